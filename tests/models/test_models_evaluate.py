"""Open-loop evaluation: curves, crossings, report and figures."""

import json
import os

import numpy as np
import pytest

from models import evaluate as ev
from models.fit_linear import main as fit_linear

from bench_scripts import load_benchmark
from models_synthetic import write_dataset


def test_curve_and_summary_on_known_residuals():
    inp = np.geomspace(0.3, 590, 4000)
    # improves by 2x above 2 nm, no better than a 1 nm floor below, fails above 200 nm
    res = np.where(inp > 200, 1.5 * inp, np.maximum(0.5 * inp, 1.0))
    c = ev.curve(inp, res)
    s = ev.summarise(c)
    assert 150 < s["dynamic_range_nm"] < 260 and s["dynamic_range_beyond_data"] is False
    assert 0.8 < s["sensitivity_limit_95_nm"] < 1.4     # residual = 0.95 input near 1.05 nm
    assert s["residual_nm_at_600nm"] == pytest.approx(1.5 * 550, rel=0.1)
    # monotone improvement everywhere: the dynamic range is the largest input
    s2 = ev.summarise(ev.curve(inp, 0.1 * inp))
    assert s2["dynamic_range_nm"] == pytest.approx(c["input_nm"][-1])
    assert s2["dynamic_range_beyond_data"] is True


def test_analytic_limit():
    # sqrt(1000 / 1e6) / 1.4 rad at 842 nm
    assert ev.analytic_limit_nm(1000, 1e6) == pytest.approx(0.0316228 / 1.4 * 842 / (2 * np.pi),
                                                            rel=1e-5)


def test_evaluate_writes_report_and_figures(tmp_path):
    data = tmp_path / "data"
    write_dataset(str(data), 600, n_modes=6, chunk=200, seed=3)
    model = str(tmp_path / "linear.npz")
    assert fit_linear(["--data", str(data), "--out", model, "--max-rms-nm", "20"]) == 0
    out = tmp_path / "report"
    rep = ev.evaluate(str(data), {"linear": model}, str(out), n_sweep=100, magnitudes=[0, 8],
                      faint_models={"linear": model})
    with open(out / "report.json") as f:
        on_disk = json.load(f)
    assert on_disk["linear"]["sensitivity_limit_nm"].keys() == {"0", "8"}
    assert "linear_faint" in rep and "residual_nm_at_600nm" in rep["linear_faint"]
    assert rep["n_test"] == 150                    # 25% of 600
    c = rep["curves"]["linear"]
    assert len(c["input_nm"]) == len(c["residual_mean_nm"]) > 3
    # a fitted linear model improves small aberrations of its own synthetic sensor
    assert min(c["improvement_factor"]) < 0.5
    g = rep["modal_gain"]["linear"]
    assert len(g["gain"]) == len(g["input_nm"]) > 3 and "gain_first_6_modes" in g
    pytest.importorskip("matplotlib")
    for f in ("fig3_accuracy.png", "fig5_magnitude8.png", "fig6_sensitivity.png", "modal_gain.png"):
        assert os.path.getsize(out / f) > 1000


def test_gain_curve_measures_the_fraction_of_the_wavefront_seen():
    rng = np.random.default_rng(0)
    true = rng.standard_normal((3000, 20)) * np.geomspace(0.5, 500, 3000)[:, None] / np.sqrt(20)
    inp = np.linalg.norm(true, axis=1)
    perfect = ev.gain_curve(inp, true, true)
    assert np.allclose(perfect["gain"], 1.0) and np.allclose(perfect["gain_first_10_modes"], 1.0)
    # sees half of the low-order modes and all of the others, plus uncorrelated noise
    pred = true.copy()
    pred[:, :10] *= 0.5
    pred += 0.3 * rng.standard_normal(pred.shape) * inp[:, None] / np.sqrt(20)
    g = ev.gain_curve(inp, pred, true)
    assert np.allclose(g["gain_first_10_modes"], 0.5, atol=0.1)
    assert np.allclose(g["gain"], 0.75, atol=0.1)
    assert g["count"] and sum(g["count"]) <= 3000


