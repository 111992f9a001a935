"""Training and dataset reading refuse what would lose work or train on nonsense."""

import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.dataset import ChunkedDataset  # noqa: E402
from models.errors import ModelError  # noqa: E402
from models.train import train  # noqa: E402
from models_synthetic import write_dataset  # noqa: E402

REPO_ROOT = str(__import__("pathlib").Path(__file__).resolve().parents[2])
TINY = ["--channels", "4", "8", "8", "--threads", "1", "--log-every", "100"]


@pytest.fixture(scope="module")
def two_sets(tmp_path_factory):
    a = tmp_path_factory.mktemp("a")
    b = tmp_path_factory.mktemp("b")
    write_dataset(a, 200, n_modes=6, chunk=100, seed=0)
    write_dataset(b, 200, n_modes=6, chunk=100, seed=5)
    return str(a), str(b)


def _run(data, out, *extra):
    return train(["--data", data, "--out", str(out), *TINY, *extra])


def test_a_run_folder_is_not_overwritten_without_resume_or_overwrite(two_sets, tmp_path):
    a, _ = two_sets
    out = tmp_path / "run"
    assert _run(a, out, "--epochs", "1", "--no-export") == 0
    before = (out / "model.pt").read_bytes()
    with pytest.raises(ValueError, match="holds a training run .*--resume continues it, "
                                         "--overwrite starts again"):
        _run(a, out, "--epochs", "1", "--stop-after-batches", "1")
    assert (out / "model.pt").read_bytes() == before
    assert _run(a, out, "--epochs", "1", "--no-export", "--overwrite") == 0


def test_resuming_on_another_dataset_or_a_corrupt_checkpoint_is_refused(two_sets, tmp_path):
    a, b = two_sets
    out = tmp_path / "run"
    assert _run(a, out, "--epochs", "2", "--stop-after-batches", "2") == 0
    with pytest.raises(ValueError, match="made on another dataset"):
        _run(b, out, "--epochs", "2", "--resume")
    # the same screens imaged by other optics: the same coefficients and chunk sizes
    band = tmp_path / "band"
    shutil.copytree(a, band)
    (band / "dataset.json").write_text('{"bench": {"wfs_bandwidth": 0.4}}')
    shutil.copytree(out, tmp_path / "run2")
    with pytest.raises(ValueError, match="made on another dataset .*bench optics"):
        _run(str(band), tmp_path / "run2", "--epochs", "2", "--resume")
    # a checkpoint saved before the optics were recorded resumes on its own data
    saved = torch.load(out / "checkpoint.pt", weights_only=False)
    assert saved["data"]["identity"]["optics"] == [None]
    del saved["data"]["identity"]["optics"]
    torch.save(saved, tmp_path / "run2" / "checkpoint.pt")
    assert _run(a, tmp_path / "run2", "--epochs", "2", "--resume", "--no-export") == 0
    ckpt = out / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    with pytest.raises(ValueError, match="cannot read the checkpoint .*restore it, delete it"):
        _run(a, out, "--epochs", "2", "--resume")


def test_a_split_with_an_empty_part_and_a_wrong_m2c_are_refused(tmp_path):
    small = tmp_path / "small"
    write_dataset(small, 3, n_modes=6, chunk=3)
    with pytest.raises(ValueError, match="3 frames split into 2 training, 0 validation"):
        _run(str(small), tmp_path / "r1", "--epochs", "1")
    data = tmp_path / "d"
    write_dataset(data, 20, n_modes=6, chunk=20)
    np.save(tmp_path / "m2c.npy", np.ones((10, 2500), np.float32))
    with pytest.raises(ValueError, match=r"--m2c .*shape \(10, 2500\); the data's modes need "
                                         r"\(6, n_actuators\)"):
        _run(str(data), tmp_path / "r2", "--epochs", "1", "--m2c", str(tmp_path / "m2c.npy"))


