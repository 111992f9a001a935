"""models.fingerprint: a file made without a basis fingerprint gets the loop's, and the
loop then refuses it under other modes."""

import os

import numpy as np
import pytest

from models.errors import ModelError
from models.fingerprint import add_fingerprint, main
from models.onnx_backend import load_reconstructor
from rtc.config import basis_problem


def _without_fingerprint(tmp_path, kind):
    """A reconstructor of 200 (CNN) or 40 (linear) modes recording only a SHA-256, as
    files made before fingerprints do, and an m2c for it."""
    from models.metadata import mode_description
    rng = np.random.default_rng(0)
    if kind == "cnn":
        pytest.importorskip("torch")
        from test_models_compact import _exported_cnn
        path = _exported_cnn(tmp_path)            # exported with the basis name only
        m2c = rng.standard_normal((200, 2500))
        return path, m2c
    from models.linear import LinearModel
    from rtc.demo import make_assets
    a = make_assets(str(tmp_path / "assets"), n_modes=40, n_frames=4, seed=0)
    m2c = np.load(a["m2c"])
    model = LinearModel.load(a["model"])
    model.modes = mode_description("fourier", model.n_modes, m2c_sha256="0" * 64)
    path = str(tmp_path / "linear_old.npz")
    model.save(path, matrix_dtype=np.float16)
    return path, m2c


@pytest.mark.parametrize("kind", ["cnn", "linear"])
def test_the_fingerprinted_file_is_checked_against_the_loop(tmp_path, kind):
    src, m2c = _without_fingerprint(tmp_path, kind)
    old = load_reconstructor(src)
    other = m2c.copy()
    other[[1, 2]] = other[[2, 1]]
    assert basis_problem(old, other) is None           # nothing to check it by
    dst = str(tmp_path / ("new" + os.path.splitext(src)[1]))
    info = add_fingerprint(src, dst, m2c)
    assert info == {"n_modes": old.n_modes, "sha256_matches": False}
    new = load_reconstructor(dst)
    assert basis_problem(new, m2c) is None
    assert basis_problem(new, m2c.astype(np.float32)) is None
    assert "2 of its" in basis_problem(new, other)
    # nothing else changed: the outputs, the preprocessing, the recorded hash
    x = np.random.default_rng(1).uniform(0, 1, (3,) + old.input_shape).astype(np.float32)
    np.testing.assert_array_equal(new.predict(x), old.predict(x))
    assert new.preprocess_params.same_as(old.preprocess_params)
    assert new.describe()["modes"].get("m2c_sha256") == old.describe()["modes"].get("m2c_sha256")
    if kind == "linear":
        with np.load(dst) as data:
            assert data["R"].dtype == np.float16
    # once: a second time is refused, saying whether the fingerprint is this m2c's
    with pytest.raises(ModelError, match="fingerprint already .it is this m2c's"):
        add_fingerprint(dst, str(tmp_path / "again.npz"), m2c)
    with pytest.raises(ModelError, match="not this m2c's: 2 of its"):
        add_fingerprint(dst, str(tmp_path / "again.npz"), other)
    assert not os.path.exists(tmp_path / "again.npz")


def test_refusals_name_the_problem_and_write_nothing(tmp_path, capsys):
    src, m2c = _without_fingerprint(tmp_path, "linear")
    out = tmp_path / "out.npz"
    np.save(tmp_path / "short.npy", m2c[:-1])
    assert main([src, str(tmp_path / "short.npy"), str(out)]) == 1
    assert "40 modes; the m2c has shape (39," in capsys.readouterr().err
    bad = m2c.copy()
    bad[0, 0] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    assert main([src, str(tmp_path / "nan.npy"), str(out)]) == 1
    assert "finite real numbers" in capsys.readouterr().err
    (tmp_path / "text.npy").write_text("not numpy")
    with pytest.raises(SystemExit):
        main([src, str(tmp_path / "text.npy"), str(out)])
    assert "no numpy header" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([src, str(tmp_path / "short.npy"), src])          # over its own input
    assert "is also the input file" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.npz"), str(tmp_path / "short.npy"), str(out)]) == 1
    assert "missing.npz" in capsys.readouterr().err
    assert not out.exists() and not list(tmp_path.glob("out*"))
    np.save(tmp_path / "m2c.npy", m2c)
    assert main([src, str(tmp_path / "m2c.npy"), str(out)]) == 0
    assert '"sha256_matches": false' in capsys.readouterr().out and out.exists()
