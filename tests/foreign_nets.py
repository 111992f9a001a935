"""Small ONNX networks "built elsewhere" (with onnx.helper, no torch) for the stamp tests."""

import numpy as np


def pooled_linear_net(path, n_modes, crop_size=64, weights=None, batch="batch",
                      elem_type=None, extra_output=False, metadata=None):
    """Input (batch, 4, S, S) -> mean of each crop (batch, 4) -> @ W (4, n_modes).

    Returns W, so a test can compute the expected output."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    elem = TensorProto.FLOAT if elem_type is None else elem_type
    w = (np.arange(4 * n_modes, dtype=np.float32).reshape(4, n_modes) / n_modes
         if weights is None else np.asarray(weights, np.float32))
    nodes = [helper.make_node("ReduceMean", ["x"], ["m"], axes=[2, 3], keepdims=0),
             helper.make_node("MatMul", ["m", "W"], ["y"])]
    outputs = [helper.make_tensor_value_info("y", elem, [batch, n_modes])]
    if extra_output:
        outputs.append(helper.make_tensor_value_info("m", elem, [batch, 4]))
    graph = helper.make_graph(
        nodes, "foreign", [helper.make_tensor_value_info("x", elem, [batch, 4, crop_size,
                                                                      crop_size])],
        outputs, initializer=[numpy_helper.from_array(
            w.astype(np.float64) if elem == TensorProto.DOUBLE else w, "W")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in (metadata or {}).items():
        model.metadata_props.add(key=k, value=v)
    onnx.save(model, str(path))
    return w
