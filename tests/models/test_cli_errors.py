"""The model tools on bad input: one line naming what is wrong, no traceback, nothing left."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CNN = os.path.join(ROOT, "models", "shipped", "cnn.onnx")


def run(*args):
    r = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert "Traceback" not in r.stderr, r.stderr
    return r.returncode, r.stderr


@pytest.mark.parametrize("extra, words", [
    (["--batch-size", "0"], "--batch-size must be >= 1"),
    (["--epochs", "0"], "--epochs must be >= 1"),
    (["--lr", "nan"], "--lr must be a finite number > 0"),
    (["--lr", "-1"], "--lr must be a finite number > 0"),
    (["--magnitude-range", "10", "0"], "MIN <= MAX"),
    (["--channels", "0", "8", "8", "8", "8"], "--channels must all be >= 1"),
    (["--norm-constant", "0"], "--norm-constant must be"),
])
def test_train_refuses_impossible_numbers(tmp_path, capsys, extra, words):
    """In the test's process (``python -m models.train`` itself: the next test)."""
    pytest.importorskip("torch")
    from models.errors import run_cli
    from models.train import train
    (tmp_path / "data").mkdir()
    with pytest.raises(SystemExit) as exc:
        run_cli(train, "models.train", ["--data", str(tmp_path / "data"), "--out",
                                        str(tmp_path / "out"), *extra])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and words in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_train_and_fit_linear_name_a_bad_data_folder(tmp_path):
    pytest.importorskip("torch")
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "afile").write_text("x")
    code, err = run("models.train", "--data", str(tmp_path / "missing"), "--out",
                    str(tmp_path / "o"))
    assert code == 2 and "no such folder" in err
    code, err = run("models.train", "--data", str(empty), "--out", str(tmp_path / "afile"))
    assert code == 2 and "not a folder" in err
    code, err = run("models.train", "--data", str(empty), "--out", str(tmp_path / "o"))
    assert code == 2 and "no *.npz chunk" in err
    (empty / "chunk_00000.npz").write_bytes(os.urandom(100))
    code, err = run("models.fit_linear", "--data", str(empty), "--out", str(tmp_path / "l.npz"))
    assert code == 2 and "chunk_00000.npz" in err
    code, err = run("models.fit_linear", "--data", str(tmp_path / "missing"), "--out",
                    str(tmp_path / "l.npz"))       # it said "no *.npz chunk in" a folder not there
    assert code == 2 and "missing: no such folder of dataset chunks" in err, err


def test_outputs_are_checked_before_the_work(tmp_path):
    code, err = run("models.fit_linear", "--data", str(tmp_path), "--out", str(tmp_path))
    assert code == 2 and "is a directory" in err
    assert not os.path.exists(str(tmp_path) + ".tmp")
    code, err = run("models.compact", "fp16", CNN, CNN)
    assert code == 2 and "also the input file" in err
    code, err = run("models.compact", "fp16", CNN, str(tmp_path / "no" / "x.onnx"))
    assert code == 2 and "does not exist" in err


def test_compact_refuses_options_of_another_kind(tmp_path):
    for kind, opts in (("int8", ["--block", "64"]), ("fp16", ["--no-scale-search"]),
                       ("linear", ["--hessian", "g.npy", "--block", "16"])):
        code, err = run("models.compact", kind, *opts, CNN, str(tmp_path / "o"))
        assert code == 2 and "only for int4, not " + kind in err, err
        assert not os.path.exists(tmp_path / "o")


def test_a_model_file_of_random_bytes_is_named(tmp_path):
    pytest.importorskip("onnx")
    bad = tmp_path / "rand.onnx"
    bad.write_bytes(os.urandom(1000))
    code, err = run("models.compact", "fp16", str(bad), str(tmp_path / "o.onnx"))
    assert code == 1 and "rand.onnx" in err and "not a readable ONNX model" in err
    code, err = run("models.evaluate", "--data", str(tmp_path), "--cnn",
                    str(tmp_path / "missing.onnx"), "--out", str(tmp_path / "ev"))
    assert code == 2 and "no *.npz chunk" in err
