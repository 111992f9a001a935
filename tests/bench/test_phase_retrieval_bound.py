"""benchmarks/phase_retrieval_bound.py: the exact-optics fit from a reconstructor's estimate."""

import json
import os

import numpy as np
import pytest

from bench_scripts import load_benchmark

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CNN = os.path.join(ROOT, "models", "shipped", "cnn.onnx")


def test_screens_are_drawn_inside_the_bin_of_the_loop_modes():
    mod = load_benchmark("phase_retrieval_bound")
    k = np.repeat(np.arange(1, 41), 40).astype(float)
    c, index = mod.screens_in_bin(np.random.default_rng(0), k, 25, (100.0, 150.0), 1000)
    size = np.linalg.norm(c[:, :1000], axis=1)
    assert c.shape == (25, 1600) and np.all((size >= 100) & (size < 150))
    assert index.shape == (25,) and np.all((index >= -3) & (index <= -1))
    # each index belongs to its screen: a steep spectrum puts more in the low modes
    low = np.linalg.norm(c[:, :40], axis=1) / np.linalg.norm(c, axis=1)
    assert np.corrcoef(index, low)[0, 1] < -0.5


def test_the_by_index_split_groups_screens_by_spectrum():
    mod = load_benchmark("phase_retrieval_bound")
    rows = mod.by_index([-2.9, -2.6, -2.4, -1.0, -1.2], {"x": [1, 3, 10, 100, 200]})
    assert [r["index"] for r in rows] == [[-3.0, -2.5], [-2.5, -2.0], [-2.0, -1.5], [-1.5, -1.0]]
    assert [r["count"] for r in rows] == [2, 1, 0, 2]
    assert [r["x"] for r in rows] == [2.0, 10.0, None, 150.0]


def test_a_coarse_to_fine_fit_holds_the_higher_modes_until_their_stage():
    pytest.importorskip("torch")
    import torch
    mod = load_benchmark("phase_retrieval_bound")

    class Linear:                  # a stand-in forward model: intensity linear in x
        def __init__(self):
            self.torch = torch
            g = torch.Generator().manual_seed(0)
            self.a = torch.rand(64, 6, generator=g)

        def intensity(self, x):
            return self.a @ x + 10.0

    model = Linear()
    truth = torch.tensor([0.5, -0.3, 0.2, 0.4, -0.1, 0.3])
    frame = model.intensity(truth).numpy().astype(np.float64)
    start = np.zeros(6, np.float32)
    start[4:] = 9.0
    held = mod.refine(model, frame, start, 50, stages=[4])
    assert np.all(held[4:] == 9.0) and np.any(held[:4] != 0)
    full = mod.refine(model, frame, start, 200, stages=[2, 6])
    assert np.all(full[4:] != 9.0)
    p = model.intensity(torch.tensor(full)).numpy()
    assert np.abs(p / p.sum() - frame / frame.sum()).max() < 1e-5


def test_torch_optics_equal_the_bench_and_the_fit_improves_on_its_start(capsys):
    pytest.importorskip("torch")
    pytest.importorskip("hcipy")
    import torch
    from drivers.bench.bench import Bench, BenchConfig
    from drivers.bench.modes import make_fourier_modes
    mod = load_benchmark("phase_retrieval_bound")
    bench = Bench(BenchConfig(photon_noise=False, pupil_pixels=60))
    basis = make_fourier_modes(1600)
    tb = mod.TorchBench(bench, basis.m2c)
    c = np.random.default_rng(1).standard_normal(1600).astype(np.float32) * 3.0
    opd = bench.mirrors.opd_m(np.zeros((11, 11), np.float32),
                              (c @ basis.m2c).reshape(50, 50).astype(np.float32))
    expected = bench.wfs_intensity(opd)
    got = tb.intensity(torch.tensor(c)).numpy()
    assert np.abs(got - expected).max() < 1e-3 * expected.max()
    # a WFS band: the same sum of wavelengths as the bench, different from one wavelength
    band = Bench(BenchConfig(photon_noise=False, pupil_pixels=60, wfs_bandwidth=0.4,
                             wfs_wavelengths=3))
    expected_band = band.wfs_intensity(opd)
    got_band = mod.TorchBench(band, basis.m2c).intensity(torch.tensor(c)).numpy()
    assert np.abs(got_band - expected_band).max() < 1e-3 * expected_band.max()
    assert np.abs(expected_band - expected).max() > 1e-2 * expected.max()
    np.testing.assert_allclose(got_band.sum(), got.sum(), rtol=1e-3)
    # the whole command: 40-80 nm screens, a noiseless 60-px bench
    assert mod.main(["--cnn", CNN, "--n", "2", "--iterations", "25", "--bin", "40", "80",
                     "--pupil-pixels", "60", "--noiseless", "--threads", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n"] == 2 and len(out["refined_per_screen_nm"]) == 2
    assert all(40 <= s < 80 for s in out["input_per_screen_nm"])
    assert out["refined_nm"] < out["models"][CNN]["residual_nm"]
    assert len(out["index_per_screen"]) == 2 and sum(r["count"] for r in out["by_index"]) == 2
    # at the true screen the misfit is the noise alone: 0 on a noiseless bench
    assert all(m < 1e-3 for m in out["truth_misfit_per_screen"])
    # a start moved all the way to the truth is the truth
    assert mod.main(["--cnn", CNN, "--n", "1", "--iterations", "1", "--bin", "40", "80",
                     "--pupil-pixels", "60", "--noiseless", "--threads", "1",
                     "--toward-truth", "1"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["start_per_screen_nm"] == [0.0] and out["refined_nm"] < 1.0


def test_bad_stages_and_fractions_are_refused():
    mod = load_benchmark("phase_retrieval_bound")
    for bad in (["--stages", "200", "50"], ["--stages", "0", "10"], ["--stages", "100", "2000"],
                ["--toward-truth", "1.5"], ["--toward-truth", "-0.1"]):
        with pytest.raises(SystemExit) as exc:
            mod.main(bad)
        assert exc.value.code == 2


def test_a_bad_model_file_is_named(tmp_path, capsys):
    pytest.importorskip("torch")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    assert load_benchmark("phase_retrieval_bound").main(["--cnn", str(bad), "--n", "1"]) == 2
    assert "bad.onnx" in capsys.readouterr().err
