"""Closed-form refit of the CNN's last layer (models.refit)."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.cnn import UNetReconstructor, load_model, save_model  # noqa: E402
from models.dataset import ChunkedDataset, split_indices  # noqa: E402
from models.errors import ModelError  # noqa: E402
from models.metadata import mode_description  # noqa: E402
from models.onnx_backend import load_reconstructor  # noqa: E402
from models.preprocess import (PreprocessParams, Preprocessor, make_crop_centres,  # noqa: E402
                               suggest_norm_constant)
from models.refit import main, refit_last_layer  # noqa: E402
from models_synthetic import write_dataset  # noqa: E402

N_MODES = 6


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    directory = tmp_path_factory.mktemp("data")
    write_dataset(directory, 400, n_modes=N_MODES, chunk=100, dtype=np.uint16)
    return str(directory)


def _params(data):
    frames = data.frames(np.arange(64))
    centres = make_crop_centres()
    return PreprocessParams(crop_centres=centres,
                            norm_constant=suggest_norm_constant(frames, centres))


def _model(n_pixels=40, seed=0):
    """A tiny U-net whose last layer reads ``n_pixels`` pixels (fewer than frames)."""
    torch.manual_seed(seed)
    mask = np.zeros((4, 64, 64), bool)
    rows = np.random.default_rng(seed).choice(20, n_pixels // 4, replace=False) + 22
    mask[:, rows, 32] = True
    model = UNetReconstructor(N_MODES, 64, (4, 8), valid_mask=mask,
                              output_scale=np.linspace(5.0, 30.0, N_MODES))
    return model.eval()


class _Relabelled:
    """A dataset whose frames are ``data``'s and whose coefficients are given."""

    def __init__(self, data, coeffs):
        self._data, self.coeffs = data, coeffs
        self.frame_shape, self.flux = data.frame_shape, data.flux

    def __len__(self):
        return len(self._data)

    def frame(self, i):
        return self._data.frame(i)


def _features(model, data, params):
    pre = Preprocessor(params, data.frame_shape)
    images = np.stack([pre(data.frame(i)) for i in range(len(data))])
    with torch.no_grad():
        return model.features(torch.from_numpy(images)).double().numpy(), images


def test_targets_linear_in_the_features_are_fitted_exactly(dataset):
    data = ChunkedDataset(dataset)
    params = _params(data)
    model = _model()
    x, images = _features(model, data, params)
    rng = np.random.default_rng(3)
    B = rng.normal(size=(N_MODES, x.shape[1])) * 20.0
    coeffs = (x @ B.T + rng.normal(size=N_MODES) * 3.0).astype(np.float32)
    train, val, test = split_indices(len(data))
    before = model.fc.weight.detach().clone()
    result = refit_last_layer(model, _Relabelled(data, coeffs), params, train, val,
                              ridge=[1e-6, 1e-1])
    assert result["chosen"] == "1e-06" and result["n_train"] == len(train)
    # float32 Gram products: exact to ~1e-3 here
    assert result["val_loss"]["1e-06"] < 3e-3 * result["val_loss"]["trained"]
    assert not torch.allclose(model.fc.weight, before)
    # the forward pass (weights / output_scale, bias) gives the targets on unseen frames
    with torch.no_grad():
        pred = model(torch.from_numpy(images[test])).numpy()
    np.testing.assert_allclose(pred, coeffs[test], rtol=1e-2,
                               atol=1e-2 * np.abs(coeffs).max())


