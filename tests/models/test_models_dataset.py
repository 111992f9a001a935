"""Chunked dataset reading, the seeded split and the photon-noise hook."""

import json
import os

import numpy as np
import pytest

from models.dataset import (ChunkedDataset, em_gain_of, magnitude_to_flux_scale, open_dataset,
                            photon_noise, split_indices)
from models_synthetic import write_dataset


def test_chunks_read_back_memory_mapped(tmp_path):
    wfs, coeffs = write_dataset(tmp_path, 250, n_modes=4, chunk=100)
    data = ChunkedDataset(tmp_path)
    assert len(data) == 250 and data.frame_shape == (120, 120) and data.n_modes == 4
    assert [len(f) for f in data._frames] == [100, 100, 50]
    assert isinstance(data._frames[0], np.memmap)
    np.testing.assert_array_equal(data.coeffs, coeffs)
    np.testing.assert_array_equal(data.frame(137), wfs.frames(coeffs[137:138])[0])
    assert data.locate(137) == (1, 37) and data.locate(249) == (2, 49)
    assert data.flux[0] == wfs.flux
    assert data.crop_centres()[0] == (29.5, 29.5)
    with pytest.raises(IndexError, match="250"):
        data.frame(250)


def test_compressed_chunks_are_read_too(tmp_path):
    frames = np.arange(3 * 120 * 120, dtype=np.uint16).reshape(3, 120, 120)
    np.savez_compressed(tmp_path / "c.npz", frames=frames, coeffs=np.ones((3, 2), np.float32),
                        flux=np.array([1e5, 2e5, 3e5]), seed=np.int64(1),
                        geometry=np.array(json.dumps({"pupil_separation_px": 60})))
    data = ChunkedDataset(tmp_path)
    np.testing.assert_array_equal(data.frames([2, 0]), frames[[2, 0]])
    np.testing.assert_array_equal(data.flux, [1e5, 2e5, 3e5])
    assert data.crop_centres()[3] == (89.5, 89.5)


def test_inconsistent_or_missing_chunks_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no \\*.npz chunk"):
        ChunkedDataset(tmp_path)
    write_dataset(tmp_path, 100, n_modes=4, chunk=100)
    np.savez(tmp_path / "chunk_9999.npz", frames=np.zeros((2, 120, 120), np.float32),
             coeffs=np.zeros((2, 5), np.float32), flux=1.0, seed=0,
             geometry=np.array("{}"))
    with pytest.raises(ValueError, match="chunk_9999.npz.* 5 modes"):
        ChunkedDataset(tmp_path)
    os.remove(tmp_path / "chunk_9999.npz")
    np.savez(tmp_path / "chunk_9999.npz", frames=np.zeros((2, 120, 120), np.float32))
    with pytest.raises(ValueError, match="chunk_9999.npz: chunk lacks"):
        ChunkedDataset(tmp_path)


def test_chunks_of_one_basis_hashed_differently_are_one_dataset(tmp_path):
    """Two machines' builds of the same modes (another BLAS rounds the last bits) hash
    differently: their chunks are still one dataset; chunks of other modes are not."""
    from models.metadata import basis_fingerprint
    rng = np.random.default_rng(0)
    m2c = rng.standard_normal((5, 50))

    def chunk(name, m, sha):
        geometry = {"frame_shape": [120, 120], "basis": "fourier", "m2c_sha256": sha,
                    "m2c_fingerprint": basis_fingerprint(m)}
        np.savez(tmp_path / name, frames=np.zeros((2, 120, 120), np.float32),
                 coeffs=np.zeros((2, 5), np.float32), flux=1.0, seed=0,
                 geometry=np.array(json.dumps(geometry)))
    chunk("chunk_0000.npz", m2c, "aaaa")
    chunk("chunk_0001.npz", m2c * (1 + 1e-10 * rng.standard_normal(m2c.shape)), "bbbb")
    data = ChunkedDataset(tmp_path)
    assert len(data) == 4 and data.geometry["m2c_sha256"] == "aaaa"
    chunk("chunk_0002.npz", m2c[::-1], "cccc")
    with pytest.raises(ValueError, match="chunk_0002.npz: its modes are not those of"):
        ChunkedDataset(tmp_path)


def test_split_is_60_15_25_disjoint_and_seeded():
    train, val, test = split_indices(1000, seed=3)
    assert (len(train), len(val), len(test)) == (600, 150, 250)
    assert len(np.union1d(np.union1d(train, val), test)) == 1000
    again = split_indices(1000, seed=3)
    assert all(np.array_equal(a, b) for a, b in zip((train, val, test), again))
    assert not np.array_equal(train, split_indices(1000, seed=4)[0])


def test_photon_noise_has_poisson_statistics_at_the_scaled_flux():
    frame = np.full((100, 100), 50.0, dtype=np.float32)  # 10,000 px
    flux = 1.0e6  # photons per frame at magnitude 0: 100 photons per pixel
    scale = magnitude_to_flux_scale(5.0)  # 1/100: 1 photon per pixel
    assert scale == pytest.approx(0.01)
    noisy = photon_noise(frame, flux, scale, np.random.default_rng(0))
    photons = noisy / 50.0  # back to photons: counts per photon = 50 / 1
    assert photons.mean() == pytest.approx(1.0, rel=0.03)
    assert photons.var() == pytest.approx(1.0, rel=0.05)
    np.testing.assert_allclose(photons, np.round(photons), atol=1e-4)  # integer photons
    bright = photon_noise(frame, flux, 1.0, np.random.default_rng(0))
    assert (bright / 0.5).var() == pytest.approx(100.0, rel=0.05)  # 100 photons/px
    dark = np.full((100, 100), 7.0)
    with_dark = photon_noise(frame + 7.0, flux, scale, np.random.default_rng(0), dark=dark)
    np.testing.assert_allclose(with_dark - 7.0, noisy, rtol=1e-5)


