"""models.stamp: a network built elsewhere becomes an rtcd reconstructor, or is refused
with a message naming what does not fit, and nothing is written."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from foreign_nets import lowmode_linear_net, pooled_linear_net

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from models.errors import ModelError  # noqa: E402
from models.metadata import basis_fingerprint, fingerprint_mismatch  # noqa: E402
from models.onnx_backend import load_reconstructor  # noqa: E402
from models.stamp import stamp_onnx  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
LINEAR = os.path.join(ROOT, "models", "shipped", "linear.npz")


@pytest.fixture(scope="module")
def reference():
    return load_reconstructor(LINEAR)


def test_a_stamped_network_runs_with_the_reference_preprocessing_and_modes(tmp_path,
                                                                         reference):
    src, dst = tmp_path / "net.onnx", tmp_path / "rtcd_net.onnx"
    w = pooled_linear_net(src, reference.n_modes,
                          metadata={"author": "me", "rtcd.units": '"um"'})
    # the pooled test network reads no wavefront: past the gain check only when allowed
    summary = stamp_onnx(str(src), str(dst), LINEAR, allow_gain_mismatch=True)
    assert summary["n_modes"] == reference.n_modes and summary["replaced_rtcd_keys"] == \
        ["rtcd.units"]
    model = load_reconstructor(dst)
    assert model.kind == "onnx" and model.n_modes == reference.n_modes
    assert model.preprocess_params.to_dict() == reference.preprocess_params.to_dict()
    assert model.modes == reference.modes
    assert model.metadata["extra"]["stamped_from"] == "net.onnx"
    import onnx
    props = {p.key: p.value for p in onnx.load(str(dst)).metadata_props}
    assert props["author"] == "me" and json.loads(props["rtcd.units"]) == "nm"
    image = np.random.default_rng(1).random((4, 64, 64), dtype=np.float32)
    np.testing.assert_allclose(model.apply(image), image.mean(axis=(1, 2)) @ w, rtol=1e-4)


def test_other_modes_need_the_m2c_and_carry_its_fingerprint(tmp_path, reference):
    src, dst = tmp_path / "net50.onnx", tmp_path / "rtcd50.onnx"
    pooled_linear_net(src, 50)
    with pytest.raises(ModelError, match="network has 50 outputs and .*linear.npz "
                                         "reconstructs 1000 modes.*--m2c"):
        stamp_onnx(str(src), str(dst), LINEAR)
    m2c = np.random.default_rng(2).standard_normal((50, 2500)).astype(np.float32)
    with pytest.raises(ModelError, match=r"--m2c has shape \(40, 2500\), expected \(50, "):
        stamp_onnx(str(src), str(dst), LINEAR, m2c=m2c[:40])
    assert not dst.exists()
    stamp_onnx(str(src), str(dst), LINEAR, m2c=m2c, basis="zonal-test")
    modes = load_reconstructor(dst).modes
    assert modes["basis"] == "zonal-test" and modes["n_modes"] == 50
    assert fingerprint_mismatch(modes["m2c_fingerprint"], m2c) is None
    assert fingerprint_mismatch(modes["m2c_fingerprint"], m2c[::-1]) is not None
    assert modes["m2c_fingerprint"] == json.loads(json.dumps(basis_fingerprint(m2c)))


@pytest.mark.parametrize("kwargs, words", [
    ({"crop_size": 32}, "has shape ['batch', 4, 32, 32]; rtcd feeds (1 or batch, 4, 64, 64)"),
    ({"batch": 8}, "has shape [8, 4, 64, 64]"),
    ({"elem_type": 11}, "is DOUBLE; rtcd needs float32"),
    ({"extra_output": True}, "outputs ['y', 'm']"),
    ({"weights": np.full((4, 1000), np.nan, np.float32)}, "not finite"),
])
def test_a_network_that_does_not_fit_is_refused_and_nothing_is_written(tmp_path, kwargs,
                                                                       words):
    src, dst = tmp_path / "net.onnx", tmp_path / "out.onnx"
    pooled_linear_net(src, 1000, **kwargs)
    with pytest.raises(ModelError) as e:
        stamp_onnx(str(src), str(dst), LINEAR)
    assert words in str(e.value) and "net.onnx" in str(e.value)
    assert sorted(os.listdir(tmp_path)) == ["net.onnx"]


def test_the_command_line(tmp_path, capsys):
    src, dst = tmp_path / "net.onnx", tmp_path / "rtcd.onnx"
    pooled_linear_net(src, 1000)

    def run(*args):
        r = subprocess.run([sys.executable, "-m", "models.stamp", *args], capture_output=True,
                           text=True, timeout=120, cwd=ROOT)
        assert "Traceback" not in r.stderr, r.stderr
        return r
    r = run(str(src), str(dst), "--like", LINEAR, "--extra", '{"run": 7}')
    assert r.returncode == 2 and "--allow-gain-mismatch writes it anyway" in r.stderr, r.stderr
    assert not dst.exists()
    r = run(str(src), str(dst), "--like", LINEAR, "--extra", '{"run": 7}',
            "--allow-gain-mismatch")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["n_modes"] == 1000
    assert load_reconstructor(dst).metadata["extra"]["run"] == 7
    (tmp_path / "junk.onnx").write_bytes(os.urandom(300))
    for args, code, words in (
            ([str(tmp_path / "junk.onnx"), str(tmp_path / "o.onnx"), "--like", LINEAR], 2,
             "not a readable ONNX model"),
            ([str(src), str(src), "--like", LINEAR], 2, "also the input file"),
            ([str(src), str(tmp_path / "o.onnx"), "--like", str(src)], 2, "not an rtcd model"),
            ([str(src), str(tmp_path / "o.npz"), "--like", LINEAR], 2, "must be an .onnx"),
            ([str(src), str(tmp_path / "o.onnx"), "--like", LINEAR, "--extra", "[1]"], 2,
             "a JSON object"),
            ([str(src), str(tmp_path / "o.onnx"), "--like", LINEAR, "--m2c", str(src)], 2,
             "no numpy header")):
        r = run(*args)
        assert r.returncode == code and words in r.stderr, (args, r.stderr)
    assert not (tmp_path / "o.onnx").exists()
    from models.stamp import main
    with pytest.raises(SystemExit) as e:    # a usage error: no need of a process
        main([str(tmp_path / "R.npy"), str(tmp_path / "o.npz"), "--like", LINEAR,
              "--allow-large-flat-output"])
    assert e.value.code == 2 and "--allow-large-flat-output are for a network" in \
        capsys.readouterr().err


def test_a_network_far_off_on_the_flat_wavefront_is_refused_unless_allowed(tmp_path,
                                                                          reference):
    """A network whose flat-image output was 1e6 nm a mode was stamped, swapped in, and
    drove the tweeter to 2 um RMS: the loop's reconstructors give a few nm there."""
    flat = reference.reference.astype(np.float64).mean(axis=(1, 2))   # the net's pooled input
    src, dst = tmp_path / "big.onnx", tmp_path / "rtcd_big.onnx"
    w = np.zeros((4, 1000), np.float32)
    w[0] = 1e4 / flat[0]                    # 1e4 nm in every mode on the flat image
    pooled_linear_net(src, 1000, weights=w)
    with pytest.raises(ModelError, match=r"gives 3\.16\de\+05 nm RMS of wavefront on the "
                                         r"loop's flat-wavefront image"):
        stamp_onnx(str(src), str(dst), LINEAR)
    assert not dst.exists()
    summary = stamp_onnx(str(src), str(dst), LINEAR, allow_large_flat_output=True,
                         allow_gain_mismatch=True)
    assert summary["flat_image_wavefront_rms_nm"] == pytest.approx(1e4 * np.sqrt(1000),
                                                                   rel=1e-3)
    w[0] = 1.0 / flat[0]                    # 1 nm a mode: 31.6 nm RMS, taken
    pooled_linear_net(src, 1000, weights=w)
    assert stamp_onnx(str(src), str(dst), LINEAR, allow_gain_mismatch=True)[
        "flat_image_wavefront_rms_nm"] == pytest.approx(np.sqrt(1000), rel=1e-3)


