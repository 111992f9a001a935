"""An int8 matrix-vector product for the linear reconstructor (onnxruntime).

The float32 reconstruction matrix of 1000 modes over the ~9,000 pupil pixels
is 36 MB: at batch 1 its product is bound by memory bandwidth (about 1.4 ms
on one core here). Stored as int8 with one scale per mode, and with the
input vector quantised per frame (dynamic, asymmetric uint8: the scale
follows each frame's range, so small residuals keep their resolution), the
matrix is 9 MB and the product about 3x faster. The relative error of the
output is about 1% for a Gaussian input (``benchmarks/inference.py`` and the
tests measure it): far below the loop's noise, and the loop integrates it
away with the residual.

The int8 levels are stored offset by 128, as uint8 with a zero point of 128,
so that onnxruntime multiplies uint8 by uint8. Its uint8 x int8 kernel on
x86 CPUs without VNNI (AVX2) adds pairs of products in 16 bits, which
saturate: with onnxruntime 1.32 that raised the error of a 2000 x 100
product of Gaussian numbers from 1.1% to 2.5% (9056 x 1000: 1.2% -> 1.4%).
The uint8 x uint8 kernel widens before it multiplies and is exact, for
about 15% more time (235 against 200 us for 9056 x 1000 on this machine).
"""

from __future__ import annotations

import numpy as np

from .errors import ModelError


def quantize_columns(R: np.ndarray, zero_point: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """int8 matrix and per-column (per-mode) float32 scales with ``R ~ Rq * scale``.

    With ``zero_point=128`` the levels come back offset by 128 as uint8 (see the
    module docstring). One float32 scratch matrix is worked in place: each
    temporary of the size of ``R`` (36 MB for the shipped model) is given back to
    the system with the interpreter lock held, about a millisecond, which the hot
    loop of a process loading a model in its control thread waits out.
    """
    R = np.asarray(R, dtype=np.float32)
    if zero_point not in (0, 128):
        raise ValueError(f"zero_point must be 0 (int8) or 128 (uint8), got {zero_point}")
    work = np.abs(R)
    scale = work.max(axis=0) / np.float32(127.0)
    scale[scale == 0] = 1.0
    np.divide(R, scale, out=work)
    np.rint(work, out=work)
    np.clip(work, -127, 127, out=work)
    if zero_point:
        work += zero_point
    return work.astype(np.uint8 if zero_point else np.int8), scale


class Int8MatVec:
    """``out = x @ R`` with R stored as int8, run by onnxruntime with bound buffers.

    Parameters
    ----------
    R : ndarray (n_in, n_out) float32
        The matrix.
    threads : int
        onnxruntime intra-op threads.

    Attributes
    ----------
    input : ndarray (n_in,) float32
        Write the vector here, then call :meth:`run` (no copy, no allocation).
    """

    def __init__(self, R: np.ndarray, threads: int = 1):
        try:
            import onnxruntime as ort
            from onnx import TensorProto, helper, numpy_helper
        except ImportError as exc:  # pragma: no cover - both are dependencies
            raise ModelError(f"int8 reconstruction needs onnx and onnxruntime ({exc})") from None
        n_in, n_out = R.shape
        Ru, scale = quantize_columns(R, zero_point=128)     # see the module docstring
        # the 9 MB of levels go to onnxruntime as an OrtValue, not inside the model's
        # protobuf: building and serialising that copied them twice with the GIL held
        # (4 ms each for the shipped model), stalling the hot loop during a swap
        levels = TensorProto(name="Rq", data_type=TensorProto.UINT8, dims=list(Ru.shape),
                             data_location=TensorProto.EXTERNAL)
        levels.external_data.add(key="location", value="rtcd-int8-levels")
        nodes = [
            helper.make_node("DynamicQuantizeLinear", ["x"], ["xq", "xs", "xz"]),
            helper.make_node("MatMulInteger", ["xq", "Rq", "xz", "Rz"], ["acc"]),
            helper.make_node("Cast", ["acc"], ["accf"], to=TensorProto.FLOAT),
            helper.make_node("Mul", ["xs", "ws"], ["s"]),
            helper.make_node("Mul", ["accf", "s"], ["y"]),
        ]
        graph = helper.make_graph(
            nodes, "rtcd_int8_mvm",
            [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, n_in])],
            [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, n_out])],
            [levels, numpy_helper.from_array(scale, "ws"),
             numpy_helper.from_array(np.full(n_out, 128, np.uint8), "Rz")])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # backed by Ru's memory, which stays alive here until the session has copied it
        levels_value = ort.OrtValue.ortvalue_from_numpy(Ru)
        so.add_external_initializers(["Rq"], [levels_value])
        blob = model.SerializeToString()
        self.model_bytes = len(blob)        # the graph alone: the levels are not in it
        self._session = ort.InferenceSession(blob, so, providers=["CPUExecutionProvider"])
        del levels_value, Ru, blob
        self._x = np.zeros((1, n_in), np.float32)
        self._y = np.zeros((1, n_out), np.float32)
        self.input = self._x[0]
        self.output = self._y[0]
        self._binding = self._session.io_binding()
        self._binding.bind_ortvalue_input("x", ort.OrtValue.ortvalue_from_numpy(self._x))
        self._binding.bind_ortvalue_output("y", ort.OrtValue.ortvalue_from_numpy(self._y))

    def run(self, out: np.ndarray) -> np.ndarray:
        """Compute ``input @ R`` into ``out`` (n_out,) float32."""
        self._session.run_with_iobinding(self._binding)
        np.copyto(out, self.output)
        return out
