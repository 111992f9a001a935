"""Bad input gives a clear error naming the stream and the problem."""

import os
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from streams import layout as L
from streams import (Reader, Stream, StreamError, StreamFormatError, StreamNotFound,
                     StreamShapeError, TooManyReaders)


def test_missing_file(shm_dir):
    with pytest.raises(StreamNotFound, match="stream 'nope': no stream file .*nope.im.shm"):
        Stream.open("nope")
    with pytest.raises(FileNotFoundError):   # also a FileNotFoundError, like pyMilk
        Reader("nope")


def _corrupt(path, offset, data):
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(data)


def test_wrong_version_string(shm_dir):
    s = Stream.create("ver", (4,), np.float32)
    _corrupt(s.path, 0, b"1.99\0")
    with pytest.raises(StreamFormatError, match=r"stream 'ver': version string b'1.99'"):
        Stream.open("ver")
    s.destroy()


def test_size_does_not_match_header(shm_dir):
    s = Stream.create("size", (4, 4), np.float32)
    with open(s.path, "r+b") as f:
        f.truncate(os.path.getsize(s.path) - 8)
    with pytest.raises(StreamFormatError, match="stream 'size': .* bytes but its header implies"):
        Stream.open("size")
    s.destroy()


def test_file_shorter_than_header(shm_dir):
    path = os.path.join(shm_dir, "short.im.shm")
    Path(path).write_bytes(b"2.00")
    with pytest.raises(StreamFormatError, match="shorter than the 384-byte header"):
        Stream.open("short")


def test_unsupported_datatype_in_file(shm_dir):
    s = Stream.create("dt", (4,), np.float32)
    _corrupt(s.path, 136, bytes([42]))
    with pytest.raises(StreamFormatError, match="stream 'dt': .*unsupported datatype code 42"):
        Stream.open("dt")
    s.destroy()


def test_inconsistent_nelement(shm_dir):
    s = Stream.create("nel", (4,), np.float32)
    _corrupt(s.path, 128, struct.pack("<Q", 5))
    with pytest.raises(StreamFormatError, match="nelement 5 does not match"):
        Stream.open("nel")
    s.destroy()


def test_bad_naxis(shm_dir):
    s = Stream.create("nax", (4,), np.float32)
    _corrupt(s.path, 112, bytes([4]))
    with pytest.raises(StreamFormatError, match="naxis is 4"):
        Stream.open("nax")
    s.destroy()


@pytest.mark.parametrize("shape, dtype, match", [
    ((2, 2), np.bool_, "unsupported datatype bool"),
    ((2, 2), object, "unsupported datatype object"),
    ((2, 2, 2, 2), np.float32, "1 to 3 axes"),
    ((0, 4), np.float32, "at least one element"),
])
def test_bad_create_arguments(shm_dir, shape, dtype, match):
    with pytest.raises(StreamShapeError, match=f"stream 'bad': .*{match}"):
        Stream.create("bad", shape, dtype)
    assert not os.listdir(shm_dir)  # nothing half-made left behind


def test_shape_or_dtype_mismatch_on_write(shm_dir):
    s = Stream.create("w", (4, 4), np.float32)
    with pytest.raises(StreamShapeError, match=r"stream 'w': frame shape \(4, 5\) does not match"):
        s.write(np.zeros((4, 5), np.float32))
    with pytest.raises(StreamShapeError, match="frame dtype float64 does not match .* float32"):
        s.write(np.zeros((4, 4)))
    assert s.cnt0 == 0  # nothing was published
    s.destroy()


def test_eleventh_reader_refused(shm_dir):
    s = Stream.create("many", (1,), np.uint8)
    readers = [Reader(s) for _ in range(10)]
    assert sorted(r.index for r in readers) == list(range(10))
    with pytest.raises(TooManyReaders, match="stream 'many': all 10 semaphores are claimed"):
        Reader(s)
    readers[4].close()
    r = Reader(s)   # a released slot is reusable
    assert r.index == 4
    for x in readers + [r]:
        x.close()
    s.destroy()


def test_slot_of_a_dead_process_is_reclaimed(shm_dir):
    s = Stream.create("dead", (1,), np.uint8)
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    os.waitpid(pid, 0)
    s.sem_read_pid[:] = pid     # every slot held by a process that no longer exists
    r = Reader(s, preferred=2)
    assert r.index == 2
    r.close()
    s.destroy()


def test_invalid_stream_name(shm_dir):
    with pytest.raises(ValueError, match="invalid stream name"):
        Stream.create("a/b", (1,), np.uint8)


