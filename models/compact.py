"""Smaller and faster model files: float16 storage, int8 fully connected layer.

:func:`compact_onnx` rewrites every large float32 initializer of an ONNX file
as float16 followed by a Cast back to float32 at the start of the graph;
onnxruntime folds the Cast when it loads the file, so inference runs in
float32 on the float16-rounded weights (relative change about 5e-4 per
weight). The CNN's last layer (1000 modes x ~9,900 pupil pixels) goes from
40 MB to 20 MB. :func:`compact_linear` does the same for a linear model's
matrix (``LinearModel.load`` reads either).

:func:`quantize_onnx` makes an int8 CNN: onnxruntime's dynamic quantisation
of the MatMul/Gemm nodes (int8 weights, the activations quantised per call),
which in this U-net is the last layer, the memory-bound part of the
inference. Measured on the 1000-mode CNN here: batch-1 latency 2.35 ms ->
0.81 ms, file 51 -> 13 MB, the mean residual on held-out data within 1%.
The rtcd metadata is kept.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from .errors import ModelError


def compact_onnx(src: str, dst: str, min_elements: int = 100_000) -> dict:
    """Write ``dst``: ``src`` with large float32 initializers stored as float16.

    Returns the names converted and the sizes before and after (bytes).
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    model = onnx.load(src)
    graph = model.graph
    converted = []
    casts = []
    for init in list(graph.initializer):
        if init.data_type != TensorProto.FLOAT:
            continue
        arr = numpy_helper.to_array(init)
        if arr.size < min_elements:
            continue
        half = numpy_helper.from_array(arr.astype(np.float16), init.name + "_fp16")
        graph.initializer.remove(init)
        graph.initializer.append(half)
        casts.append(helper.make_node("Cast", [half.name], [init.name], to=TensorProto.FLOAT,
                                      name=f"rtcd_fp16_cast_{len(casts)}"))
        converted.append(init.name)
    for node in reversed(casts):
        graph.node.insert(0, node)
    tmp = dst + ".tmp"
    onnx.save(model, tmp)
    os.replace(tmp, dst)
    return {"converted": converted, "bytes_before": os.path.getsize(src),
            "bytes_after": os.path.getsize(dst)}


def compact_linear(src: str, dst: str) -> dict:
    """Write ``dst``: the linear model ``src`` with its matrix stored as float16."""
    from .linear import LinearModel
    model = LinearModel.load(src)
    model.save(dst, matrix_dtype=np.float16)
    try:
        LinearModel.load(dst)
    except ModelError:
        os.unlink(dst)
        raise
    return {"bytes_before": os.path.getsize(src), "bytes_after": os.path.getsize(dst)}


def quantize_onnx(src: str, dst: str) -> dict:
    """Write ``dst``: ``src`` with its MatMul/Gemm weights in int8 (dynamic quantisation)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from .onnx_backend import load_reconstructor
    tmp = dst + ".tmp.onnx"
    quantize_dynamic(src, tmp, op_types_to_quantize=["MatMul", "Gemm"],
                     weight_type=QuantType.QInt8)
    try:
        a, b = load_reconstructor(src), load_reconstructor(tmp)
    except ModelError:
        os.unlink(tmp)
        raise
    if not b.preprocess_params.same_as(a.preprocess_params) or b.n_modes != a.n_modes:
        os.unlink(tmp)
        raise ModelError(f"{src}: quantisation lost the rtcd metadata")
    os.replace(tmp, dst)
    return {"bytes_before": os.path.getsize(src), "bytes_after": os.path.getsize(dst)}


def main(argv=None) -> int:
    """``python -m models.compact {fp16,int8,linear} SRC DST``: write the compact file."""
    import argparse
    import json
    p = argparse.ArgumentParser(prog="python -m models.compact",
                                description="smaller and faster model files")
    p.add_argument("kind", choices=("fp16", "int8", "linear"),
                   help="fp16: ONNX weights stored as float16; int8: ONNX fully connected "
                        "layer quantised; linear: a linear model's matrix as float16")
    p.add_argument("src")
    p.add_argument("dst")
    args = p.parse_args(argv)
    fn = {"fp16": compact_onnx, "int8": quantize_onnx, "linear": compact_linear}[args.kind]
    try:
        print(json.dumps(fn(args.src, args.dst)))
    except (ModelError, OSError) as exc:
        print(f"models.compact: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
