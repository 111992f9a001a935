"""benchmarks/refinement_probe.py: a second U-net fed the frame and its first estimate's image."""

import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("hcipy")

from bench_scripts import load_benchmark  # noqa: E402
from models.train import train  # noqa: E402
from models_synthetic import write_dataset  # noqa: E402


def _bench_dataset(directory, n=160, n_modes=20, n_controlled=40):
    """A small dataset recorded as `rtcd dataset` does, on the 60-px bench, in-process."""
    from drivers.bench.bench import Bench, BenchConfig
    from drivers.bench.modes import make_fourier_modes
    from models.metadata import matrix_sha256
    from rtc.dataset import draw_screens
    bench = Bench(BenchConfig(pupil_pixels=60, wfs_dtype="uint16", seed=2))
    basis = make_fourier_modes(n_controlled)
    m2c = basis.m2c.astype(np.float32)
    coeffs = draw_screens(np.random.default_rng(0), np.hypot(*basis.frequencies.T), n)[0]
    woofer = np.zeros((11, 11), np.float32)
    frames = np.stack([bench.camera.read(bench.wfs_intensity(
        bench.mirrors.opd_m(woofer, (c @ m2c).reshape(50, 50)))) for c in coeffs])
    geometry = {"frame_shape": [120, 120], "pupil_separation_px": 60.0,
                "pupil_diameter_px": 56.0, "basis": "fourier", "n_modes": n_modes,
                "n_controlled_modes": n_controlled, "m2c_sha256": matrix_sha256(m2c[:n_modes])}
    directory.mkdir()
    np.savez(directory / "chunk_00000.npz", frames=frames, coeffs=coeffs[:, :n_modes],
             flux=np.float64(bench.photons_per_frame), seed=np.int64(0),
             geometry=np.array(json.dumps(geometry, sort_keys=True)))
    return str(directory)


def test_refiner_trains_on_frame_and_rendered_estimate(tmp_path, capsys):
    data = _bench_dataset(tmp_path / "data")
    run = tmp_path / "run"
    assert train(["--data", data, "--out", str(run), "--channels", "4", "8", "8", "--epochs",
                  "1", "--threads", "1", "--log-every", "2"]) == 0
    capsys.readouterr()
    probe = load_benchmark("refinement_probe")
    assert probe.main(["--data", data, "--init", str(run / "model.pt"), "--cnn",
                       str(run / "model.onnx"), "--threshold", "0", "--edges", "0", "100",
                       "1000", "--epochs", "2", "--n-test", "30", "--pupil-pixels", "60",
                       "--threads", "1", "--batch-size", "8"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_test"] == sum(out["count"]) and out["n_train"] >= 8
    assert len(out["per_epoch"]) == 2 and len(out["first_stage"]) == 2
    assert all(v is None or np.isfinite(v) for row in out["per_epoch"] for v in row)


def test_data_from_another_basis_is_refused(tmp_path, capsys):
    data = tmp_path / "synthetic"
    write_dataset(str(data), 100, n_modes=6, chunk=100, dtype=np.uint16)
    run = tmp_path / "run"
    assert train(["--data", str(data), "--out", str(run), "--channels", "4", "8", "8",
                  "--epochs", "1", "--threads", "1"]) == 0
    capsys.readouterr()
    assert load_benchmark("refinement_probe").main(
        ["--data", str(data), "--init", str(run / "model.pt"), "--cnn",
         str(run / "model.onnx")]) == 1
    assert "Fourier basis" in capsys.readouterr().err