def test_sizes_whose_product_overflows_are_a_format_error(shm_dir):
    """naxis 3 of 2^31 each with nelement 0: np.prod wraps to 0 and every size check
    passed; then numpy refused the array with an error that was not a StreamError."""
    s = Stream.create("wrap", (4,), np.float32)
    _corrupt(s.path, 112, bytes([3]))
    _corrupt(s.path, 116, struct.pack("<3I", 2 ** 31, 2 ** 31, 2 ** 31))
    _corrupt(s.path, 128, struct.pack("<Q", 0))
    _corrupt(s.path, 312, struct.pack("<Q", 0))
    with pytest.raises(StreamFormatError, match="stream 'wrap': bad header .*more than a "
                                                "stream may hold"):
        Stream.open("wrap")
    s.destroy()


def _sem_record(s, i):
    return s.layout.semaphores + i * 32


@pytest.mark.parametrize("i, record, words", [
    (3, struct.pack("<Qi", 0, 0x41414141), "semaphore 3 is not a POSIX semaphore"),
    (10, struct.pack("<Qi", 0, -1), "semlog is not a POSIX semaphore"),
    (0, struct.pack("<Qi", 2 ** 31 - 1, 128), "semaphore 0 holds 2147483647 posts"),
])
def test_a_semaphore_that_would_abort_or_stall_a_reader_is_refused(shm_dir, i, record, words):
    """Garbage in a sem_t made glibc abort the process that waited on it (the daemon
    itself, recording that stream); a legal but huge value made a reader drain 2^31
    stale posts, minutes at 100% CPU."""
    s = Stream.create("sem", (4,), np.float32)
    _corrupt(s.path, _sem_record(s, i), record)
    with pytest.raises(StreamFormatError, match=f"stream 'sem': .*{words}"):
        Stream.open("sem")
    with pytest.raises(StreamFormatError, match=words):
        Reader("sem")
    s.destroy()


def test_a_drain_is_bounded(shm_dir):
    s = Stream.create("drain", (4,), np.float32)
    for _ in range(5):
        s.write(np.zeros(4, np.float32))     # posts each semaphore up to the ceiling
    v0 = s.sems.value(0)
    assert v0 >= 5
    assert s.sems.drain(0, limit=3) == 3 and s.sems.value(0) == v0 - 3
    assert s.sems.drain(0) == v0 - 3 and s.sems.value(0) == 0
    s.destroy()


def test_a_keyword_of_unknown_type_is_shown_not_fatal(shm_dir):
    s = Stream.create("kw", (4,), np.float32)
    s.set_keyword("GAIN", 1.5)
    rec_type = L.KEYWORD_DTYPE.fields["type"][1]
    _corrupt(s.path, s.layout.keywords + rec_type, b"\xff")
    t = Stream.open("kw")
    (rec,) = t.keyword_records()
    assert rec["name"] == "GAIN" and rec["type"] == "\ufffd" and rec["value"] is None
    t.close()
    s.destroy()


def test_a_re_created_stream_with_every_semaphore_taken_is_read_by_polling(shm_dir):
    """A re-created camera stream whose semaphores were all claimed (many viewers on
    MagAO-X's camwfs) crashed the reconstructor with TooManyReaders."""
    s = Stream.create("cam", (4,), np.float32)
    r = Reader("cam")
    s.write(np.ones(4, np.float32))
    assert r.wait(1.0) == 1
    s.destroy()
    s2 = Stream.create("cam", (4,), np.float32)
    s2.sem_read_pid[:] = 1                  # every semaphore held by a live process
    s2.write(np.full(4, 2, np.float32))
    assert r.wait(2.0) == 1 and r.reopened == 1
    assert r.index == -1 and "all 10 semaphores are claimed" in r.problem
    np.testing.assert_array_equal(r.stream.data, 2)
    s2.write(np.full(4, 3, np.float32))
    assert r.wait(1.0) == 2 and r.problem is not None
    s2.sem_read_pid[4] = -1                 # one frees up: claimed within a poll slice
    time.sleep(0.15)
    s2.write(np.full(4, 4, np.float32))
    assert r.wait(1.0) == 3
    s2.write(np.full(4, 5, np.float32))
    assert r.wait(1.0) == 4
    assert r.index == 4 and r.problem is None
    r.close()
    s2.destroy()


def test_a_directory_in_the_way_of_a_new_stream_is_a_stream_error(shm_dir):
    os.mkdir(os.path.join(shm_dir, "dirty.im.shm"))
    with pytest.raises(StreamError, match="stream 'dirty': cannot create .*dirty.im.shm: Is a "
                                          "directory"):
        Stream.create("dirty", (4,), np.float32)
    assert sorted(os.listdir(shm_dir)) == ["dirty.im.shm"]    # no temporary file left
    os.rmdir(os.path.join(shm_dir, "dirty.im.shm"))


def test_an_interrupt_just_after_the_file_is_made_leaves_no_file(shm_dir, monkeypatch):
    """A process stopped while starting (SIGTERM raises in its handler) can be hit right
    after the temporary file is opened: the file stayed, under a name with its PID."""
    real_open = os.open

    class Stopped(BaseException):      # as rtc.worker.StoppedWhileStarting
        pass

    def open_then_interrupted(path, *a, **k):
        fd = real_open(path, *a, **k)
        if str(path).endswith(".tmp"):
            os.close(fd)
            raise Stopped
        return fd
    monkeypatch.setattr(os, "open", open_then_interrupted)
    with pytest.raises(Stopped):
        Stream.create("halfway", (4,), np.float32)
    monkeypatch.undo()
    assert os.listdir(shm_dir) == []


