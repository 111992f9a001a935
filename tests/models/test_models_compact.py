"""Compact model files: float16 storage keeps the outputs and the metadata."""

import os

import numpy as np
import pytest

from models.compact import compact_linear, compact_onnx
from models.onnx_backend import load_reconstructor


def _exported_cnn(tmp_path, n_modes=200, window=(8, 56)) -> str:
    """A small untrained U-net with a 200-mode output reading the pixels of a square
    ``window`` of each crop, exported to ONNX."""
    torch = pytest.importorskip("torch")
    from models.cnn import UNetReconstructor
    from models.export import export_onnx
    from models.preprocess import PreprocessParams, make_crop_centres
    torch.manual_seed(0)
    mask = np.zeros((4, 64, 64), bool)
    mask[:, window[0]:window[1], window[0]:window[1]] = True
    model = UNetReconstructor(n_modes, channels=(4, 8, 8), valid_mask=mask,
                              output_scale=np.full(n_modes, 50.0)).eval()
    params = PreprocessParams(crop_centres=make_crop_centres(), norm_constant=1e4)
    src = str(tmp_path / "cnn.onnx")
    export_onnx(model, src, params, {"basis": "fourier"})
    return src


def test_compact_onnx_halves_the_file_and_keeps_outputs(tmp_path):
    src = _exported_cnn(tmp_path)
    dst = str(tmp_path / "cnn16.onnx")
    info = compact_onnx(src, dst)
    assert info["converted"], "the fully connected weight should be converted"
    assert info["bytes_after"] < 0.6 * info["bytes_before"]
    a, b = load_reconstructor(src), load_reconstructor(dst)
    assert b.preprocess_params.same_as(a.preprocess_params) and b.n_modes == 200
    x = np.random.default_rng(1).uniform(0, 1, (4, 64, 64)).astype(np.float32)
    ya, yb = a.apply(x), b.apply(x)
    assert np.linalg.norm(yb - ya) / np.linalg.norm(ya) < 2e-3


def test_compact_linear_round_trip(tmp_path):
    from rtc.demo import make_assets
    a = make_assets(str(tmp_path), n_modes=40, n_frames=4, seed=0)
    dst = str(tmp_path / "linear16.npz")
    info = compact_linear(a["model"], dst)
    assert info["bytes_after"] < 0.6 * info["bytes_before"]
    m32, m16 = load_reconstructor(a["model"]), load_reconstructor(dst)
    assert m16.R.dtype == np.float32
    np.testing.assert_allclose(m16.R, m32.R, rtol=1e-3, atol=1e-3 * np.abs(m32.R).max())
    assert os.path.exists(dst)


def test_quantize_onnx_keeps_metadata_and_outputs(tmp_path):
    from models.compact import quantize_onnx
    src = _exported_cnn(tmp_path)
    dst = str(tmp_path / "cnn_int8.onnx")
    info = quantize_onnx(src, dst)
    assert info["bytes_after"] < 0.5 * info["bytes_before"]
    a, b = load_reconstructor(src), load_reconstructor(dst)
    assert b.preprocess_params.same_as(a.preprocess_params)
    x = np.random.default_rng(1).uniform(0, 1, (4, 64, 64)).astype(np.float32)
    ya, yb = a.apply(x), b.apply(x)
    assert np.linalg.norm(yb - ya) / np.linalg.norm(ya) < 0.05


