"""rtc.telemetry.record: frames, counters and timestamps of live streams to FITS."""

import multiprocessing as mp
import os
import threading
import time
from datetime import datetime

import numpy as np
import pytest

from rtc.fits import read_fits
from rtc.telemetry import COLUMNS, TelemetryError, record
from streams import Stream

N_WRITTEN = 200
N_RECORDED = 100
PERIOD_S = 1e-3


def _wait_for_readers(streams, timeout_s=10.0):
    end = time.monotonic() + timeout_s
    while not all(s.reader_pids() for s in streams):
        if time.monotonic() > end:
            raise RuntimeError("no reader claimed the streams")
        time.sleep(0.001)


def _writer_process(directory, created, written):
    """Two streams at ~1 kHz; every pixel of frame k holds k (= its cnt0).

    Writes N_WRITTEN frames; only on an overloaded machine, where the recorder
    skipped so many that it still waits, it goes on (at most 5 s more).
    """
    os.environ["MILK_SHM_DIR"] = directory
    cam = Stream.create("camA", (16, 16), np.float32, cbsize=16)
    dm = Stream.create("dm_cmd", (2, 3, 4), np.uint16)
    cam.set_keyword("EXPTIME", 0.001, "exposure [s]")
    cam.set_keyword("mode", "fast")
    cam.set_keyword("toolongname", 1)  # not a FITS key: skipped by record
    created.set()
    _wait_for_readers([cam, dm])
    fc = np.empty((16, 16), np.float32)
    fd = np.empty((2, 3, 4), np.uint16)
    next_t = time.perf_counter()
    k = 0
    overtime = time.monotonic() + 5.0
    while k < N_WRITTEN or (cam.reader_pids() and time.monotonic() < overtime):
        k += 1
        written.value = k
        fc.fill(k)
        cam.write(fc, cnt1=1000 + k)
        fd.fill(k)
        dm.write(fd, atime_ns=time.time_ns() - 50_000, cnt1=2 * k)
        next_t += PERIOD_S
        while time.perf_counter() < next_t:
            pass
    cam.close()
    dm.close()


