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


def test_the_bench_publishes_each_frames_true_residual_in_the_loops_modes(rtcd_factory,
                                                                          rtc_env, tmp_path):
    """camera.sim.truth: a mode poked on the test channel appears, at its amplitude, in
    <loop>_modevalTrue, the frame number as cnt1; the stream is removed at stop (the
    fixture checks)."""
    import numpy as np
    import yaml
    from drivers.bench.modes import make_fourier_modes
    m2c = make_fourier_modes(20).m2c.astype(np.float32)
    np.save(tmp_path / "m2c.npy", m2c)
    cfg = {"instance": "test",
           "camera": {"driver": "sim", "rate_hz": 2000.0,
                      "sim": {"seed": 1, "truth": True, "lockstep": False,
                              "pupil_pixels": 60, "turbulence_mode": "none"}},
           "reconstructor": {"model": None}, "controller": {"m2c": str(tmp_path / "m2c.npy")},
           "supervision": {"heartbeat_s": 0.2}}
    (tmp_path / "truth.yaml").write_text(yaml.safe_dump(cfg))
    d = rtcd_factory(str(tmp_path / "truth.yaml"))
    d.wait_running(timeout=90)
    truth = Stream.wait_open("aol1_modevalTrue", 10)
    poke = Stream.wait_open("dm01disp02", 10)
    try:
        assert truth.shape == (20,)
        coeffs = np.zeros(20, np.float32)
        coeffs[[4, 11]] = [25.0, -10.0]
        poke.write((coeffs @ m2c).reshape(50, 50))
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            values, _ = truth.copy_frame()
            if abs(values[4] - 25.0) < 0.01:
                break
            time.sleep(0.05)
        np.testing.assert_allclose(values, coeffs, atol=0.01)
        deadline = time.monotonic() + 5          # status comes with the next heartbeat
        while time.monotonic() < deadline:
            camera = d.call("status")["processes"]["camera"]["driver"]
            if camera["truth_rms_nm"]:
                break
            time.sleep(0.1)
        assert camera["truth_rms_nm"] == pytest.approx(np.hypot(25, 10), abs=0.05)
        assert 0 < truth.cnt1 <= camera["frames"] + 100
        # rtcctl record takes it with the frames, frame numbers with it
        from rtc.fits import read_fits
        out = tmp_path / "telemetry.fits"
        result = d.client.call("record", timeout_s=60, frames=30, out=str(out),
                               streams=["camwfs", "aol1_modevalTrue"])
        assert result["frames"] == 30, result
        hdus = {name: data for name, data, _ in read_fits(out)}
        assert hdus["AOL1_MODEVALTRUE"].shape == (30, 20)
        np.testing.assert_allclose(hdus["AOL1_MODEVALTRUE"], np.tile(coeffs, (30, 1)), atol=0.01)
        frames = hdus["AOL1_MODEVALTRUE_T"][:, 1]             # cnt1: the camera frame
        cam_frames = hdus["CAMWFS_T"][:, 1]
        # the bench runs free at 2 kHz: on a loaded machine a collector may fall behind and
        # skip a frame (MISSED), or read a frame's cnt1 from the header after the next frame
        # was published (METARACE: that frame shows the next one's number); every gap and
        # every repeated number must be one the recording reported, and none may go back
        lost = 0
        for name, numbers in (("aol1_modevalTrue", frames), ("camwfs", cam_frames)):
            info = result["streams"][name]
            steps = np.diff(numbers)
            assert np.all(steps >= 0), (name, numbers)
            assert int(np.count_nonzero(steps == 0)) <= info["meta_races"], (name, numbers, info)
            assert int((steps[steps > 1] - 1).sum()) <= info["missed"] + info["meta_races"], \
                (name, numbers, info)
            lost += info["missed"] + info["meta_races"]
        # each stream's recording starts at its own next frame, so on a loaded machine the
        # two may start several frames apart; cnt1 pairs them frame for frame: every frame
        # both recordings span is in both, but for the frames they reported lost
        common = np.intersect1d(frames, cam_frames)
        span = min(frames[-1], cam_frames[-1]) - max(frames[0], cam_frames[0]) + 1
        assert span >= 10, (frames, cam_frames)
        assert len(common) >= span - lost, (frames, cam_frames, result["streams"])
    finally:
        truth.close()
        poke.close()
