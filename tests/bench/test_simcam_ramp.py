"""The simulated camera's turbulence ramp (camera.sim.turbulence_ramp_s)."""

import pytest

from drivers.base import DriverError
from drivers.simcam import SimCamera, bench_config_from, ramp_factor


def test_ramp_factor_rises_linearly_then_stays_at_one():
    assert ramp_factor(0.0, 0.15) == 0.0
    assert ramp_factor(0.075, 0.15) == pytest.approx(0.5)
    assert ramp_factor(0.15, 0.15) == 1.0 and ramp_factor(3.0, 0.15) == 1.0
    assert ramp_factor(0.0, 0.0) == 1.0      # no ramp: full turbulence from the first frame


@pytest.mark.parametrize("bad", [-0.1, "soon", float("nan"), float("inf")])
def test_a_bad_ramp_is_refused_with_its_key(bad):
    config = bench_config_from({"turbulence_mode": "lab", "turbulence_ramp_s": 0.1}, 2000)
    with pytest.raises(DriverError, match="turbulence_ramp_s"):
        SimCamera(config, {}, "dm01", turbulence_ramp_s=bad)


def test_the_ramp_is_a_camera_key_not_a_bench_key():
    config = bench_config_from({"turbulence_ramp_s": 0.15}, 2000)   # accepted, not passed on
    assert not hasattr(config, "turbulence_ramp_s")
    with pytest.raises(DriverError, match="turbulence_ramp_s"):   # listed among known keys
        bench_config_from({"turbulence_ramp": 0.15}, 2000)
