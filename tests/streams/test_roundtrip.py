"""Round trips of every datatype and axis count, keywords, circular buffer."""

from pathlib import Path

import numpy as np
import pytest

from streams import DATATYPES, Reader, Stream

SHAPES = [(7,), (5, 6), (3, 4, 5)]


@pytest.mark.parametrize("code", sorted(DATATYPES))
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"{len(s)}d")
def test_roundtrip_every_datatype_and_axis_count(shm_dir, code, shape):
    dtype = DATATYPES[code]
    rng = np.random.default_rng(code)
    frame = (rng.standard_normal(shape) * 50).astype(dtype) if dtype.kind != "c" else \
        (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(dtype)
    w = Stream.create("rt", shape, dtype)
    try:
        w.write(frame)
        r = Stream.open("rt")
        assert r.shape == shape
        assert r.dtype == dtype
        assert int(r.header["datatype"]) == code
        assert int(r.header["naxis"]) == len(shape)
        assert list(r.header["size"][: len(shape)]) == list(reversed(shape))
        np.testing.assert_array_equal(r.data, frame)
        assert r.cnt0 == 1
        r.close()
    finally:
        w.destroy()


def test_data_is_zero_copy_view(shm_dir):
    w = Stream.create("zc", (4, 4), np.int32)
    r = Stream.open("zc")
    try:
        w.data[1, 2] = 42  # written through one mapping, seen through the other
        assert r.data[1, 2] == 42
        assert r.data.base is not None
    finally:
        r.close()
        w.destroy()


def test_element_order_x_fastest(shm_dir):
    w = Stream.create("order", (2, 3), np.uint8)
    try:
        w.write(np.arange(6, dtype=np.uint8).reshape(2, 3))
        raw = Path(w.path).read_bytes()
        # element [y][x] at index y*size[0] + x, size[0] = 3 columns
        assert list(raw[384:390]) == [0, 1, 2, 3, 4, 5]
    finally:
        w.destroy()


def test_keywords_int_double_string(shm_dir):
    w = Stream.create("kw", (2,), np.float32, nbkw=4)
    try:
        w.set_keyword("EXPTIME", 0.0005, "exposure in s")
        w.set_keyword("EMGAIN", 600)
        w.set_keyword("MODE", "2x2binning")
        w.set_keyword("EMGAIN", 300)   # update in place, cnt increments
        r = Stream.open("kw")
        assert r.keywords == {"EXPTIME": 0.0005, "EMGAIN": 300, "MODE": "2x2binning"}
        rec = {k["name"]: k for k in r.keyword_records()}
        assert rec["EMGAIN"]["cnt"] == 2 and rec["EMGAIN"]["type"] == "L"
        assert rec["EXPTIME"]["comment"] == "exposure in s"
        w.set_keyword("FOURTH", 1)
        with pytest.raises(Exception, match="no free keyword slot"):
            w.set_keyword("FIFTH", 1)
        with pytest.raises(Exception, match="longer than 16"):
            w.set_keyword("MODE", "x" * 17)
        with pytest.raises(Exception, match="expected int, float or str"):
            w.set_keyword("MODE", [1, 2])
        r.close()
    finally:
        w.destroy()


def test_circular_buffer_wraps(shm_dir):
    w = Stream.create("cb", (3, 3), np.uint16, cbsize=4)
    try:
        assert w.cb_data.shape == (4, 3, 3)
        for k in range(1, 11):
            w.write(np.full((3, 3), k, np.uint16), atime_ns=k * 1000)
        # frame k goes to slot k % 4 (the first write advances CBindex from 0 to 1);
        # the buffer wraps at frames 4 and 8
        assert w.cnt0 == 10
        assert w.cb_index == 10 % 4
        assert w.cb_cycle == 2
        for k in (7, 8, 9, 10):
            slot = w.cb_slot(k)
            assert slot == k % 4
            assert int(w.cb_records[slot]["cnt0"]) == k
            assert tuple(w.cb_records[slot]["atime"]) == (0, k * 1000)
            assert np.all(w.cb_data[slot] == k)
            np.testing.assert_array_equal(w.copy_cb_frame(k), np.full((3, 3), k))
        assert w.cb_slot(6) is None  # overwritten
        assert w.copy_cb_frame(11) is None  # not yet written
    finally:
        w.destroy()


def test_counters_at_the_top_of_uint64_wrap_without_a_warning(shm_dir):
    """A header another program filled with 0xff: the writer's next frame wraps cnt0 and
    CBcycle to 0 as the C library's unsigned arithmetic does (CBcycle used to go through
    a numpy scalar add: a RuntimeWarning on every wrap)."""
    import warnings
    w = Stream.create("top", (2,), np.float32, cbsize=2)
    try:
        w._cnt0[0] = w._cbcycle[0] = np.uint64(2 ** 64 - 1)
        w._cbindex[0] = 1                       # the next slot is 0: a new cycle
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert w.write(np.ones(2, np.float32)) == 0
        assert w.cnt0 == 0 and w.cb_cycle == 0 and w.cb_index == 0
    finally:
        w.destroy()


def test_reader_counts_missed_frames_and_timestamps(shm_dir):
    w = Stream.create("miss", (2,), np.float64)
    r = Reader("miss")
    try:
        w.write(np.array([1.0, 1.0]), atime_ns=123_456_789_012)
        assert r.wait(1.0) == 1 and r.missed == 0
        assert r.stream.atime_ns == 123_456_789_012
        assert r.stream.writetime_ns > 0
        for k in range(2, 6):
            w.write(np.array([k, k], dtype=np.float64))
        assert r.wait(1.0) == 5
        assert r.missed == 3 and r.missed_total == 3
        with pytest.raises(TimeoutError):
            r.wait(0.05)   # stale posts of frames 2..5 are not new frames
        assert r.latest()[0] == 5.0
    finally:
        r.close()
        w.destroy()


def test_first_wait_returns_a_frame_newer_than_the_reader(shm_dir):
    w = Stream.create("fresh", (1,), np.int64)
    try:
        for k in range(5):
            w.write(np.array([k]))
        r = Reader("fresh")
        with pytest.raises(TimeoutError):
            r.wait(0.05)
        w.write(np.array([99]))
        assert r.wait(1.0) == 6
        assert r.data[0] == 99
        r.close()
    finally:
        w.destroy()


def test_reader_claims_and_releases_semaphore(shm_dir):
    w = Stream.create("claim", (1,), np.int64)
    try:
        r1 = Reader("claim", preferred=3)
        r2 = Reader("claim", preferred=3)  # same process, must not share
        assert r1.index == 3 and r2.index != 3
        assert list(w.sem_read_pid).count(__import__("os").getpid()) == 2
        r1.close()
        assert w.sem_read_pid[3] == -1
        r3 = Reader("claim", preferred=3)
        assert r3.index == 3
        r2.close()
        r3.close()
    finally:
        w.destroy()


def test_begin_end_write_in_place(shm_dir):
    w = Stream.create("inplace", (4,), np.float32)
    r = Reader("inplace")
    try:
        buf = w.begin_write()
        assert w.writing
        buf[:] = [1, 2, 3, 4]
        assert w.end_write() == 1
        assert not w.writing
        assert r.read(1.0).tolist() == [1, 2, 3, 4]
    finally:
        r.close()
        w.destroy()
