"""Smaller and faster model files: float16 storage, int8 or 4-bit fully connected layer.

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

:func:`quantize_onnx_nbits` (``int4``, the shipped CNN) stores the fully
connected layer's weights in 4 bits, blockwise (one float32 scale per
``block`` consecutive input pixels of each mode, symmetric, zero point 8,
the scale chosen per block for the least squared error),
as onnxruntime's ``com.microsoft.MatMulNBits`` operator; with
``accuracy_level=4`` the activations are quantised to int8 per block too, so
a faint pixel is not rounded against the brightest one of the whole image,
which is what the per-tensor activation quantisation of ``int8`` does (on the
shipped CNN the int8 file's residual from 0.2 to 20 nm is 12-78% above
float32; the 4-bit one's 0.5-3.2%, see ``models/report`` and the README). Half the bytes of
int8 to read per frame: the last layer is bound by memory bandwidth.

:func:`gather_as_elements` (applied by every function here and by
:func:`models.export.export_onnx`; ``gather`` alone for an older file)
selects the valid pixels with ``GatherElements`` instead of ``Gather``:
the same values, about 120 us sooner per frame on this project's machine.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from .errors import ModelError, check_out_file


def compact_onnx(src: str, dst: str, min_elements: int = 100_000) -> dict:
    """Write ``dst``: ``src`` with large float32 initializers stored as float16.

    Returns the names converted and the sizes before and after (bytes).
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    model = onnx.load(src)
    gather_as_elements(model)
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
    """Write ``dst``: ``src`` with its MatMul/Gemm weights in 8 bits (dynamic quantisation).

    The weights are uint8 with a zero point (onnxruntime's uint8 x uint8
    kernel): its uint8 x int8 kernel saturates on AVX2 CPUs (see
    :mod:`models.quantized`).
    """
    from onnxruntime.quantization import QuantType, quantize_dynamic
    tmp = dst + ".tmp.onnx"
    quantize_dynamic(src, tmp, op_types_to_quantize=["MatMul", "Gemm"],
                     weight_type=QuantType.QUInt8)
    import onnx
    model = onnx.load(tmp)
    if gather_as_elements(model):
        onnx.save(model, tmp)
    _install_if_same_model(src, tmp, dst)
    return {"bytes_before": os.path.getsize(src), "bytes_after": os.path.getsize(dst)}


def _install_if_same_model(src: str, tmp: str, dst: str, exact: bool = False) -> None:
    """Rename the rewritten ``tmp`` to ``dst`` if it loads with ``src``'s rtcd metadata
    (and, with ``exact``, gives bit-identical outputs: :func:`_check_same_outputs`)."""
    from .onnx_backend import load_reconstructor
    try:
        a, b = load_reconstructor(src), load_reconstructor(tmp)
        if not b.preprocess_params.same_as(a.preprocess_params) or b.n_modes != a.n_modes:
            raise ModelError(f"{src}: quantisation lost the rtcd metadata")
        if exact:
            _check_same_outputs(src, a, b)
    except ModelError:
        os.unlink(tmp)
        raise
    os.replace(tmp, dst)


GATHER_MIN_INDICES = 1000
"""Gathers of at least this many columns are rewritten by :func:`gather_as_elements`."""