def test_leftover_temporaries_are_found_by_pid(shm_dir):
    from streams.stream import leftover_temporaries, stream_path, temporary_path
    path = stream_path("dm00disp10")
    for pid in (4242, 77):
        open(temporary_path(path, pid), "w").close()
    open(os.path.join(shm_dir, ".dm00disp10.im.shm.x1.tmp"), "w").close()    # not a PID
    open(os.path.join(shm_dir, ".dm00disp1.im.shm.5.tmp"), "w").close()      # another stream
    found = leftover_temporaries("dm00disp10")
    assert sorted(found) == [77, 4242]
    assert found[4242] == temporary_path(path, 4242)
    assert leftover_temporaries("absent") == {}


def test_a_read_only_open_inspects_without_touching(shm_dir):
    s = Stream.create("ro", (4,), np.float32)
    s.set_keyword("GAIN", 2)
    s.write(np.ones(4, np.float32))
    os.chmod(s.path, 0o444)
    t = Stream.open("ro", readonly=True)
    assert t.cnt0 == 1 and t.keywords == {"GAIN": 2} and not t.data.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        t.write(np.zeros(4, np.float32))
    with pytest.raises(StreamError, match="opened read-only"):
        Reader(t)
    np.testing.assert_array_equal(s.data, 1)
    t.close()
    s.destroy()


def test_a_frame_copied_after_a_wait_is_not_returned_again(shm_dir):
    """A reconstructor that waits, then copies for itself, processed a frame written
    during that gap twice (the controller saw each such camera frame twice)."""
    s = Stream.create("gap", (4,), np.float32)
    r = Reader("gap")
    s.write(np.ones(4, np.float32))
    assert r.wait(1.0) == 1
    s.write(np.full(4, 2, np.float32))          # arrives between the wait and the copy
    _, c = r.stream.copy_frame()
    r.copied(c)
    assert c == 2 and r.missed == 1
    from streams import StreamTimeout
    with pytest.raises(StreamTimeout):
        r.wait(0.2)                             # frame 2 was had already
    r.close()
    s.destroy()


def test_a_labelled_copy_carries_the_copied_frames_own_cnt1_and_time(tmp_path):
    """cnt1 and atime read after copy_frame could belong to a frame written in between:
    the controller then took frame N's modes for N+1 and dropped the real N+1 as a
    duplicate (10 in 19,226 frames of a free-running bench)."""
    import threading
    s = Stream.create("labels", (64,), np.int64, directory=tmp_path)
    r = Stream.open("labels", directory=tmp_path)
    stop = threading.Event()

    def writer():
        k = 0
        while not stop.is_set():
            k += 1
            s.write(np.full(64, k, np.int64), atime_ns=k * 1000, cnt1=k)

    t = threading.Thread(target=writer)
    t.start()
    try:
        bad = 0
        for _ in range(20000):
            frame, _, cnt1, atime = r.copy_frame_labelled()
            bad += not (frame[0] == cnt1 and atime == cnt1 * 1000 and (frame == cnt1).all())
        assert bad == 0
    finally:
        stop.set()
        t.join()
        r.close()
        s.destroy()


def test_what_other_writers_leave_in_a_header_is_not_taken_for_an_overwrite(shm_dir):
    """Other programs' streams: size entries past naxis set to 1 were reported every
    second as "overwritten by another program"; a header inode left at 0 (or a copied
    file) made a reader re-open the stream on every wait and hand out the same frame
    again; a semWritePID entry other than the first, changed by another program, was
    never set back."""
    s = Stream.create("foreign", (4, 4), np.float32)
    path = s.path
    s.close()
    _corrupt(path, 116 + 8, struct.pack("<I", 1))     # size[2] (uint32[3] at 116)
    _corrupt(path, 232, struct.pack("<Q", 0))          # inode
    w = Stream.open("foreign")
    assert tuple(int(x) for x in w.header["size"]) == (4, 4, 1)
    assert w.header_problem() is None and not w.is_stale()
    r = Reader("foreign")
    w.write(np.full((4, 4), 1.0, np.float32))
    c, frame = r.wait(timeout=2), r.stream.data.copy()
    assert c == 1 and frame[0, 0] == 1.0
    with pytest.raises(TimeoutError):                  # no new frame: none handed out
        r.wait(timeout=0.3)
    assert r.reopened == 0
    w.sem_write_pid[5] = 12345
    w.write(np.zeros((4, 4), np.float32))
    assert (w.sem_write_pid == os.getpid()).all()
    os.unlink(path)                                     # now it is stale
    assert w.is_stale()
    r.close()
    w.close()