@pytest.mark.parametrize("kind", ["fp32", "fp16", "int8", "int4"])
def test_onnx_file_back_to_a_trainable_model(tmp_path, kind):
    """An exported (and compacted) CNN rebuilds as torch with the same outputs."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from models.cnn import load_onnx_model
    from models.compact import quantize_onnx
    src = _exported_cnn(tmp_path)
    path = src
    if kind != "fp32":
        path = str(tmp_path / f"cnn_{kind}.onnx")
        from models.compact import quantize_onnx_nbits
        {"fp16": compact_onnx, "int8": quantize_onnx, "int4": quantize_onnx_nbits}[kind](src, path)
    model, info = load_onnx_model(path)
    ref = load_reconstructor(src)
    assert info["preprocess_params"].same_as(ref.preprocess_params)
    assert info["modes"] == ref.modes and info["config"]["channels"] == [4, 8, 8]
    exported_mask = np.zeros((4, 64, 64), bool)      # the mask _exported_cnn gave the model
    exported_mask[:, 8:56, 8:56] = True
    assert np.array_equal(model.valid_mask(), exported_mask)
    x = np.random.default_rng(2).uniform(0, 1, (4, 64, 64)).astype(np.float32)
    with torch.no_grad():
        y = model(torch.from_numpy(x[None]))[0].numpy()
    # 4 bits move each weight of this random model by ~10%: compare with the file itself
    expected = (load_reconstructor(path) if kind == "int4" else ref).apply(x)
    tol = {"fp32": 1e-5, "fp16": 2e-3, "int8": 2e-2, "int4": 2e-2}[kind]
    assert np.linalg.norm(y - expected) / np.linalg.norm(expected) < tol
    model.train()   # trainable: gradients reach every weight
    model(torch.from_numpy(x[None])).sum().backward()
    assert all(p.grad is not None for p in model.parameters())


def test_onnx_back_to_torch_refuses_a_foreign_file(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from models.cnn import load_onnx_model
    from models.errors import ModelError
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="bad.onnx"):
        load_onnx_model(bad)


def test_blockwise_quantisation_round_trip_within_half_a_step():
    from models.compact import dequantize_blockwise, quantize_blockwise
    rng = np.random.default_rng(3)
    w = rng.standard_normal((7, 100)).astype(np.float32)
    w[2, 40:72] = 0.0                                   # an all-zero block
    w[3, :] *= np.linspace(1e-3, 1, 100)                # blocks of very different scales
    for bits in (4, 8):
        packed, scales = quantize_blockwise(w, bits, block=32, search=False)
        assert packed.shape == (7, 4, 32 * bits // 8) and scales.shape == (7, 4)
        back = dequantize_blockwise(packed, scales, bits, 100)
        step = np.repeat(scales, 32, axis=1)[:, :100]
        assert np.all(np.abs(back - w) <= 0.5 * step + 1e-7)
        assert np.all(back[2, 40:64] == 0)
    with pytest.raises(ValueError, match="block"):
        quantize_blockwise(w, 4, block=24)
    with pytest.raises(ValueError, match="bits"):
        quantize_blockwise(w, 3)


def test_blockwise_scale_search_lowers_the_error_of_every_block():
    """The searched scale is never worse than the largest-magnitude one, block by block,
    and better overall on heavy-tailed weights (what a trained layer's look like)."""
    from models.compact import dequantize_blockwise, quantize_blockwise
    rng = np.random.default_rng(5)
    w = rng.standard_t(3, (50, 256)).astype(np.float32)
    w[0, :32] = 0.0
    w[1, :32] = 0.25                                     # one value per block: exact either way

    def block_errors(search):
        packed, scales = quantize_blockwise(w, 4, block=32, search=search)
        back = dequantize_blockwise(packed, scales, 4, 256)
        assert np.all(back[0, :32] == 0) and np.allclose(back[1, :32], 0.25)
        return ((back - w) ** 2).reshape(50, 8, 32).sum(axis=2)

    plain, searched = block_errors(False), block_errors(True)
    assert np.all(searched <= plain + 1e-9)
    assert searched.sum() < 0.95 * plain.sum(), searched.sum() / plain.sum()


def test_int4_file_computes_the_dequantised_layer_exactly(tmp_path):
    """accuracy_level 0 (float32 on the dequantised weights) equals numpy: the packing is right."""
    import onnx
    from onnx import numpy_helper
    from models.compact import dequantize_blockwise, quantize_onnx_nbits
    src = _exported_cnn(tmp_path)
    dst = str(tmp_path / "cnn_q4_exact.onnx")
    quantize_onnx_nbits(src, dst, accuracy_level=0)
    # numpy: the float32 graph with fc.weight replaced by its dequantised 4-bit version
    g = onnx.load(dst)
    w = {i.name: numpy_helper.to_array(i) for i in g.graph.initializer}
    k = int(np.sum(w["valid_index"] >= 0))
    w4 = dequantize_blockwise(w["fc.weight_nbits_q"], w["fc.weight_nbits_scales"], 4, k)
    ref = onnx.load(src)
    for init in ref.graph.initializer:
        if init.name == "fc.weight":
            assert not np.array_equal(numpy_helper.to_array(init), w4)   # it was quantised
            init.CopyFrom(numpy_helper.from_array(w4, "fc.weight"))
    ref_path = str(tmp_path / "cnn_dequantised.onnx")
    onnx.save(ref, ref_path)
    x = np.random.default_rng(4).uniform(0, 1, (4, 64, 64)).astype(np.float32)
    y4, yref = load_reconstructor(dst).apply(x), load_reconstructor(ref_path).apply(x)
    np.testing.assert_allclose(y4, yref, rtol=1e-4, atol=1e-4 * np.abs(yref).max())


def test_int4_keeps_metadata_outputs_and_refuses_a_compacted_file(tmp_path, capsys):
    from models.compact import main, quantize_onnx_nbits
    from models.errors import ModelError
    src = _exported_cnn(tmp_path)
    dst = str(tmp_path / "cnn_q4.onnx")
    info = quantize_onnx_nbits(src, dst)
    assert info["quantised"] == ["fc.weight"] and info["bits"] == 4
    assert info["bytes_after"] < 0.25 * info["bytes_before"]
    a, b = load_reconstructor(src), load_reconstructor(dst)
    assert b.preprocess_params.same_as(a.preprocess_params) and b.n_modes == a.n_modes
    x = np.random.default_rng(1).uniform(0, 1, (4, 64, 64)).astype(np.float32)
    ya, yb = a.apply(x), b.apply(x)
    assert np.linalg.norm(yb - ya) / np.linalg.norm(ya) < 0.1   # random weights: ~10% each
    with pytest.raises(ModelError, match="no float32 fully connected"):
        quantize_onnx_nbits(dst, str(tmp_path / "again.onnx"))
    assert main(["int4", dst, str(tmp_path / "again.onnx")]) == 1
    assert main(["int4", src, str(tmp_path / "bad.onnx"), "--block", "24"]) == 1
    assert not os.path.exists(tmp_path / "bad.onnx")
    # the loop tells ONNX from linear files by the name: an ONNX file named .npz was
    # written without a word
    for kind, name in (("int4", "bad.npz"), ("fp16", "bad"), ("linear", "bad.onnx")):
        with pytest.raises(SystemExit) as exc:
            main([kind, src, str(tmp_path / name)])
        assert exc.value.code == 2 and not os.path.exists(tmp_path / name)
    err = capsys.readouterr().err
    assert all(w in err for w in ("bad.npz: int4 writes an .onnx file",
                                  "bad: fp16 writes an .onnx file",
                                  "bad.onnx: linear writes a .npz file")), err


def _correlated_inputs(n, k, seed):
    """Inputs whose pixels are strongly correlated, as a pupil image's are (the same
    correlations for every ``seed``, which draws the samples)."""
    fixed = np.random.default_rng(0)
    mix = fixed.standard_normal((16, k)) + 0.3 * fixed.standard_normal((1, k))
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((n, 16)) @ mix + 0.05 * rng.standard_normal((n, k)))