def test_record_two_streams_from_a_writer_process(shm_dir, tmp_path):
    ctx = mp.get_context("fork")
    created = ctx.Event()
    written = ctx.Value("l", 0)
    p = ctx.Process(target=_writer_process, args=(shm_dir, created, written))
    p.start()
    try:
        assert created.wait(10)
        out = tmp_path / "tlm.fits"
        t0 = time.time()
        summary = record(["camA", "dm_cmd"], N_RECORDED, out, timeout_s=5.0)
        t1 = time.time()
    finally:
        p.join(10)
        if p.is_alive():
            p.kill()
    assert p.exitcode == 0

    assert summary["path"] == str(out) and summary["frames"] == N_RECORDED
    assert set(summary["streams"]) == {"camA", "dm_cmd"}
    assert summary["streams"]["camA"]["shape"] == (16, 16)
    assert summary["streams"]["camA"]["dtype"] == "float32"
    assert summary["streams"]["dm_cmd"]["shape"] == (2, 3, 4)
    assert summary["streams"]["dm_cmd"]["dtype"] == "uint16"
    assert os.path.getsize(out) % 2880 == 0

    hdus = read_fits(out)
    assert [h[0] for h in hdus] == [None, "CAMA", "CAMA_T", "DM_CMD", "DM_CMD_T"]
    _, prim_data, prim = hdus[0]
    assert prim_data is None
    assert prim["NFRAMES"] == N_RECORDED and prim["NSTREAMS"] == 2
    assert (prim["STREAM0"], prim["STREAM1"]) == ("camA", "dm_cmd")
    date = datetime.fromisoformat(prim["DATE"] + "+00:00").timestamp()
    assert t0 - 1 <= date <= t1 + 1
    assert prim["DATE-BEG"] <= prim["DATE-END"] <= prim["DATE"]

    for name, ext, shape, dtype in (("camA", "CAMA", (16, 16), np.float32),
                                    ("dm_cmd", "DM_CMD", (2, 3, 4), np.uint16)):
        (_, cube, h), (_, tab, th) = [x for x in hdus if x[0] in (ext, ext + "_T")]
        info = summary["streams"][name]
        assert h["STREAM"] == name and th["STREAM"] == name
        assert h["MISSED"] == info["missed"] and h["METARACE"] == info["meta_races"]
        assert [th[f"COL{i}"] for i in range(4)] == list(COLUMNS)
        assert cube.shape == (N_RECORDED,) + shape and cube.dtype == dtype
        assert tab.shape == (N_RECORDED, 4) and tab.dtype == np.int64
        cnt0, cnt1, atime, wtime = tab.T
        # untorn frames that match their own cnt0
        flat = cube.reshape(N_RECORDED, -1).astype(np.int64)
        assert (flat == cnt0[:, None]).all(), f"{name}: a frame does not match its cnt0"
        assert 1 <= cnt0[0] and cnt0[-1] <= written.value
        gaps = np.diff(cnt0)
        assert (gaps >= 1).all()
        assert gaps.sum() - (N_RECORDED - 1) == info["missed"]
        if info["missed"] == 0:
            np.testing.assert_array_equal(cnt0, np.arange(cnt0[0], cnt0[0] + N_RECORDED))
        assert (np.diff(wtime) >= 0).all() and (np.diff(atime) >= 0).all()
        assert (atime <= wtime).all()
        assert t0 - 1 <= wtime[0] / 1e9 and wtime[-1] / 1e9 <= t1 + 1
        if info["meta_races"] == 0:
            assert (np.diff(wtime) > 0).all()
    # camA has a circular buffer: its cnt1 and timestamps come from the frame's own record
    assert summary["streams"]["camA"]["meta_races"] == 0
    cam_t = hdus[2][1]
    np.testing.assert_array_equal(cam_t[:, 1], 1000 + cam_t[:, 0])
    dm_t = hdus[4][1]
    assert (dm_t[:, 1] >= 2 * dm_t[:, 0]).all()  # from the header: maybe a newer frame's
    assert (dm_t[:, 3] - dm_t[:, 2] >= 50_000).sum() >= N_RECORDED - summary["streams"]["dm_cmd"]["meta_races"]
    # the stream's keywords that FITS can hold
    cam_h = hdus[1][2]
    assert cam_h["EXPTIME"] == 0.001 and cam_h["MODE"] == "fast"
    assert "TOOLONGNAME" not in cam_h and cam_h["DTYPE"] == "float32"
    # the readers gave their semaphores back
    for name in ("camA", "dm_cmd"):
        with Stream.open(name) as s:
            assert s.reader_pids() == []


class _ThreadWriter:
    """Writes frames k = 1, 2, ... (value k) to streams at ~1 kHz until stopped."""

    def __init__(self, streams, n=None):
        self.streams = streams
        self.n = n
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        try:
            _wait_for_readers(self.streams, 5)
        except RuntimeError:
            return
        frames = [np.empty(s.shape, s.dtype) for s in self.streams]
        k = 0
        while not self.stop.is_set() and (self.n is None or k < self.n):
            k += 1
            for s, f in zip(self.streams, frames):
                f.fill(k)
                s.write(f)
            time.sleep(PERIOD_S)

    def close(self):
        self.stop.set()
        self.thread.join(5)


def test_record_complex_and_half_streams_from_a_writer_thread(shm_dir, tmp_path):
    cx = Stream.create("cx", (2, 2), np.complex64)
    half = Stream.create("half", (3,), np.float16)
    w = _ThreadWriter([cx, half], n=80)
    try:
        summary = record(["cx", "half"], 20, tmp_path / "t.fits", timeout_s=5.0)
    finally:
        w.close()
    hdus = {name: (data, h) for name, data, h in read_fits(tmp_path / "t.fits")}
    cube, h = hdus["CX"]
    assert cube.shape == (20, 2, 2, 2) and cube.dtype == np.float32 and h["DTYPE"] == "complex64"
    cnt0 = hdus["CX_T"][0][:, 0]
    np.testing.assert_array_equal(cube[..., 0], np.broadcast_to(cnt0[:, None, None], (20, 2, 2)))
    assert (cube[..., 1] == 0).all()
    cube, h = hdus["HALF"]
    assert cube.dtype == np.float32 and h["DTYPE"] == "float16"
    np.testing.assert_array_equal(cube, np.broadcast_to(hdus["HALF_T"][0][:, :1], (20, 3)))
    assert summary["streams"]["half"]["dtype"] == "float16"
    cx.close()
    half.close()


