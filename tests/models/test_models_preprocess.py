"""Preprocessing: crop geometry, padding, flux normalisation, batch == single."""

import subprocess
import sys

import numpy as np
import pytest

REPO_ROOT = str(__import__("pathlib").Path(__file__).resolve().parents[2])
from models.preprocess import (PreprocessParams, Preprocessor, make_crop_centres,
                               preprocess_batch, pupil_fluxes, pupil_mask_from_images,
                               suggest_norm_constant, tip_tilt_signals)
from models_synthetic import pupil_masks


def _params(**kw):
    kw.setdefault("crop_centres", make_crop_centres())
    kw.setdefault("norm_constant", 1.0)
    return PreprocessParams(**kw)


def test_default_geometry_centres_sit_30px_from_frame_centre():
    centres = make_crop_centres((120, 120), 60.0)
    assert centres == [(29.5, 29.5), (29.5, 89.5), (89.5, 29.5), (89.5, 89.5)]
    # 64 px crops start 2 px before the frame and overlap their neighbours by 4 px
    assert _params().crop_origins() == [(-2, -2), (-2, 58), (58, -2), (58, 58)]
    assert Preprocessor(_params(), (120, 120)).pad == 2


def test_fractional_centres_round_the_crop_start():
    p = _params(crop_centres=[(30.0, 29.6), (29.4, 89.5), (89.5, 29.5), (90.2, 89.5)])
    assert p.crop_origins() == [(-1, -2), (-2, 58), (58, -2), (59, 58)]


def test_crops_hold_the_known_pupils_and_zero_padding():
    masks = pupil_masks()
    levels = [1.0, 2.0, 3.0, 4.0]
    frame = np.zeros((120, 120), dtype=np.float64)
    for mask, level in zip(masks, levels):
        frame[mask] = level
    out = Preprocessor(_params(norm_constant=1000.0), (120, 120))(frame)
    assert out.shape == (4, 64, 64) and out.dtype == np.float32
    scale = 1000.0 / frame.sum()
    for k, level in enumerate(levels):
        crop = out[k]
        # the disc is centred in the crop: its centroid is at (31.5, 31.5)
        rows, cols = np.nonzero(crop == crop.max())
        assert rows.mean() == pytest.approx(31.5) and cols.mean() == pytest.approx(31.5)
        assert crop.max() == pytest.approx(level * scale, rel=1e-6)
    # pupil 0 (top-left): crop pixel (i, j) is frame pixel (i - 2, j - 2)
    np.testing.assert_array_equal(out[0][2:, 2:], (frame[:62, :62] * scale).astype(np.float32))
    np.testing.assert_array_equal(out[0][:2, :], 0.0)  # padding above the frame
    np.testing.assert_array_equal(out[3][62:, :], 0.0)  # padding below the frame
    np.testing.assert_array_equal(out[3][:, 62:], 0.0)  # padding right of the frame
    # pupil 1 (top-right) starts at column 58
    np.testing.assert_array_equal(out[1][2:, :62], (frame[:62, 58:] * scale).astype(np.float32))


def test_flux_normalisation_is_independent_of_brightness_and_subtracts_dark():
    rng = np.random.default_rng(1)
    frame = rng.uniform(10, 100, size=(120, 120))
    dark = np.full((120, 120), 7.0)
    plain = Preprocessor(_params(norm_constant=5e3), (120, 120))
    with_dark = Preprocessor(_params(norm_constant=5e3, dark=dark), (120, 120))
    a = plain(frame)
    b = plain(frame * 30.0)
    np.testing.assert_allclose(a, b, rtol=1e-5)
    c = with_dark(frame + 7.0)
    np.testing.assert_allclose(c, a, rtol=1e-4)
    # every pixel of the frame appears in exactly one crop except the overlaps,
    # so the crops add up to norm_constant when the overlap strips are empty
    frame2 = np.zeros((120, 120))
    frame2[pupil_masks().any(axis=0)] = 1.0
    assert plain(frame2).sum(dtype=np.float64) == pytest.approx(5e3, rel=1e-5)


def test_uint16_frames_and_out_argument():
    frame = np.random.default_rng(2).integers(0, 4000, size=(120, 120)).astype(np.uint16)
    pre = Preprocessor(_params(norm_constant=1e4), (120, 120))
    out = np.empty((4, 64, 64), dtype=np.float32)
    result = pre(frame, out=out)
    assert result is out
    np.testing.assert_array_equal(out, pre(frame.astype(np.float32)))