def test_a_huge_ridge_keeps_the_trained_layer_and_a_worse_fit_is_not_taken(dataset):
    data = ChunkedDataset(dataset)
    params = _params(data)
    model = _model(seed=1)
    train, val, _ = split_indices(len(data))
    weight, bias = model.fc.weight.detach().clone(), model.fc.bias.detach().clone()
    result = refit_last_layer(model, data, params, train, val, ridge=[1e9])
    np.testing.assert_allclose(model.fc.weight.detach(), weight, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(model.fc.bias.detach(), bias, rtol=1e-4, atol=1e-6)
    assert set(result["val_loss"]) == {"trained", "1e+09"}
    # an untrained layer on real (nonlinear) data: the refit is chosen and far better
    refit = _model(seed=1)
    result = refit_last_layer(refit, data, params, train, val, ridge=[1e-6, 1e-2])
    assert result["chosen"] != "trained"
    assert result["val_loss"][result["chosen"]] < 0.5 * result["val_loss"]["trained"]
    with pytest.raises(ValueError, match="ridge values must be > 0"):
        refit_last_layer(refit, data, params, train, val, ridge=[0.0])


def _saved_model(tmp_path, data, n_modes=N_MODES):
    model = _model(seed=2) if n_modes == N_MODES else UNetReconstructor(
        n_modes, 64, (4, 8), valid_mask=np.ones((4, 64, 64), bool))
    path = tmp_path / "init.pt"
    save_model(path, model, _params(data), mode_description("synthetic", n_modes),
               {"epoch": 1})
    return path


def test_cli_writes_a_model_an_onnx_file_and_a_report(dataset, tmp_path, capsys):
    data = ChunkedDataset(dataset)
    init = _saved_model(tmp_path, data)
    out = tmp_path / "refit"
    assert main(["--data", dataset, "--init", str(init), "--out", str(out), "--threads", "1",
                 "--n-val", "40", "--ridge", "1e-6", "1e-3", "--batch", "64"]) == 0
    assert "validation loss" in capsys.readouterr().out
    report = json.loads((out / "refit.json").read_text())
    assert report["n_val"] == 40 and report["chosen"] in ("1e-06", "0.001")
    assert report["val_loss"][report["chosen"]] < report["val_loss"]["trained"]
    model, info = load_model(out / "model.pt")
    assert info["training"]["refit"]["chosen"] == report["chosen"]
    rec = load_reconstructor(out / "model.onnx")
    assert rec.metadata["extra"]["refit"]["chosen"] == report["chosen"]
    image = Preprocessor(rec.preprocess_params, data.frame_shape)(data.frame(7))
    with torch.no_grad():
        expected = model(torch.from_numpy(image[None]))[0].numpy()
    np.testing.assert_allclose(rec.apply(image), expected, rtol=1e-4,
                               atol=1e-4 * np.abs(expected).max())


def test_cli_errors_name_the_problem(dataset, tmp_path):
    data = ChunkedDataset(dataset)
    wrong = _saved_model(tmp_path, data, n_modes=4)
    with pytest.raises(ModelError, match="model has 4 modes, the data 6"):
        main(["--data", dataset, "--init", str(wrong), "--out", str(tmp_path / "o")])
    with pytest.raises(ModelError, match="--init: .*cannot read torch model"):
        (tmp_path / "junk.pt").write_bytes(b"junk")
        main(["--data", dataset, "--init", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match="ridge values must be > 0"):
        main(["--data", dataset, "--init", str(_saved_model(tmp_path, data)), "--out",
              str(tmp_path / "o"), "--ridge", "-1"])


def test_faint_refit_draws_photon_noise_and_records_the_magnitudes(dataset, tmp_path):
    data = ChunkedDataset(dataset)
    init = _saved_model(tmp_path, data)
    common = ["--data", dataset, "--init", str(init), "--threads", "1", "--n-val", "40",
              "--ridge", "1e-3"]
    assert main(common + ["--out", str(tmp_path / "bright")]) == 0
    assert main(common + ["--out", str(tmp_path / "faint"), "--magnitude-range", "6", "8"]) == 0
    bright = json.loads((tmp_path / "bright" / "refit.json").read_text())
    faint = json.loads((tmp_path / "faint" / "refit.json").read_text())
    # the same trained layer scores worse on the noisy frames
    assert faint["val_loss"]["trained"] > bright["val_loss"]["trained"]
    rec = load_reconstructor(tmp_path / "faint" / "model.onnx")
    assert rec.metadata["training_magnitude_range"] == [6.0, 8.0]
    with pytest.raises(SystemExit, match="--magnitude-range must be"):
        main(common + ["--out", str(tmp_path / "bad"), "--magnitude-range", "8", "6"])


def test_the_init_models_folder_as_out_is_refused(dataset, tmp_path):
    """--out the --init's own folder replaced the trained model with the refit one."""
    data = ChunkedDataset(dataset)
    (tmp_path / "run").mkdir()
    init = _saved_model(tmp_path, data).rename(tmp_path / "run" / "model.pt")
    before = init.read_bytes()
    with pytest.raises(ValueError, match="its model.pt is the --init model"):
        main(["--data", dataset, "--init", str(init), "--out", str(init.parent),
              "--threads", "1", "--n-val", "40", "--ridge", "1e-3", "--batch", "64"])
    assert init.read_bytes() == before


def test_normal_equations_with_nan_are_an_error_not_a_kept_layer(dataset):
    data = ChunkedDataset(dataset)
    model, params = _model(), _params(data)
    coeffs = data.coeffs.copy()
    coeffs[3] = np.nan
    train, val, _ = split_indices(len(data))
    train = np.concatenate([[3], train[train != 3]])
    with pytest.raises(ValueError, match="normal equations hold NaN or Inf"):
        refit_last_layer(model, _Relabelled(data, coeffs), params, train, val, ridge=[1e-3])


def _features_needed_by(x, needed, rng, n_modes=N_MODES):
    """Targets (nm) linear in the ``needed`` columns of ``x`` alone, plus a bias."""
    B = np.zeros((n_modes, x.shape[1]))
    B[:, needed] = rng.normal(size=(n_modes, len(needed))) * 20.0
    return (x @ B.T + rng.normal(size=n_modes) * 3.0).astype(np.float32)


def test_select_features_keeps_the_features_the_targets_need():
    from models.refit import select_features
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 30))
    x[:, 7] = 0.9 * x[:, 3] + 0.1 * x[:, 7]      # correlated with a needed one, not needed
    needed = [3, 5, 11, 17, 26]
    t = _features_needed_by(x, needed, rng)
    xb = np.hstack([x, np.ones((len(x), 1))])
    gram, rhs = torch.from_numpy(xb.T @ xb), torch.from_numpy(xb.T @ t.astype(np.float64))
    rounds = []
    kept = select_features(gram, rhs, 1e-6, len(needed), step=0.2, progress=rounds.append)
    assert kept.tolist() == needed + [30]          # the constant is always kept
    assert rounds[-1] == len(needed) and rounds == sorted(rounds, reverse=True)
    assert len(rounds) > 1                         # several rounds, each updated exactly
    with pytest.raises(ValueError, match="n_keep must be from 1 to 29"):
        select_features(gram, rhs, 1e-6, 30)