@pytest.mark.parametrize("cbsize", [0, 16])
def test_a_cnt1_past_int64_is_recorded_as_its_bits_not_an_error(shm_dir, tmp_path, cbsize):
    """Another program's cnt1 (or a header filled with 0xff) past 2^63 - 1 failed the
    recording ("unexpected OverflowError"): the int64 timing table holds its bits."""
    s = Stream.create("big", (2,), np.float32, cbsize=cbsize)
    stop = threading.Event()

    def write():
        _wait_for_readers([s], 5)
        k = 0
        while not stop.is_set():
            k += 1
            s.write(np.full(2, k, np.float32), cnt1=2 ** 64 - k)
            time.sleep(PERIOD_S)
    t = threading.Thread(target=write, daemon=True)
    t.start()
    try:
        record(["big"], 5, tmp_path / "b.fits", timeout_s=5.0)
    finally:
        stop.set()
        t.join(5)
    hdus = {name: data for name, data, _ in read_fits(tmp_path / "b.fits")}
    table = hdus["BIG_T"]
    k = table[:, 0]
    np.testing.assert_array_equal(table[:, 1], -k)                  # 2^64 - k as int64
    assert table[:, 1].view(np.uint64).tolist() == [2 ** 64 - int(x) for x in k]
    np.testing.assert_array_equal(hdus["BIG"][:, 0], k)
    s.destroy()


def test_missing_stream_raises_and_writes_nothing(shm_dir, tmp_path):
    s = Stream.create("exists", (4,), np.float32)
    out = tmp_path / "none.fits"
    with pytest.raises(TelemetryError, match="'nope'.*no such stream") as info:
        record(["exists", "nope"], 10, out)
    assert info.value.stream == "nope"
    assert os.listdir(tmp_path) == []
    assert s.reader_pids() == []  # the reader opened on 'exists' was closed
    s.close()


def test_timeout_raises_naming_the_stream_and_writes_nothing(shm_dir, tmp_path):
    live = Stream.create("live", (4, 4), np.int32)
    idle = Stream.create("idle", (4,), np.float64)
    w = _ThreadWriter([live])
    out = tmp_path / "none.fits"
    t0 = time.monotonic()
    try:
        with pytest.raises(TelemetryError, match="'idle'.*no new frame within 0.3 s") as info:
            record(["live", "idle"], 100_000, out, timeout_s=0.3)
    finally:
        w.close()
    assert info.value.stream == "idle"
    assert time.monotonic() - t0 < 3  # the live stream's thread stopped early too
    assert os.listdir(tmp_path) == []
    assert live.reader_pids() == [] and idle.reader_pids() == []
    live.close()
    idle.close()


@pytest.mark.parametrize("args, match", [
    (("camA", 10), "list of names"),
    (([], 10), "empty"),
    ((["a", "a"], 10), "duplicates"),
    ((["a"], 0), "positive"),
    ((["a"], 2.5), "positive"),
])
def test_bad_arguments(shm_dir, tmp_path, args, match):
    with pytest.raises(ValueError, match=match):
        record(*args, tmp_path / "x.fits")


def test_names_that_clash_or_do_not_fit_fits(shm_dir, tmp_path):
    for name in ("wfs", "WFS"):
        Stream.create(name, (2,), np.float32).close()
    with pytest.raises(TelemetryError, match="clash"):
        record(["wfs", "WFS"], 1, tmp_path / "x.fits")
    with pytest.raises(TelemetryError, match="cannot be stored"):
        record(["x" * 70], 1, tmp_path / "x.fits")
    assert os.listdir(tmp_path) == []