@pytest.mark.parametrize("scale, words", [
    (1e-3, "1e+03 times too small: um instead of nm"),
    (1e3, "1e+03 times too large: pm instead of nm"),
    (-1.0, "opposite sign"),
])
def test_a_network_in_other_units_is_refused_by_its_gain_unless_allowed(tmp_path, reference,
                                                                        scale, words):
    """A network giving um where the loop takes nm (1000 times too small) passed: its
    flat-image output is small either way. Its response to the images the linear
    model's calibration implies for small wavefronts is compared with the linear
    model's."""
    src, dst = tmp_path / "net.onnx", tmp_path / "rtcd_net.onnx"
    lowmode_linear_net(src, reference, scale=scale)
    with pytest.raises(ModelError) as e:
        stamp_onnx(str(src), str(dst), LINEAR)
    assert re.search(re.escape(f"net.onnx: answers small known wavefronts with {scale:.3g}")
                     + " times the "
                     r"response of .*linear\.npz .*10 nm RMS in its lowest 10 modes", str(e.value))
    assert words in str(e.value) and "--allow-gain-mismatch writes it anyway" in str(e.value)
    assert sorted(os.listdir(tmp_path)) == ["net.onnx"]
    summary = stamp_onnx(str(src), str(dst), LINEAR, allow_gain_mismatch=True)
    assert summary["gain_vs_like"] == pytest.approx(scale, rel=1e-3)


