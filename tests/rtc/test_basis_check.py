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
