"""The mode-basis fingerprint: the same modes built two ways match, other modes do not
(the loop's refusal of a model of other modes: tests/rtc/test_basis_check.py)."""

import numpy as np
import pytest

from models.metadata import basis_fingerprint, basis_identity_mismatch, fingerprint_mismatch, \
    fingerprints_mismatch, matrix_sha256, mode_description


def test_the_same_basis_built_two_ways_matches_where_the_hash_does_not():
    pytest.importorskip("hcipy")
    from drivers.bench.modes import make_fourier_modes
    first = make_fourier_modes(1600).m2c[:1000]     # a dataset's loop modes
    loop = make_fourier_modes(1000).m2c              # the calibration's m2c
    assert np.abs(first - loop).max() < 1e-8
    fp = basis_fingerprint(first)
    assert fingerprint_mismatch(fp, loop) is None
    assert fingerprint_mismatch(fp, loop.astype(np.float32)) is None
    # whether the two builds round alike depends on the numpy and BLAS in use: a change
    # in the last bit of every value (as another build makes) changes the hash, not the match
    nudged = loop.astype(np.float32)
    nudged = np.nextafter(nudged, np.float32(np.inf), dtype=np.float32)
    assert matrix_sha256(nudged) != matrix_sha256(loop.astype(np.float32))
    assert fingerprint_mismatch(fp, nudged) is None


def test_other_modes_are_told_apart():
    rng = np.random.default_rng(0)
    m2c = rng.standard_normal((30, 400))
    fp = basis_fingerprint(m2c)
    assert fingerprint_mismatch(fp, m2c) is None
    swapped = m2c.copy()
    swapped[[3, 4]] = swapped[[4, 3]]
    assert "2 of its 30 modes" in fingerprint_mismatch(fp, swapped)
    assert "30 of its 30" in fingerprint_mismatch(fp, 1.01 * m2c)
    assert "covers 30 modes" in fingerprint_mismatch(fp, m2c[:20])
    assert fingerprint_mismatch("junk", m2c) is not None
    d = mode_description("x", 30, m2c=m2c)
    assert d["m2c_fingerprint"] == fp and d["m2c_sha256"] == matrix_sha256(m2c)


def test_two_fingerprints_of_one_basis_rounded_differently_match():
    """Chunks of one dataset recorded on two machines: their m2c hash differs when the
    two builds round differently, their fingerprints match within the tolerance."""
    rng = np.random.default_rng(1)
    m2c = rng.standard_normal((30, 400))
    fp = basis_fingerprint(m2c)
    other = basis_fingerprint(m2c * (1 + 1e-9 * rng.standard_normal(m2c.shape)))
    assert fingerprints_mismatch(fp, other) is None
    swapped = m2c.copy()
    swapped[[3, 4]] = swapped[[4, 3]]
    assert "2 of its 30 modes are not the other's" in fingerprints_mismatch(
        fp, basis_fingerprint(swapped))
    assert "covers 30 modes, the other covers 20" in fingerprints_mismatch(
        fp, basis_fingerprint(m2c[:20]))
    assert fingerprints_mismatch(fp, "junk") is not None
    a = {"m2c_sha256": matrix_sha256(m2c), "m2c_fingerprint": fp}
    b = {"m2c_sha256": "another hash", "m2c_fingerprint": other}
    assert basis_identity_mismatch(a, b) is None                 # the fingerprints decide
    assert basis_identity_mismatch(a, {"m2c_sha256": a["m2c_sha256"]}) is None
    assert "hashes differ" in basis_identity_mismatch(a, {"m2c_sha256": "another hash"})
    assert basis_identity_mismatch({}, {}) is None               # neither names its modes
