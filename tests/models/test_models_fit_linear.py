"""Linear calibration from a chunked dataset, and the latency helper."""

import numpy as np
import pytest

from models.fit_linear import main as fit_linear
from models.latency import time_apply
from models.onnx_backend import load_reconstructor
from models.preprocess import Preprocessor
from models_synthetic import write_dataset


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    directory = tmp_path_factory.mktemp("lin")
    wfs, coeffs = write_dataset(directory / "data", 600, n_modes=6, chunk=200)
    out = directory / "linear.npz"
    assert fit_linear(["--data", str(directory / "data"), "--out", str(out),
                       "--max-rms-nm", "20"]) == 0
    return wfs, coeffs, directory, out


def test_fit_linear_cli_improves_small_aberrations(fitted):
    wfs, coeffs, directory, out = fitted
    rec = load_reconstructor(out)
    assert rec.kind == "linear" and rec.n_modes == 6 and rec.modes["basis"] == "synthetic"
    meta = rec.metadata
    assert meta["max_rms_nm"] == 20.0 and not meta["rho_at_scan_edge"]
    rms_in = np.sqrt(np.mean(np.sum(coeffs[np.linalg.norm(coeffs, axis=1) < 20] ** 2, axis=1)))
    assert meta["val_rms_nm"] < 0.3 * rms_in


def test_estimated_reference_matches_the_flat_wavefront_image(fitted):
    wfs, _, _, out = fitted
    rec = load_reconstructor(out)
    flat = Preprocessor(rec.preprocess_params, (120, 120))(wfs.frames(np.zeros((1, 6)))[0])
    mask = rec.valid_mask
    np.testing.assert_allclose(rec.reference[mask], flat[mask], rtol=0.02)
    modes = rec.apply(flat)
    assert np.linalg.norm(modes) < 1.0  # nm: the flat wavefront reads as (nearly) zero


def test_like_reuses_the_preprocessing(fitted, tmp_path):
    _, _, directory, out = fitted
    again = tmp_path / "again.npz"
    assert fit_linear(["--data", str(directory / "data"), "--out", str(again), "--like",
                       str(out), "--n-train", "100"]) == 0
    a, b = load_reconstructor(out), load_reconstructor(again)
    assert a.preprocess_params.same_as(b.preprocess_params)
    assert b.metadata["n_train"] == 100


def test_time_apply_reports_latency(fitted):
    stats = time_apply(load_reconstructor(fitted[3]), n=50, warmup=5)
    assert stats["n"] == 50 and 0 < stats["median_us"] <= stats["p99_us"] <= stats["max_us"]


def test_fewer_fit_samples_than_modes_is_refused_with_or_without_a_reference(fitted,
                                                                             tmp_path):
    """With --reference, 364 samples for 1000 modes were fitted without a word (rho alone
    filled the rest) and the model took the loop's Strehl to 0.001; with --like the
    reference's affine fit refused the same set, in other words."""
    wfs, _, directory, out = fitted
    reference = tmp_path / "ref.npy"
    np.save(reference, wfs.frames(np.zeros((1, 6)))[0])
    for extra in (["--reference", str(reference)], ["--like", str(out)], []):
        with pytest.raises(SystemExit, match=r"^5 fit samples under 20 nm RMS in .*'s "
                                             r"training split, for 6 modes: at least 7"):
            fit_linear(["--data", str(directory / "data"), "--out", str(tmp_path / "l.npz"),
                        "--n-train", "5", *extra])
    assert not (tmp_path / "l.npz").exists()
