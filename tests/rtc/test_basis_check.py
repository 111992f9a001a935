"""The loop refuses a model whose basis fingerprint is not its controller.m2c's, at start
and on a swap, and keeps running on the model it has."""

import numpy as np
import pytest

from models.linear import LinearModel
from models.metadata import basis_fingerprint
from rtc import protocol

from rtc_helpers import write_config


def other_basis_model(assets, tmp_path):
    """The test assets' linear model, relabelled as a model of other modes."""
    model = LinearModel.load(assets["model"])
    m2c = np.load(assets["m2c"])
    model.modes["m2c_fingerprint"] = basis_fingerprint(m2c[::-1])
    path = tmp_path / "other_basis.npz"
    model.save(path)
    return str(path)


def test_the_loop_refuses_a_model_of_other_modes_at_start(tmp_path, assets):
    from rtc.config import ConfigError, load_config
    good = write_config(tmp_path / "good.yaml", assets)
    assert load_config(good)["reconstructor"]["model"] == assets["model"]
    bad = write_config(tmp_path / "bad.yaml", assets,
                       reconstructor={"model": other_basis_model(assets, tmp_path)})
    with pytest.raises(ConfigError, match="a model of the loop's modes.*20 of its 20 modes"):
        load_config(bad)


def test_a_swap_to_a_model_of_other_modes_is_refused(rtcd_factory, assets, tmp_path):
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    d.wait_running()
    with pytest.raises(protocol.CommandError, match="not a model of the loop's modes") as e:
        d.call("swap", path=other_basis_model(assets, tmp_path))
    assert e.value.code == "bad_value"
    assert d.call("status")["reconstructor"] == assets["model"]
    assert d.call("swap", path=assets["model"])["model"] == assets["model"]   # the same: fine


def test_a_network_built_elsewhere_and_stamped_runs_in_the_loop(rtcd_factory, assets,
                                                                tmp_path):
    """models.stamp with the loop's m2c: accepted at start and on a swap; stamped with
    other modes' m2c, refused by the same check."""
    pytest.importorskip("onnx")
    from foreign_nets import pooled_linear_net

    from models.stamp import stamp_onnx
    from rtc.config import ConfigError, load_config
    ref = LinearModel.load(assets["model"])
    m2c = np.load(assets["m2c"])
    pooled_linear_net(tmp_path / "net.onnx", ref.n_modes, crop_size=ref.preprocess_params.crop_size,
                      weights=np.zeros((4, ref.n_modes), np.float32))
    good, bad = str(tmp_path / "good.onnx"), str(tmp_path / "bad.onnx")
    # a network of zeros: past the gain check against the linear model only when allowed
    stamp_onnx(str(tmp_path / "net.onnx"), good, assets["model"], m2c=m2c,
               allow_gain_mismatch=True)
    stamp_onnx(str(tmp_path / "net.onnx"), bad, assets["model"], m2c=m2c[::-1])
    with pytest.raises(ConfigError, match="a model of the loop's modes"):
        load_config(write_config(tmp_path / "bad.yaml", assets, reconstructor={"model": bad}))
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    d.wait_running()
    assert d.call("swap", path=good)["model"] == good
    assert d.call("status")["reconstructor"] == good
    with pytest.raises(protocol.CommandError, match="not a model of the loop's modes"):
        d.call("swap", path=bad)
    # not stamped: the refusal says how to stamp it
    with pytest.raises(protocol.CommandError, match="not an rtcd model.*python -m models.stamp"):
        d.call("swap", path=str(tmp_path / "net.onnx"))
    # stamped, but NaN on the camera's frame: named as that frame (was "the test image")
    import onnx
    nan = str(tmp_path / "nan.onnx")
    pooled_linear_net(nan, ref.n_modes, crop_size=ref.preprocess_params.crop_size,
                      weights=np.full((4, ref.n_modes), np.nan, np.float32),
                      metadata={p.key: p.value for p in onnx.load(good).metadata_props})
    with pytest.raises(protocol.CommandError, match="reconstruction of the camera's current "
                                                    "frame is not finite"):
        d.call("swap", path=nan)
    assert d.call("status")["reconstructor"] == good


def test_a_swap_that_outlasts_its_request_is_abandoned(rtcd_factory, assets, tmp_path):
    """A model slow to load and warm: the request timed out ('refused'), and then the
    swap happened anyway, a minute later."""
    pytest.importorskip("onnx")
    from foreign_nets import slow_net

    from models.stamp import stamp_onnx
    ref = LinearModel.load(assets["model"])
    slow_net(tmp_path / "slow.onnx", ref.n_modes, crop_size=ref.preprocess_params.crop_size)
    slow = str(tmp_path / "slow_rtcd.onnx")
    stamp_onnx(str(tmp_path / "slow.onnx"), slow, assets["model"], m2c=np.load(assets["m2c"]),
               allow_gain_mismatch=True)   # its output is zeros
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    d.wait_running()
    with pytest.raises(protocol.CommandError, match="did not answer 'swap' in time") as e:
        d.call("swap", path=slow, load_timeout_s=1.5)
    assert e.value.code == "timeout"
    from rtc_helpers import wait_until
    assert wait_until(lambda: "swap to " + slow + " abandoned" in d.logs(), 30)
    assert d.call("status")["reconstructor"] == assets["model"]
    with pytest.raises(protocol.CommandError, match="load_timeout_s must be 1..3600"):
        d.call("swap", path=slow, load_timeout_s=0)
