"""rtcd experiment: a short closed-loop run through the daemon raises the Strehl."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from rtc.cli.rtcd import parse_overrides
from rtc_helpers import write_bench_config

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

pytest.importorskip("hcipy")
pytest.importorskip("matplotlib")


def test_parse_overrides_nests_and_parses_yaml_values():
    assert parse_overrides(["controller.gain=0.3", "camera.sim.seed=4",
                            "camera.sim.lockstep=false", "controller.tip_tilt.enabled=no"]) == {
        "controller": {"gain": 0.3, "tip_tilt": {"enabled": False}},
        "camera": {"sim": {"seed": 4, "lockstep": False}}}
    assert parse_overrides([]) is None
    assert parse_overrides(["reconstructor.model=x.onnx"])["reconstructor"]["model"] == \
        os.path.abspath("x.onnx")
    for bad in ("gain", "=3", "a..b=1", "a.b=[1,"):
        with pytest.raises(ValueError, match="KEY=VALUE|YAML"):
            parse_overrides([bad])


def test_rtcd_start_set_overrides_are_validated(tmp_path):
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", "check", "--config",
                        "configs/demo.yaml", "--set", "controller.gain=-1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "controller.gain" in r.stderr and "-1" in r.stderr
    # calibrate and dataset take --set too (the bench's own keys are checked when it starts)
    for cmd in ("calibrate", "dataset"):
        r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", cmd, "--config",
                            "configs/magaox.yaml", "--simulate", "--out", str(tmp_path / cmd),
                            "--set", "camera.rate_hz=-5"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (cmd, r.stderr)
        assert "camera.rate_hz" in r.stderr and "-5" in r.stderr
        assert not (tmp_path / cmd).exists()


def _config(path):
    return write_bench_config(path, lab_modes=60)


def test_short_closed_loop_experiment_raises_the_strehl_and_writes_its_outputs(
        rtc_env, tmp_path):
    cfg = _config(tmp_path / "bench.yaml")
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", "calibrate", "--config", cfg,
                        "--out", str(tmp_path / "cal"), "--modes", "60", "--average", "2",
                        "--validation", "20"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "exp"
    cmd = [sys.executable, "-m", "rtc.cli.rtcd", "experiment", "--config", cfg,
           "--out", str(out), "--name", "short",
           "--reconstructor", f"linear={tmp_path / 'cal' / 'linear.npz'}",
           "--seeing", "0.3", "--wind", "18", "--repeats", "2", "--iterations", "150",
           "--open-iterations", "10", "--close-at-frame", "300", "--psf",
           "--work-dir", rtc_env["root"]]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads((out / "short.json").read_text())
    assert doc["meta"]["command"].startswith("rtcd experiment ")
    (rec,) = doc["records"]
    for key in ("seeing_arcsec", "wind_mps", "reconstructor", "nd", "repeats", "iterations",
                "strehl_mean", "strehl_min", "strehl_max", "fitting_error_strehl"):
        assert key in rec
    assert rec["repeats"] == 2 and rec["iterations"] == 150 and rec["reconstructor"] == "linear"
    assert rec["seeds"] == [100, 101]
    assert rec["lost_frames"] == 0 and rec["saturated_frames"] == 0   # ND2: none
    # the loop raises the Strehl well above the open-loop one, below the fitting limit
    assert rec["strehl_mean"] > rec["strehl_open_loop"] + 0.1, rec
    assert rec["strehl_min"] <= rec["strehl_mean"] <= rec["strehl_max"]
    assert rec["strehl_max"] < rec["fitting_error_strehl"] + 0.05, rec
    curves = np.load(out / "short_curves.npz")
    c = curves["strehl_s0.3_w18_nd2_linear"]
    assert c.shape == (2, 160) and np.all(np.isfinite(c))
    assert curves["psf_s0.3_w18_nd2_linear"].shape == (64, 64)
    for png in ("short_strehl.png", "short_psf.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(os.listdir(out / "runs")) == 2
    # every run cleaned up after itself
    assert [p for p in os.listdir(rtc_env["root"]) if p.startswith("rtcd-experiment-")] == []

    # --resume reuses the recorded runs: same record, no daemon started
    r2 = subprocess.run(cmd + ["--resume", "--no-fitting-error"], capture_output=True,
                        text=True, timeout=120)
    assert r2.returncode == 0, r2.stderr[-3000:]
    # nothing ran: each run's line says it was reused, and from where
    lines = [ln for ln in r2.stderr.splitlines() if " seed " in ln]
    assert len(lines) == 2 and all("(reused " in ln and ln.endswith(".npz)") for ln in lines), \
        r2.stderr
    doc2 = json.loads((out / "short.json").read_text())
    rec2 = doc2["records"][0]
    assert rec2["strehl_mean"] == rec["strehl_mean"]
    # the runs' own durations survive the reuse; the invocation's is its own
    assert (doc["meta"]["reused_runs"], doc2["meta"]["reused_runs"]) == (0, 2)
    assert doc["meta"]["runs_without_seconds"] == doc2["meta"]["runs_without_seconds"] == 0
    assert doc2["meta"]["run_seconds"] == doc["meta"]["run_seconds"] > 0
    assert doc2["meta"]["seconds"] < doc["meta"]["run_seconds"]

    # the loop closes on bench frame 300 in every run: a seed run again gives the same run
    out2 = tmp_path / "exp2"
    again = [out2 if a == str(out) else a for a in cmd]
    again[again.index("--repeats") + 1] = "1"
    r3 = subprocess.run([str(a) for a in again] + ["--no-fitting-error"], capture_output=True,
                        text=True, timeout=300)
    assert r3.returncode == 0, r3.stderr[-3000:]
    rec3 = json.loads((out2 / "short.json").read_text())["records"][0]
    assert json.loads((out2 / "short.json").read_text())["meta"]["close_at_frame"] == 300
    c3 = np.load(out2 / "short_curves.npz")["strehl_s0.3_w18_nd2_linear"]
    if rec["lockstep_timeouts"] == 0 and rec3["lockstep_timeouts"] == 0:
        np.testing.assert_allclose(c3[0], c[0], rtol=1e-6)


def test_experiment_refuses_a_missing_model(tmp_path):
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", "experiment", "--config",
                        "configs/magaox.yaml", "--out", str(tmp_path / "x"),
                        "--reconstructor", "cnn=/nonexistent.onnx"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "/nonexistent.onnx" in r.stderr


def test_a_bad_model_is_refused_before_any_run(rtc_env, tmp_path):
    cfg = tmp_path / "bench.yaml"
    np.save(tmp_path / "m2c.npy", np.zeros((10, 2500), np.float32))
    cfg.write_text("instance: test\ncamera: {driver: sim, rate_hz: 2000.0}\n"
                   "reconstructor: {model: null}\ncontroller: {m2c: m2c.npy}\n")
    bad = tmp_path / "garbage.onnx"
    bad.write_bytes(b"not an onnx file")
    base = [sys.executable, "-m", "rtc.cli.rtcd", "experiment", "--config", str(cfg),
            "--out", str(tmp_path / "x"), "--repeats", "1", "--iterations", "20",
            "--no-fitting-error", "--work-dir", rtc_env["root"]]
    for extra, words in ((["--reconstructor", f"cnn={bad}"], "garbage.onnx"),
                         (["--reconstructor", f"cnn={bad}", "--seeing", "-1"], "seeing")):
        r = subprocess.run(base + extra, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and words in r.stderr, r.stderr[-2000:]
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()
    assert sorted(os.listdir(rtc_env["root"])) == ["run", "shm"]   # no run was started


def test_a_failing_run_is_reported_with_the_daemon_log(rtc_env, tmp_path, assets):
    cfg = tmp_path / "bench.yaml"
    cfg.write_text(f"instance: test\ncamera: {{driver: sim, rate_hz: 2000.0}}\n"
                   f"reconstructor: {{model: null}}\ncontroller: {{m2c: {assets['m2c']}}}\n")
    # the daemon cannot bind its request socket to an address this machine does not have
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", "experiment", "--config", str(cfg),
                        "--out", str(tmp_path / "x"), "--reconstructor", f"lin={assets['model']}",
                        "--seeing", "0.3", "--wind", "18", "--repeats", "1", "--iterations", "20",
                        "--no-fitting-error", "--work-dir", rtc_env["root"],
                        "--set", "command.endpoint=tcp://192.0.2.1:5999"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 1, r.stderr[-2000:]
    assert "s0.3_w18_nd2_lin seed 100 failed" in r.stderr
    assert "192.0.2.1" in r.stderr
    assert [p for p in os.listdir(rtc_env["root"]) if p.startswith("rtcd-experiment-")] == []


def test_a_model_replaced_in_place_does_not_reuse_cached_runs(tmp_path):
    from rtc.experiment import run_signature
    model, config = tmp_path / "cnn.onnx", tmp_path / "bench.yaml"
    model.write_bytes(b"old model")
    config.write_text("instance: x\n")
    before = run_signature(str(model), 2000, 10, {"a": 1}, str(config))
    assert run_signature(str(model), 2000, 10, {"a": 1}, str(config)) == before
    model.write_bytes(b"new model")                      # same path, new contents
    assert run_signature(str(model), 2000, 10, {"a": 1}, str(config)) != before
    model.write_bytes(b"old model")
    config.write_text("instance: y\n")
    assert run_signature(str(model), 2000, 10, {"a": 1}, str(config)) != before


def test_runs_with_other_overrides_are_cached_under_their_own_names(tmp_path):
    """Two experiments in one folder, the same reconstructor name at another --set (a
    magnitude, a gain), must not overwrite each other's cached runs."""
    from rtc.experiment import Condition, run_file_path
    cond = Condition(0.7, 18.0, 2.0, "cnn", "cnn.onnx")
    plain = run_file_path(str(tmp_path), cond, 100)
    assert plain == str(tmp_path / "runs" / "s0.7_w18_nd2_cnn_seed100.npz")  # as before
    assert run_file_path(str(tmp_path), cond, 100, {}) == plain
    faint = run_file_path(str(tmp_path), cond, 100, {"camera.sim.magnitude": 8})
    gain = run_file_path(str(tmp_path), cond, 100, {"controller.gain": 0.6})
    assert len({plain, faint, gain}) == 3
    assert faint.endswith("_seed100.npz") and "s0.7_w18_nd2_cnn_set-" in faint
    both = {"controller.gain": 0.6, "camera.sim.magnitude": 8}
    assert run_file_path(str(tmp_path), cond, 100, both) == \
        run_file_path(str(tmp_path), cond, 100, dict(reversed(list(both.items()))))
    assert run_file_path(str(tmp_path), cond, 101, both) != \
        run_file_path(str(tmp_path), cond, 100, both)


