"""The file layout matches the ImageStreamIO 2.00 test vectors byte by byte."""

import os
import struct
from pathlib import Path

import numpy as np

from streams import Stream, compute_layout
from streams import layout as L


def test_test_vector_120x120_float():
    lay = compute_layout((120, 120), np.float32, nbkw=50, nsem=10, cbsize=0)
    assert lay.data == 384
    assert lay.keywords == 57984
    assert lay.semaphores == 64384
    assert lay.semlog == 64704
    assert lay.sem_read_pid == 64736
    assert lay.sem_write_pid == 64776
    assert lay.semctrl == 64816
    assert lay.semstatus == 64856
    assert lay.proctrace == 64896
    assert lay.file_size == 65536


def test_test_vector_circular_buffer():
    lay = compute_layout((120, 120), np.float32, nbkw=50, nsem=10, cbsize=4)
    assert lay.cb_records == 65536
    assert lay.cb_frames == 65728
    assert lay.file_size == 296128


def test_blocks_are_aligned_not_the_arrays_inside_them():
    """Each block's start is rounded up to 8, not each array: semWritePID follows
    semReadPID directly, semstatus semctrl, the buffer frames their records, and the
    file ends where the last block does. With an odd sem or an odd-sized buffer frame
    the layout was 4-8 bytes off, and a spec-exact file was refused as the wrong size."""
    lay = compute_layout((3, 3), np.uint8, nbkw=50, nsem=3, cbsize=1)
    assert lay.data == 384 and lay.keywords == 400             # 384 + 9, rounded up
    assert lay.semaphores == 6800 and lay.semlog == 6896
    assert lay.sem_read_pid == 6928 and lay.sem_write_pid == 6928 + 12
    assert lay.semctrl == 6952 and lay.semstatus == 6952 + 12   # 6952 = 6940 rounded up
    assert lay.proctrace == 6976                                # 6976 = 6964 rounded up
    assert lay.cb_records == 6976 + 640 and lay.cb_frames == 7616 + 48
    assert lay.file_size == 7664 + 9                            # no padding at the end
    ten = compute_layout((3, 3), np.uint8, nbkw=50, nsem=10, cbsize=1)
    assert (ten.sem_write_pid - ten.sem_read_pid, ten.file_size) == (40, 8009)


def test_test_vector_cube():
    lay = compute_layout((5, 120, 120), np.float32, nbkw=50, nsem=10, cbsize=0)
    assert lay.keywords == 288384
    assert lay.semaphores == 294784
    assert lay.file_size == 295936


def test_header_field_offsets_match_the_table():
    expected = {
        "version": 0, "name": 32, "naxis": 112, "size": 116, "nelement": 128, "datatype": 136,
        "imagetype": 144, "creationtime": 152, "lastaccesstime": 168, "atime": 184,
        "writetime": 200, "creatorPID": 216, "ownerPID": 220, "shared": 224, "inode": 232,
        "location": 240, "status": 241, "flag": 248, "logflag": 256, "sem": 258,
        "NBproctrace": 260, "cnt0": 264, "cnt1": 272, "cnt2": 280, "write": 288, "NBkw": 290,
        "CBsize": 292, "CBindex": 296, "CBcycle": 304, "imdatamemsize": 312,
        "cudaMemHandle": 320,
    }
    for field, off in expected.items():
        assert L.HEADER_DTYPE.fields[field][1] == off, field
    assert L.HEADER_DTYPE.itemsize == 384


def test_created_file_bytes(shm_dir):
    """Read the raw file with struct, independently of the numpy header type."""
    s = Stream.create("vec", (120, 120), np.float32, cbsize=4)
    try:
        raw = Path(s.path).read_bytes()
        assert len(raw) == 296128 == os.path.getsize(s.path)
        assert raw[:32] == b"2.00".ljust(32, b"\0")
        assert raw[32:112].rstrip(b"\0") == b"vec"
        assert raw[112] == 2                                   # naxis
        assert struct.unpack_from("<3I", raw, 116) == (120, 120, 0)
        assert struct.unpack_from("<Q", raw, 128)[0] == 14400  # nelement
        assert raw[136] == 9                                   # FLOAT
        assert struct.unpack_from("<Q", raw, 144)[0] & L.CIRCULAR_BUFFER
        assert struct.unpack_from("<i", raw, 216)[0] == os.getpid()
        assert raw[224] == 1                                   # shared
        assert struct.unpack_from("<Q", raw, 232)[0] == os.stat(s.path).st_ino
        assert struct.unpack_from("<b", raw, 240)[0] == -1     # location CPU
        assert struct.unpack_from("<HH", raw, 258) == (10, 10)  # sem, NBproctrace
        assert struct.unpack_from("<H", raw, 290)[0] == 50      # NBkw
        assert struct.unpack_from("<I", raw, 292)[0] == 4       # CBsize
        assert struct.unpack_from("<Q", raw, 312)[0] == 57600   # imdatamemsize
        assert struct.unpack_from("<10i", raw, 64736) == (-1,) * 10  # semReadPID
        assert struct.unpack_from("<10i", raw, 64776) == (-1,) * 10  # semWritePID
        assert raw[57984 + 16:57984 + 17] == b"N"              # keyword slot unused
        s.write(np.full((120, 120), 2.5, np.float32))
        raw = Path(s.path).read_bytes()
        assert struct.unpack_from("<Q", raw, 264)[0] == 1       # cnt0
        assert raw[288] == 0                                    # write flag cleared
        assert np.frombuffer(raw, "<f4", 14400, 384).tolist() == [2.5] * 14400
        # the reference writes the first frame to slot (CBindex + 1) % CBsize = 1
        assert struct.unpack_from("<Q", raw, 65536 + 48)[0] == 1  # CB record 1: cnt0
        assert np.frombuffer(raw, "<f4", 14400, 65728 + 57600)[0] == 2.5
        assert struct.unpack_from("<I", raw, 296)[0] == 1         # CBindex
    finally:
        s.destroy()


def test_default_permissions_0660_and_configurable(shm_dir):
    a = Stream.create("perm_a", (4,), np.uint8)
    b = Stream.create("perm_b", (4,), np.uint8, mode=0o666)
    try:
        assert os.stat(a.path).st_mode & 0o777 == 0o660
        assert os.stat(b.path).st_mode & 0o777 == 0o666
    finally:
        a.destroy()
        b.destroy()


def test_directory_resolved_at_call_time(shm_dir, monkeypatch, tmp_path):
    from streams import shm_dir as resolve
    assert str(resolve()) == shm_dir
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path / "does-not-exist"))
    assert str(resolve()) in ("/milk/shm", "/tmp")
