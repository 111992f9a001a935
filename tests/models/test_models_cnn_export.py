"""CNN architecture, relative loss, ONNX export, metadata round trip and bad files."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.cnn import UNetReconstructor, load_model, relative_loss, save_model  # noqa: E402
from models.errors import ModelError  # noqa: E402
from models.export import export_onnx  # noqa: E402
from models.metadata import basis_fingerprint, matrix_sha256, mode_description  # noqa: E402
from models.onnx_backend import OnnxReconstructor, check_output, load_reconstructor  # noqa: E402
from models.preprocess import PreprocessParams, make_crop_centres  # noqa: E402

N_MODES = 6


def _mask():
    rows, cols = np.indices((64, 64))
    disc = (rows - 31.5) ** 2 + (cols - 31.5) ** 2 <= 28 ** 2
    return np.repeat(disc[None], 4, axis=0)


def _model(seed=0, **kw):
    torch.manual_seed(seed)
    kw.setdefault("channels", (4, 8, 8))
    kw.setdefault("valid_mask", _mask())
    kw.setdefault("output_scale", np.linspace(5.0, 30.0, N_MODES))
    return UNetReconstructor(N_MODES, **kw)


def _params(dark=None):
    return PreprocessParams(crop_centres=make_crop_centres(), norm_constant=1.2e4, dark=dark)


def _image(seed=1):
    return np.random.default_rng(seed).uniform(0, 1, size=(4, 64, 64)).astype(np.float32)


def test_relative_loss_matches_hand_computation():
    y_true = torch.tensor([[3.0, 4.0], [0.0, 0.0]])
    y_pred = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    expected = (5.0 / (5.0 + 2.0) + 1.0 / (0.0 + 2.0)) / 2.0
    assert relative_loss(y_true, y_pred).item() == pytest.approx(expected, rel=1e-6)
    assert relative_loss(y_true, y_pred, eps_nm=1.0).item() == pytest.approx(
        (5.0 / 6.0 + 1.0) / 2.0, rel=1e-6)
    assert relative_loss(y_true, y_true).item() == 0.0


def test_forward_shapes_and_output_scale():
    model = _model().eval()
    x = torch.from_numpy(np.stack([_image(1), _image(2)]))
    y = model(x)
    assert y.shape == (2, N_MODES)
    assert model.fc.in_features == int(_mask().sum())
    doubled = _model(output_scale=2 * np.linspace(5.0, 30.0, N_MODES)).eval()
    torch.testing.assert_close(doubled(x), 2 * y)


def test_linear_path_goes_straight_from_image_to_fc():
    model = _model().eval()
    with torch.no_grad():
        model.dec1.weight.zero_()
        model.dec1.bias.zero_()
    x = torch.from_numpy(_image()[None])
    flat = x.flatten(1)[:, torch.from_numpy(np.flatnonzero(_mask()))]
    expected = model.fc(flat) * model.output_scale
    torch.testing.assert_close(model(x), expected)
    # pixels outside the valid mask then have no influence at all
    x2 = x.clone()
    x2[0, 0, 0, 0] += 100.0
    torch.testing.assert_close(model(x2), model(x))


def test_dropout_is_active_only_in_training():
    model = _model()
    x = torch.from_numpy(_image()[None])
    model.train()
    assert not torch.equal(model(x), model(x))
    model.eval()
    assert torch.equal(model(x), model(x))


def test_bad_architecture_arguments():
    with pytest.raises(ValueError, match="multiple of 8"):
        UNetReconstructor(4, crop_size=60)
    with pytest.raises(ValueError, match="multiple of 32 for 5 levels"):
        UNetReconstructor(4, crop_size=48, channels=(4, 4, 4, 4, 4))
    with pytest.raises(ValueError, match="positive ints"):
        UNetReconstructor(4, channels=())
    with pytest.raises(ValueError, match="valid_mask must have shape"):
        UNetReconstructor(4, valid_mask=np.ones((4, 8, 8), bool))
    with pytest.raises(ValueError, match="output_scale"):
        UNetReconstructor(4, output_scale=0.0)


@pytest.mark.parametrize("channels", [(4,), (4, 8), (4, 8, 8, 16, 16)])
def test_any_number_of_levels(channels):
    model = _model(channels=channels).eval()
    x = torch.from_numpy(np.stack([_image(1), _image(2)]))
    assert model(x).shape == (2, N_MODES)
    assert model.levels == len(channels)
    assert model.dec1.out_channels == 4 and model.enc1.in_channels == 4


def test_deepened_model_starts_from_the_same_output_and_then_learns():
    model = _model().eval()
    grown = model.deepened([16, 16])
    assert grown.config["channels"] == [4, 8, 8, 16, 16] and not grown.training
    x = torch.from_numpy(np.stack([_image(1), _image(2)]))
    torch.testing.assert_close(grown(x), model(x), rtol=0, atol=1e-6)
    # the zeroed weights that read the new levels get a gradient at once; after one
    # step the new levels feed the output, so their own weights learn too
    grown.train()
    opt = torch.optim.SGD(grown.parameters(), lr=1e-2)
    grown(x).square().sum().backward()
    assert grown.dec3.weight.grad[:8].abs().sum() > 0
    opt.step()
    opt.zero_grad()
    grown(x).square().sum().backward()
    assert grown.enc5.weight.grad.abs().sum() > 0
    assert grown.dec5.weight.grad.abs().sum() > 0
    # and the original model is untouched
    assert model.dec3.weight.shape[0] == 8
    with pytest.raises(ValueError, match="empty"):
        model.deepened([])


def test_save_load_model_round_trip(tmp_path):
    model = _model().eval()
    dark = np.full((120, 120), 2.0, np.float32)
    save_model(tmp_path / "m.pt", model, _params(dark), mode_description("fourier", N_MODES),
               {"epochs": 3})
    loaded, info = load_model(tmp_path / "m.pt")
    x = torch.from_numpy(_image()[None])
    torch.testing.assert_close(loaded(x), model(x), rtol=0, atol=0)
    assert info["preprocess_params"].same_as(_params(dark))
    assert info["training"] == {"epochs": 3}
    (tmp_path / "bad.pt").write_bytes(b"junk")
    with pytest.raises(ModelError, match="bad.pt"):
        load_model(tmp_path / "bad.pt")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "cnn.onnx"
    model = _model().eval()
    m2c = np.arange(20 * N_MODES, dtype=np.float32).reshape(20, N_MODES)
    dark = np.random.default_rng(5).uniform(0, 3, (120, 120)).astype(np.float32)
    export_onnx(model, path, _params(dark), {
        "basis": "fourier", "m2c": m2c, "training_flux_photons": 2.5e6,
        "training_magnitude_range": (0, 10), "frame_shape": (120, 120),
        "extra": {"note": "test"}})
    return model, path, m2c, dark


def test_onnx_output_equals_torch(exported):
    model, path, _, _ = exported
    rec = OnnxReconstructor(path)
    images = np.stack([_image(s) for s in range(4)])
    with torch.no_grad():
        expected = model(torch.from_numpy(images)).numpy()
    out = np.empty(N_MODES, np.float32)
    for i in range(4):
        rec.apply(images[i], out)
        np.testing.assert_allclose(out, expected[i], rtol=1e-4, atol=1e-4 * np.abs(expected).max())
    # dynamic batch axis
    np.testing.assert_allclose(rec.predict(images), expected, rtol=1e-4,
                               atol=1e-4 * np.abs(expected).max())


def test_metadata_round_trips(exported):
    model, path, m2c, dark = exported
    rec = load_reconstructor(path)
    assert rec.kind == "onnx" and rec.n_modes == N_MODES
    assert rec.preprocess_params.same_as(_params(dark))
    assert rec.modes == {"basis": "fourier", "n_modes": N_MODES, "units": "nm",
                         "m2c_sha256": matrix_sha256(m2c),
                         "m2c_fingerprint": basis_fingerprint(m2c)}
    meta = rec.metadata
    assert meta["units"] == "nm"
    assert meta["training_flux_photons"] == 2.5e6
    assert meta["training_magnitude_range"] == [0.0, 10.0]
    assert meta["frame_shape"] == [120, 120]
    np.testing.assert_allclose(meta["output_scale"], model.output_scale.numpy())
    assert meta["extra"] == {"note": "test"}
    assert "created" in meta and meta["architecture"]["channels"] == [4, 8, 8]
    d = rec.describe()
    assert d["kind"] == "onnx" and d["providers"] == ["CPUExecutionProvider"]
    assert "dark" not in d["metadata"]


def test_apply_allocates_nothing(exported):
    import tracemalloc
    _, path, _, _ = exported
    rec = OnnxReconstructor(path)
    rec.warmup(5)
    image, out = _image(), np.empty(N_MODES, np.float32)
    tracemalloc.start()
    for _ in range(50):
        rec.apply(image, out)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 16_000


def test_garbage_and_truncated_onnx_are_model_errors(tmp_path, exported):
    _, path, _, _ = exported
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00\x01garbage" * 50)
    with pytest.raises(ModelError, match="junk.onnx: onnxruntime cannot load it"):
        OnnxReconstructor(junk)
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(ModelError, match="cut.onnx"):
        load_reconstructor(cut)
    with pytest.raises(ModelError, match="no such file"):
        OnnxReconstructor(tmp_path / "absent.onnx")


def _edit_metadata(src, dst, **changes):
    import json

    import onnx
    proto = onnx.load(str(src))
    for entry in list(proto.metadata_props):
        name = entry.key[len("rtcd."):]
        if name in changes:
            if changes[name] is None:
                proto.metadata_props.remove(entry)
            else:
                entry.value = json.dumps(changes[name])
    onnx.save(proto, str(dst))


@pytest.mark.parametrize("changes, match", [
    ({"crop_size": 32}, r"input shape .*rtcd.crop_size=32"),
    ({"modes": {"basis": "fourier", "n_modes": 7, "units": "nm"}}, "n_modes=7"),
    ({"norm_constant": None}, r"lacks \['rtcd.norm_constant'\]"),
    ({"format_version": 2}, "format_version 2"),
    ({"units": "rad"}, "units"),
    ({"output_scale": [1.0, 2.0]}, "output_scale has 2 values"),
])
def test_inconsistent_metadata_is_refused(tmp_path, exported, changes, match):
    _, path, _, _ = exported
    bad = tmp_path / "bad.onnx"
    _edit_metadata(path, bad, **changes)
    with pytest.raises(ModelError, match=match):
        OnnxReconstructor(bad)


def test_plain_onnx_without_rtcd_metadata_is_refused(tmp_path):
    model = _model().eval()
    plain = tmp_path / "plain.onnx"
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (torch.zeros(1, 4, 64, 64),), str(plain), dynamo=False,
                          opset_version=17)
    with pytest.raises(ModelError, match="not an rtcd model"):
        OnnxReconstructor(plain)


def test_providers_are_checked(exported):
    _, path, _, _ = exported
    import onnxruntime
    if "CUDAExecutionProvider" not in onnxruntime.get_available_providers():
        with pytest.raises(ModelError, match="available: .*CPUExecutionProvider"):
            OnnxReconstructor(path, providers=("cuda", "cpu"))
    with pytest.raises(ValueError, match="unknown execution provider"):
        OnnxReconstructor(path, providers=("gpu",))


def test_loader_dispatch_and_options(tmp_path, exported):
    _, path, _, _ = exported
    with pytest.raises(ModelError, match="unknown reconstructor file type '.txt'"):
        load_reconstructor(tmp_path / "model.txt")
    with pytest.raises(TypeError, match="threads_per_core"):
        load_reconstructor(path, threads_per_core=2)
    assert load_reconstructor(path, intra_op_threads=2).n_modes == N_MODES


def test_non_finite_model_fails_the_output_check(tmp_path):
    model = _model().eval()
    with torch.no_grad():
        model.fc.bias[2] = float("nan")
    path = tmp_path / "nan.onnx"
    with pytest.raises(ModelError, match="differs from torch"):
        export_onnx(model, path, _params(), {"basis": "fourier"})
    export_onnx(model, path, _params(), {"basis": "fourier"}, verify=False)
    with pytest.raises(ModelError, match="not finite"):
        check_output(load_reconstructor(path), _image())


def test_export_argument_errors(tmp_path):
    model = _model()
    with pytest.raises(ValueError, match="basis"):
        export_onnx(model, tmp_path / "a.onnx", _params(), {})
    with pytest.raises(ValueError, match="unknown metadata key"):
        export_onnx(model, tmp_path / "a.onnx", _params(), {"basis": "f", "colour": 1})
    with pytest.raises(ValueError, match="opset"):
        export_onnx(model, tmp_path / "a.onnx", _params(), {"basis": "f"}, opset=13)


def test_dynamo_exporter_gives_the_same_output(tmp_path):
    pytest.importorskip("onnxscript")
    model = _model().eval()
    path = tmp_path / "dynamo.onnx"
    export_onnx(model, path, _params(), {"basis": "fourier"}, exporter="dynamo", opset=18)
    rec = OnnxReconstructor(path)
    with torch.no_grad():
        expected = model(torch.from_numpy(_image()[None]))[0].numpy()
    np.testing.assert_allclose(rec.apply(_image()), expected, rtol=1e-4,
                               atol=1e-4 * np.abs(expected).max())


def test_a_model_of_other_frames_is_refused_by_the_loop_check(tmp_path):
    """The frame_shape a model was trained on was stored and never read: a model of
    120 x 120 frames ran on a 128 x 128 camera, its crops 4 px off the pupils."""
    from rtc.config import ConfigError, check_model_fits
    path = tmp_path / "m.onnx"
    export_onnx(_model().eval(), path, _params(), {"basis": "fourier",
                                                   "frame_shape": (120, 120)})
    cfg = {"camera": {"shape": [128, 128]},
           "reconstructor": {"providers": ["cpu"], "precision": "float32"}}
    with pytest.raises(ConfigError, match=r"trained on \[120, 120\] frames, these are "
                                          r"\[128, 128\]"):
        check_model_fits(cfg, str(path), N_MODES)
    cfg["camera"]["shape"] = [120, 120]
    assert check_model_fits(cfg, str(path), N_MODES).n_modes == N_MODES


def test_model_and_data_mismatches_are_named():
    from models.metadata import basis_fingerprint, model_data_mismatch
    fp = basis_fingerprint(np.eye(6, 40))
    other = basis_fingerprint(np.eye(6, 40)[::-1])
    assert model_data_mismatch({"basis": "fourier"}, [120, 120], (128, 128), {}) \
        .startswith("it was trained on [120, 120] frames")
    assert "its modes are 'synthetic', the data's 'fourier'" in model_data_mismatch(
        {"basis": "synthetic"}, None, (120, 120), {"basis": "fourier"})
    assert "m2c fingerprints differ" in model_data_mismatch(
        {"basis": "fourier", "m2c_fingerprint": fp}, None, (120, 120),
        {"basis": "fourier", "m2c_fingerprint": other})
    assert model_data_mismatch({"basis": "fourier", "m2c_fingerprint": fp}, [120, 120],
                               (120, 120), {"basis": "fourier", "m2c_fingerprint": fp}) is None
    assert model_data_mismatch({"basis": "unknown"}, None, (1, 1), {"basis": "fourier"}) is None