def test_recorder_starts_at_the_requested_bench_frame_even_when_attached_later(rtc_env):
    """The experiment's recorder goes back into the circular buffer to the first frame of the
    run's window, so a recorder attached after that frame still records it."""
    from streams import Stream
    from rtc.experiment import _Recorder
    shm = rtc_env["shm"]
    strehl = Stream.create("strehl", (2,), np.float32, cbsize=64, directory=shm)
    psf = Stream.create("camsci", (4, 4), np.float32, cbsize=64, directory=shm)
    try:
        def write(k):
            psf.write(np.full((4, 4), k, np.float32), cnt1=k)
            strehl.write(np.array([k / 100, k / 50], np.float32), cnt1=k)
        for k in range(1, 31):
            write(k)
        rec = _Recorder(shm, timeout_s=5, first=10)    # attaches at frame 30
        write(31)
        got = list(rec.frames(5.0))
        assert [g[0] for g in got] == list(range(10, 32))
        assert got[0][1] == pytest.approx(0.10) and got[0][2] == pytest.approx(0.20)
        assert np.all(got[-1][3] == 31)
        write(32)
        assert [g[0] for g in rec.frames(5.0)] == [32]     # then goes on from there
        rec.close()
    finally:
        strehl.destroy()
        psf.destroy()
    assert os.listdir(shm) == []


