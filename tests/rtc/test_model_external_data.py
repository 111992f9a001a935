"""The reconstructor process runs after a restart the model it loaded or none: an ONNX
model's external data file (a .data file beside the .onnx) counts as the model."""

import os

import numpy as np
import pytest

from models.errors import ModelError
from models.linear import LinearModel

from rtc_helpers import write_config

onnx = pytest.importorskip("onnx")


def _external_data_model(assets, tmp_path):
    """A network of the test loop, stamped, its weights in net.onnx.data."""
    from foreign_nets import lowmode_linear_net

    from models.stamp import stamp_onnx
    foreign, stamped = tmp_path / "foreign.onnx", tmp_path / "stamped.onnx"
    lowmode_linear_net(foreign, LinearModel.load(assets["model"]))
    stamp_onnx(str(foreign), str(stamped), assets["model"],
               m2c=np.load(assets["m2c"]))
    path = tmp_path / "net.onnx"
    onnx.save(onnx.load(str(stamped)), str(path), save_as_external_data=True,
              location="net.onnx.data")   # the large tensors (a Reshape's shape stays)
    return str(path), tmp_path / "net.onnx.data"


class _Reached(Exception):
    """The setup got past its model check, to waiting for the camera."""


def _setup(cfg, loaded=None):
    """The reconstructor's setup (of a restart when ``loaded``, the sha256 the previous
    process reported) up to its model check; the worker when it got past it."""
    from rtc.procs.reconstructor import ReconstructorWorker
    worker = ReconstructorWorker({"config": cfg, "name": "reconstructor",
                                  "process": cfg["reconstructor"]["process"],
                                  "daemon_pid": os.getpid(),
                                  **({"model_sha256": loaded} if loaded else {})})
    try:
        worker.setup()
    except _Reached:
        return worker
    raise AssertionError("the setup went on without a camera")


def test_a_restart_after_the_external_data_changed_is_refused_naming_it(tmp_path, assets,
                                                                        monkeypatch):
    """A changed net.onnx.data beside an unchanged net.onnx: the restarted process ran
    the new weights unchecked (only the .onnx was hashed)."""
    from rtc.config import load_config
    model, data = _external_data_model(assets, tmp_path)
    config = load_config(write_config(tmp_path / "rtcd.yaml", assets,
                                      reconstructor={"model": model}))

    def no_camera(*args, **kwargs):
        raise _Reached
    monkeypatch.setattr("rtc.procs.reconstructor.Reader.wait_for", no_camera)
    loaded = _setup(config).model_sha256        # the first process's
    assert _setup(config, loaded).model_sha256 == loaded   # the same files: it runs
    kept = data.read_bytes()
    weights = np.frombuffer(kept, np.uint8).copy()
    weights[-1] ^= 0x40                         # another weight; net.onnx itself unchanged
    data.write_bytes(weights.tobytes())
    with pytest.raises(ModelError, match=r"net\.onnx or its external data file "
                                         r"net\.onnx\.data: changed on disk since the loop "
                                         r"loaded it .*put those files back"):
        _setup(config, loaded)
    data.unlink()
    with pytest.raises(ModelError, match=r"net\.onnx: its external data file "
                                         r"'net\.onnx\.data' \(.*\) is missing"):
        _setup(config, loaded)
    data.write_bytes(kept)
    assert _setup(config, loaded).model_sha256 == loaded
