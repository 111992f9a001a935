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
