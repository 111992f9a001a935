"""Closed-form refit of the CNN's last layer (models.refit)."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.cnn import UNetReconstructor, load_model, save_model  # noqa: E402
from models.dataset import ChunkedDataset, split_indices  # noqa: E402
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
    with pytest.raises(SystemExit, match="model has 4 modes, the data 6"):
        main(["--data", dataset, "--init", str(wrong), "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match="--init: .*cannot read torch model"):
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
