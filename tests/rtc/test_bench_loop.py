"""rtcd closes its loop on the simulated bench: calibrate, close, Strehl rises."""

import json
import os
import subprocess
import sys
import time

import pytest

from streams import Stream

from rtc_helpers import processes_mentioning, write_bench_config

pytest.importorskip("hcipy")


def _config(path, **camera_sim):
    return write_bench_config(path, static_aberration_nm_rms=40.0, **camera_sim)


def _strehl(timeout=10.0):
    s = Stream.wait_open("strehl", timeout)
    try:
        return float(s.data[0]), float(s.data[1]), s.cnt0
    finally:
        s.close()


def test_calibrate_then_close_the_loop_on_a_static_aberration(rtcd_factory, rtc_env, tmp_path):
    cfg = _config(tmp_path / "bench.yaml")
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", "calibrate", "--config", cfg,
                        "--out", str(tmp_path / "cal"), "--modes", "60", "--average", "3",
                        "--validation", "30"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    cal = json.loads(r.stdout.strip().splitlines()[-1])
    assert cal["n_modes"] == 60
    assert cal["validation_rms_nm"] < 0.7 * cal["validation_input_rms_nm"]
    for f in ("m2c.npy", "linear.npz", "tt_matrix.json", "reference.npy", "calibration.json"):
        assert os.path.exists(tmp_path / "cal" / f)
    assert os.listdir(rtc_env["shm"]) == [] and os.listdir(rtc_env["run"]) == []

    d = rtcd_factory(cfg)
    st = d.wait_running(timeout=90)
    assert st["processes"]["camera"]["driver"]["mode"] == "lockstep"
    time.sleep(0.5)
    open_exact, open_measured, n0 = _strehl()
    assert 0.8 < open_exact < 0.97          # 40 nm RMS at 875 nm: about 0.92 (Marechal)
    d.call("loop", state="close")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        exact, measured, n = _strehl()
        if n > n0 + 400:
            break
        time.sleep(0.2)
    assert n > n0 + 400, "the lockstep loop ran fewer than 400 frames in 60 s"
    assert exact > open_exact + 0.03, (open_exact, exact)
    assert measured > open_measured
    st = d.call("status")
    assert st["processes"]["camera"]["driver"]["lockstep_timeouts"] <= 2
    assert st["loop"] == "closed"


def test_sigterm_stops_a_calibration_and_its_bench(rtc_env, tmp_path):
    import signal
    import time
    cfg = _config(tmp_path / "bench.yaml")
    proc = subprocess.Popen([sys.executable, "-m", "rtc.cli.rtcd", "calibrate", "--config", cfg,
                             "--out", str(tmp_path / "cal"), "--modes", "600"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120      # the bench is up once its camera streams
        while time.monotonic() < deadline and "camwfs.im.shm" not in os.listdir(rtc_env["shm"]):
            assert proc.poll() is None, proc.communicate()[1]
            time.sleep(0.1)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "stopped by SIGTERM" in err
    assert processes_mentioning(rtc_env["run"]) == []
    assert os.listdir(rtc_env["shm"]) == [] and os.listdir(rtc_env["run"]) == []
