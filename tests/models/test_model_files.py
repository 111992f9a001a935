"""models.model_files: an ONNX model's external data files are part of its sha256, read
from the protobuf without the onnx package, and a missing one is named."""

import os

import numpy as np
import pytest

from models.errors import ModelError
from models.metadata import file_sha256
from models.model_files import external_data_locations, model_sha256

onnx = pytest.importorskip("onnx")     # to write the test models; rtcd reads them without


def _model():
    """y = (x @ W + c) + (If(cond): t else e): tensors in an initializer, in a node
    attribute and in the attributes of two subgraphs."""
    from onnx import TensorProto, helper, numpy_helper

    def const(name, value):
        return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(
            np.asarray(value, np.float32), name + "_v"))

    f = TensorProto.FLOAT
    branch = [helper.make_graph([const(n, np.full(3, v))], n, [],
                                [helper.make_tensor_value_info(n, f, [3])])
              for n, v in (("t", 0.0), ("e", 1.0))]
    nodes = [helper.make_node("MatMul", ["x", "W"], ["m"]), const("c", np.full(3, 2.0)),
             helper.make_node("Add", ["m", "c"], ["a"]),
             helper.make_node("If", ["cond"], ["i"], then_branch=branch[0],
                              else_branch=branch[1]),
             helper.make_node("Add", ["a", "i"], ["y"])]
    graph = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("x", f, [1, 4])],
        [helper.make_tensor_value_info("y", f, [1, 3])],
        initializer=[numpy_helper.from_array(np.ones((4, 3), np.float32), "W"),
                     numpy_helper.from_array(np.array(True), "cond")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def test_a_model_in_one_file_hashes_as_the_file(tmp_path):
    path = tmp_path / "one.onnx"
    onnx.save(_model(), str(path))
    assert external_data_locations(path) == []
    assert model_sha256(path) == file_sha256(path)
    junk = tmp_path / "junk.onnx"            # not a protobuf: its loader says so, not this
    junk.write_bytes(os.urandom(500))
    assert model_sha256(junk) == file_sha256(junk)
    assert model_sha256(tmp_path / "none.onnx") is None
    npz = tmp_path / "m.npz"
    npz.write_bytes(b"PK....")
    assert model_sha256(npz) == file_sha256(npz)


def test_external_data_files_are_found_and_hashed(tmp_path):
    """A changed .data file beside an unchanged .onnx used to leave the model's sha256 as
    it was: a restarted reconstructor ran other weights under the same sha256."""
    from onnx.external_data_helper import convert_model_to_external_data
    model = _model()
    convert_model_to_external_data(model, all_tensors_to_one_file=False, size_threshold=0,
                                   convert_attribute=True)
    path = tmp_path / "ext.onnx"
    onnx.save(model, str(path))
    # every tensor, the subgraphs' among them, as onnx itself lists them
    assert external_data_locations(path) == ["W", "c_v", "cond", "e_v", "t_v"]
    shared = _model()
    path2 = tmp_path / "shared.onnx"
    onnx.save(shared, str(path2), save_as_external_data=True, location="shared.onnx.data",
              size_threshold=0)
    assert external_data_locations(path2) == ["shared.onnx.data"]
    before, onnx_before = model_sha256(path2), file_sha256(path2)
    assert before != onnx_before
    data = tmp_path / "shared.onnx.data"
    weights = bytearray(data.read_bytes())
    weights[0] ^= 1
    data.write_bytes(bytes(weights))
    assert file_sha256(path2) == onnx_before and model_sha256(path2) != before
    weights[0] ^= 1
    data.write_bytes(bytes(weights))
    assert model_sha256(path2) == before
    data.unlink()
    with pytest.raises(ModelError, match=r"shared\.onnx: its external data file "
                                         r"'shared\.onnx\.data' \(.*shared\.onnx\.data\) "
                                         "is missing"):
        model_sha256(path2)


def test_an_experiments_cached_runs_are_not_reused_for_other_external_data(tmp_path):
    """`rtcd experiment --resume` (and `rtcd loop-dataset`'s resume) identified a model by
    its .onnx file alone: new weights in its .data file reused the old weights' runs."""
    from rtc.experiment import run_signature
    path = tmp_path / "net.onnx"
    onnx.save(_model(), str(path), save_as_external_data=True, location="net.onnx.data",
              size_threshold=0)
    config = tmp_path / "c.yaml"
    config.write_text("x: 1\n")
    before = run_signature(str(path), 100, 10, {}, str(config))
    data = tmp_path / "net.onnx.data"
    weights = bytearray(data.read_bytes())
    weights[0] ^= 1
    data.write_bytes(bytes(weights))
    assert run_signature(str(path), 100, 10, {}, str(config)) != before
