"""Linear reconstructor: fit, rho choice, runtime MVM, file round trip and bad files."""

import json

import numpy as np
import pytest

from models.errors import ModelError
from models.linear import LinearModel, fit, reconstruction_rms
from models.metadata import mode_description
from models.preprocess import PreprocessParams

SIZE = 8


def _params():
    centres = [(4.0, 4.0), (4.0, 12.0), (12.0, 4.0), (12.0, 12.0)]
    return PreprocessParams(crop_centres=centres, crop_size=SIZE, norm_constant=100.0)


def _problem(n_train, n_val, n_modes=5, noise=0.0, seed=0):
    """Images = reference + A y (+ noise) on valid pixels; returns everything."""
    rng = np.random.default_rng(seed)
    mask = np.zeros((4, SIZE, SIZE), dtype=bool)
    mask[:, 1:-1, 1:-1] = True
    n_valid = int(mask.sum())
    reference = np.where(mask, 1.0, 0.0).astype(np.float32)
    A = rng.normal(size=(n_modes, n_valid)) * 1e-3  # normalised intensity per nm

    def images(n):
        y = rng.normal(size=(n, n_modes)) * 10.0  # nm
        x = np.repeat(reference[None], n, axis=0)
        x[:, mask] += y @ A + noise * rng.normal(size=(n, n_valid))
        return x.astype(np.float32), y.astype(np.float32)

    X, Y = images(n_train)
    Xv, Yv = images(n_val)
    return dict(X=X, Y=Y, Xv=Xv, Yv=Yv, reference=reference, mask=mask, A=A)


def _fit(p, rhos):
    return fit(p["X"], p["Y"], rhos, p["Xv"], p["Yv"], reference=p["reference"],
               valid_mask=p["mask"], preprocess_params=_params(),
               modes=mode_description("test", p["Y"].shape[1]))


def test_fit_recovers_a_known_linear_map():
    p = _problem(n_train=400, n_val=100)
    model, rho, val_rms = _fit(p, [1e-12, 1e-9])
    assert val_rms < 1e-3  # nm, against 22 nm RMS inputs
    pred = model.predict(p["Xv"])
    np.testing.assert_allclose(pred, p["Yv"], atol=1e-2)
    # R is the left inverse of the response on the valid pixels
    np.testing.assert_allclose(p["A"] @ model.R.astype(np.float64), np.eye(5), atol=1e-4)


def test_rho_is_chosen_on_held_out_data():
    # fewer samples than pixels plus noise: rho -> 0 overfits, rho -> inf predicts 0
    p = _problem(n_train=60, n_val=200, noise=2e-3, seed=4)
    rhos = [1e-12, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e2]
    model, rho, val_rms = _fit(p, rhos)
    scan = model.metadata["val_rms_scan_nm"]
    assert rho not in (rhos[0], rhos[-1])
    assert val_rms == min(scan) < min(scan[0], scan[-1])
    assert scan[-1] == pytest.approx(reconstruction_rms(p["Yv"], 0 * p["Yv"]), rel=1e-2)


def test_apply_equals_predict_and_allocates_nothing():
    import tracemalloc
    p = _problem(n_train=300, n_val=20)
    model, _, _ = _fit(p, [1e-9])
    out = np.empty(model.n_modes, dtype=np.float32)
    for i in range(5):
        model.apply(p["Xv"][i], out)
        np.testing.assert_allclose(out, model.predict(p["Xv"][i:i + 1])[0], rtol=1e-4,
                                   atol=1e-4)
    tracemalloc.start()
    for _ in range(20):
        model.apply(p["Xv"][0], out)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 8_000
    with pytest.raises(ValueError, match="image shape"):
        model.apply(np.zeros((4, 9, 9), np.float32), out)


def test_reference_image_gives_zero_modes():
    p = _problem(n_train=300, n_val=20)
    model, _, _ = _fit(p, [1e-9])
    np.testing.assert_array_equal(model.apply(p["reference"]), 0.0)


@pytest.fixture()
def saved(tmp_path):
    p = _problem(n_train=300, n_val=20)
    model, _, _ = _fit(p, [1e-9])
    model.preprocess_params = model.preprocess_params.replace(
        dark=np.full((16, 16), 3.0, dtype=np.float32))
    path = tmp_path / "linear.npz"
    model.save(path)
    return model, path


def test_save_load_round_trip(saved):
    model, path = saved
    loaded = LinearModel.load(path)
    np.testing.assert_array_equal(loaded.R, model.R)
    np.testing.assert_array_equal(loaded.reference, model.reference)
    np.testing.assert_array_equal(loaded.valid_mask, model.valid_mask)
    assert loaded.preprocess_params.same_as(model.preprocess_params)
    assert loaded.modes == model.modes and loaded.modes["units"] == "nm"
    assert loaded.metadata["rho"] == model.metadata["rho"]
    assert loaded.describe()["kind"] == "linear"


def test_truncated_file_is_a_model_error(saved):
    _, path = saved
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError, match=str(path)):
        LinearModel.load(path)
    # and the file is closed by the loader (numpy left its own open of it to the
    # collector, which warned of an unclosed file)
    import warnings
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(ModelError):
            LinearModel.load(path)
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)], caught


def test_garbage_and_missing_files_are_model_errors(tmp_path):
    bad = tmp_path / "junk.npz"
    bad.write_bytes(b"not a zip file at all" * 10)
    with pytest.raises(ModelError, match="junk.npz.*not a readable"):
        LinearModel.load(bad)
    with pytest.raises(ModelError, match="no such file"):
        LinearModel.load(tmp_path / "absent.npz")


def _rewrite(path, **changes):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def test_missing_key_is_named(saved):
    _, path = saved
    _rewrite(path, reference=None)
    with pytest.raises(ModelError, match=r"missing keys \['reference'\]"):
        LinearModel.load(path)


def test_nan_in_matrix_is_refused(saved):
    model, path = saved
    R = model.R.copy()
    R[3, 1] = np.nan
    _rewrite(path, R=R)
    with pytest.raises(ModelError, match="R contains non-finite"):
        LinearModel.load(path)


@pytest.mark.parametrize("key, value, match", [
    ("R", np.zeros((7, 5), np.float32), "R must have shape"),
    ("R", np.zeros((144, 5), np.float64), "R has dtype float64"),
    ("valid_mask", np.ones((4, 8, 8), np.float32), "valid_mask has dtype"),
    ("format_version", np.array(99), "format_version 99"),
    ("format", np.array("something.else"), "format is"),
    ("modes", np.array(json.dumps({"basis": "x", "n_modes": 4, "units": "nm"})), "n_modes=4"),
    ("preprocess", np.array("{not json"), "invalid JSON"),
])
def test_inconsistent_content_is_named(saved, key, value, match):
    _, path = saved
    _rewrite(path, **{key: value})
    with pytest.raises(ModelError, match=match):
        LinearModel.load(path)