def test_modal_scaling_separates_under_scaled_from_noisy_estimates():
    mod = load_benchmark("modal_scaling")
    rng = np.random.default_rng(0)
    true = rng.standard_normal((4000, 20))
    scaled = true * np.repeat([1.0, 0.25], 10)           # first half exact, second a quarter
    gain, corr = mod.modal_scaling(scaled, true, parts=2)
    assert gain == pytest.approx([1.0, 0.25], abs=1e-3) and corr == pytest.approx([1.0, 1.0])
    noisy = true + 2.0 * rng.standard_normal(true.shape)  # right scale, poor correlation
    gain, corr = mod.modal_scaling(noisy, true, parts=2)
    assert gain == pytest.approx([1.0, 1.0], abs=0.1)
    assert corr == pytest.approx([1 / np.sqrt(5)] * 2, abs=0.03)


def test_large_inputs_splits_the_residual_by_psd_index_and_mode_group(tmp_path, capsys):
    from models.dataset import ChunkedDataset
    from models.evaluate import held_out_sample
    from models.onnx_backend import load_reconstructor
    from models.preprocess import Preprocessor
    large = load_benchmark("large_inputs")
    data = tmp_path / "data"
    write_dataset(str(data), 600, n_modes=6, chunk=200, seed=3)
    model = str(tmp_path / "linear.npz")
    assert fit_linear(["--data", str(data), "--out", model, "--max-rms-nm", "20"]) == 0
    capsys.readouterr()
    args = [model, "--data", str(data), "--n", "1000", "--bin", "20", "60",
            "--mode-edges", "0", "2", "6"]
    assert large.main(args) == 0
    plain = json.loads(capsys.readouterr().out)
    assert plain["psd_index"] is None                 # these chunks carry no psd_index
    rng = np.random.default_rng(0)
    for path in sorted(data.glob("*.npz")):           # now they do
        with np.load(path) as z:
            fields = {k: z[k] for k in z.files}
        np.savez(path, psd_index=rng.uniform(-3, -1, len(fields["coeffs"])).astype(np.float32),
                 **fields)
    assert large.main(args) == 0
    out = json.loads(capsys.readouterr().out)
    # the same frames and residuals, computed here directly
    ds = ChunkedDataset(str(data))
    idx = held_out_sample(ds, 1000, 0)
    size = np.linalg.norm(ds.coeffs[idx], axis=1)
    idx = idx[(size >= 20) & (size < 60)]
    m = load_reconstructor(model)
    pre = Preprocessor(m.preprocess_params, ds.frame_shape)
    resid = ds.coeffs[idx] - np.array([m.predict(pre(ds.frame(int(i)))[None])[0] for i in idx])
    assert out["count"] == len(idx) == sum(out["psd_index"]["count"]) > 10
    assert out["mode_groups"]["input_nm"] == pytest.approx(
        [np.linalg.norm(ds.coeffs[idx][:, a:b], axis=1).mean() for a, b in ((0, 2), (2, 6))],
        abs=0.01)
    assert out["mode_groups"]["models"][model] == pytest.approx(
        [np.linalg.norm(resid[:, a:b], axis=1).mean() for a, b in ((0, 2), (2, 6))], abs=0.01)
    psd = np.concatenate([np.load(p)["psd_index"] for p in sorted(data.glob("*.npz"))])[idx]
    steep = psd < -2.5
    assert out["psd_index"]["models"][model]["residual_nm"][0] == pytest.approx(
        np.linalg.norm(resid[steep], axis=1).mean(), abs=0.01)
    assert plain["mode_groups"] == out["mode_groups"]
    assert large.main([model, "--data", str(data), "--bin", "700", "800",
                       "--mode-edges", "0", "6"]) == 1
    assert "no held-out frame between 700 and 800 nm" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        large.main([model, "--data", str(data)])      # 1000 modes asked of a 6-mode set
    assert "--mode-edges go to 1000, the data has 6 modes" in capsys.readouterr().err


def test_evaluate_refuses_data_of_other_modes_and_too_few_test_frames(tmp_path):
    data = tmp_path / "data"
    write_dataset(str(data), 200, n_modes=6, chunk=200, seed=3)
    model = str(tmp_path / "linear.npz")
    assert fit_linear(["--data", str(data), "--out", model, "--max-rms-nm", "20"]) == 0
    with pytest.raises(ValueError, match="no input-RMS bin holds the 5"):
        ev.evaluate(str(data), {"linear": model}, str(tmp_path / "r1"), n_test=4)
    relabelled = tmp_path / "fourier"
    relabelled.mkdir()
    with np.load(data / "chunk_0000.npz") as z:
        parts = dict(z)
    geometry = json.loads(str(parts["geometry"]))
    parts["geometry"] = np.array(json.dumps({**geometry, "basis": "fourier"}))
    np.savez(relabelled / "chunk_0000.npz", **parts)
    with pytest.raises(ValueError, match="its modes are 'synthetic', the data's 'fourier'"):
        ev.evaluate(str(relabelled), {"linear": model}, str(tmp_path / "r2"))