@pytest.mark.parametrize("scale", [1.0, 0.5, 2.0])
def test_the_gain_against_the_linear_model_is_in_the_summary(tmp_path, reference, scale):
    """The reference's own reconstruction reads 1; a factor 2 (surface for wavefront) is
    inside the accepted band (networks in nm read 0.5-1) and is reported, not refused."""
    src, dst = tmp_path / "net.onnx", tmp_path / "rtcd_net.onnx"
    lowmode_linear_net(src, reference, scale=scale)
    summary = stamp_onnx(str(src), str(dst), LINEAR)
    assert summary["gain_vs_like"] == pytest.approx(scale, rel=1e-3)
    assert summary["gain_check"]["gain_range"] == pytest.approx([scale, scale], rel=1e-3)
    assert summary["flat_image_wavefront_rms_nm"] == pytest.approx(0, abs=1e-3)


def test_the_shipped_cnn_passes_the_gain_check(tmp_path):
    """The good case: the shipped CNN against the shipped linear model (0.73 here)."""
    summary = stamp_onnx(os.path.join(ROOT, "models", "shipped", "cnn.onnx"),
                         str(tmp_path / "cnn.onnx"), LINEAR)
    assert 0.5 < summary["gain_vs_like"] < 1.0
    assert load_reconstructor(tmp_path / "cnn.onnx").n_modes == 1000


def test_the_gain_check_is_skipped_where_it_has_nothing_to_compare(tmp_path, reference):
    """An ONNX --like has no known response, and a network of other modes (--m2c) is not
    compared with the reference's modes: the summary says why."""
    src = tmp_path / "net.onnx"
    lowmode_linear_net(src, reference, scale=1e-3)
    onnx_like = str(tmp_path / "like.onnx")
    stamp_onnx(str(src), onnx_like, LINEAR, allow_gain_mismatch=True)
    summary = stamp_onnx(str(src), str(tmp_path / "a.onnx"), onnx_like)
    assert summary["gain_vs_like"] is None
    assert "not a linear model" in summary["gain_check"]["skipped"]
    m2c = np.random.default_rng(2).standard_normal((1000, 50)).astype(np.float32)
    summary = stamp_onnx(str(src), str(tmp_path / "b.onnx"), LINEAR, m2c=m2c)
    assert "are not those of --like" in summary["gain_check"]["skipped"]