@pytest.mark.parametrize("pixels", [60, 120])
def test_fitting_error_uses_the_bench_pupil_sampling(pixels):
    from rtc.experiment import FittingError
    rng = np.random.default_rng(3)
    m2c = (0.01 * rng.normal(size=(12, 2500))).astype(np.float32)   # 12 modes, um per unit
    fit = FittingError(m2c, pupil_pixels=pixels)
    assert fit.shape == (pixels, pixels)
    true = np.array([1.0, -2.0, 0.5] + [0.0] * 9)
    opd = fit._opd((true @ m2c).reshape(50, 50))   # with its piston, which the modes hold
    assert np.allclose(fit.coefficients(opd), true, atol=1e-3)
    residual = opd.copy()
    residual[fit.inside] -= fit._basis @ fit.coefficients(opd)
    assert fit.science.strehl_exact(fit.field(residual)) > 0.999
    assert fit.science.strehl_exact(fit.field(opd)) < 0.99   # the fitted OPD was not flat


@pytest.mark.parametrize("extra, words", [
    (["--reconstructor", "a=models/shipped/linear.npz"], "the name 'a' is given twice"),
    (["--set", "camera.sim.nd=5"], "--set camera.sim.nd: each run sets it"),
    (["--set", "reconstructor.model=models/shipped/cnn.onnx"], "--set reconstructor.model"),
    (["--seed", "-1"], "--seed -1: a turbulence seed is an integer >= 0"),
    (["--iterations", "0"], "--iterations 0: at least 2 is needed"),
    (["--repeats", "0"], "--repeats 0: at least 1 is needed"),
    (["--name", "sub/x"], "--name 'sub/x': a file name stem, without '/'"),
    (["--out", "README.md"], "--out README.md: exists and is not a folder"),
])
def test_experiment_arguments_that_would_fail_late_or_mix_results_are_refused(
        tmp_path, capsys, extra, words):
    """Each of these failed minutes into the grid, with a traceback, or silently
    mixed or mislabelled the results (a repeated NAME, a --set of a grid key)."""
    from rtc.experiment import main
    argv = ["--config", "configs/magaox.yaml", "--out", str(tmp_path / "x"),
            "--reconstructor", "a=models/shipped/linear.npz", *extra]
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        assert main(argv) == 2
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err, err
    assert not (tmp_path / "x").exists()