def test_gain_schedule_fits_the_scale_that_undoes_a_shrunk_output(tmp_path, capsys):
    from models.linear import LinearModel
    gs = load_benchmark("gain_schedule")
    # the schedule's pieces on known numbers: outputs half the truth want gain 2
    true = np.random.default_rng(0).standard_normal((400, 5)) * np.geomspace(1, 100, 400)[:, None]
    edges = np.geomspace(0.1, 1000, 5)
    g = gs.fit_schedule(0.5 * true, true, edges, min_count=5)
    filled = np.bincount(gs.output_bin(0.5 * true, edges), minlength=4) >= 5
    assert np.allclose(g[filled], 2.0) and np.all(g[~filled] == 1.0) and filled.sum() >= 2
    in_filled = filled[gs.output_bin(0.5 * true, edges)]
    assert np.allclose(gs.apply_schedule(0.5 * true, g, edges)[in_filled], true[in_filled])
    skewed = 0.5 * true * [1, 1, 1, 1, 4]
    gm = gs.fit_schedule(skewed, true, edges, 5, per_mode=True)
    filled = np.bincount(gs.output_bin(skewed, edges), minlength=4) >= 5
    assert np.allclose(gm[filled], [2, 2, 2, 2, 0.5]) and np.all(gm[~filled] == 1.0)
    # end to end: a linear model and the same model with its matrix halved
    data = tmp_path / "data"
    write_dataset(str(data), 600, n_modes=6, chunk=200, seed=3)
    model = str(tmp_path / "linear.npz")
    assert fit_linear(["--data", str(data), "--out", model, "--max-rms-nm", "20"]) == 0
    half = str(tmp_path / "half.npz")
    m = LinearModel.load(model)
    LinearModel(0.5 * m.R, m.reference, m.valid_mask, m.preprocess_params, m.modes,
                m.metadata).save(half)
    capsys.readouterr()
    args = ["--data", str(data), "--n", "150", "--n-fit", "360", "--gain-bins", "4",
            "--mode-bins", "2", "--min-count", "10"]
    assert gs.main([model, half] + args) == 0
    out = json.loads(capsys.readouterr().out)
    full, halved = out["models"][model], out["models"][half]
    assert out["n_fit"] == 360 and 0 < sum(out["count"]) <= 150
    assert len(full["schedule"]["gain"]) == 4 and len(full["raw_nm"]) == 8
    # the halved model's outputs fall in the same (halved) bins: twice the gains, and
    # once scheduled the same estimates as the full model's
    assert np.allclose(halved["schedule"]["gain"], 2 * np.array(full["schedule"]["gain"]),
                       rtol=1e-3, atol=2e-3)
    assert halved["scalar_nm"] == pytest.approx(full["scalar_nm"], abs=0.02)
    assert halved["per_mode_nm"] == pytest.approx(full["per_mode_nm"], abs=0.02)
    assert halved["raw_nm"] != full["raw_nm"]
    with pytest.raises(SystemExit) as exc:
        gs.main([model, "--data", str(data), "--n", "0"])
    assert exc.value.code == 2