def test_the_reader_skips_unfinished_chunks_and_names_bad_ones(tmp_path):
    d = tmp_path / "d"
    write_dataset(d, 200, n_modes=6, chunk=100, dtype=np.float32)
    shutil.copy(d / "chunk_0000.npz", d / "chunk_0001.npz.tmp.npz")   # a killed writer's
    assert len(ChunkedDataset(d)) == 200
    with np.load(d / "chunk_0001.npz") as z:
        parts = dict(z)
    parts["coeffs"] = parts["coeffs"].copy()
    parts["coeffs"][7, 2] = np.nan
    np.savez(d / "chunk_0001.npz", **parts)
    with pytest.raises(ValueError, match=r"chunk_0001.npz: frame 7's mode coefficients hold "
                                         r"NaN"):
        ChunkedDataset(d)
    parts["coeffs"][7, 2] = 0.0
    parts["flux"] = np.float64(0.0)
    np.savez(d / "chunk_0001.npz", **parts)
    with pytest.raises(ValueError, match="flux is 0.0, not a positive number"):
        ChunkedDataset(d)
    # a compressed chunk whose frames fail their CRC: named when read
    parts["flux"] = np.float64(1e6)
    np.savez_compressed(d / "chunk_0001.npz", **parts)
    raw = bytearray((d / "chunk_0001.npz").read_bytes())
    with zipfile.ZipFile(d / "chunk_0001.npz") as zf:
        info = zf.getinfo("frames.npy")
    middle = info.header_offset + 30 + len(info.filename) + info.compress_size // 2
    raw[middle] ^= 0xFF
    (d / "chunk_0001.npz").write_bytes(bytes(raw))
    data = ChunkedDataset(d)
    with pytest.raises(ValueError, match="chunk_0001.npz: the frames cannot be read"):
        data.frame(150)


def test_a_signal_during_one_batch_epochs_stops_at_the_epoch_end(tmp_path):
    """With one batch an epoch the signal flag was only looked at inside the batch loop,
    before the flag was set: all 400 epochs ran."""
    data = tmp_path / "d"
    write_dataset(data, 40, n_modes=6, chunk=40)
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [REPO_ROOT, os.path.join(REPO_ROOT, "tests", "models")]))
    proc = subprocess.Popen([sys.executable, "-m", "models.train", "--data", str(data),
                             "--out", str(out), *TINY, "--epochs", "400", "--no-export"],
                            cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        for line in proc.stdout:
            if "epoch 2/400 done" in line:
                break
        proc.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        rest = proc.communicate(timeout=60)[0]
        assert proc.returncode == 143, rest      # not 0: `train && compact` stops here
        assert "(signal)" in rest and time.monotonic() - t0 < 30
        assert "epoch 400/400" not in rest
    finally:
        if proc.poll() is None:
            proc.kill()


def test_setup_options_given_with_resume_are_named_as_unused(two_sets, tmp_path, capsys):
    a, _ = two_sets
    out = tmp_path / "run"
    assert _run(a, out, "--epochs", "2", "--stop-after-batches", "1") == 0
    assert _run(a, out, "--epochs", "2", "--resume", "--crop-size", "48",
                "--stop-after-batches", "1") == 0
    text = capsys.readouterr()
    assert "resume: --crop-size 48 is not used" in text.out + text.err


def test_an_init_model_of_other_modes_or_an_unreadable_one_is_refused(two_sets, tmp_path,
                                                                      capsys):
    a, _ = two_sets
    four = tmp_path / "four"
    write_dataset(four, 100, n_modes=4, chunk=100, seed=1)
    assert _run(str(four), tmp_path / "run4", "--epochs", "1", "--no-export") == 0
    with pytest.raises(ModelError, match="--init .*model has 4 modes, the data 6"):
        _run(a, tmp_path / "o", "--epochs", "1", "--init", str(tmp_path / "run4" / "model.pt"))
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    with pytest.raises(ModelError, match="--init: .*junk.onnx"):
        _run(a, tmp_path / "o", "--epochs", "1", "--init", str(tmp_path / "junk.onnx"))
    # the command line gives one line naming the file and exit status 2, no traceback
    from models.errors import run_cli
    assert run_cli(train, "models.train", ["--data", a, "--out", str(tmp_path / "o"), *TINY,
                                           "--epochs", "1", "--init",
                                           str(tmp_path / "junk.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("models.train: --init: ") and "junk.onnx" in err, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert not (tmp_path / "o" / "model.pt").exists()