@pytest.mark.parametrize("declared", ["none", "symbolic"])
def test_an_output_shape_left_to_onnxruntime_is_taken(tmp_path, reference, declared):
    """A converter's output declared without a shape, or as (batch, 'unk__1'), runs in the
    loop (onnxruntime infers (batch, 1000)); the stamp refused it as 'shape []'."""
    import onnx
    src, dst = tmp_path / "net.onnx", tmp_path / "rtcd_net.onnx"
    w = pooled_linear_net(src, reference.n_modes)
    model = onnx.load(str(src))
    shape = model.graph.output[0].type.tensor_type.shape
    if declared == "none":
        model.graph.output[0].type.tensor_type.ClearField("shape")
    else:
        shape.dim[1].dim_param = "unk__1"
    onnx.save(model, str(src))
    assert stamp_onnx(str(src), str(dst), LINEAR, allow_gain_mismatch=True)["n_modes"] == \
        reference.n_modes
    image = np.random.default_rng(3).random((4, 64, 64), dtype=np.float32)
    np.testing.assert_allclose(load_reconstructor(dst).apply(image),
                               image.mean(axis=(1, 2)) @ w, rtol=1e-4)


def test_a_matrix_of_one_s_own_calibration_becomes_a_linear_model(tmp_path, reference):
    """A reconstruction matrix made with numpy (e.g. a truncated inverse of rtcd
    calibrate's interaction.npy) gets the loop's reference frame, valid pixels,
    preprocessing and modes; the README had no way to run one."""
    from models.stamp import stamp_linear
    n_valid, n_modes = reference.n_valid_pixels, reference.n_modes
    R = np.random.default_rng(4).standard_normal((n_valid, n_modes)).astype(np.float32)
    src, dst = tmp_path / "R.npy", tmp_path / "mine.npz"
    np.save(src, R)     # no reconstructor of the loop's modes: only with the override
    assert stamp_linear(str(src), str(dst), LINEAR,
                        allow_gain_mismatch=True)["n_modes"] == n_modes
    model = load_reconstructor(dst)
    assert model.kind == "linear" and model.modes == reference.modes
    image = reference.reference * 1.01
    np.testing.assert_allclose(model.apply(image), (image - reference.reference)
                               .reshape(-1)[reference.valid_mask.reshape(-1)] @ R,
                               rtol=1e-3, atol=1e-3)
    dst.unlink()
    for bad, words in ((R.T, "the transpose of what rtcd applies"),
                       (R[:-1], f"expected ({n_valid}, n_modes)"),
                       (np.where(R > 3, np.nan, R), "values are NaN or infinite"),
                       (R[:, :10], "reconstructs 1000 modes; give the loop's mode-to-command")):
        np.save(src, bad)
        with pytest.raises(ModelError, match=".*".join(map(re.escape, words.split(";")))):
            stamp_linear(str(src), str(dst), LINEAR)
        assert not dst.exists()
    r = subprocess.run([sys.executable, "-m", "models.stamp", str(src), str(tmp_path / "o.onnx"),
                        "--like", LINEAR], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "must be an .npz file" in r.stderr


def test_a_matrix_in_other_units_is_refused_by_its_gain(tmp_path, reference):
    """A matrix of one's own in um instead of nm was stamped and run (its outputs 1000
    times too small): the network's gain check applies to matrices too."""
    from models.stamp import stamp_linear
    src, dst = tmp_path / "R.npy", tmp_path / "mine.npz"
    np.save(src, np.asarray(reference.R) * 0.9)
    got = stamp_linear(str(src), str(dst), LINEAR)
    assert got["gain_vs_like"] == pytest.approx(0.9, rel=1e-3)
    dst.unlink()
    np.save(src, np.asarray(reference.R) * 1e-3)
    with pytest.raises(ModelError, match=r"0\.001 times the response.*um instead of nm"):
        stamp_linear(str(src), str(dst), LINEAR)
    assert not dst.exists()
    r = subprocess.run([sys.executable, "-m", "models.stamp", str(src), str(dst), "--like",
                        LINEAR, "--allow-gain-mismatch"], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["gain_vs_like"] == pytest.approx(1e-3, rel=1e-3)