def gather_as_elements(model) -> list[str]:
    """Rewrite, in place, each column selection of a 2-D tensor as GatherElements.

    The CNN selects its fully connected layer's input, the valid pupil
    pixels, with ``Gather(flat, index, axis=1)`` (``index_select`` in torch).
    onnxruntime copies a Gather's output element by element when each index
    selects a single value: about 120 us for the 13,407 pixels of the shipped
    CNN on this project's 2-core machine. ``GatherElements`` with the index
    expanded to ``(batch, K)`` gives the same values (a copy, exact) in about
    8 us. Only Gathers on axis 1 of a rank-2 tensor by a constant 1-D index
    of at least :data:`GATHER_MIN_INDICES` entries are rewritten.

    Returns the names of the rewritten nodes (empty when there is none).
    """
    import onnx
    from onnx import helper, numpy_helper
    if any(o.version < 15 for o in model.opset_import if o.domain in ("", "ai.onnx")):
        return []            # Shape's start and end need opset 15; rtcd exports 17
    graph = model.graph
    inits = {i.name: i for i in graph.initializer}
    try:
        inferred = onnx.shape_inference.infer_shapes(model).graph
    except Exception:        # an unknown operator's inference failing: leave the file as it is
        return []
    ranks = {v.name: len(v.type.tensor_type.shape.dim)
             for v in list(inferred.value_info) + list(inferred.input)
             if v.type.tensor_type.HasField("shape")}
    done = []
    for node in list(graph.node):
        if node.op_type != "Gather" or node.domain not in ("", "ai.onnx"):
            continue
        axis = next((helper.get_attribute_value(a) for a in node.attribute if a.name == "axis"),
                    0)
        data, index = node.input
        init = inits.get(index)
        if axis not in (1, -1) or ranks.get(data) != 2 or init is None or len(init.dims) != 1 \
                or init.dims[0] < GATHER_MIN_INDICES:
            continue
        values = numpy_helper.to_array(init)
        if values.dtype not in (np.int32, np.int64):
            continue
        tag = (node.name or node.output[0]).strip("/").replace("/", "_")
        shared = sum(1 for n in graph.node for i in n.input if i == index) > 1 \
            or any(i.name == index for i in graph.input)
        # the same name when no other node reads it (models.cnn.load_onnx_model finds
        # the CNN's valid pixels by it), now of shape (1, K)
        row = numpy_helper.from_array(values.reshape(1, -1),
                                      f"{index}_row" if shared else index)
        width = numpy_helper.from_array(np.array([values.size], np.int64), f"{tag}_width")
        if not shared:
            graph.initializer.remove(init)
        graph.initializer.extend([row, width])
        new = [helper.make_node("Shape", [data], [f"{tag}_batch"], start=0, end=1,
                                name=f"{tag}_batch"),
               helper.make_node("Concat", [f"{tag}_batch", width.name], [f"{tag}_shape"],
                                axis=0, name=f"{tag}_shape"),
               helper.make_node("Expand", [row.name, f"{tag}_shape"], [f"{tag}_index"],
                                name=f"{tag}_index"),
               helper.make_node("GatherElements", [data, f"{tag}_index"], list(node.output),
                                axis=1, name=f"{tag}_elements")]
        at = list(graph.node).index(node)
        graph.node.remove(node)
        for j, nd in enumerate(new):
            graph.node.insert(at + j, nd)
        done.append(node.name or node.output[0])
    return done


def rewrite_gather(src: str, dst: str) -> dict:
    """Write ``dst``: ``src`` with :func:`gather_as_elements` applied, checked exact.

    For CNN files exported before the rewrite (exports and compactions now
    apply it themselves). The result must give bit-identical outputs to
    ``src`` on random images, at batch 1 and 3, or nothing is written.
    """
    import onnx
    model = onnx.load(src)
    done = gather_as_elements(model)
    if not done:
        raise ModelError(f"{src}: no column Gather to rewrite (rewritten already, or not "
                         f"an rtcd CNN)")
    tmp = dst + ".tmp.onnx"
    onnx.save(model, tmp)
    _install_if_same_model(src, tmp, dst, exact=True)
    return {"rewritten": done, "bytes_before": os.path.getsize(src),
            "bytes_after": os.path.getsize(dst)}


def _check_same_outputs(src: str, a, b) -> None:
    """Raise ModelError unless the loaded models ``a`` (of ``src``) and ``b`` give
    identical outputs on random images."""
    rng = np.random.default_rng(0)
    single = rng.uniform(0.0, 1.0, a.input_shape).astype(np.float32)
    batch = rng.uniform(0.0, 1.0, (3,) + a.input_shape).astype(np.float32)
    for x, ya, yb in ((single, a.apply(single), b.apply(single)),
                      (batch, a.predict(batch), b.predict(batch))):
        if ya.shape != yb.shape or not np.array_equal(ya, yb):
            raise ModelError(f"{src}: the rewritten graph's output differs (batch "
                             f"{1 if x.ndim == 3 else len(x)}); nothing written")


NBITS_BLOCK = 32
"""Input pixels per scale of a 4-bit weight row (the accuracy/speed trade, see the README)."""


SCALE_SEARCH = tuple(np.round(np.linspace(1.0, 0.5, 26), 3))
"""Fractions of the largest-magnitude scale :func:`quantize_blockwise` tries (1.0 first)."""


def _block_scales(blocks: np.ndarray, qmax: int, search: bool) -> np.ndarray:
    """Scales (..., n_blocks) of blocks (..., n_blocks, block): see :func:`quantize_blockwise`."""
    amax = np.abs(blocks).max(axis=-1)
    scales = np.where(amax > 0, amax / qmax, 1.0).astype(np.float32)
    if search:
        base = scales
        best = np.sum((_levels(blocks, base, qmax) * base[..., None] - blocks) ** 2, axis=-1)
        for f in SCALE_SEARCH[1:]:
            trial = base * np.float32(f)
            err = np.sum((_levels(blocks, trial, qmax) * trial[..., None] - blocks) ** 2,
                         axis=-1)
            better = err < best
            scales, best = np.where(better, trial, scales), np.minimum(err, best)
    return scales