def test_batch_is_bit_identical_to_single_frames():
    rng = np.random.default_rng(3)
    frames = rng.poisson(50.0, size=(17, 120, 120)).astype(np.uint16)
    params = _params(norm_constant=8e3, dark=rng.uniform(0, 2, size=(120, 120)))
    batch = preprocess_batch(frames, params)
    pre = Preprocessor(params, (120, 120))
    for i in range(len(frames)):
        single = pre(frames[i])
        assert np.array_equal(batch[i], single), f"frame {i} differs"


def test_wrong_frame_shape_names_the_shape():
    pre = Preprocessor(_params(), (120, 120))
    with pytest.raises(ValueError, match=r"\(100, 120\)"):
        pre(np.ones((100, 120)))
    with pytest.raises(ValueError, match="frames must have shape"):
        pre.batch(np.ones((120, 120)))
    with pytest.raises(ValueError, match="dark frame shape"):
        Preprocessor(_params(dark=np.zeros((64, 64))), (120, 120))


def test_crop_outside_the_frame_is_refused():
    centres = make_crop_centres()
    centres[3] = (200.0, 89.5)
    with pytest.raises(ValueError, match="crop centre 3 .*200.0"):
        Preprocessor(_params(crop_centres=centres), (120, 120))


@pytest.mark.parametrize("kw, match", [
    ({"crop_centres": [(1, 1)] * 3}, "4 .* got 3"),
    ({"crop_centres": [(89.5, 29.5), (29.5, 89.5), (29.5, 29.5), (89.5, 89.5)]}, "ordered"),
    ({"crop_centres": [(np.nan, 1), (1, 5), (5, 1), (5, 5)]}, "finite"),
    ({"norm_constant": 0.0}, "norm_constant"),
    ({"crop_size": 0}, "crop_size"),
])
def test_bad_parameters_name_the_value(kw, match):
    with pytest.raises(ValueError, match=match):
        _params(**kw)


def test_zero_flux_frame_is_refused():
    with pytest.raises(ValueError, match="total flux"):
        Preprocessor(_params(), (120, 120))(np.zeros((120, 120)))


def test_pupil_fluxes_and_tip_tilt_follow_the_pupil_order():
    masks = pupil_masks()
    frame = np.zeros((120, 120))
    for mask, level in zip(masks, [4.0, 3.0, 2.0, 1.0]):  # A B C D
        frame[mask] = level
    image = Preprocessor(_params(norm_constant=1e3), (120, 120))(frame)
    f = pupil_fluxes(image)
    np.testing.assert_allclose(f, [0.4, 0.3, 0.2, 0.1], rtol=1e-5)
    tip, tilt = tip_tilt_signals(f)
    assert tip == pytest.approx(0.4 + 0.3 - 0.2 - 0.1, rel=1e-5)   # top brighter
    assert tilt == pytest.approx(0.4 + 0.2 - 0.3 - 0.1, rel=1e-5)  # left brighter
    flat = np.zeros((120, 120))
    flat[masks.any(axis=0)] = 1.0
    tip0, tilt0 = tip_tilt_signals(pupil_fluxes(Preprocessor(_params(), (120, 120))(flat)))
    assert abs(tip0) < 1e-6 and abs(tilt0) < 1e-6


def test_suggested_norm_constant_maps_pupils_to_about_one():
    frame = np.zeros((3, 120, 120))
    frame[:, pupil_masks().any(axis=0)] = 5.0
    norm = suggest_norm_constant(frame, make_crop_centres(), percentile=99.0)
    image = Preprocessor(_params(norm_constant=norm), (120, 120))(frame[0])
    assert image.max() == pytest.approx(1.0, rel=1e-5)
    mask = pupil_mask_from_images(image)
    assert mask.sum() == pupil_masks().sum()


def test_hot_path_allocates_no_array():
    import tracemalloc
    pre = Preprocessor(_params(norm_constant=1e4, dark=np.ones((120, 120))), (120, 120))
    frame = np.full((120, 120), 9, dtype=np.uint16)
    out = np.empty((4, 64, 64), dtype=np.float32)
    fluxes = np.empty(4, dtype=np.float32)
    pre(frame, out)
    tracemalloc.start()
    for _ in range(20):
        pre(frame, out)
        pupil_fluxes(out, fluxes)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 16_000, f"{peak} bytes traced: an array is allocated per call"


def test_runtime_modules_import_without_torch():
    code = ("import sys; sys.modules['torch'] = None\n"
            "import models.preprocess, models.linear, models.onnx_backend, models.dataset\n"
            "import models.fit_linear, models.latency, models.metadata\n"
            "print('ok')")
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"