def test_error_compensated_rounding_lowers_the_output_error_on_unseen_inputs():
    from models.compact import dequantize_blockwise, quantize_blockwise
    k = 128
    w = np.random.default_rng(7).standard_t(4, (20, k)).astype(np.float32)
    fit, unseen = _correlated_inputs(4000, k, 8), _correlated_inputs(2000, k, 9)
    gram = fit.T @ fit / len(fit)

    def output_error(**kw):
        back = dequantize_blockwise(*quantize_blockwise(w, 4, block=32, **kw), 4, k)
        return np.sum(((back - w) @ unseen.T) ** 2)

    plain, compensated = output_error(), output_error(hessian=gram)
    assert compensated < 0.5 * plain, compensated / plain
    # uncorrelated inputs: nothing to compensate, the plain rounding comes back
    same = quantize_blockwise(w, 4, block=32, hessian=np.eye(k))
    for a, b in zip(same, quantize_blockwise(w, 4, block=32)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match=r"hessian must be \(128, 128\)"):
        quantize_blockwise(w, 4, hessian=np.eye(64))
    with pytest.raises(ValueError, match="non-finite"):
        quantize_blockwise(w, 4, hessian=np.full((k, k), np.nan))
    indefinite = 2.0 * np.ones((k, k)) - np.eye(k)
    with pytest.raises(ValueError, match="not positive definite"):
        quantize_blockwise(w, 4, hessian=indefinite)


def test_int4_cli_takes_a_hessian_of_the_right_size(tmp_path, capsys):
    import onnx
    from onnx import numpy_helper
    from models.compact import main
    src = _exported_cnn(tmp_path, window=(24, 40))       # 1024 inputs: a quick hessian
    inits = {i.name: numpy_helper.to_array(i) for i in onnx.load(src).graph.initializer}
    k = inits["fc.weight"].shape[1]
    good, bad = tmp_path / "gram.npy", tmp_path / "gram_bad.npy"
    np.save(good, np.eye(k, dtype=np.float32) + 0.5)
    np.save(bad, np.eye(k - 1, dtype=np.float32))
    assert main(["int4", src, str(tmp_path / "q.onnx"), "--hessian", str(good)]) == 0
    assert '"error_compensation": true' in capsys.readouterr().out
    assert load_reconstructor(str(tmp_path / "q.onnx")).n_modes == 200
    assert main(["int4", src, str(tmp_path / "q2.onnx"), "--hessian", str(bad)]) == 1
    assert f"hessian must be ({k}, {k})" in capsys.readouterr().err
    assert main(["int4", src, str(tmp_path / "q3.onnx"), "--hessian",
                 str(tmp_path / "missing.npy")]) == 1
    assert "--hessian" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["fp16", src, str(tmp_path / "h.onnx"), "--hessian", str(good)])


