"""rtc.fits: round trips, header values, block layout, BZERO bytes, errors."""

import os
from pathlib import Path

import numpy as np
import pytest

from rtc.fits import BLOCK, CARD, read_fits, write_fits

DTYPES = [np.uint8, np.int8, np.int16, np.uint16, np.int32, np.uint32, np.int64, np.uint64,
          np.float32, np.float64]
SHAPES = [(7,), (3, 5), (2, 3, 4)]


def _sample(dtype, shape, rng):
    dt = np.dtype(dtype)
    n = int(np.prod(shape))
    if dt.kind == "f":
        a = rng.standard_normal(n).astype(dt) * 1e3
        a[0] = np.finfo(dt).max
        if n > 1:
            a[1] = np.finfo(dt).tiny
    else:
        info = np.iinfo(dt)
        a = rng.integers(info.min, info.max, n, dtype=dt, endpoint=True)
        a[0] = info.min
        if n > 1:
            a[1] = info.max
    return a.reshape(shape)


def _cards(path):
    """The cards of the primary header (up to END)."""
    raw = Path(path).read_bytes()
    raw = raw[:raw.index(b"END     ") + CARD]
    return [raw[i:i + CARD].decode("ascii") for i in range(0, len(raw), CARD)]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"{len(s)}axes")
@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).name)
def test_round_trip_every_dtype_and_axes(tmp_path, dtype, shape):
    rng = np.random.default_rng(1)
    a = _sample(dtype, shape, rng)
    p = tmp_path / "a.fits"
    write_fits(p, [(None, a, {"OBJECT": "test"}), ("EXT", a[::-1].copy(), {})])
    hdus = read_fits(p)
    assert len(hdus) == 2
    (n0, d0, h0), (n1, d1, h1) = hdus
    assert n0 is None and n1 == "EXT"
    for got, want in ((d0, a), (d1, a[::-1])):
        assert got.dtype == np.dtype(dtype) and got.dtype.isnative
        assert got.shape == shape
        np.testing.assert_array_equal(got, want)
    assert h0 == {"OBJECT": "test"} and h1 == {}
    assert os.path.getsize(p) % BLOCK == 0


def test_axis_order_naxis1_is_last_numpy_axis(tmp_path):
    a = np.zeros((2, 3, 5), np.float32)
    p = tmp_path / "a.fits"
    write_fits(p, [(None, a, {})])
    cards = {c[:8].strip(): c[10:30].strip() for c in _cards(p)[:8]}
    assert (cards["NAXIS"], cards["NAXIS1"], cards["NAXIS2"], cards["NAXIS3"]) == ("3", "5", "3", "2")
    assert cards["BITPIX"] == "-32"


def test_non_native_and_non_contiguous_input(tmp_path):
    a = np.arange(24, dtype=">i4").reshape(4, 6)[:, ::2]
    p = tmp_path / "a.fits"
    write_fits(p, [(None, a, {})])
    d = read_fits(p)[0][1]
    assert d.dtype == np.int32
    np.testing.assert_array_equal(d, a)