def test_models_record_their_training_optics_and_evaluate_names_other_optics(tmp_path,
                                                                            capsys):
    """A model trained on a 60-px bench's set scored on a 120-px one (or swapped into its
    loop) gave plausible figures with nothing said: models now carry the recorded optics
    of their training set, and models.evaluate names the settings that differ."""
    from models.dataset import ChunkedDataset, ConcatDataset, training_optics
    from models.onnx_backend import load_reconstructor
    bench = {"pupil_pixels": 60, "wavelength_wfs": 8.42e-07, "nd": 2, "magnitude": 0.0}
    a, b = tmp_path / "a", tmp_path / "b"
    write_dataset(str(a), 600, n_modes=6, chunk=200, seed=3)
    write_dataset(str(b), 600, n_modes=6, chunk=200, seed=4)
    (a / "dataset.json").write_text(json.dumps({"bench": bench}))
    (b / "dataset.json").write_text(json.dumps({"bench": dict(bench, pupil_pixels=120,
                                                              nd=5)}))
    assert training_optics(ChunkedDataset(str(a))) == {"pupil_pixels": 60,
                                                       "wavelength_wfs": 8.42e-07}
    both = ConcatDataset([ChunkedDataset(str(a)), ChunkedDataset(str(b))], mixed_optics=True)
    assert training_optics(both) is None                 # two benches: no one record
    model = str(tmp_path / "linear.npz")
    assert fit_linear(["--data", str(a), "--out", model, "--max-rms-nm", "20"]) == 0
    assert load_reconstructor(model).metadata["training_optics"] == training_optics(
        ChunkedDataset(str(a)))
    capsys.readouterr()
    rep = ev.evaluate(str(a), {"linear": model}, str(tmp_path / "ra"), n_sweep=50,
                      magnitudes=[0])
    assert "trained_on_other_optics" not in rep and "warning" not in capsys.readouterr().err
    rep = ev.evaluate(str(b), {"linear": model}, str(tmp_path / "rb"), n_sweep=50,
                      magnitudes=[0])
    err = capsys.readouterr().err
    # the ND is other noise, not other optics: not named
    assert rep["trained_on_other_optics"] == {
        "linear": ["camera.sim.pupil_pixels 60 in its training, 120 here"]}
    assert f"models.evaluate: warning: {model} was trained on other bench optics than " \
        f"{b}'s (camera.sim.pupil_pixels 60 in its training, 120 here)" in err, err


def test_the_inference_benchmark_refuses_a_model_of_the_wrong_kind(tmp_path, capsys):
    """--cnn linear.npz was timed and labelled cnn_us; --linear cnn.onnx and a missing
    file were tracebacks; --n 50 ran 100 calls."""
    bench = load_benchmark("inference")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    linear = os.path.join(root, "models", "shipped", "linear.npz")
    cnn = os.path.join(root, "models", "shipped", "cnn.onnx")
    for argv, words in ((["--cnn", linear], "a linear model; this option takes an ONNX CNN"),
                        (["--linear", cnn], "an ONNX model; this option takes a linear .npz"),
                        (["--n", "50"], "--n 50: a multiple of 100")):
        with pytest.raises(SystemExit) as exc:
            bench.main(argv)
        assert exc.value.code == 2 and words in capsys.readouterr().err
    assert bench.main(["--linear", str(tmp_path / "none.npz")]) == 1
    assert "none.npz" in capsys.readouterr().err


def test_a_model_is_scored_on_an_instrument_set_with_the_sets_dark(tmp_path, capsys):
    """A model scored on raw frames recorded against another dark (another night's bias)
    subtracted its own and gave the figures of inputs the loop never sees: the set's dark
    is used, as the loop uses the camera's dark of its night, and the difference is said."""
    from models.onnx_backend import load_reconstructor
    from models_synthetic import write_instrument_dataset
    a, b, clean = tmp_path / "a", tmp_path / "b", tmp_path / "clean"
    write_instrument_dataset(str(a), 600, 300.0, n_modes=6, chunk=200, seed=3)
    write_instrument_dataset(str(b), 600, 340.0, n_modes=6, chunk=200, seed=3)
    write_dataset(str(clean), 600, n_modes=6, chunk=200, seed=3)     # no bias, no dark
    model = str(tmp_path / "linear.npz")
    assert fit_linear(["--data", str(a), "--out", model, "--max-rms-nm", "20"]) == 0
    assert load_reconstructor(model).preprocess_params.dark is not None
    capsys.readouterr()
    rep_a = ev.evaluate(str(a), {"linear": model}, str(tmp_path / "ra"), n_sweep=50,
                        magnitudes=[0])
    assert "other_dark" not in rep_a and "warning" not in capsys.readouterr().err
    rep_b = ev.evaluate(str(b), {"linear": model}, str(tmp_path / "rb"), n_sweep=50,
                        magnitudes=[0])
    assert rep_b["other_dark"] == {"linear": "it carries another dark than the set's: the "
                                             "set's frames less the set's dark"}
    assert "warning" in capsys.readouterr().err
    # the same frames less their own bias: the same figures as on the set of its own dark
    np.testing.assert_allclose(rep_b["curves"]["linear"]["residual_mean_nm"],
                               rep_a["curves"]["linear"]["residual_mean_nm"], rtol=1e-4)
    from models.dataset import ChunkedDataset
    assert "recorded without one" in ev.dark_difference(load_reconstructor(model),
                                                        ChunkedDataset(str(clean)))
