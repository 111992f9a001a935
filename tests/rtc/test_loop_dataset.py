"""rtcd loop-dataset: camera frames and their true residual, recorded in closed loop."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from rtc_helpers import write_bench_config

pytest.importorskip("hcipy")


def _rtcd(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture
def calibrated(tmp_path):
    cfg = write_bench_config(tmp_path / "bench.yaml", lab_modes=60)
    r = _rtcd("calibrate", "--config", cfg, "--out", str(tmp_path / "cal"), "--modes", "60",
              "--average", "2", "--validation", "20", timeout=300)
    assert r.returncode == 0, r.stderr
    return cfg, str(tmp_path / "cal")


def test_a_closed_loop_recording_pairs_each_frame_with_its_truth_and_resumes(
        rtc_env, calibrated, tmp_path):
    cfg, cal = calibrated
    out = tmp_path / "loop"
    cmd = ["loop-dataset", "--config", cfg, "--out", str(out),
           "--reconstructor", os.path.join(cal, "linear.npz"), "--seeing", "0.3",
           "--wind", "18", "--repeats", "1", "--frames", "120", "--chunk", "50",
           "--close-at-frame", "300", "--work-dir", rtc_env["root"]]
    r = _rtcd(*cmd)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["runs_written"] == 1 and summary["frames"] == 120
    names = sorted(os.listdir(out))
    assert names == ["chunk_0000_00.npz", "chunk_0000_01.npz", "chunk_0000_02.npz",
                     "dataset.json"]
    chunks = [np.load(out / n) for n in names[:3]]
    frames = np.concatenate([c["bench_frame"] for c in chunks])
    # every frame from the first closed-loop one on, in order, none missing
    np.testing.assert_array_equal(frames, np.arange(301, 421))
    truth = np.concatenate([c["coeffs"] for c in chunks])
    assert truth.shape == (120, 60) and np.isfinite(truth).all()
    images = np.concatenate([c["frames"] for c in chunks])
    assert images.shape[0] == 120 and images.dtype == np.uint16
    assert len({images[i].tobytes() for i in range(0, 120, 10)}) == 12   # frames, not copies
    rms = np.linalg.norm(truth, axis=1)
    np.testing.assert_allclose(np.concatenate([c["rms_loop_modes_nm"] for c in chunks]), rms,
                               rtol=1e-5)
    # the capture is in it: the loop brings the residual of its modes down
    assert np.median(rms[:3]) > 2 * np.median(rms[-40:]), rms
    cond = json.loads(str(chunks[0]["condition"]))
    assert cond["seeing_arcsec"] == 0.3 and cond["wind_mps"] == 18 and cond["seed"] == 200
    assert cond["gain"] == 0.4 and cond["close_at_frame"] == 300 and cond["skip"] == 0
    # mixable with rtcd dataset's chunks: the same geometry and modes
    from models.dataset import open_dataset
    from rtc.dataset import dataset_geometry
    data = open_dataset(str(out))
    assert len(data) == 120 and data.n_modes == 60 and data.optics == cond["bench"]
    m2c = np.load(os.path.join(cal, "m2c.npy"))
    assert data.geometry["m2c_sha256"] == dataset_geometry((120, 120), 60, 1600,
                                                           m2c)["m2c_sha256"]
    assert float(chunks[0]["flux"]) > 0
    # the same command again: nothing recorded, nothing changed
    stamps = [os.stat(out / n).st_mtime_ns for n in names[:3]]
    r = _rtcd(*cmd)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "already recorded" in r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["runs_skipped"] == 1
    assert [os.stat(out / n).st_mtime_ns for n in names[:3]] == stamps
    # other arguments into the same folder: refused, naming the chunk and what differs
    r = _rtcd(*cmd, "--gain", "0.3")
    assert r.returncode == 1
    assert "chunk_0000_00.npz" in r.stderr and "gain" in r.stderr, r.stderr
    # ... and other optics: each setting named with both values
    assert cond["bench"]["pyramid_edge_rounding"] == 0.0 and "nd" not in cond["bench"]
    r = _rtcd(*cmd, "--set", "camera.sim.pyramid_edge_rounding=0.05")
    assert r.returncode == 1, r.stderr[-2000:]
    assert "camera.sim.pyramid_edge_rounding 0.0 there, 0.05 now" in r.stderr, r.stderr
    # a run interrupted between its chunks is recorded again
    os.remove(out / names[2])
    r = _rtcd(*cmd)
    assert r.returncode == 0 and sorted(os.listdir(out)) == names, r.stderr[-2000:]
    # both truths are kept; at 0.3" no wave is parked, so they agree
    wrapped = np.concatenate([c["coeffs_wrapped"] for c in chunks])
    parked = np.concatenate([c["parked_rms_nm"] for c in chunks])
    np.testing.assert_allclose(parked, np.linalg.norm(truth - wrapped, axis=1), rtol=1e-4,
                               atol=1e-3)
    assert cond["labels"] == "wavefront" and np.median(parked) < 0.1 * np.median(rms)
    # the wrapped truth as the labels: the same lockstep run, the two truths swapped
    r = _rtcd(*cmd, "--labels", "wrapped")
    assert r.returncode == 1 and "labels" in r.stderr, r.stderr[-2000:]
    cmd[cmd.index("--out") + 1] = str(tmp_path / "wrapped")
    r = _rtcd(*cmd, "--labels", "wrapped")
    assert r.returncode == 0, r.stderr[-2000:]
    other = [np.load(tmp_path / "wrapped" / n) for n in names[:3]]
    assert json.loads(str(other[0]["condition"]))["labels"] == "wrapped"
    np.testing.assert_array_equal(np.concatenate([c["frames"] for c in other]), images)
    np.testing.assert_allclose(np.concatenate([c["coeffs"] for c in other]), wrapped,
                               atol=1e-4)
    np.testing.assert_allclose(np.concatenate([c["coeffs_wavefront"] for c in other]), truth,
                               atol=1e-4)
    # the rim's islands alone removed: some of the whole waves the full wrap removes
    cmd[cmd.index("--out") + 1] = str(tmp_path / "rim")
    r = _rtcd(*cmd, "--labels", "rim")
    assert r.returncode == 0, r.stderr[-2000:]
    rim = [np.load(tmp_path / "rim" / n) for n in names[:3]]
    assert "coeffs_wrapped" not in rim[0].files
    np.testing.assert_allclose(np.concatenate([c["coeffs_wavefront"] for c in rim]), truth,
                               atol=1e-4)
    rim_parked = np.linalg.norm(np.concatenate([c["coeffs"] for c in rim]) - truth, axis=1)
    np.testing.assert_allclose(np.concatenate([c["parked_rms_nm"] for c in rim]), rim_parked,
                               rtol=1e-4, atol=1e-3)
    assert rim_parked.max() > 1 and np.all(rim_parked <= 1.05 * parked + 0.5), (rim_parked, parked)
    # in a WFS band: the wavefront's truth alone (no whole waves of every wavelength)
    band = ["--set", "camera.sim.wfs_bandwidth=0.2", "--set", "camera.sim.wfs_wavelengths=3"]
    cmd[cmd.index("--out") + 1] = str(tmp_path / "band")
    r = _rtcd(*cmd, *band, "--labels", "rim")
    assert r.returncode == 2 and "--labels rim: a WFS band" in r.stderr, r.stderr[-2000:]
    assert not os.path.exists(tmp_path / "band")
    r = _rtcd(*cmd, *band)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "whole waves" not in r.stderr
    inband = [np.load(tmp_path / "band" / n) for n in names[:3]]
    assert "coeffs_wrapped" not in inband[0].files and "parked_rms_nm" not in inband[0].files
    assert json.loads(str(inband[0]["condition"]))["bench"]["wfs_bandwidth"] == 0.2
    band_images = np.concatenate([c["frames"] for c in inband])
    assert band_images.shape == images.shape and not np.array_equal(band_images, images)
    band_rms = np.linalg.norm(np.concatenate([c["coeffs"] for c in inband]), axis=1)
    assert np.median(band_rms[:3]) > 2 * np.median(band_rms[-40:]), band_rms
    assert not [n for n in os.listdir(rtc_env["root"]) if n.startswith("rtcd-loopdata")]


@pytest.mark.parametrize("args, message", [
    (["--gain", "1.5"], "--gain 1.5: a loop gain above 1"),
    (["--gain", "0"], "--gain 0: expected a finite number > 0"),
    (["--frames", "0"], "--frames 0: expected >= 1"),
    (["--seeing", "-1"], "--seeing -1"),
    (["--set", "camera.sim.seed=3"], "--set camera.sim.seed: each run sets it"),
    (["--set", "controller.gain=0.3"], "--set controller.gain: each run sets it"),
])
def test_bad_arguments_are_refused_before_any_bench_starts(tmp_path, args, message):
    model = tmp_path / "m.npz"
    model.write_bytes(b"x")
    r = _rtcd("loop-dataset", "--config", "configs/magaox.yaml", "--out",
              str(tmp_path / "o"), "--reconstructor", str(model), *args, timeout=60)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


def test_a_missing_model_and_a_foreign_chunk_are_named(tmp_path):
    r = _rtcd("loop-dataset", "--config", "configs/magaox.yaml", "--out", str(tmp_path / "o"),
              "--reconstructor", str(tmp_path / "none.onnx"), timeout=60)
    assert r.returncode == 2 and "none.onnx: not a file" in r.stderr
    model = tmp_path / "m.onnx"                  # rtcd experiment's NAME=FILE given here
    model.write_bytes(b"x")
    r = _rtcd("loop-dataset", "--config", "configs/magaox.yaml", "--out", str(tmp_path / "o"),
              "--reconstructor", f"cnn={model}", timeout=60)
    assert r.returncode == 2 and "takes the model file alone (no NAME=" in r.stderr, r.stderr
    from rtc.loop_dataset import check_out
    (tmp_path / "o").mkdir()
    np.savez(tmp_path / "o" / "chunk_00000.npz", frames=np.zeros((1, 2, 2)))
    cond = {"frames": 10, "chunk": 10}
    with pytest.raises(ValueError, match="chunk_00000.npz: not a chunk of this recording"):
        check_out(str(tmp_path / "o"), [cond], {})
    assert check_out(str(tmp_path / "none"), [cond], {}) == [False]


def test_the_grid_runs_wind_then_seeing_gain_and_seed_and_names_its_chunks():
    from argparse import Namespace

    from rtc.loop_dataset import chunk_paths, grid
    args = Namespace(seeing=[0.55, 1.1], wind=[18.0, 36.0], gain=[0.3, 0.5], nd=2.0,
                     seed=200, repeats=2)
    runs = grid(args, default_gain=0.4)
    assert len(runs) == 16
    assert [(r["wind_mps"], r["seeing_arcsec"], r["gain"], r["seed"]) for r in runs[:5]] == [
        (18.0, 0.55, 0.3, 200), (18.0, 0.55, 0.3, 201), (18.0, 0.55, 0.5, 200),
        (18.0, 0.55, 0.5, 201), (18.0, 1.1, 0.3, 200)]
    assert runs[-1] == {"seeing_arcsec": 1.1, "wind_mps": 36.0, "gain": 0.5, "nd": 2.0,
                        "seed": 201}
    args.gain = None            # the configuration's gain
    assert {r["gain"] for r in grid(args, default_gain=0.4)} == {0.4}
    assert [os.path.basename(p) for p in chunk_paths("d", 7, 2500, 1000)] == [
        "chunk_0007_00.npz", "chunk_0007_01.npz", "chunk_0007_02.npz"]