def test_refit_to_fewer_pixels_shrinks_the_layer_and_beats_random_pixels(dataset):
    data = ChunkedDataset(dataset)
    params = _params(data)
    train, val, test = split_indices(len(data))
    model = _model(seed=4)
    pixels_before = model.valid_index.clone()
    result = refit_last_layer(model, data, params, train, val, ridge=[1e-3, 1e-1],
                              n_pixels=8)
    assert model.fc.in_features == 8 and result["gram"].shape == (8, 8)
    kept = model.valid_index.tolist()
    assert kept == sorted(kept) and set(kept) <= set(pixels_before.tolist())
    assert result["pixels"]["before"] == 40 and result["pixels"]["kept"] == 8
    assert set(result["pixels"]["val_loss_all_pixels"]) == {"0.001", "0.1"}
    assert result["chosen"] in ("0.001", "0.1")    # the 40-pixel layer cannot be kept
    chosen = result["val_loss"][result["chosen"]]
    # the same refit on 8 pixels drawn at random is worse than on the chosen ones
    rng = np.random.default_rng(0)
    for _ in range(3):
        other = _model(seed=4)
        other.keep_features(np.sort(rng.choice(40, 8, replace=False)))
        loss = refit_last_layer(other, data, params, train, val, ridge=[1e-3, 1e-1])["val_loss"]
        assert chosen < min(v for v in loss.values() if v is not None)
    with pytest.raises(ValueError, match="--pixels must be from 1 to 7"):
        refit_last_layer(model, data, params, train, val, n_pixels=8)


def test_keep_features_is_the_layer_with_the_other_weights_zeroed(dataset):
    data = ChunkedDataset(dataset)
    params = _params(data)
    model = _model(seed=6)
    _, images = _features(model, data, params)
    keep = np.array([0, 3, 4, 20, 39])
    zeroed = _model(seed=6)
    with torch.no_grad():
        others = np.setdiff1d(np.arange(40), keep)
        zeroed.fc.weight[:, others] = 0.0
        expected = zeroed(torch.from_numpy(images[:8])).numpy()
    index = model.valid_index.clone()
    model.keep_features(keep)
    assert model.valid_mask().sum() == len(keep)
    assert model.valid_index.tolist() == index[keep].tolist()
    with torch.no_grad():
        np.testing.assert_allclose(model(torch.from_numpy(images[:8])).numpy(), expected,
                                   rtol=1e-5, atol=1e-5)
    for bad, why in (([], "at least one"), ([2, 2], "increasing, unique"),
                     ([5, 3], "increasing, unique"), ([0, 5], r"in \[0, 5\)")):
        with pytest.raises(ValueError, match=why):
            model.keep_features(bad)