def _levels(values: np.ndarray, scales: np.ndarray, qmax: int) -> np.ndarray:
    """Symmetric rounding to ``[-qmax, qmax]`` steps (a clipped block stays unbiased)."""
    return np.clip(np.rint(values / scales[..., None]), -qmax, qmax)


def _compensated_levels(w: np.ndarray, hessian: np.ndarray, block: int, qmax: int,
                        search: bool, damp: float):
    """Levels and scales of (N, K) weights rounded one input column at a time, each
    column's rounding error spread on the columns not yet rounded (Frantar et al.
    2022, "GPTQ") so that ``||(W - Q) X||`` is least for inputs X whose Gram matrix
    is ``hessian`` (K, K); a block's scale is chosen when its first column is reached."""
    n, k = w.shape
    h = np.array(hessian, dtype=np.float64)
    if h.shape != (k, k):
        raise ValueError(f"hessian must be ({k}, {k}) for this weight, got {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ValueError("hessian has non-finite values")
    dead = np.diag(h) <= 0
    h[dead, dead] = 1.0
    h[np.diag_indices(k)] += damp * float(np.mean(np.diag(h)))
    try:
        upper = np.linalg.cholesky(np.linalg.inv(h)).T       # inv(h) = upper.T @ upper
    except np.linalg.LinAlgError:
        raise ValueError("hessian is not positive definite") from None
    work = np.array(w, dtype=np.float64)
    work[:, dead] = 0.0
    n_blocks = -(-k // block)
    levels = np.zeros((n, n_blocks * block), np.int16)
    scales = np.empty((n, n_blocks), np.float32)
    for b in range(n_blocks):
        a, e = b * block, min((b + 1) * block, k)
        chunk = np.zeros((n, block))
        chunk[:, :e - a] = work[:, a:e]
        scales[:, b] = _block_scales(chunk[:, None, :], qmax, search)[:, 0]
        sc = scales[:, b].astype(np.float64)
        err = np.empty((n, e - a))
        for j in range(a, e):
            q = _levels(work[:, j:j + 1], sc, qmax)[:, 0]
            levels[:, j] = q
            err[:, j - a] = (work[:, j] - q * sc) / upper[j, j]
            work[:, j + 1:e] -= np.outer(err[:, j - a], upper[j, j + 1:e])
        work[:, e:] -= err @ upper[a:e, e:]
    return levels.reshape(n, n_blocks, block), scales


def quantize_blockwise(w: np.ndarray, bits: int = 4, block: int = NBITS_BLOCK,
                       search: bool = True, hessian: np.ndarray | None = None,
                       damp: float = 0.01):
    """Blockwise symmetric quantisation of a (N, K) weight, MatMulNBits layout.

    Each row is cut into ``ceil(K / block)`` blocks (the last padded with
    zeros); a block's values are stored as ``clip(round(w / scale))
    + 2**(bits-1)``, two per byte for 4 bits (the first in the low nibble).
    Without ``search`` the scale is the block's largest magnitude over
    ``2**(bits-1) - 1`` (nothing clipped, every value within half a step);
    with it (the default) each block takes, of the scales ``f`` times that for
    ``f`` in ``SCALE_SEARCH``, the one with the least squared error: a finer
    step for the many small weights at the cost of clipping the few largest
    (on the shipped CNN's last layer 11% less squared error than ``f = 1``).

    With ``hessian`` (the (K, K) Gram matrix of the layer's inputs, e.g.
    ``models.refit --save-gram``) the columns are rounded in order and each
    one's error is compensated on the columns still to come, which minimises
    the error of the layer's *output* on such inputs instead of the weights'
    own error; ``damp`` (a fraction of the mean diagonal) keeps its inverse
    well conditioned.

    Returns
    -------
    packed : numpy.ndarray
        uint8 (N, n_blocks, block * bits // 8).
    scales : numpy.ndarray
        float32 (N, n_blocks).
    """
    if bits not in (4, 8):
        raise ValueError(f"bits must be 4 or 8, got {bits}")
    if block < 16 or block & (block - 1):
        raise ValueError(f"block must be a power of 2 >= 16, got {block}")
    w = np.asarray(w, dtype=np.float32)
    n, k = w.shape
    qmax = 2 ** (bits - 1) - 1
    if hessian is not None:
        q, scales = _compensated_levels(w, hessian, block, qmax, search, damp)
    else:
        n_blocks = -(-k // block)
        padded = np.zeros((n, n_blocks * block), np.float32)
        padded[:, :k] = w
        blocks = padded.reshape(n, n_blocks, block)
        scales = _block_scales(blocks, qmax, search)
        q = _levels(blocks, scales, qmax).astype(np.int16)
    q = (q + 2 ** (bits - 1)).astype(np.uint8)
    if bits == 4:
        q = (q[..., 0::2] | (q[..., 1::2] << 4)).astype(np.uint8)
    return np.ascontiguousarray(q), scales


def dequantize_blockwise(packed: np.ndarray, scales: np.ndarray, bits: int, k: int) -> np.ndarray:
    """The float32 (N, K) weight that :func:`quantize_blockwise` output stands for."""
    packed = np.asarray(packed, dtype=np.uint8)
    n, n_blocks = packed.shape[:2]
    if bits == 4:
        q = np.empty(packed.shape[:2] + (2 * packed.shape[2],), np.uint8)
        q[..., 0::2] = packed & 0x0F
        q[..., 1::2] = packed >> 4
    else:
        q = packed
    scales = np.asarray(scales, dtype=np.float32).reshape(n, n_blocks)
    w = (q.astype(np.float32) - 2 ** (bits - 1)) * scales[..., None]
    return np.ascontiguousarray(w.reshape(n, -1)[:, :k])


def _fully_connected_nodes(graph, inits: dict, min_elements: int):
    """(node, weight name, (N, K) float32 weight, bias name or None) of each large FC."""
    from onnx import helper, numpy_helper
    found = []
    for node in graph.node:
        if node.op_type not in ("Gemm", "MatMul") or len(node.input) < 2:
            continue
        init = inits.get(node.input[1])
        if init is None or init.data_type != 1 or np.prod(init.dims) < min_elements:
            continue
        w = numpy_helper.to_array(init)
        bias = None
        if node.op_type == "Gemm":
            attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
            if attrs.get("transA", 0) or attrs.get("alpha", 1.0) != 1.0 \
                    or attrs.get("beta", 1.0) != 1.0:
                raise ModelError(f"Gemm node {node.name!r}: only alpha = beta = 1 without "
                                 f"transA can be quantised, got {attrs}")
            w = w if attrs.get("transB", 0) else w.T
            bias = node.input[2] if len(node.input) > 2 and node.input[2] else None
        else:
            w = w.T          # MatMul: (K, N)
        found.append((node, node.input[1], np.ascontiguousarray(w, dtype=np.float32), bias))
    return found


def quantize_onnx_nbits(src: str, dst: str, bits: int = 4, block: int = NBITS_BLOCK,
                        accuracy_level: int = 4, min_elements: int = 100_000,
                        search: bool = True, hessian: np.ndarray | None = None) -> dict:
    """Write ``dst``: ``src`` with its large fully connected weights as MatMulNBits.

    ``search`` and ``hessian`` are :func:`quantize_blockwise`'s (``search``
    False: largest-magnitude scales; ``hessian``, the Gram matrix of the layer's
    input, for a file with one such layer: rounding errors compensated).

    ``src`` must hold the weights in float32 (an exported CNN, not an already
    compacted file). ``accuracy_level`` is onnxruntime's: 4 computes in int8
    with the activations quantised per block, 0 in float32 on the dequantised
    weights (slower; the reference the tests compare with).

    Raises
    ------
    ModelError
        When ``src`` has no float32 fully connected weight of at least
        ``min_elements`` values, or the result loses the rtcd metadata.
    """
    import onnx
    from onnx import helper, numpy_helper
    if accuracy_level not in (0, 1, 2, 3, 4):
        raise ValueError(f"accuracy_level must be 0-4, got {accuracy_level}")
    model = onnx.load(src)
    gather_as_elements(model)
    graph = model.graph
    inits = {i.name: i for i in graph.initializer}
    found = _fully_connected_nodes(graph, inits, min_elements)
    if not found:
        raise ModelError(f"{src}: no float32 fully connected weight of at least {min_elements} "
                         f"values (is it already compacted?)")
    if hessian is not None and len(found) != 1:
        raise ModelError(f"{src}: a hessian is for a file with one fully connected layer, "
                         f"this one has {len(found)}")
    quantised = []
    for node, wname, w, bias in found:
        n, k = w.shape
        try:
            packed, scales = quantize_blockwise(w, bits, block, search=search, hessian=hessian)
        except ValueError as exc:
            raise ModelError(f"{src}: layer {wname} ({n} x {k}): {exc}") from None
        qname, sname = wname + "_nbits_q", wname + "_nbits_scales"
        graph.initializer.remove(inits[wname])
        graph.initializer.extend([numpy_helper.from_array(packed, qname),
                                  numpy_helper.from_array(scales.ravel(), sname)])
        out = node.output[0]
        mm_out = out + "_nbits" if bias else out
        new = [helper.make_node("MatMulNBits", [node.input[0], qname, sname], [mm_out],
                                domain="com.microsoft", name=(node.name or wname) + "_nbits",
                                K=k, N=n, bits=bits, block_size=block,
                                accuracy_level=accuracy_level)]
        if bias:
            new.append(helper.make_node("Add", [mm_out, bias], [out],
                                        name=(node.name or wname) + "_bias"))
        at = list(graph.node).index(node)
        graph.node.remove(node)
        for j, nd in enumerate(new):
            graph.node.insert(at + j, nd)
        quantised.append(wname)
    if not any(o.domain == "com.microsoft" for o in model.opset_import):
        model.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    tmp = dst + ".tmp.onnx"
    onnx.save(model, tmp)
    _install_if_same_model(src, tmp, dst)
    return {"quantised": quantised, "bits": bits, "block": block,
            "accuracy_level": accuracy_level, "scale_search": bool(search),
            "error_compensation": hessian is not None,
            "bytes_before": os.path.getsize(src),
            "bytes_after": os.path.getsize(dst)}


def main(argv=None) -> int:
    """``python -m models.compact {fp16,int8,int4,linear} SRC DST``: write the compact file."""
    import argparse
    import json
    p = argparse.ArgumentParser(prog="python -m models.compact",
                                description="smaller and faster model files")
    p.add_argument("kind", choices=("fp16", "int8", "int4", "linear", "gather"),
                   help="fp16: ONNX weights stored as float16; int8: ONNX fully connected "
                        "layer quantised (per-tensor activations); int4: the fully connected "
                        "layer in 4 bits, blockwise (the shipped CNN); linear: a linear "
                        "model's matrix as float16; gather: only the CNN's pixel selection "
                        "rewritten as GatherElements (exact, faster; for files exported "
                        "before it, the others do it too)")
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--block", type=int, default=None,
                   help=f"int4: input pixels per scale (power of 2 >= 16, default {NBITS_BLOCK})")
    p.add_argument("--no-scale-search", action="store_true",
                   help="int4: each block's scale from its largest weight (default: the "
                        "scale of least squared error)")
    p.add_argument("--hessian", metavar="GRAM.npy",
                   help="int4: the Gram matrix of the layer's input (models.refit "
                        "--save-gram): each rounding error compensated on the weights not "
                        "yet rounded, for the least error of the layer's output")
    args = p.parse_args(argv)

    def int4(src, dst):
        hessian = None
        if args.hessian:
            try:
                hessian = np.load(args.hessian, mmap_mode="r")
            except (OSError, ValueError) as exc:
                raise ValueError(f"--hessian {args.hessian}: {exc}") from None
        return quantize_onnx_nbits(src, dst, block=args.block or NBITS_BLOCK,
                                   search=not args.no_scale_search, hessian=hessian)

    if args.kind != "int4":      # options of the 4-bit layer only: refuse, not ignore
        given = [o for o, v in (("--block", args.block is not None),
                                ("--no-scale-search", args.no_scale_search),
                                ("--hessian", args.hessian)) if v]
        if given:
            p.error(f"{', '.join(given)}: only for int4, not {args.kind}")
    suffix = ".npz" if args.kind == "linear" else ".onnx"
    if not args.dst.endswith(suffix):   # the loop tells the two kinds apart by the name
        p.error(f"{args.dst}: {args.kind} writes a{'' if suffix == '.npz' else 'n'} "
                f"{suffix} file; name it so")
    try:
        check_out_file(args.dst, args.src)
    except ValueError as exc:
        p.error(str(exc))
    fn = {"fp16": compact_onnx, "int8": quantize_onnx, "linear": compact_linear,
          "int4": int4, "gather": rewrite_gather}[args.kind]
    from google.protobuf.message import DecodeError
    from onnx.checker import ValidationError
    try:
        print(json.dumps(fn(args.src, args.dst)))
    except (ModelError, OSError, ValueError) as exc:
        print(f"models.compact: {exc}", file=sys.stderr)
        return 1
    except (DecodeError, ValidationError) as exc:
        print(f"models.compact: {args.src}: not a readable ONNX model of this kind "
              f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    from .errors import run_cli
    sys.exit(run_cli(main, "models.compact"))