def test_header_values_round_trip(tmp_path):
    header = {
        "INTV": 42, "NEG": -7, "BIG": 2**62, "FLT": 0.1, "TINY": 1e-300, "HUGE": 1.5e300,
        "EXPO": 1e16, "NEGZERO": -0.0, "TRUE": True, "FALSE": False, "NPBOOL": np.bool_(True),
        "NPINT": np.int16(-3), "NPFLT": np.float32(0.5),
        "STR": "hello", "QUOTE": "it's a 'test'", "EMPTY": "", "LEAD": "  x", "SLASH": "a/b",
        "LONGSTR": "x" * 68, "UNDEF": None, "DATE-OBS": "2024-01-02T03:04:05.123",
        "WITHCOM": (3.25, "a comment"),
        "LONGCOM": (1, "c" * 200),
        "COMMENT": "first line\nsecond line",
        "HISTORY": "h" * 100,
    }
    p = tmp_path / "h.fits"
    write_fits(p, [(None, None, header)])
    (_, data, h), = read_fits(p)
    assert data is None
    want = dict(header)
    want["NPBOOL"], want["NPINT"], want["NPFLT"] = True, -3, 0.5
    want["WITHCOM"], want["LONGCOM"] = 3.25, 1
    want["HISTORY"] = "h" * 72 + "\n" + "h" * 28  # a long commentary line spans two cards
    assert h == want
    for k in ("INTV", "BIG", "TRUE", "NPINT"):
        assert type(h[k]) is type(want[k])
    assert type(h["FLT"]) is float and type(h["EXPO"]) is float
    assert h.comments["WITHCOM"] == "a comment"
    assert h.comments["LONGCOM"].startswith("ccc")
    assert list(h)[:3] == ["INTV", "NEG", "BIG"]  # card order kept
    cards = _cards(p)
    assert all(len(c) == CARD for c in cards)
    by_key = {c[:8].rstrip(): c for c in cards}
    # fixed format: logical in column 30, strings from column 11, closing quote >= column 20
    assert by_key["TRUE"][29] == "T" and by_key["INTV"][10:30] == f"{42:>20}"
    assert by_key["STR"][10:20] == "'hello   '"
    assert by_key["QUOTE"][10:].startswith("'it''s a ''test'''")
    assert by_key["LONGCOM"][:30].endswith("1") and len(by_key["LONGCOM"].rstrip()) == CARD


def test_empty_primary_and_block_alignment(tmp_path):
    p = tmp_path / "e.fits"
    write_fits(p, [(None, None, {})])
    assert os.path.getsize(p) == BLOCK
    cards = _cards(p)
    assert cards[0].startswith("SIMPLE  =                    T")
    assert cards[1].startswith("BITPIX  =                    8")
    assert cards[2].startswith("NAXIS   =                    0")
    assert any(c.startswith("END     ") for c in cards)
    # one header block, one data block each for a tiny image; an exact block has no padding
    write_fits(p, [(None, np.zeros(3, np.uint8), {}), ("B", np.zeros(720, np.float32), {})])
    assert os.path.getsize(p) == 4 * BLOCK
    raw = Path(p).read_bytes()
    assert raw[BLOCK + 3:2 * BLOCK] == b"\0" * (BLOCK - 3)  # data padded with zeros
    hdr = raw[:BLOCK].decode("ascii")
    end = hdr.index("END     ")
    assert end % CARD == 0 and hdr[end + 3:] == " " * (BLOCK - end - 3)  # header padded with spaces


def test_header_spanning_several_blocks(tmp_path):
    header = {f"K{i:04d}": i for i in range(100)}  # > 36 cards per block
    p = tmp_path / "m.fits"
    write_fits(p, [(None, np.arange(5, dtype=np.int16), header)])
    assert os.path.getsize(p) % BLOCK == 0 and os.path.getsize(p) == 4 * BLOCK
    (_, d, h), = read_fits(p)
    assert h == header
    np.testing.assert_array_equal(d, np.arange(5))


def test_uint16_bzero_bytes_by_hand(tmp_path):
    """uint16 is stored as value - 32768 in big-endian int16, BZERO = 32768 (standard 5.3)."""
    a = np.array([[0, 1], [32768, 65535]], np.uint16)
    p = tmp_path / "u.fits"
    write_fits(p, [(None, a, {})])
    raw = Path(p).read_bytes()
    cards = _cards(p)
    assert "BITPIX  =                   16" in [c[:30] for c in cards]
    assert "BZERO   =                32768" in [c[:30] for c in cards]
    assert "BSCALE  =                    1" in [c[:30] for c in cards]
    # 0 -> -32768 = 0x8000, 1 -> -32767 = 0x8001, 32768 -> 0 = 0x0000, 65535 -> 32767 = 0x7FFF
    assert raw[BLOCK:BLOCK + 8] == bytes([0x80, 0x00, 0x80, 0x01, 0x00, 0x00, 0x7F, 0xFF])
    assert raw[BLOCK + 8:] == b"\0" * (BLOCK - 8)
    np.testing.assert_array_equal(read_fits(p)[0][1], a)


