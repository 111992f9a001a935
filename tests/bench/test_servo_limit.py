"""benchmarks/servo_limit.py: the ideal-reconstructor loop on the lab turbulence."""

import json

import numpy as np
import pytest

from bench_scripts import load_benchmark


def _servo_limit():
    return load_benchmark("servo_limit")


def test_ideal_loop_gains_strehl_with_gain_and_stays_under_the_fitting_limit(tmp_path, capsys):
    pytest.importorskip("hcipy")
    from drivers.bench.bench import Bench, BenchConfig
    from drivers.bench.modes import make_fourier_modes
    bench = Bench(BenchConfig(photon_noise=False, pupil_pixels=60))
    m2c = tmp_path / "m2c.npy"
    np.save(m2c, make_fourier_modes(300, bench.mirrors, bench.aperture).m2c.astype(np.float32))
    out = tmp_path / "servo.json"
    assert _servo_limit().main(["--m2c", str(m2c), "--seeing", "0.7", "--wind", "18",
                                "--gains", "0.02", "0.4", "--repeats", "1", "--iterations",
                                "160", "--close-at-frame", "40", "--pupil-pixels", "60",
                                "--out", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(out.read_text())
    slow, fast = printed["records"]
    assert (slow["gain"], fast["gain"]) == (0.02, 0.4)
    # a loop that barely corrects stays near the open-loop Strehl (0.09 here); gain 0.4
    # reaches the fitting-error limit of its 300 modes (0.836 against 0.824 here)
    assert fast["strehl_mean"] > slow["strehl_mean"] + 0.5, printed
    assert abs(fast["strehl_mean"] - fast["fitting_error_strehl"]) < 0.05, printed
    assert 0 <= fast["strehl_min"] <= fast["strehl_mean"] <= fast["strehl_max"] <= 1


def test_servo_limit_names_a_missing_calibration(tmp_path, capsys):
    with pytest.raises(SystemExit):
        _servo_limit().main(["--m2c", str(tmp_path / "none.npy")])
    assert "none.npy: no such file" in capsys.readouterr().err
