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


def slow_net(path, n_modes, crop_size=64, repeats=60, width=1024, rows=256):
    """A network whose every call costs ``repeats`` (rows x width) @ (width x width)
    products (about 0.2 s on one core with the defaults); output zeros."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    f = TensorProto.FLOAT
    inits = [numpy_helper.from_array(np.zeros((4, width), np.float32), "W1"),
             numpy_helper.from_array(np.full((width, width), 1e-3, np.float32), "W"),
             numpy_helper.from_array(np.zeros((width, n_modes), np.float32), "W2"),
             numpy_helper.from_array(np.array([rows, width], np.int64), "shape")]
    nodes = [helper.make_node("ReduceMean", ["x"], ["m"], axes=[2, 3], keepdims=0),
             helper.make_node("MatMul", ["m", "W1"], ["h0"]),
             helper.make_node("Expand", ["h0", "shape"], ["e0"])]
    prev = "e0"
    for k in range(repeats):
        nodes.append(helper.make_node("MatMul", [prev, "W"], [f"e{k + 1}"]))
        prev = f"e{k + 1}"
    nodes += [helper.make_node("ReduceMean", [prev], ["r"], axes=[0], keepdims=1),
              helper.make_node("MatMul", ["r", "W2"], ["y"])]
    graph = helper.make_graph(nodes, "slow", [helper.make_tensor_value_info(
        "x", f, [1, 4, crop_size, crop_size])], [helper.make_tensor_value_info(
            "y", f, [1, n_modes])], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


def lowmode_linear_net(path, reference, scale=1.0, n_read=10):
    """The linear model ``reference``'s reconstruction of its lowest ``n_read`` modes
    (the others 0), times ``scale``: input (batch, 4, S, S) -> valid pixels minus the
    reference's -> @ R[:, :n_read] -> (batch, n_modes). A network in nm of these modes
    at ``scale`` 1; in um at 1e-3."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper
    size = reference.preprocess_params.crop_size
    n_modes = reference.n_modes
    idx = np.flatnonzero(reference.valid_mask).astype(np.int64)
    ref = reference.reference.reshape(-1)[idx].astype(np.float32)
    select = np.eye(n_read, n_modes, dtype=np.float32)
    inits = [numpy_helper.from_array(np.array([-1, 4 * size * size], np.int64), "shape"),
             numpy_helper.from_array(idx, "idx"), numpy_helper.from_array(ref, "ref"),
             numpy_helper.from_array((reference.R[:, :n_read] * scale).astype(np.float32),
                                     "W"),
             numpy_helper.from_array(select, "E")]
    nodes = [helper.make_node("Reshape", ["x", "shape"], ["flat"]),
             helper.make_node("Gather", ["flat", "idx"], ["v"], axis=1),
             helper.make_node("Sub", ["v", "ref"], ["d"]),
             helper.make_node("MatMul", ["d", "W"], ["low"]),
             helper.make_node("MatMul", ["low", "E"], ["y"])]
    f = TensorProto.FLOAT
    graph = helper.make_graph(
        nodes, "lowmode", [helper.make_tensor_value_info("x", f, ["batch", 4, size, size])],
        [helper.make_tensor_value_info("y", f, ["batch", n_modes])], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