def test_uint32_and_float_bytes_by_hand(tmp_path):
    p = tmp_path / "u.fits"
    write_fits(p, [(None, np.array([0, 2**31 + 1], np.uint32), {}),
                   ("F", np.array([1.0, -2.0], np.float32), {})])
    raw = Path(p).read_bytes()
    assert raw[BLOCK:BLOCK + 8] == bytes([0x80, 0, 0, 0, 0, 0, 0, 0x01])
    assert raw[3 * BLOCK:3 * BLOCK + 8] == bytes([0x3F, 0x80, 0, 0, 0xC0, 0, 0, 0])


def _hand_file(cards, data=b""):
    text = "".join(c.ljust(80) for c in cards + ["END"])
    text += " " * (-len(text) % BLOCK)
    return text.encode("ascii") + data + b"\0" * (-len(data) % BLOCK)


def test_reads_a_file_from_another_tool(tmp_path):
    """Free-format values, D exponent, lower-case logical position, scaling, no EXTEND."""
    cards = [
        "SIMPLE  = T / free-format logical",
        "BITPIX  = 16",
        "NAXIS   = 2",
        "NAXIS1  = 3",
        "NAXIS2  = 2",
        "BSCALE  = 0.5D0",
        "BZERO   = 10.0",
        "EXPTIME =            1.25D-3 / [s] exposure",
        "OBJECT  = 'M31     '",
        "HISTORY made by hand",
        "        blank keyword card",
        "LONGSTR = 'abc&'",
        "CONTINUE  'def'",
    ]
    data = np.array([[1, 2, 3], [-4, 5, 6]], ">i2").tobytes()
    p = tmp_path / "other.fits"
    p.write_bytes(_hand_file(cards, data))
    (name, d, h), = read_fits(p)
    assert name is None
    assert d.dtype == np.float64
    np.testing.assert_array_equal(d, np.array([[1, 2, 3], [-4, 5, 6]]) * 0.5 + 10.0)
    assert h["EXPTIME"] == 1.25e-3 and h.comments["EXPTIME"] == "[s] exposure"
    assert h["OBJECT"] == "M31" and h["HISTORY"] == "made by hand"
    assert h["LONGSTR"] == "abcdef"
    assert "BITPIX" not in h and "BZERO" not in h


def test_table_extension_is_skipped_with_header(tmp_path):
    prim = _hand_file(["SIMPLE  =                    T", "BITPIX  =                    8",
                       "NAXIS   =                    0", "EXTEND  =                    T"])
    table = _hand_file(["XTENSION= 'BINTABLE'", "BITPIX  =                    8",
                        "NAXIS   =                    2", "NAXIS1  =                    4",
                        "NAXIS2  =                    3", "PCOUNT  =                    0",
                        "GCOUNT  =                    1", "TFIELDS =                    1",
                        "TFORM1  = '1J      '", "EXTNAME = 'TAB     '"], b"\1" * 12)
    image = _hand_file(["XTENSION= 'IMAGE   '", "BITPIX  =                    8",
                        "NAXIS   =                    1", "NAXIS1  =                    2",
                        "PCOUNT  =                    0", "GCOUNT  =                    1",
                        "EXTNAME = 'IMG     '"], b"\x07\x08")
    p = tmp_path / "t.fits"
    p.write_bytes(prim + table + image)
    hdus = read_fits(p)
    assert [h[0] for h in hdus] == [None, "TAB", "IMG"]
    assert hdus[1][1] is None and hdus[1][2]["XTENSION"] == "BINTABLE"
    np.testing.assert_array_equal(hdus[2][1], [7, 8])


def test_write_is_atomic_and_replaces(tmp_path):
    p = tmp_path / "r.fits"
    write_fits(p, [(None, np.ones(3, np.float32), {})])
    write_fits(p, [(None, np.zeros(4, np.int16), {"V": 2})])
    (_, d, h), = read_fits(p)
    assert d.tolist() == [0, 0, 0, 0] and h == {"V": 2}
    assert sorted(os.listdir(tmp_path)) == ["r.fits"]  # no temporary left