def test_missing_output_directory(shm_dir, tmp_path):
    Stream.create("s", (2,), np.float32).close()
    with pytest.raises(FileNotFoundError):
        record(["s"], 1, tmp_path / "no" / "x.fits")


def test_frames_the_recorder_fell_behind_on_come_back_from_the_circular_buffer(shm_dir,
                                                                               tmp_path):
    # bursts of 20 frames written back to back by a thread of this process: the recorder
    # (another thread, same GIL) falls behind on nearly every burst, by far less than the
    # 256 frames of the circular buffer
    with_cb = Stream.create("with_cb", (8,), np.float32, cbsize=256)
    without = Stream.create("without_cb", (8,), np.float32)
    streams = [with_cb, without]
    stop = threading.Event()

    def bursts():
        _wait_for_readers(streams, 5)
        f = np.empty(8, np.float32)
        k = 0
        while not stop.is_set() and k < 4000:
            for _ in range(20):
                k += 1
                f.fill(k)
                for s in streams:
                    s.write(f)
            time.sleep(0.005)

    t = threading.Thread(target=bursts, daemon=True)
    t.start()
    try:
        summary = record(["with_cb", "without_cb"], 400, tmp_path / "t.fits", timeout_s=5)
    finally:
        stop.set()
        t.join(5)
    hdus = {name: (data, h) for name, data, h in read_fits(tmp_path / "t.fits")}
    got, lost = summary["streams"]["with_cb"], summary["streams"]["without_cb"]
    assert lost["missed"] > 0 and lost["recovered"] == 0      # it did fall behind
    assert got["missed"] == 0 and got["recovered"] > 0
    cube, h = hdus["WITH_CB"]
    cnt0 = hdus["WITH_CB_T"][0][:, 0]
    np.testing.assert_array_equal(cnt0, np.arange(cnt0[0], cnt0[0] + 400))
    assert (cube == cnt0[:, None]).all(), "a recovered frame is not the frame of its cnt0"
    assert h["CBRECOV"] == got["recovered"] and h["MISSED"] == 0
    assert hdus["WITHOUT_CB"][1]["CBRECOV"] == 0
    for s in streams:
        s.destroy()


@pytest.mark.parametrize("cbsize", [0, 64])
def test_a_stream_re_created_while_recorded_is_counted_and_its_lost_frames_too(
        shm_dir, tmp_path, cbsize):
    """The recording joined the two streams' frames (cnt0 204, 205, then 19) with
    MISSED 0 and nothing in the header saying so."""
    s = Stream.create("re", (4,), np.float32, cbsize=cbsize)
    stop = threading.Event()

    def writer():
        nonlocal s
        _wait_for_readers([s], 5)
        f = np.zeros(4, np.float32)
        for k in range(30):
            s.write(f)
            time.sleep(0.005)
        s.destroy()                                   # the writer restarts...
        s = Stream.create("re", (4,), np.float32, cbsize=cbsize)
        for k in range(5):                            # ...and writes 5 frames at once
            s.write(f)
        while not stop.is_set():
            s.write(f)
            time.sleep(0.005)

    t = threading.Thread(target=writer, daemon=True)
    t.start()
    try:
        summary = record(["re"], 60, tmp_path / "r.fits", timeout_s=5)
    finally:
        stop.set()
        t.join(5)
        s.destroy()
    got = summary["streams"]["re"]
    assert got["recreated"] == 1
    hdus = {name: (data, h) for name, data, h in read_fits(tmp_path / "r.fits")}
    cnt0 = hdus["RE_T"][0][:, 0].astype(np.int64)
    k = int(np.flatnonzero(np.diff(cnt0) <= 0)[0]) + 1       # first frame of the new stream
    assert got["missed"] >= cnt0[k] - 1                       # the new one's earlier frames
    if cbsize:                                                # taken from its buffer
        assert cnt0[k] == 1
    assert hdus["RE"][1]["RECREATE"] == 1 and hdus["RE"][1]["MISSED"] == got["missed"]
