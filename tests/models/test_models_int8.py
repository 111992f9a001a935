"""The int8 linear MVM: accuracy against float32 and the loop-facing API."""

import numpy as np
import pytest

from models.errors import ModelError
from models.onnx_backend import load_reconstructor
from models.quantized import Int8MatVec, quantize_columns


def test_quantize_columns_reconstructs_within_half_a_step():
    R = np.random.default_rng(0).normal(size=(300, 40)).astype(np.float32)
    Rq, scale = quantize_columns(R)
    assert Rq.dtype == np.int8 and scale.shape == (40,)
    assert np.all(np.abs(Rq * scale - R) <= 0.5 * scale + 1e-7)


def test_quantize_columns_in_place_equals_the_whole_matrix_formula():
    """The in-place form gives the levels and scales of the one-expression form the
    loop used before, and with zero_point 128 those levels + 128 as uint8."""
    R = np.random.default_rng(3).normal(size=(300, 40)).astype(np.float32)
    R[:, 5] = 0.0                                       # a mode no pixel sees
    scale = np.abs(R).max(axis=0) / 127.0
    scale[scale == 0] = 1.0
    expected = np.clip(np.round(R / scale), -127, 127).astype(np.int8)
    Rq, got = quantize_columns(R)
    assert got.dtype == np.float32 and np.array_equal(got, scale.astype(np.float32))
    assert np.array_equal(Rq, expected)
    Ru, got = quantize_columns(R, zero_point=128)
    assert Ru.dtype == np.uint8 and np.array_equal(Ru, expected.astype(np.int16) + 128)
    with pytest.raises(ValueError, match="zero_point must be 0"):
        quantize_columns(R, zero_point=3)


@pytest.mark.parametrize("amplitude", [1e-6, 1.0, 1e3])
def test_int8_product_within_2_percent_at_any_amplitude(amplitude):
    rng = np.random.default_rng(1)
    R = rng.normal(size=(2000, 100)).astype(np.float32)
    mvm = Int8MatVec(R)
    x = (rng.normal(size=2000) * amplitude).astype(np.float32)
    mvm.input[:] = x
    out = np.empty(100, np.float32)
    mvm.run(out)
    exact = x @ R
    assert np.linalg.norm(out - exact) / np.linalg.norm(exact) < 0.02


def test_the_levels_reach_onnxruntime_outside_the_model_protobuf():
    """Copying 9 MB of levels into a protobuf and serialising it held the interpreter
    lock for milliseconds at a time during a swap; they go as an OrtValue instead."""
    R = np.random.default_rng(4).normal(size=(2000, 100)).astype(np.float32)
    mvm = Int8MatVec(R)
    assert mvm.model_bytes < 0.1 * R.size        # 200,000 levels: the graph is ~2 kB
    mvm.input[:] = 1.0
    out = np.empty(100, np.float32)
    assert np.linalg.norm(mvm.run(out) - R.sum(axis=0)) / np.linalg.norm(R.sum(axis=0)) < 0.02


def test_linear_model_int8_matches_float32(tmp_path):
    from rtc.demo import make_assets
    a = make_assets(str(tmp_path), n_modes=30, n_frames=8, seed=2)
    f32 = load_reconstructor(a["model"])
    i8 = load_reconstructor(a["model"], precision="int8")
    assert i8.describe()["precision"] == "int8"
    cube = np.load(a["cube"])
    from models.preprocess import Preprocessor
    pre = Preprocessor(f32.preprocess_params, cube.shape[1:])
    for frame in cube:
        img = pre(frame).copy()
        y32, y8 = f32.apply(img), i8.apply(img)
        assert np.linalg.norm(y8 - y32) / np.linalg.norm(y32) < 0.03
    with pytest.raises(ModelError, match="precision must be 'float32' or 'int8'"):
        load_reconstructor(a["model"], precision="int4")
