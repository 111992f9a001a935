"""Writer and reader in separate processes: no frame lost or torn; re-creation."""

import multiprocessing as mp
import os
import time

import numpy as np
import pytest

from streams import Reader, Stream

N_FRAMES = 10_000
SHAPE = (32, 32)


def _writer(directory, n, cbsize, period_s, ready):
    os.environ["MILK_SHM_DIR"] = directory
    w = Stream.create("ipc", SHAPE, np.uint32, cbsize=cbsize)
    ready.wait(10)
    frame = np.empty(SHAPE, np.uint32)
    next_t = time.perf_counter()
    for k in range(1, n + 1):
        frame.fill(k)            # every element carries the frame number: a torn frame shows
        w.write(frame)
        next_t += period_s
        while time.perf_counter() < next_t:
            pass
    w.close()


def _start_writer(directory, n, cbsize, period_s):
    ctx = mp.get_context("fork")
    ready = ctx.Event()
    p = ctx.Process(target=_writer, args=(directory, n, cbsize, period_s, ready))
    p.start()
    reader = Reader.wait_for("ipc", timeout=10)
    ready.set()
    return p, reader


def test_10000_frames_none_lost_none_torn_via_circular_buffer(shm_dir):
    """The reader recovers any frame it slept through from the circular buffer."""
    p, r = _start_writer(shm_dir, N_FRAMES, cbsize=4096, period_s=50e-6)
    s = r.stream
    got = np.zeros(N_FRAMES + 1, bool)
    torn = 0
    buf = np.empty(SHAPE, np.uint32)
    try:
        last = 0
        while last < N_FRAMES:
            c = r.wait(timeout=10)
            for k in range(last + 1, c + 1):
                frame = s.copy_cb_frame(k, buf)
                assert frame is not None, f"frame {k} overwritten before it was read"
                if not np.all(frame == k):
                    torn += 1
                got[k] = True
            last = c
    finally:
        p.join(30)
        r.close()
        Stream.open("ipc").destroy()
    assert p.exitcode == 0
    assert torn == 0
    assert got[1:].all(), f"{(~got[1:]).sum()} frames lost"


def test_live_frame_reads_are_never_torn_and_misses_are_counted(shm_dir):
    """Without a circular buffer every read is whole; received + missed = written."""
    p, r = _start_writer(shm_dir, N_FRAMES, cbsize=0, period_s=0.0)  # as fast as it can
    received = torn = 0
    buf = np.empty(SHAPE, np.uint32)
    try:
        while True:
            try:
                frame = r.read(timeout=2, out=buf)
            except TimeoutError:
                break
            received += 1
            if not np.all(frame == frame.flat[0]):
                torn += 1
            if r.last_cnt0 == N_FRAMES:
                break
    finally:
        p.join(30)
        r.close()
        Stream.open("ipc").destroy()
    assert p.exitcode == 0
    assert torn == 0
    assert r.last_cnt0 == N_FRAMES
    assert received + r.missed_total == N_FRAMES


def _recreate(directory, delay_s):
    os.environ["MILK_SHM_DIR"] = directory
    time.sleep(delay_s)
    w = Stream.create("re", (4,), np.float32)   # replaces the file: new inode
    for _ in range(50):
        w.write(np.full(4, 7.0, np.float32))
        time.sleep(0.01)
    w.close()


def test_reader_follows_a_recreated_stream(shm_dir):
    old = Stream.create("re", (4,), np.float32)
    old.write(np.zeros(4, np.float32))
    r = Reader("re")
    old_inode = r.stream.inode
    ctx = mp.get_context("fork")
    p = ctx.Process(target=_recreate, args=(shm_dir, 0.3))
    p.start()
    try:
        c = r.wait(timeout=5)   # blocks on the old stream, notices the new inode
        assert r.reopened == 1
        assert r.stream.inode != old_inode
        assert r.data.tolist() == [7.0] * 4
        assert c >= 1
        assert os.getpid() in r.stream.sem_read_pid
    finally:
        p.join(10)
        r.close()
        old.close()
        Stream.open("re").destroy()


def test_wait_for_a_stream_that_does_not_exist_yet(shm_dir):
    ctx = mp.get_context("fork")
    p = ctx.Process(target=_recreate, args=(shm_dir, 0.2))
    p.start()
    try:
        t0 = time.monotonic()
        r = Reader.wait_for("re", timeout=5)
        assert time.monotonic() - t0 >= 0.1
        assert r.wait(timeout=5) >= 1
        r.close()
    finally:
        p.join(10)
        Stream.open("re").destroy()
    with pytest.raises(TimeoutError, match="did not appear"):
        Reader.wait_for("never", timeout=0.1)