def _ops(path):
    import onnx
    return [n.op_type for n in onnx.load(path).graph.node]


def test_export_selects_the_valid_pixels_with_gather_elements(tmp_path):
    """No per-element Gather left: the valid pixels go through GatherElements, and the
    file (checked against torch by the export) still rebuilds as the same torch model."""
    torch = pytest.importorskip("torch")
    from models.cnn import load_onnx_model
    src = _exported_cnn(tmp_path)
    ops = _ops(src)
    assert "Gather" not in ops and ops.count("GatherElements") == 1
    model, _ = load_onnx_model(src)
    assert int(model.valid_index.numel()) == 4 * 48 * 48
    x = np.random.default_rng(2).uniform(0, 1, (3, 4, 64, 64)).astype(np.float32)
    with torch.no_grad():
        expected = model(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(load_reconstructor(src).predict(x), expected,
                               rtol=1e-4, atol=1e-4 * np.abs(expected).max())


def _old_style_cnn(tmp_path, monkeypatch):
    """A CNN exported the way rtcd did before the rewrite (Gather of the valid pixels)."""
    import models.export
    monkeypatch.setattr(models.export, "gather_as_elements", lambda model: [])
    src = _exported_cnn(tmp_path)
    monkeypatch.undo()
    assert "Gather" in _ops(src) and "GatherElements" not in _ops(src)
    return src


def test_rewrite_gather_of_an_older_file_is_exact(tmp_path, monkeypatch, capsys):
    from models.compact import main
    src = _old_style_cnn(tmp_path, monkeypatch)
    dst = str(tmp_path / "rewritten.onnx")
    assert main(["gather", src, dst]) == 0
    assert '"rewritten": ["/Gather"]' in capsys.readouterr().out
    assert "Gather" not in _ops(dst) and "GatherElements" in _ops(dst)
    a, b = load_reconstructor(src), load_reconstructor(dst)
    assert b.preprocess_params.same_as(a.preprocess_params)
    x = np.random.default_rng(5).uniform(0, 1, (5, 4, 64, 64)).astype(np.float32)
    np.testing.assert_array_equal(b.predict(x), a.predict(x))
    np.testing.assert_array_equal(b.apply(x[0]), a.apply(x[0]))
    # once is enough; a file without such a Gather is named, nothing written
    assert main(["gather", dst, str(tmp_path / "again.onnx")]) == 1
    assert "no column Gather to rewrite" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "again.onnx")


@pytest.mark.parametrize("kind", ["fp16", "int8", "int4"])
def test_compacting_an_older_file_rewrites_its_gather(tmp_path, monkeypatch, kind):
    from models.compact import quantize_onnx, quantize_onnx_nbits
    src = _old_style_cnn(tmp_path, monkeypatch)
    dst = str(tmp_path / f"{kind}.onnx")
    {"fp16": compact_onnx, "int8": quantize_onnx, "int4": quantize_onnx_nbits}[kind](src, dst)
    assert "Gather" not in _ops(dst) and "GatherElements" in _ops(dst)


def test_gather_rewrite_leaves_other_gathers_alone():
    """A row Gather (axis 0), a short index and a computed index are not pixel selections."""
    from onnx import TensorProto, helper, numpy_helper
    from models.compact import gather_as_elements
    idx = numpy_helper.from_array(np.arange(2000, dtype=np.int64), "idx")
    short = numpy_helper.from_array(np.arange(10, dtype=np.int64), "short")
    nodes = [helper.make_node("Gather", ["x", "idx"], ["rows"], axis=0),
             helper.make_node("Gather", ["x", "short"], ["few"], axis=1),
             helper.make_node("ArgMax", ["x"], ["am"], axis=0, keepdims=0),
             helper.make_node("Gather", ["x", "am"], ["computed"], axis=1)]
    graph = helper.make_graph(
        nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [3000, 3000])],
        [helper.make_tensor_value_info(n, TensorProto.FLOAT, None)
         for n in ("rows", "few", "computed")], [idx, short])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    before = model.SerializeToString()
    assert gather_as_elements(model) == []
    assert model.SerializeToString() == before