def test_an_unreadable_cached_run_is_run_again_not_a_traceback(tmp_path, capsys):
    from rtc.experiment import _load_run
    bad = tmp_path / "run.npz"
    np.savez(bad, signature=np.array([object()], dtype=object))
    assert _load_run(str(bad), "sig") is None
    assert "not a readable run" in capsys.readouterr().err


def test_a_run_of_other_settings_is_kept_beside_not_overwritten(tmp_path):
    """`--resume` with another --iterations ran the condition again, correctly, and wrote
    over the cached run of the grid's settings (40 minutes of runs for a quick test)."""
    from rtc.experiment import _cache_slot, _load_run, _save_run
    path = str(tmp_path / "s0.7_w18_nd2_cnn_seed100.npz")
    assert _cache_slot(path, "grid") == path                # nothing there yet
    run = {"strehl_measured": np.ones(4), "strehl_exact": np.ones(4), "psf_sum": None,
           "psf_frames": 0, "lost": 0, "saturated_frames": 3, "seed": 100}
    _save_run(path, run, "grid")
    assert _cache_slot(path, "grid") == path
    other = _cache_slot(path, "quick")
    assert other != path and other.startswith(path[:-4] + "_sig-") and other.endswith(".npz")
    _save_run(other, dict(run, strehl_measured=np.zeros(4)), "quick")
    assert _load_run(path, "grid")["strehl_measured"].tolist() == [1, 1, 1, 1]
    assert _load_run(other, "quick")["saturated_frames"] == 3
    assert _cache_slot(path, "quick") == other               # and found again


def test_a_saturating_run_says_that_the_loop_did_not_run():
    """At --nd 1 the camera saturates, the reconstructor skips every frame and the
    'closed loop' is the open one: its Strehl was printed as any other run's."""
    from rtc.experiment import saturation_warning
    text = saturation_warning(2000)
    assert text.startswith("the camera saturated on 2000 frames, which the reconstructor "
                           "skips") and "--nd 2 or more" in text