@pytest.mark.parametrize("key", ["lower", "TOOLONGKEY", "BAD KEY", "", "É", 5])
def test_invalid_key_raises_naming_it(tmp_path, key):
    p = tmp_path / "k.fits"
    with pytest.raises(ValueError, match=str(key) if key else "invalid"):
        write_fits(p, [(None, None, {key: 1})])
    assert not p.exists() and os.listdir(tmp_path) == []


@pytest.mark.parametrize("key", ["BITPIX", "NAXIS2", "BZERO", "EXTNAME", "SIMPLE"])
def test_reserved_key_raises(tmp_path, key):
    with pytest.raises(ValueError, match=f"{key} is reserved"):
        write_fits(tmp_path / "k.fits", [(None, np.zeros(2), {key: 1})])


@pytest.mark.parametrize("value, match", [
    (float("nan"), "not finite"), (float("inf"), "not finite"), ("x" * 69, "too long"),
    ("caf\u00e9", "ASCII"), ([1, 2], "unsupported value type"), (10**21, "20 digits"),
])
def test_bad_values_raise_naming_the_key(tmp_path, value, match):
    with pytest.raises(ValueError, match=f"KEYX.*{match}"):
        write_fits(tmp_path / "v.fits", [(None, None, {"KEYX": value})])
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("data", [np.zeros(3, np.complex64), np.zeros(3, bool),
                                  np.zeros(3, np.float16), np.array(1.0)])
def test_unsupported_data_raises(tmp_path, data):
    with pytest.raises(ValueError, match="primary HDU"):
        write_fits(tmp_path / "d.fits", [(None, data, {})])
    assert os.listdir(tmp_path) == []


def test_error_in_a_later_hdu_writes_nothing(tmp_path):
    p = tmp_path / "x.fits"
    with pytest.raises(ValueError, match="HDU 2 \\(C\\).*lower"):
        write_fits(p, [(None, None, {}), ("B", np.zeros(3), {}), ("C", np.zeros(3), {"lower": 1})])
    assert os.listdir(tmp_path) == []


def test_truncated_and_non_fits_files_raise_naming_the_file(tmp_path):
    good = tmp_path / "good.fits"
    write_fits(good, [(None, None, {}), ("A", np.arange(2000, dtype=np.float64), {})])
    raw = good.read_bytes()
    cases = {
        "empty.fits": (b"", "not a FITS file"),
        "text.fits": (b"hello world\n" * 300, "not a FITS file"),
        "binary.fits": (bytes(range(256)) * 12, "not a FITS file"),
        "shorthead.fits": (raw[:1000], "truncated"),
        "noend.fits": (raw[:CARD * 3].ljust(BLOCK, b" "), "truncated"),
        "halfext.fits": (raw[:BLOCK + 500], "truncated"),
        "halfdata.fits": (raw[:3 * BLOCK + 100], "truncated.*data"),
    }
    for name, (content, match) in cases.items():
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(ValueError, match=match) as info:
            read_fits(p)
        assert name in str(info.value)
    with pytest.raises(FileNotFoundError):
        read_fits(tmp_path / "missing.fits")


def test_astropy_reads_our_file_identically(tmp_path):
    fits = pytest.importorskip("astropy.io.fits")
    rng = np.random.default_rng(2)
    arrays = {np.dtype(d).name.upper(): _sample(d, (2, 3, 4), rng) for d in DTYPES}
    p = tmp_path / "a.fits"
    write_fits(p, [(None, None, {"STR": "it's", "FLT": 0.1, "INTV": 3, "BOOL": True,
                                 "COM": (2.5, "a comment")})]
               + [(k, v, {}) for k, v in arrays.items()])
    with fits.open(p) as hdul:
        hdul.verify("exception")
        assert hdul[0].header["STR"] == "it's" and hdul[0].header["FLT"] == 0.1
        assert hdul[0].header["INTV"] == 3 and hdul[0].header["BOOL"] is True
        assert hdul[0].header["COM"] == 2.5 and hdul[0].header.comments["COM"] == "a comment"
        for k, v in arrays.items():
            got = hdul[k].data
            assert got.dtype.newbyteorder("=") == v.dtype
            np.testing.assert_array_equal(got, v)
