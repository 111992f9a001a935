"""Several datasets mixed into one (``--data A --data B``): models.dataset.ConcatDataset."""

import json
import os

import numpy as np
import pytest

from models.dataset import (ChunkedDataset, ConcatDataset, open_dataset, split_dataset,
                            split_indices)
from models_synthetic import SyntheticWFS, random_coeffs, write_dataset


def _second_set(directory, wfs, n, seed, n_modes=6, geometry_of=None):
    """A set of the same synthetic WFS with other screens (as a closed-loop recording)."""
    os.makedirs(directory, exist_ok=True)
    coeffs = random_coeffs(n, n_modes, seed, rms_range_nm=(5.0, 30.0))
    frames = np.round(wfs.frames(coeffs)).astype(np.uint16)
    with np.load(geometry_of, allow_pickle=False) as z:
        geometry = str(z["geometry"])
    np.savez(os.path.join(directory, "chunk_0000_00.npz"), frames=frames, coeffs=coeffs,
             flux=np.float64(wfs.flux), seed=np.int64(seed), geometry=np.array(geometry))
    return coeffs


@pytest.fixture(scope="module")
def two_sets(tmp_path_factory):
    a = tmp_path_factory.mktemp("bench")
    wfs, _ = write_dataset(a, 400, chunk=100, dtype=np.uint16)
    b = tmp_path_factory.mktemp("loop")
    _second_set(b, wfs, 200, seed=9, geometry_of=os.path.join(a, "chunk_0000.npz"))
    return str(a), str(b)


def test_the_parts_are_read_in_order_and_each_split_on_its_own(two_sets):
    a, b = two_sets
    data = open_dataset([a, b])
    first, second = ChunkedDataset(a), ChunkedDataset(b)
    assert isinstance(data, ConcatDataset) and len(data) == 600
    np.testing.assert_array_equal(data.frame(450), second.frame(50))
    np.testing.assert_array_equal(data.frames([3, 399, 400]),
                                  np.stack([first.frame(3), first.frame(399), second.frame(0)]))
    np.testing.assert_array_equal(data.coeffs[400:], second.coeffs)
    assert data.flux.shape == (600,) and data.frame_shape == first.frame_shape
    train, val, test = split_dataset(data, seed=0)
    # the held-out frames of each folder are the ones that folder alone holds out
    np.testing.assert_array_equal(test[test < 400], split_indices(400, 0)[2])
    np.testing.assert_array_equal(test[test >= 400] - 400, split_indices(200, 0)[2])
    np.testing.assert_array_equal(train[train >= 400] - 400, split_indices(200, 0)[0])
    assert len(set(train) | set(val) | set(test)) == 600
    assert not (set(train) & set(test)) and not (set(val) & set(test))
    # one folder: the same split as before
    for got, want in zip(split_dataset(first, seed=3), split_indices(400, 3)):
        np.testing.assert_array_equal(got, want)
    assert open_dataset(a).files == first.files
    with pytest.raises(IndexError, match="outside 0..599"):
        data.frame(600)


def test_datasets_of_other_benches_are_refused_naming_the_folder(two_sets, tmp_path):
    a, _ = two_sets
    other = tmp_path / "other"
    write_dataset(other, 50, n_modes=4, chunk=50)
    with pytest.raises(ValueError, match=f"{other}: frames .* x 4 modes differ from {a}"):
        open_dataset([a, str(other)])
    moved = tmp_path / "moved"
    wfs = SyntheticWFS()
    write_dataset(moved, 50, chunk=50)
    for f in os.listdir(moved):       # the same data, another pupil layout
        path = os.path.join(moved, f)
        with np.load(path) as z:
            d = dict(z)
        g = json.loads(str(d["geometry"]))
        g["pupil_diameter_px"] = 50.0
        d["geometry"] = np.array(json.dumps(g))
        np.savez(path, **d)
    del wfs
    with pytest.raises(ValueError, match=f"{moved}: geometry .* differs from {a}"):
        open_dataset([a, str(moved)])
    with pytest.raises(ValueError, match="no dataset given"):
        ConcatDataset([])


def _record_optics(directory, **settings):
    optics = {"pupil_pixels": 120, "wavelength_wfs": 8.42e-07, "wfs_bandwidth": 0.0,
              "wfs_wavelengths": 5, "q": 2, "nd": 2.0, "magnitude": 0.0, **settings}
    with open(os.path.join(directory, "dataset.json"), "w") as f:
        json.dump({"frames": 0, "bench": optics}, f)


def test_sets_of_other_bench_optics_are_mixed_only_when_asked(two_sets, tmp_path):
    a, b = two_sets
    mono, band = tmp_path / "mono", tmp_path / "band"
    for d in (mono, band):
        write_dataset(d, 40, chunk=40)
    _record_optics(mono)
    _record_optics(band, wfs_bandwidth=0.4)
    assert ChunkedDataset(mono).optics["wfs_bandwidth"] == 0.0
    assert ChunkedDataset(a).optics is None          # a set without the record
    with pytest.raises(ValueError, match=rf"{band} was recorded with other bench optics "
                       rf"\(camera.sim.wfs_bandwidth 0.4 there, 0.0 in {mono}\).*"
                       rf"--mixed-optics"):
        open_dataset([str(mono), str(band)])
    assert len(open_dataset([str(mono), str(band)], mixed_optics=True)) == 80
    # another flux or ND is other noise, not other optics; an unrecorded set is not compared
    _record_optics(band, nd=5.0, magnitude=8.0)
    assert len(open_dataset([str(mono), str(band), a])) == 480
    # a closed-loop set's record is in its chunks' condition
    loop = tmp_path / "loop"
    write_dataset(loop, 20, chunk=20)
    for f in os.listdir(loop):
        path = os.path.join(loop, f)
        with np.load(path) as z:
            d = dict(z)
        d["condition"] = np.array(json.dumps({"seed": 200, "bench": {"pupil_pixels": 60}}))
        np.savez(path, **d)
    assert ChunkedDataset(loop).optics == {"pupil_pixels": 60}
    with pytest.raises(ValueError, match=r"camera.sim.pupil_pixels 60 there, 120"):
        open_dataset([str(mono), str(loop)])


