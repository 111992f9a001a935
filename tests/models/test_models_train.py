"""Training CLI: end to end, resume after an interruption, transfer learning, DDP."""

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

REPO_ROOT = str(__import__("pathlib").Path(__file__).resolve().parents[2])
from models.cnn import load_model  # noqa: E402
from models.dataset import ChunkedDataset  # noqa: E402
from models.onnx_backend import load_reconstructor  # noqa: E402
from models.preprocess import Preprocessor  # noqa: E402
from models.train import train  # noqa: E402
from models_synthetic import write_dataset  # noqa: E402
from bench_scripts import load_benchmark  # noqa: E402

TINY = ["--channels", "4", "8", "8", "--threads", "1", "--log-every", "2"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    directory = tmp_path_factory.mktemp("data")
    write_dataset(directory, 300, n_modes=6, chunk=100, dtype=np.uint16)
    return str(directory)


def _run(data, out, *extra):
    return train(["--data", data, "--out", str(out), *TINY, *extra])


def test_train_export_load_run(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert _run(dataset, out, "--epochs", "3") == 0
    text = capsys.readouterr().out
    assert "epoch 3/3 done" in text and "exported" in text
    for name in ("checkpoint.pt", "model.pt", "model.onnx", "history.json", "losses.png",
                 "test.json", "config.json"):
        assert (out / name).exists(), name
    history = json.loads((out / "history.json").read_text())
    assert len(history["val_loss"]) == 3 and history["lr"][1] == pytest.approx(3e-3 * 0.96)
    assert history["val_loss"][-1] < history["val_loss"][0]  # it learns something
    # the exported model runs on a real frame through its own preprocessing
    data = ChunkedDataset(dataset)
    rec = load_reconstructor(out / "model.onnx")
    assert rec.kind == "onnx" and rec.n_modes == 6
    assert rec.metadata["training_flux_photons"] == pytest.approx(data.flux[0])
    assert rec.metadata["frame_shape"] == [120, 120]
    assert rec.modes["basis"] == "synthetic"
    image = Preprocessor(rec.preprocess_params, data.frame_shape)(data.frame(5))
    modes = rec.apply(image)
    model, info = load_model(out / "model.pt")
    with torch.no_grad():
        expected = model(torch.from_numpy(image[None]))[0].numpy()
    np.testing.assert_allclose(modes, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())
    test = json.loads((out / "test.json").read_text())
    assert test["n_test"] == 75 and np.isfinite(test["test_rms_nm"])

    # transfer learning: --init keeps the preprocessing and records the magnitudes
    faint = tmp_path / "faint"
    assert _run(dataset, faint, "--epochs", "1", "--init", str(out / "model.pt"),
                "--magnitude-range", "0", "10") == 0
    faint_rec = load_reconstructor(faint / "model.onnx")
    assert faint_rec.metadata["training_magnitude_range"] == [0.0, 10.0]
    assert faint_rec.preprocess_params.same_as(rec.preprocess_params)

    # fine-tuning an exported model: --init accepts the .onnx file itself
    tuned = tmp_path / "tuned"
    assert _run(dataset, tuned, "--epochs", "1", "--init", str(out / "model.onnx")) == 0
    tuned_rec = load_reconstructor(tuned / "model.onnx")
    assert tuned_rec.preprocess_params.same_as(rec.preprocess_params)
    assert json.loads((tuned / "config.json").read_text())["training"]["init"] == str(out / "model.onnx")

    # deepening: --init with a longer --channels adds U-net levels below the initial model's
    deep = tmp_path / "deep"
    deep_args = ["--data", dataset, "--out", str(deep), "--channels", "4", "8", "8", "16",
                 "--threads", "1", "--init", str(out / "model.onnx"), "--init-lr-factor", "0.1",
                 "--log-every", "2"]
    assert train(deep_args + ["--epochs", "2", "--stop-after-batches", "3"]) == 0
    ckpt = torch.load(deep / "checkpoint.pt", map_location="cpu", weights_only=False)
    groups = ckpt["optimizer"]["param_groups"]
    assert [g["lr"] for g in groups] == pytest.approx([3e-3, 3e-4])
    fresh = ckpt["args"]["fresh_params"]
    assert "enc4.weight" in fresh and "dec3.weight" in fresh and "fc.weight" not in fresh
    assert len(groups[0]["params"]) == len(fresh)
    assert train(deep_args + ["--epochs", "1", "--resume"]) == 0     # same groups on resume
    deep_model, deep_info = load_model(deep / "model.pt")
    assert deep_info["config"]["channels"] == [4, 8, 8, 16]
    deep_rec = load_reconstructor(deep / "model.onnx")
    with torch.no_grad():
        expected = deep_model(torch.from_numpy(image[None]))[0].numpy()
    np.testing.assert_allclose(deep_rec.apply(image), expected, rtol=1e-4,
                               atol=1e-4 * np.abs(expected).max())
    with pytest.raises(SystemExit):                  # argparse error, exit status 2
        train(["--data", dataset, "--out", str(tmp_path / "bad"), "--init-lr-factor", "-1"])
    assert "--init-lr-factor must be a finite number >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="must repeat them and add levels"):
        train(["--data", dataset, "--out", str(tmp_path / "bad"), "--channels", "8", "8", "8",
               "--threads", "1", "--epochs", "1", "--init", str(out / "model.onnx")])


def _final_state(out):
    ckpt = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)
    return ckpt


def test_resume_after_an_interrupted_epoch_matches_an_uninterrupted_run(dataset, tmp_path,
                                                                          capsys):
    common = ["--epochs", "2", "--no-export", "--magnitude-range", "0", "3"]
    straight, broken = tmp_path / "straight", tmp_path / "broken"
    assert _run(dataset, straight, *common) == 0
    # 180 training samples = 6 batches per epoch: stop inside epoch 1
    assert _run(dataset, broken, *common, "--stop-after-batches", "4") == 0
    assert "stopped at epoch 1 batch 4" in capsys.readouterr().out
    ckpt = _final_state(broken)
    assert (ckpt["epoch"], ckpt["batch"]) == (0, 4)
    assert not (broken / "model.pt").exists()
    # second interruption in epoch 2, then run to the end
    assert _run(dataset, broken, *common, "--resume", "--stop-after-batches", "5") == 0
    assert (_final_state(broken)["epoch"], _final_state(broken)["batch"]) == (1, 3)
    assert _run(dataset, broken, *common, "--resume") == 0
    text = capsys.readouterr().out
    assert "resumed from" in text and "epoch 2/2 done" in text
    a, b = _final_state(straight), _final_state(broken)
    assert (b["epoch"], b["batch"], b["step"]) == (2, 0, 12)
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    assert a["history"]["train_loss"] == pytest.approx(b["history"]["train_loss"], rel=1e-6)
    assert a["history"]["val_loss"] == b["history"]["val_loss"]


def test_resume_without_checkpoint_starts_fresh(dataset, tmp_path, capsys):
    assert _run(dataset, tmp_path / "r", "--epochs", "1", "--no-export", "--resume") == 0
    assert "no checkpoint" in capsys.readouterr().out


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _progress_losses(text):
    """(epoch, batch, loss) of each progress line."""
    return [(w[1], w[3], float(w[5])) for w in (line.split() for line in text.splitlines())
            if len(w) > 5 and w[0] == "epoch" and w[2] == "batch"]


@pytest.mark.parametrize("emphasis", [False, True])
def test_ddp_two_cpu_processes_on_gloo(dataset, tmp_path, emphasis, capsys):
    out = tmp_path / "ddp"
    entry = ["-m", "models.train"]
    if emphasis:
        size = np.linalg.norm(ChunkedDataset(dataset).coeffs, axis=1)
        extra = ["--emphasis", f"{np.median(size):.4f}", "0.5"]
        # rank 1 runs as on another machine, with an --out of its own that holds junk
        # where a checkpoint would be: only rank 0 reads (and writes) --out
        entry = [os.path.join(REPO_ROOT, "tests", "models", "train_rank_out.py")]
        other = tmp_path / "ddp.rank1"
        other.mkdir()
        (other / "checkpoint.pt").write_text("junk")
    else:
        extra = ["--dropout", "0", "0", "0"]      # no dropout: compared with one process
    env = dict(os.environ, PYTHONPATH=REPO_ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    # torchrun's logs in the test's folder (its default, a torchelastic_* folder in /tmp,
    # was left behind by every run)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", "--nproc_per_node=2",
           "--master_addr=127.0.0.1", f"--master_port={_free_port()}",
           f"--log-dir={tmp_path / 'torchrun_logs'}", *entry, "--data", dataset, "--out", str(out), "--epochs", "2",
           "--batch-size", "16", *TINY, *extra]
    res = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    # only rank 0 prints progress and writes files
    assert res.stdout.count("epoch 2/2 done") == 1, res.stdout
    assert res.stdout.count("exported") == 1, res.stdout
    assert res.stdout.count("2 processes (gloo): rank 0, on ") == 1, res.stdout
    ckpt = torch.load(out / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert len(ckpt["ranks"]) == 2
    # each rank saw half of the 180 samples: 6 batches of 16 per epoch
    assert ckpt["step"] == 12
    for name in ("model.onnx", "test.json", "history.json", "losses.png"):
        assert (out / name).exists(), name
    assert not list(out.glob("*.tmp"))
    if emphasis:
        assert sorted(os.listdir(other)) == ["checkpoint.pt"]
        assert (other / "checkpoint.pt").read_text() == "junk"
        return
    # two processes of 16 samples a step train as one process of 32 (the same batches,
    # gradients averaged over them), and report the same losses, progress lines included
    capsys.readouterr()
    single = tmp_path / "single"
    assert _run(dataset, single, "--epochs", "2", "--batch-size", "32", "--no-export",
                *extra) == 0
    one = _final_state(single)
    for key, value in one["state_dict"].items():
        torch.testing.assert_close(ckpt["state_dict"][key], value, rtol=1e-5, atol=1e-6)
    for key in ("train_loss", "val_loss", "val_rms_nm"):
        assert ckpt["history"][key] == pytest.approx(one["history"][key], rel=1e-5), key
    test = [json.loads((o / "test.json").read_text()) for o in (out, single)]
    assert test[0]["test_loss"] == pytest.approx(test[1]["test_loss"], rel=1e-5)
    lines, reference = _progress_losses(res.stdout), _progress_losses(capsys.readouterr().out)
    assert [w[:2] for w in lines] == [w[:2] for w in reference] and len(lines) == 6
    assert [w[2] for w in lines] == pytest.approx([w[2] for w in reference], abs=2e-4)


def test_dropout_can_be_set_for_a_fine_tuning(dataset, tmp_path, capsys):
    base = tmp_path / "base"
    assert _run(dataset, base, "--epochs", "1") == 0
    tuned = tmp_path / "tuned"
    assert _run(dataset, tuned, "--epochs", "1", "--init", str(base / "model.pt"),
                "--dropout", "0.1", "0.1", "0") == 0
    model, _ = load_model(tuned / "model.pt")
    assert model.config["dropout"] == [0.1, 0.1, 0.0] and model.drop_fc.p == 0.0
    assert load_model(base / "model.pt")[0].config["dropout"] == [0.1, 0.1, 0.3]
    with pytest.raises(SystemExit, match=r"--dropout: dropout must be three rates in \[0, 1\)"):
        _run(dataset, tmp_path / "bad", "--epochs", "1", "--dropout", "0.1", "0.1", "1.0")


def test_freeze_last_trains_only_the_unet(dataset, tmp_path, capsys):
    base = tmp_path / "base"
    assert _run(dataset, base, "--epochs", "1", "--no-export") == 0
    tuned = tmp_path / "tuned"
    assert _run(dataset, tuned, "--epochs", "1", "--no-export", "--init", str(base / "model.pt"),
                "--freeze-last") == 0
    before, after = load_model(base / "model.pt")[0], load_model(tuned / "model.pt")[0]
    assert torch.equal(before.fc.weight, after.fc.weight)
    assert torch.equal(before.fc.bias, after.fc.bias)
    assert not torch.equal(before.enc1.weight, after.enc1.weight)
    ckpt = _final_state(tuned)
    assert ckpt["args"]["freeze_last"] is True
    with pytest.raises(SystemExit, match="--freeze-last keeps the --init model's last layer"):
        _run(dataset, tmp_path / "bad", "--epochs", "1", "--freeze-last")


def test_emphasis_batches_mix_the_two_pools():
    from models.train import emphasis_batches, emphasis_pools
    coeffs = np.zeros((50, 3), np.float32)
    coeffs[:, 0] = np.arange(50)          # modal RMS 0..49 nm
    large, small = emphasis_pools(coeffs, 40, 0.25)
    assert list(large) == list(range(40, 50)) and list(small) == list(range(40))
    batches = emphasis_batches(large, small, 0.25, 8, 5, seed=1, epoch=0)
    assert len(batches) == 5 and all(len(b) == 8 for b in batches)
    assert all(sum(i >= 40 for i in b) == 2 for b in batches)
    # 10 large positions drawn: each once; 30 small ones: no repeat
    drawn_large = [i for b in batches for i in b if i >= 40]
    drawn_small = [i for b in batches for i in b if i < 40]
    assert sorted(drawn_large) == list(range(40, 50))
    assert len(set(drawn_small)) == 30
    assert batches == emphasis_batches(large, small, 0.25, 8, 5, seed=1, epoch=0)
    assert batches != emphasis_batches(large, small, 0.25, 8, 5, seed=1, epoch=1)
    # more batches than a pool holds: it is gone through again
    many = emphasis_batches(large, small, 0.25, 8, 12, seed=1, epoch=0)
    counts = np.bincount([i for b in many for i in b if i >= 40], minlength=50)[40:]
    assert counts.min() >= 2 and counts.max() <= 3
    # two DDP ranks share out the single process's batches: no screen drawn twice
    r0 = emphasis_batches(large, small, 0.25, 8, 2, seed=1, epoch=0, rank=0, world=2)
    r1 = emphasis_batches(large, small, 0.25, 8, 2, seed=1, epoch=0, rank=1, world=2)
    whole = emphasis_batches(large, small, 0.25, 8, 4, seed=1, epoch=0)
    assert r0 == whole[0::2] and r1 == whole[1::2]
    assert not {i for b in r0 for i in b} & {i for b in r1 for i in b}
    with pytest.raises(SystemExit, match="--emphasis 60: 0 training screens at or above"):
        emphasis_pools(coeffs, 60, 0.5)
    with pytest.raises(SystemExit, match="0 < FRACTION < 1"):
        emphasis_pools(coeffs, 10, 1.0)


def test_emphasis_run_resumes_to_the_same_weights(dataset, tmp_path, capsys):
    size = np.linalg.norm(ChunkedDataset(dataset).coeffs, axis=1)
    common = ["--epochs", "2", "--no-export", "--emphasis", f"{np.median(size):.4f}", "0.5"]
    straight, broken = tmp_path / "straight", tmp_path / "broken"
    assert _run(dataset, straight, *common) == 0
    assert _run(dataset, broken, *common, "--stop-after-batches", "3") == 0
    assert _run(dataset, broken, *common, "--resume") == 0
    a, b = _final_state(straight), _final_state(broken)
    assert b["step"] == a["step"] == 12       # 180 samples, batch 32: 6 batches an epoch
    for key, value in a["state_dict"].items():
        assert torch.equal(value, b["state_dict"][key]), key
    assert a["args"]["emphasis"] == pytest.approx([float(f"{np.median(size):.4f}"), 0.5])


def test_capacity_probe_trains_variants_on_a_frozen_read_out(dataset, tmp_path, capsys):
    probe = load_benchmark("capacity_probe")
    base = tmp_path / "base"
    assert _run(dataset, base, "--epochs", "1", "--no-export") == 0
    capsys.readouterr()
    size = np.linalg.norm(ChunkedDataset(dataset).coeffs, axis=1)
    threshold = float(np.quantile(size, 0.3))
    edges = [threshold, float(np.quantile(size, 0.7)), float(size.max()) + 1]
    assert probe.main(["--data", dataset, "--init", str(base / "model.pt"), "--variant", "init",
                       "--variant", "small=4,4,4", "--variant", "wider=8,16,16",
                       "--threshold", str(threshold), "--edges", *map(str, edges),
                       "--epochs", "2", "--threads", "1", "--batch-size", "16"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_train"] > 16 and sum(out["count"]) == out["n_test"] > 0
    v = out["variants"]
    assert set(v) == {"init", "small", "wider"}
    assert v["small"]["conv_parameters"] < v["wider"]["conv_parameters"]
    # the new variants start as the same read-out of the raw image, then train
    assert v["small"]["start"] == v["wider"]["start"] != v["init"]["start"]
    assert all(len(r["per_epoch"]) == 2 and r["per_epoch"][-1] != r["start"] for r in v.values())
    assert probe.parse_variant("a=1,2") == ("a", [1, 2])
    for bad in ("a", "a=", "=1", "a=1,x", "a=0"):
        with pytest.raises(Exception, match="expected NAME=C1,C2"):
            probe.parse_variant(bad)
    assert probe.main(["--data", dataset, "--init", str(tmp_path / "missing.pt"),
                       "--variant", "init"]) == 1
    assert "missing.pt" in capsys.readouterr().err


def test_an_instrument_sets_dark_goes_into_the_models_made_of_it(tmp_path):
    """Raw instrument frames (bias included) trained on with the dark they were recorded
    against: the exported models subtract it (models.train, models.fit_linear; models.refit
    in its tests), so the running reconstructor sees what they learned."""
    from models.dataset import split_dataset
    from models.fit_linear import main as fit_linear
    from models.preprocess import make_crop_centres, suggest_norm_constant
    from models_synthetic import write_instrument_dataset
    data, clean = str(tmp_path / "inst"), str(tmp_path / "clean")
    dark = write_instrument_dataset(data, 100, 300.0, n_modes=6, chunk=50)
    write_dataset(clean, 100, n_modes=6, chunk=50)        # the same frames without the bias
    out = tmp_path / "run"
    assert _run(data, out, "--epochs", "1") == 0
    rec = load_reconstructor(out / "model.onnx")
    assert np.array_equal(rec.preprocess_params.dark, dark)
    # its normalisation is that of the frames less the dark
    train_idx = split_dataset(ChunkedDataset(clean))[0][:256]
    norm = suggest_norm_constant(ChunkedDataset(clean).frames(train_idx), make_crop_centres())
    assert rec.preprocess_params.norm_constant == pytest.approx(norm, rel=1e-5)
    assert fit_linear(["--data", data, "--out", str(tmp_path / "linear.npz"),
                       "--max-rms-nm", "60"]) == 0
    assert np.array_equal(load_reconstructor(tmp_path / "linear.npz").preprocess_params.dark,
                          dark)
    # photon noise on a set whose flux is in counts: refused before training
    counts = str(tmp_path / "counts")
    write_instrument_dataset(counts, 100, 300.0, flux_units="counts", n_modes=6, chunk=50)
    with pytest.raises(ValueError, match="camera.photons_per_count"):
        _run(counts, tmp_path / "faint", "--epochs", "1", "--magnitude-range", "0", "5")
    assert not (tmp_path / "faint" / "model.pt").exists()


def test_the_best_model_is_scored_on_the_training_device(dataset, tmp_path, monkeypatch):
    """_finish scores model.pt where the test frames go (cuda:LOCAL_RANK on a GPU; the
    "meta" device stands in for it here): it was left on the CPU, so a GPU run met a
    device mismatch in the test-set score, after all its epochs."""
    import argparse
    import models.train as mt
    out = tmp_path / "run"
    assert _run(dataset, out, "--epochs", "1", "--no-export") == 0
    d = mt._Dist("cpu")
    d.device = torch.device("meta")
    seen = {}

    def evaluate(model, data, dist, args):
        seen["device"] = next(model.parameters()).device
        return 1.0, 1.0

    monkeypatch.setattr(mt, "_evaluate", evaluate)
    monkeypatch.setattr(mt, "_write_results", lambda *a: seen.setdefault("written", True))
    mt._finish(argparse.Namespace(out=str(out)), d, [0] * 3, {}, {})
    assert seen == {"device": torch.device("meta"), "written": True}


def test_rank_0s_error_and_data_check_reach_every_rank(monkeypatch):
    """What rank 0 raised reading --out is raised on the others (not a wait for a rank
    that has left); ranks that read other copies of --data are refused by name."""
    import argparse
    import models.train as mt
    d = mt._Dist("cpu")
    d.rank, d.world, d.enabled = 1, 2, True
    monkeypatch.setattr(mt.dist, "broadcast_object_list",
                        lambda box, src: box.__setitem__(0, (None, (ValueError, "--out x"))))
    with pytest.raises(ValueError, match="--out x"):
        d.from_main(lambda: pytest.fail("only rank 0 reads"))
    monkeypatch.setattr(mt.dist, "broadcast_object_list",
                        lambda box, src: box.__setitem__(0, ({"epoch": 3}, None)))
    assert d.from_main(lambda: pytest.fail("only rank 0 reads")) == {"epoch": 3}
    args = argparse.Namespace(data=["data/a"])
    monkeypatch.setattr(d, "gather", lambda obj: [obj, obj])
    mt._check_same_data_on_ranks(d, {"chunks": [["c0.npz", 10]]}, args)
    monkeypatch.setattr(d, "gather", lambda obj: [obj, "another", obj])
    with pytest.raises(ValueError, match=r"rank\(s\) \[1\] read another dataset"):
        mt._check_same_data_on_ranks(d, {"chunks": [["c0.npz", 10]]}, args)


def test_each_process_takes_a_cuda_device_it_can_see():
    """cuda:LOCAL_RANK was taken as it is: a scheduler that gives each process its own GPU
    (SLURM's --gpus-per-task=1: one visible device) failed on every rank above 0."""
    from models.train import cuda_index
    assert [cuda_index(r, 4) for r in range(4)] == [0, 1, 2, 3]      # torchrun on a node
    assert [cuda_index(r, 1) for r in range(4)] == [0, 0, 0, 0]      # one GPU each
    with pytest.raises(SystemExit, match=r"LOCAL_RANK 2: this process sees 2 CUDA devices"):
        cuda_index(2, 2)
    with pytest.raises(SystemExit, match="no CUDA device is visible"):
        cuda_index(0, 0)