def test_photon_noise_of_an_emccd_set_has_the_em_registers_excess_noise(tmp_path):
    frame = np.full((100, 100), 50.0, dtype=np.float32)
    flux, scale = 1.0e6, magnitude_to_flux_scale(5.0)      # 1 photon per pixel
    plain = photon_noise(frame, flux, scale, np.random.default_rng(1)) / 50.0
    em = photon_noise(frame, flux, scale, np.random.default_rng(1), em_gain=300.0) / 50.0
    assert em.mean() == pytest.approx(1.0, rel=0.03)       # the same photons on average
    assert plain.var() == pytest.approx(1.0, rel=0.05)
    assert em.var() == pytest.approx(2.0, rel=0.05)        # excess-noise factor sqrt(2)
    assert np.all(em[plain == 0] == 0)                     # no electron, nothing multiplied
    # the gain a set was recorded at: the instrument's record, the bench's emccd_gain, or 1
    write_dataset(tmp_path / "inst", 200)
    with open(tmp_path / "inst" / "dataset.json", "w") as f:
        json.dump({"frames": 200, "flux_units": "photons", "camera": {"em_gain": 300}}, f)
    write_dataset(tmp_path / "sim", 100)
    with open(tmp_path / "sim" / "dataset.json", "w") as f:
        json.dump({"frames": 100, "bench": {"emccd_gain": 1.0}}, f)
    write_dataset(tmp_path / "old", 100)
    assert ChunkedDataset(tmp_path / "inst").em_gain.tolist() == [300.0] * 200
    assert ChunkedDataset(tmp_path / "sim").em_gain.tolist() == [1.0] * 100
    assert ChunkedDataset(tmp_path / "old").em_gain.tolist() == [1.0] * 100
    both = open_dataset([tmp_path / "sim", tmp_path / "inst"])
    assert em_gain_of(both, 99) == 1.0 and em_gain_of(both, 100) == 300.0


def test_a_set_missing_a_chunk_its_record_counts_is_refused(tmp_path):
    """A deleted chunk moved the 60/15/25 split: 152 of 438 'held-out' frames of a 1,750
    of 2,000-frame set were training frames of the whole one, and nothing said so."""
    write_dataset(tmp_path, 250, n_modes=4, chunk=100)
    for i in range(3):                                    # rtcd dataset's names
        os.rename(tmp_path / f"chunk_{i:04d}.npz", tmp_path / f"chunk_{i:05d}.npz")
    (tmp_path / "dataset.json").write_text(json.dumps({"frames": 250, "chunk": 100}))
    assert len(ChunkedDataset(tmp_path)) == 250
    os.remove(tmp_path / "chunk_00001.npz")
    with pytest.raises(ValueError, match=r"its chunks hold 150 frames, its dataset.json "
                                         r"records 250 \(missing: chunk_00001.npz\): the "
                                         r"60/15/25 split"):
        ChunkedDataset(tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps({"frames": 200}))   # no chunk size
    with pytest.raises(ValueError, match=r"hold 150 frames, its dataset.json records 200: "):
        ChunkedDataset(tmp_path)
    (tmp_path / "dataset.json").write_text(json.dumps({"frames": 100}))  # being extended
    assert len(ChunkedDataset(tmp_path)) == 150


def test_sets_of_other_darks_are_not_mixed_and_a_set_in_counts_gets_no_photon_noise(tmp_path):
    from models.dataset import check_photon_flux, open_dataset
    from models_synthetic import write_instrument_dataset
    a, b, sim = (str(tmp_path / n) for n in ("a", "b", "sim"))
    dark = write_instrument_dataset(a, 20, 300.0, chunk=10)
    write_instrument_dataset(b, 20, 250.0, chunk=10)
    write_dataset(sim, 20, chunk=10)
    assert np.array_equal(ChunkedDataset(a).dark, dark) and ChunkedDataset(sim).dark is None
    # one model subtracts one dark: refused, also when other optics may mix
    with pytest.raises(ValueError, match=r"b was recorded against the dark dark.npy \(sha256 "
                                         r"\w{12}\.\.\.\), \S+a against the dark dark.npy"):
        open_dataset([a, b], mixed_optics=True)
    with pytest.raises(ValueError, match=r"sim was recorded against no dark, \S+a against"):
        open_dataset([a, sim])
    assert np.array_equal(open_dataset([a, a]).dark, dark)
    # photon noise asked of a set whose flux is in counts: refused, naming it and the key
    counts = str(tmp_path / "counts")
    write_instrument_dataset(counts, 20, 300.0, flux_units="counts", chunk=10)
    with pytest.raises(ValueError, match=r"counts: its flux is in camera counts, not photons.*"
                                         r"--magnitude-range.*camera.photons_per_count"):
        check_photon_flux(open_dataset([a, counts]), "--magnitude-range")
    check_photon_flux(ChunkedDataset(a), "--magnitude-range")
    check_photon_flux(ChunkedDataset(sim), "--magnitude-range")
    # an instrument set of a version before the record (its flux was the summed counts)
    old = str(tmp_path / "old")
    write_dataset(old, 20, chunk=10)
    with open(os.path.join(old, "dataset.json"), "w") as f:
        json.dump({"frames": 20, "chunk": 10, "settle": 3, "flux": 1.0e6}, f)
    assert ChunkedDataset(old).flux_units == "counts"
    # the raw frames need their dark: a replaced one is refused
    np.save(os.path.join(a, "dark.npy"), dark + 1)
    with pytest.raises(ValueError, match="not the dark the set was recorded against"):
        ChunkedDataset(a)