def test_training_refuses_mixed_optics_naming_the_flag(two_sets, tmp_path):
    pytest.importorskip("torch")
    from models.train import train
    mono, band = tmp_path / "mono", tmp_path / "band"
    for d in (mono, band):
        write_dataset(d, 40, chunk=40)
    _record_optics(mono)
    _record_optics(band, pupil_pixels=240)
    with pytest.raises(ValueError, match="camera.sim.pupil_pixels 240 there, 120 in"):
        train(["--data", str(mono), "--data", str(band), "--out", str(tmp_path / "run"),
               "--epochs", "1"])


def test_refit_on_two_folders_counts_validation_per_folder(two_sets, tmp_path, capsys):
    torch = pytest.importorskip("torch")
    from models.cnn import UNetReconstructor, save_model
    from models.metadata import mode_description
    from models.preprocess import PreprocessParams, make_crop_centres, suggest_norm_constant
    from models.refit import main
    a, b = two_sets
    first = ChunkedDataset(a)
    centres = make_crop_centres()
    params = PreprocessParams(crop_centres=centres, norm_constant=suggest_norm_constant(
        first.frames(np.arange(64)), centres))
    torch.manual_seed(0)
    mask = np.zeros((4, 64, 64), bool)
    mask[:, 22:32, 32] = True             # a last layer on 40 pixels: a quick refit
    model = UNetReconstructor(6, 64, (4, 8), valid_mask=mask, output_scale=np.full(6, 20.0))
    init = tmp_path / "init.pt"
    save_model(init, model, params, mode_description("synthetic", 6), {"epoch": 1})
    out = tmp_path / "refit"
    assert main(["--data", a, "--data", b, "--init", str(init), "--out", str(out),
                 "--threads", "1", "--n-val", "20", "--ridge", "1e-3", "--batch", "64"]) == 0
    report = json.loads((out / "refit.json").read_text())
    assert report["n_val"] == 40            # 20 of each folder
    assert report["n_train"] == 240 + 120   # each folder's 60%
    assert report["data"] == [a, b]
    assert report["val_loss"]["0.001"] < report["val_loss"]["trained"]
    # each folder's validation loss is reported on its own; the overall one is their mean
    by_part = report["val_loss_by_part"]
    assert set(by_part) == {"0", "1"} and set(by_part["0"]) == {"trained", "0.001"}
    assert report["val_loss"]["0.001"] == pytest.approx(
        (by_part["0"]["0.001"] + by_part["1"]["0.001"]) / 2, rel=1e-9)
    # --weight: the second folder's frames count three times, in the fit and the loss
    heavy = tmp_path / "heavy"
    assert main(["--data", a, "--data", b, "--init", str(init), "--out", str(heavy),
                 "--threads", "1", "--n-val", "20", "--ridge", "1e-3", "--batch", "64",
                 "--weight", "1", "3"]) == 0
    weighted = json.loads((heavy / "refit.json").read_text())
    parts = weighted["val_loss_by_part"]
    assert weighted["weight"] == [1.0, 3.0]
    assert weighted["val_loss"]["0.001"] == pytest.approx(
        (parts["0"]["0.001"] + 3 * parts["1"]["0.001"]) / 4, rel=1e-9)
    assert parts["1"]["0.001"] < by_part["1"]["0.001"]      # the heavier folder fits better
    with pytest.raises(SystemExit, match="--weight: 1 value.* for 2 --data"):
        main(["--data", a, "--data", b, "--init", str(init), "--out", str(tmp_path / "w"),
              "--weight", "2"])
    with pytest.raises(SystemExit, match="--weight must be finite numbers > 0"):
        main(["--data", a, "--data", b, "--init", str(init), "--out", str(tmp_path / "w"),
              "--weight", "1", "0"])
    one = tmp_path / "one"
    assert main(["--data", a, "--init", str(init), "--out", str(one), "--threads", "1",
                 "--n-val", "20", "--ridge", "1e-3", "--batch", "64"]) == 0
    single = json.loads((one / "refit.json").read_text())
    assert single["n_train"] == 240 and single["n_val"] == 20 and single["data"] == a
    assert "val_loss_by_part" not in single
    capsys.readouterr()


def test_train_on_two_folders_splits_each_and_a_resume_must_find_both(two_sets, tmp_path,
                                                                     capsys):
    pytest.importorskip("torch")
    from models.train import train
    a, b = two_sets
    out = tmp_path / "run"
    tiny = ["--channels", "4", "8", "--threads", "1", "--log-every", "50"]
    assert train(["--data", a, "--data", b, "--out", str(out), "--epochs", "1", *tiny]) == 0
    info = json.loads((out / "config.json").read_text())["training"]
    assert info["data"] == [os.path.abspath(a), os.path.abspath(b)]
    assert (info["n_train"], info["n_val"], info["n_test"]) == (240 + 120, 60 + 30, 100 + 50)
    with pytest.raises(SystemExit, match="checkpoint was made on 600 frames"):
        train(["--data", a, "--out", str(out), "--epochs", "2", "--resume", *tiny])
    with pytest.raises(SystemExit):
        train(["--data", a, "--data", str(tmp_path / "none"), "--out", str(tmp_path / "x")])
    assert "--data " + str(tmp_path / "none") in capsys.readouterr().err