def test_cli_pixels_writes_a_smaller_model_that_runs_as_the_torch_one(dataset, tmp_path,
                                                                      capsys):
    data = ChunkedDataset(dataset)
    init = _saved_model(tmp_path, data)
    out = tmp_path / "small"
    assert main(["--data", dataset, "--init", str(init), "--out", str(out), "--threads", "1",
                 "--n-val", "40", "--ridge", "1e-6", "1e-3", "--batch", "64", "--pixels", "12",
                 "--save-gram"]) == 0
    assert "on 12 of its 40 pixels" in capsys.readouterr().out
    report = json.loads((out / "refit.json").read_text())
    assert report["pixels"]["kept"] == 12 and report["chosen"] in ("1e-06", "0.001")
    assert np.load(out / "gram.npy").shape == (12, 12)
    model, _ = load_model(out / "model.pt")
    assert model.fc.in_features == 12
    rec = load_reconstructor(out / "model.onnx")
    assert rec.metadata["extra"]["refit"]["pixels"]["kept"] == 12
    image = Preprocessor(rec.preprocess_params, data.frame_shape)(data.frame(9))
    with torch.no_grad():
        expected = model(torch.from_numpy(image[None]))[0].numpy()
    np.testing.assert_allclose(rec.apply(image), expected, rtol=1e-4,
                               atol=1e-4 * np.abs(expected).max())
    for value, why in (("0", "--pixels must be at least 1"),
                       ("40", "--pixels must be from 1 to 39")):
        with pytest.raises(SystemExit, match=why):
            main(["--data", dataset, "--init", str(init), "--out", str(tmp_path / "o"),
                  "--n-val", "40", "--ridge", "1e-3", "--pixels", value])


def test_last_layer_rank_benchmark_full_rank_is_the_layer_and_less_drops_signal(
        dataset, tmp_path, capsys):
    """benchmarks/last_layer_rank.py: the full rank reproduces the refitted layer's
    held-out loss exactly, and the signal each rank drops is the eigenvalue tail of
    W G W^T, computed here independently."""
    from bench_scripts import load_benchmark
    rank = load_benchmark("last_layer_rank")
    data = ChunkedDataset(dataset)
    out = tmp_path / "refit"
    assert main(["--data", dataset, "--init", str(_saved_model(tmp_path, data)), "--out",
                 str(out), "--threads", "1", "--n-val", "40", "--ridge", "1e-3",
                 "--batch", "64", "--save-gram"]) == 0
    capsys.readouterr()
    args = ["--model", str(out / "model.pt"), "--gram", str(out / "gram.npy"), "--data",
            dataset, "--n", "60", "--threads", "1", "--ranks", "1", "3", str(N_MODES)]
    assert rank.main(args) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["pixels"] == 40 and res["n"] == 60
    full = res["ranks"][str(N_MODES)]
    assert full["loss"] == pytest.approx(res["full"]["loss"], rel=1e-6)
    assert full["signal_lost"] == pytest.approx(0.0, abs=1e-9)
    model, _ = load_model(out / "model.pt")
    w = (model.fc.weight.detach().double() * model.output_scale.detach().double()[:, None]).numpy()
    ev = np.sort(np.linalg.eigvalsh(w @ np.load(out / "gram.npy").astype(np.float64) @ w.T))[::-1]
    for r in (1, 3):
        got = res["ranks"][str(r)]
        assert got["signal_lost"] == pytest.approx(ev[r:].sum() / ev.sum(), abs=1e-4)
        assert got["macs_fraction"] == pytest.approx((40 + N_MODES) * r / (40 * N_MODES),
                                                     abs=1e-3)
    assert res["ranks"]["1"]["signal_lost"] > res["ranks"]["3"]["signal_lost"] > 0
    assert rank.main(args + ["--ranks", "0"]) == 1
    assert "--ranks must be from 1 to 6, got [0]" in capsys.readouterr().err
    missing = [str(out / "missing.npy") if a.endswith("gram.npy") else a for a in args]
    assert rank.main(missing) == 1
    assert "missing.npy" in capsys.readouterr().err


def test_the_refit_of_an_instrument_set_carries_its_dark(dataset, tmp_path):
    """--init without a dark refitted on raw frames recorded against one: the refitted
    model subtracts that dark (the --init's crops and normalisation are kept)."""
    from models_synthetic import write_instrument_dataset
    init = _saved_model(tmp_path, ChunkedDataset(dataset))
    data = str(tmp_path / "inst")
    dark = write_instrument_dataset(data, 100, 300.0, n_modes=N_MODES, chunk=50)
    out = tmp_path / "refit"
    assert main(["--data", data, "--init", str(init), "--out", str(out), "--threads", "1",
                 "--n-val", "10", "--ridge", "1e-3"]) == 0
    rec = load_reconstructor(out / "model.onnx")
    assert np.array_equal(rec.preprocess_params.dark, dark)
    assert rec.preprocess_params.norm_constant == _params(ChunkedDataset(dataset)).norm_constant
    # photon noise on a set whose flux is in counts: refused, naming the key
    counts = str(tmp_path / "counts")
    write_instrument_dataset(counts, 100, 300.0, flux_units="counts", n_modes=N_MODES, chunk=50)
    with pytest.raises(SystemExit, match="camera.photons_per_count"):
        main(["--data", counts, "--init", str(init), "--out", str(tmp_path / "faint"),
              "--magnitude-range", "0", "5"])
