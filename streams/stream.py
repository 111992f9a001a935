"""ImageStreamIO 2.00 shared-memory streams: create, open, write, read.

A :class:`Stream` is one mapped ``<dir>/<NAME>.im.shm`` file. ``Stream.create``
makes a new stream (replacing an old one, which gives it a new inode);
``Stream.open`` maps an existing one. ``Stream.write`` publishes a frame in
the reference order; a :class:`Reader` claims one of the in-file semaphores
and waits for frames.

The stream directory is read at call time: ``$MILK_SHM_DIR`` when set and
existing, else ``/milk/shm`` when it exists, else ``/tmp``.
"""

from __future__ import annotations

import mmap
import os
import struct
import time
from pathlib import Path

import numpy as np

from . import layout as L
from .errors import StreamError, StreamFormatError, StreamNotFound, StreamShapeError
from .sem import SemaphoreSet, sem_init

SUFFIX = ".im.shm"
DEFAULT_MODE = 0o660


def shm_dir() -> Path:
    """The stream directory, resolved now (so tests can redirect it)."""
    env = os.environ.get("MILK_SHM_DIR")
    if env and os.path.isdir(env):
        return Path(env)
    if os.path.isdir("/milk/shm"):
        return Path("/milk/shm")
    return Path("/tmp")


def stream_path(name: str, directory=None) -> Path:
    """Path of stream ``name`` in ``directory`` (default :func:`shm_dir`)."""
    _check_name(name)
    return Path(directory or shm_dir()) / f"{name}{SUFFIX}"


def temporary_path(path: Path, pid: int) -> Path:
    """Where process ``pid`` builds the stream file ``path`` before renaming it into
    place (:meth:`Stream.create`); a process killed in between leaves it."""
    return path.with_name(f".{path.name}.{pid}.tmp")


def leftover_temporaries(name: str, directory=None) -> dict:
    """``{pid: path}`` of the half-built files of stream ``name`` (see
    :func:`temporary_path`) in ``directory``: a creator killed before its rename."""
    path = stream_path(name, directory)
    found = {}
    prefix, suffix = f".{path.name}.", ".tmp"
    try:
        entries = os.listdir(path.parent)
    except OSError:
        return found
    for entry in entries:
        middle = entry[len(prefix):-len(suffix)]
        if entry.startswith(prefix) and entry.endswith(suffix) and middle.isdigit():
            found[int(middle)] = path.parent / entry
    return found


def _check_name(name: str) -> None:
    if not name or "/" in name or len(name.encode()) >= 80:
        raise ValueError(f"invalid stream name {name!r}: 1..79 bytes, no '/'")


def _split_ns(ns: int):
    return divmod(int(ns), 1_000_000_000)


def counter_as_int64(count: int) -> int:
    """A stream's uint64 counter (cnt0, cnt1, CBcycle) as the int64 of the same bits,
    for int64 arrays: values past 2^63 - 1, which no real count reaches but another
    program's cnt1 or a header filled with 0xff does, read negative
    (``numpy.int64(x).view(numpy.uint64)`` gives them back) instead of raising
    OverflowError where they are stored."""
    return count - (1 << 64) if count >= 1 << 63 else count


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` runs; a zombie (exited, not yet reaped, as the orphans
    of a killed parent can stay where nothing reaps them) does not."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True



def check_semaphores(raw: bytes) -> str | None:
    """What is wrong with the ``sem_t`` records of a stream file (its semaphores, then
    its semlog), or None. glibc's process-shared semaphore (x86-64 and aarch64): a
    64-bit word whose low half is the value (at most SEM_VALUE_MAX), then an int
    ``private``: 128 for a process-shared one (what ``sem_init(ptr, 1, 0)`` writes,
    checked with glibc 2.36), 0 for a process-private one, accepted too (an area never
    initialised also reads 0, and its futex calls still work). Garbage there makes
    the futex calls fail, and glibc aborts the process; a value near SEM_VALUE_MAX
    makes a reader's drain of stale posts take minutes."""
    n = len(raw) // L.SEM_T_SIZE
    for i in range(n):
        data, private = struct.unpack_from("<Qi", raw, i * L.SEM_T_SIZE)
        value = data & 0xFFFFFFFF
        which = "semlog" if i == n - 1 else f"semaphore {i}"
        if private not in (0, 128):
            return f"{which} is not a POSIX semaphore (its futex flag is {private})"
        if value > MAX_SEM_VALUE:
            return (f"{which} holds {value} posts (a writer leaves at most "
                    f"{L.SEM_POST_CEILING}; this library accepts up to {MAX_SEM_VALUE})")
    return None


MAX_SEM_VALUE = 1 << 20
"""Posts a stream's semaphore may hold when it is opened: writers stop posting at
SEM_POST_CEILING, so more is a corrupt file (draining 2^31 stale posts takes minutes)."""


class Stream:
    """One mapped ImageStreamIO stream.

    Use :meth:`create` or :meth:`open` rather than the constructor. The
    ``data`` attribute is a zero-copy numpy view of the live frame (C order,
    numpy shape slowest axis first, i.e. ``(size[1], size[0])`` for 2-D).
    """

    def __init__(self, path: Path, fd: int, mm: mmap.mmap, lay: L.Layout, name: str):
        self.path = Path(path)
        self.name = name
        self.layout = lay
        self._fd = fd
        self._mm = mm
        buf = np.frombuffer(mm, dtype=np.uint8)
        self._buf = buf
        self._base = buf.ctypes.data
        self.header = np.ndarray((), dtype=L.HEADER_DTYPE, buffer=mm, offset=0)
        self.data = np.ndarray(lay.shape, dtype=lay.dtype, buffer=mm, offset=lay.data)
        self._cnt0 = np.ndarray((1,), np.uint64, buffer=mm, offset=L.OFF_CNT0)
        self._cnt1 = np.ndarray((1,), np.uint64, buffer=mm, offset=L.OFF_CNT1)
        self._write = np.ndarray((1,), np.uint8, buffer=mm, offset=L.OFF_WRITE)
        self._atime = np.ndarray((2,), np.int64, buffer=mm, offset=L.OFF_ATIME)
        self._writetime = np.ndarray((2,), np.int64, buffer=mm, offset=L.OFF_WRITETIME)
        self._cbindex = np.ndarray((1,), np.uint32, buffer=mm, offset=L.OFF_CBINDEX)
        self._cbcycle = np.ndarray((1,), np.uint64, buffer=mm, offset=L.OFF_CBCYCLE)
        self.sem_read_pid = np.ndarray((lay.nsem,), np.int32, buffer=mm, offset=lay.sem_read_pid)
        self.sem_write_pid = np.ndarray((lay.nsem,), np.int32, buffer=mm, offset=lay.sem_write_pid)
        self._kw = np.ndarray((lay.nbkw,), L.KEYWORD_DTYPE, buffer=mm, offset=lay.keywords)
        self.sems = SemaphoreSet(self._base + lay.semaphores, lay.nsem, L.SEM_T_SIZE)
        if lay.cbsize > 0:
            self.cb_data = np.ndarray((lay.cbsize,) + lay.shape, lay.dtype, buffer=mm,
                                      offset=lay.cb_frames)
            self.cb_records = np.ndarray((lay.cbsize,), L.CB_RECORD_DTYPE, buffer=mm,
                                         offset=lay.cb_records)
        else:
            self.cb_data = None
            self.cb_records = None
        st = os.fstat(fd)             # the file mapped, whatever the header's inode says
        self.inode, self._dev = int(st.st_ino), int(st.st_dev)
        self._pid = os.getpid()
        # semWritePID as a write leaves it: compared as bytes, 0.13 us a frame
        self._own_write_pids = np.full(lay.nsem, self._pid, np.int32).tobytes()
        self._closed = False
        self.readonly = False

    # ------------------------------------------------------------------ create/open
    @classmethod
    def create(cls, name: str, shape, dtype=np.float32, *, nbkw: int = L.DEFAULT_NBKW,
               nsem: int = L.DEFAULT_NSEM, cbsize: int = 0, mode: int = DEFAULT_MODE,
               directory=None, imagetype: int = 0) -> "Stream":
        """Create (or replace) stream ``name`` and return it mapped.

        The file is built under a temporary name and renamed into place, so a
        reader never maps a half-initialised stream; an existing stream of
        that name is replaced by a new file with a new inode.

        Parameters
        ----------
        name : str
            Stream name (the file is ``<dir>/<name>.im.shm``).
        shape : tuple of int
            Numpy shape of a frame, 1 to 3 axes, slowest first.
        dtype : numpy dtype
            One of the ImageStreamIO datatypes.
        nbkw, nsem, cbsize : int
            Keyword slots, semaphores (readers) and circular-buffer frames.
        mode : int
            File permission bits (default 0o660; the C library uses 0o666).
        directory : path, optional
            Stream directory (default :func:`shm_dir`).
        """
        path = stream_path(name, directory)
        try:
            lay = L.compute_layout(shape, dtype, nbkw=nbkw, nsem=nsem, cbsize=cbsize)
        except (TypeError, ValueError) as exc:
            raise StreamShapeError(name, str(exc)) from None
        tmp = temporary_path(path, os.getpid())
        fd = None
        try:
            # the open inside the clean-up: an exception raised by a signal handler just
            # after it (a process stopped while starting) must not leave the file behind
            try:
                fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, mode)
            except OSError as exc:
                raise StreamError(name, f"cannot create {tmp}: {exc.strerror}") from None
            os.fchmod(fd, mode)
            os.ftruncate(fd, lay.file_size)
            mm = mmap.mmap(fd, lay.file_size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
            inode = os.fstat(fd).st_ino
            cls._init_header(mm, name, lay, inode, imagetype)
            base = np.frombuffer(mm, dtype=np.uint8).ctypes.data
            for i in range(lay.nsem + 1):  # the stream's semaphores, then semlog
                sem_init(base + lay.semaphores + i * L.SEM_T_SIZE, 0)
            try:
                os.rename(tmp, path)
            except OSError as exc:   # a directory (or a mount point) in the way
                raise StreamError(name, f"cannot create {path}: {exc.strerror}") from None
        except BaseException:
            if fd is not None:
                os.close(fd)
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
        return cls(path, fd, mm, lay, name)

    @staticmethod
    def _init_header(mm, name: str, lay: L.Layout, inode: int, imagetype: int) -> None:
        hdr = np.ndarray((), dtype=L.HEADER_DTYPE, buffer=mm, offset=0)
        now = _split_ns(time.clock_gettime_ns(time.CLOCK_REALTIME))
        hdr["version"] = L.VERSION
        hdr["name"] = name.encode()
        hdr["naxis"] = lay.naxis
        hdr["size"] = lay.size
        hdr["nelement"] = lay.nelement
        hdr["datatype"] = L.datatype_code(lay.dtype)
        hdr["imagetype"] = imagetype | (L.CIRCULAR_BUFFER if lay.cbsize > 0 else 0)
        hdr["creationtime"] = now
        hdr["lastaccesstime"] = now
        hdr["creatorPID"] = os.getpid()
        hdr["ownerPID"] = os.getpid()
        hdr["shared"] = 1
        hdr["inode"] = inode
        hdr["location"] = -1
        hdr["sem"] = lay.nsem
        hdr["NBproctrace"] = lay.nbproctrace
        hdr["NBkw"] = lay.nbkw
        hdr["CBsize"] = lay.cbsize
        hdr["imdatamemsize"] = lay.frame_bytes
        kw = np.ndarray((lay.nbkw,), L.KEYWORD_DTYPE, buffer=mm, offset=lay.keywords)
        kw["type"] = b"N"
        for off in (lay.sem_read_pid, lay.sem_write_pid):
            np.ndarray((lay.nsem,), np.int32, buffer=mm, offset=off)[:] = -1

    @classmethod
    def open(cls, name: str, directory=None, readonly: bool = False) -> "Stream":
        """Map an existing stream, checking its version and size.

        ``readonly`` maps it for inspection only (listing, printing a header): a stream
        this user may read but not write opens, and nothing in it can be changed (its
        arrays are read-only; it cannot be written or read through a :class:`Reader`,
        which claims a semaphore).

        Raises
        ------
        StreamNotFound
            No such file.
        StreamFormatError
            Wrong version string, unsupported datatype, inconsistent header
            or a file size that does not match the header.
        """
        path = stream_path(name, directory)
        try:
            fd = os.open(path, os.O_RDONLY if readonly else os.O_RDWR)
        except FileNotFoundError:
            raise StreamNotFound(name, f"no stream file {path}") from None
        except OSError as exc:
            raise StreamError(name, f"cannot open {path}: {exc.strerror}") from None
        try:
            lay, mm = cls._map_checked(name, path, fd, readonly)
        except BaseException:
            os.close(fd)
            raise
        try:
            stream = cls(path, fd, mm, lay, name)
            stream.readonly = readonly
            return stream
        except (ValueError, TypeError, OverflowError) as exc:   # a header no check foresaw
            mm.close()
            os.close(fd)
            raise StreamFormatError(name, f"bad header in {path}: {exc}") from None

    @classmethod
    def wait_open(cls, name: str, timeout: float, directory=None, poll_s: float = 0.01) -> "Stream":
        """:meth:`open`, waiting up to ``timeout`` seconds for the stream to appear.

        Raises
        ------
        StreamTimeout
            It did not appear (or stayed malformed) in time.
        """
        from .errors import StreamTimeout
        deadline = time.monotonic() + timeout
        while True:
            try:
                return cls.open(name, directory)
            except (StreamNotFound, StreamFormatError) as exc:
                if time.monotonic() >= deadline:
                    what = ("did not appear" if isinstance(exc, StreamNotFound) else
                            "is there but not a valid stream")
                    raise StreamTimeout(name, f"stream {what} within {timeout:g} s "
                                              f"({exc.problem})") from None
            time.sleep(poll_s)

    @staticmethod
    def _map_checked(name: str, path: Path, fd: int, readonly: bool = False):
        st = os.fstat(fd)
        if st.st_size < L.HEADER_SIZE:
            raise StreamFormatError(name, f"{path} is {st.st_size} bytes, shorter than the "
                                          f"{L.HEADER_SIZE}-byte header")
        head = os.pread(fd, L.HEADER_SIZE, 0)
        hdr = np.frombuffer(head, dtype=L.HEADER_DTYPE)[0]
        version = bytes(hdr["version"]).split(b"\0", 1)[0]
        if version != L.VERSION:
            raise StreamFormatError(name, f"version string {version!r} in {path}, expected "
                                          f"{L.VERSION!r}")
        try:
            lay = L.layout_from_header(hdr)
        except (TypeError, ValueError, OverflowError) as exc:
            raise StreamFormatError(name, f"bad header in {path}: {exc}") from None
        if int(hdr["nelement"]) != lay.nelement:
            raise StreamFormatError(name, f"header nelement {int(hdr['nelement'])} does not "
                                          f"match size {lay.size[:lay.naxis]}")
        if int(hdr["imdatamemsize"]) != lay.frame_bytes:
            raise StreamFormatError(name, f"header imdatamemsize {int(hdr['imdatamemsize'])} "
                                          f"does not match {lay.frame_bytes} bytes per frame")
        if st.st_size != lay.file_size:
            raise StreamFormatError(name, f"{path} is {st.st_size} bytes but its header "
                                          f"implies {lay.file_size}")
        problem = check_semaphores(os.pread(fd, (lay.nsem + 1) * L.SEM_T_SIZE, lay.semaphores))
        if problem:
            raise StreamFormatError(name, f"{path}: {problem}; waiting on it would abort or "
                                          "stall the process (a corrupt file, or not one "
                                          "ImageStreamIO wrote)")
        mm = mmap.mmap(fd, lay.file_size, mmap.MAP_SHARED,
                       mmap.PROT_READ if readonly else mmap.PROT_READ | mmap.PROT_WRITE)
        return lay, mm

    # ------------------------------------------------------------------ properties
    @property
    def shape(self) -> tuple:
        return self.layout.shape

    @property
    def dtype(self) -> np.dtype:
        return self.layout.dtype

    @property
    def cnt0(self) -> int:
        """Frames written since creation."""
        return int(self._cnt0[0])

    @property
    def cnt1(self) -> int:
        return int(self._cnt1[0])

    @property
    def writing(self) -> bool:
        """True while a writer is filling the frame (the ``write`` flag)."""
        return bool(self._write[0])

    @property
    def atime_ns(self) -> int:
        """Acquisition time of the current frame, ns since the epoch (CLOCK_REALTIME)."""
        return int(self._atime[0]) * 1_000_000_000 + int(self._atime[1])

    @property
    def writetime_ns(self) -> int:
        """Time the current frame was written, ns since the epoch (CLOCK_REALTIME)."""
        return int(self._writetime[0]) * 1_000_000_000 + int(self._writetime[1])

    @property
    def cb_index(self) -> int:
        return int(self._cbindex[0])

    @property
    def cb_cycle(self) -> int:
        return int(self._cbcycle[0])

    def is_stale(self) -> bool:
        """True when the file on disk is gone or was re-created: the path's file is not
        the one mapped (inode and device). Not the header's ``inode`` field: another
        writer may leave it 0 or copy a file, and a reader then re-opened the stream on
        every wait and handed out the same frame again."""
        try:
            now = os.stat(self.path)
        except FileNotFoundError:
            return True
        return (now.st_ino, now.st_dev) != (self.inode, self._dev)

    def truncated(self) -> bool:
        """True when the mapped file is now shorter than the stream (another program
        truncated it): touching the missing pages would kill this process with SIGBUS,
        so a reader outside the loop (a recorder, a listing) checks this first."""
        try:
            return os.fstat(self._fd).st_size < self.layout.file_size
        except OSError:
            return True

    def reader_pids(self) -> list:
        """PIDs of the live processes holding a semaphore of this stream."""
        return [int(p) for p in self.sem_read_pid if pid_alive(int(p))]

    def info(self) -> dict:
        """The header as a plain dict (for listing and printing)."""
        h = self.header
        return {
            "name": bytes(h["name"]).split(b"\0", 1)[0].decode(errors="replace"),
            "version": bytes(h["version"]).split(b"\0", 1)[0].decode(errors="replace"),
            "naxis": int(h["naxis"]),
            "size": [int(s) for s in h["size"]],
            "shape": list(self.shape),
            "datatype": L.DATATYPE_NAMES[int(h["datatype"])],
            "dtype": str(self.dtype),
            "nelement": int(h["nelement"]),
            "imagetype": int(h["imagetype"]),
            "creationtime_ns": int(h["creationtime"][0]) * 10**9 + int(h["creationtime"][1]),
            "atime_ns": self.atime_ns,
            "writetime_ns": self.writetime_ns,
            "creatorPID": int(h["creatorPID"]),
            "ownerPID": int(h["ownerPID"]),
            "inode": int(h["inode"]),
            "location": int(h["location"]),
            "sem": int(h["sem"]),
            "NBkw": int(h["NBkw"]),
            "NBproctrace": int(h["NBproctrace"]),
            "cnt0": self.cnt0,
            "cnt1": self.cnt1,
            "cnt2": int(h["cnt2"]),
            "write": int(h["write"]),
            "CBsize": int(h["CBsize"]),
            "CBindex": self.cb_index,
            "CBcycle": self.cb_cycle,
            "imdatamemsize": int(h["imdatamemsize"]),
            "semReadPID": [int(p) for p in self.sem_read_pid],
            "semWritePID": [int(p) for p in self.sem_write_pid],
            "file_size": self.layout.file_size,
        }

    # ------------------------------------------------------------------ keywords
    @property
    def keywords(self) -> dict:
        """All used keywords as ``{name: value}`` (int, float or str)."""
        return {r["name"]: r["value"] for r in self.keyword_records()}

    def keyword_records(self) -> list:
        """Used keywords as dicts with name, type, value, cnt and comment."""
        out = []
        for slot, rec in enumerate(self._kw):
            kind = bytes(rec["type"])
            if kind in (b"N", b"", b"\0"):
                continue
            out.append({
                "name": bytes(rec["name"]).split(b"\0", 1)[0].decode(errors="replace"),
                "type": kind.decode("ascii", errors="replace"),   # a foreign file's byte
                "value": self._kw_value(slot, kind),
                "cnt": int(rec["cnt"]),
                "comment": bytes(rec["comment"]).split(b"\0", 1)[0].decode(errors="replace"),
            })
        return out

    def _kw_value(self, slot: int, kind: bytes):
        voff = self.layout.keywords + slot * L.KEYWORD_SIZE + 24
        raw = self._buf[voff:voff + 16].tobytes()
        if kind == b"L":
            return int(np.frombuffer(raw[:8], "<i8")[0])
        if kind == b"D":
            return float(np.frombuffer(raw[:8], "<f8")[0])
        if kind == b"S":
            return raw.split(b"\0", 1)[0].decode(errors="replace")
        return None

    def set_keyword(self, name: str, value, comment: str = "") -> None:
        """Set keyword ``name`` to an int64, double or string (up to 16 bytes).

        Raises
        ------
        StreamError
            Bad name, value type or length, or no free keyword slot.
        """
        key = name.encode()
        if not key or len(key) > 15:
            raise StreamError(self.name, f"keyword name {name!r} must be 1..15 bytes")
        if isinstance(value, (bool, np.bool_)):
            value = int(value)
        if isinstance(value, (int, np.integer)):
            kind, raw = b"L", np.int64(value).tobytes()
        elif isinstance(value, (float, np.floating)):
            kind, raw = b"D", np.float64(value).tobytes()
        elif isinstance(value, str):
            raw = value.encode()
            if len(raw) > 16:
                raise StreamError(self.name, f"keyword {name}: string {value!r} longer than "
                                             "16 bytes")
            kind = b"S"
        else:
            raise StreamError(self.name, f"keyword {name}: value {value!r} of type "
                                         f"{type(value).__name__}; expected int, float or str")
        cbytes = comment.encode()
        if len(cbytes) > 79:
            raise StreamError(self.name, f"keyword {name}: comment longer than 79 bytes")
        names = [bytes(n).split(b"\0", 1)[0] for n in self._kw["name"]]
        types = [bytes(t) for t in self._kw["type"]]
        slot = None
        for i, (n, t) in enumerate(zip(names, types)):
            if n == key and t not in (b"N", b"", b"\0"):
                slot = i
                break
        if slot is None:
            free = [i for i, t in enumerate(types) if t in (b"N", b"", b"\0")]
            if not free:
                raise StreamError(self.name, f"no free keyword slot for {name} "
                                             f"(NBkw = {self.layout.nbkw})")
            slot = free[0]
        rec = self._kw[slot]
        rec["name"] = key
        voff = self.layout.keywords + slot * L.KEYWORD_SIZE + 24
        self._buf[voff:voff + 16] = np.frombuffer(raw.ljust(16, b"\0"), dtype=np.uint8)
        rec["comment"] = cbytes
        rec["cnt"] = int(rec["cnt"]) + 1
        rec["type"] = kind

    # ------------------------------------------------------------------ writing
    def begin_write(self) -> np.ndarray:
        """Set the write flag and return the live frame to fill in place."""
        self._write[0] = 1
        return self.data

    def end_write(self, atime_ns: int | None = None, cnt1: int | None = None) -> int:
        """Publish the frame filled since :meth:`begin_write`; return its cnt0.

        Follows the reference order: circular-buffer slot, writetime (and
        atime when none is given), cnt0 + 1, write flag cleared, then every
        semaphore below 10 posted.
        """
        if cnt1 is not None and not (isinstance(cnt1, (int, np.integer))
                                     and 0 <= cnt1 <= 0xFFFFFFFFFFFFFFFF):
            self._write[0] = 0      # nothing published; readers are not left waiting on a torn frame
            raise ValueError(f"stream {self.name!r}: cnt1 must be an integer in 0..2^64-1 "
                             f"(uint64), got {cnt1!r}")
        now = time.clock_gettime_ns(time.CLOCK_REALTIME)
        cnt0 = (int(self._cnt0[0]) + 1) & 0xFFFFFFFFFFFFFFFF   # uint64 in the file
        if cnt1 is not None:
            self._cnt1[0] = cnt1
        if self.cb_data is not None:
            slot = (int(self._cbindex[0]) + 1) % self.layout.cbsize   # even if overwritten
            if slot == 0:    # uint64 in the file: wraps as the C library's does, no warning
                self._cbcycle[0] = (int(self._cbcycle[0]) + 1) & 0xFFFFFFFFFFFFFFFF
            np.copyto(self.cb_data[slot], self.data)
            at_s, at_ns = _split_ns(now if atime_ns is None else atime_ns)
            wt_s, wt_ns = _split_ns(now)
            # the record (cnt0, cnt1, atime, writetime) in one call: a few us faster per
            # frame than setting the structured fields one by one
            L.CB_RECORD_STRUCT.pack_into(self._mm, self.layout.cb_records + slot * L.CB_RECORD_SIZE,
                                 cnt0, int(self._cnt1[0]), at_s, at_ns, wt_s, wt_ns)
            self._cbindex[0] = slot
        s, ns = divmod(now, 1_000_000_000)
        self._writetime[0] = s
        self._writetime[1] = ns
        if atime_ns is None:
            self._atime[0] = s
            self._atime[1] = ns
        else:
            self._atime[0], self._atime[1] = divmod(int(atime_ns), 1_000_000_000)
        self._cnt0[0] = cnt0
        self._write[0] = 0
        self.sems.post_below(L.SEM_POST_CEILING)
        if self.sem_write_pid.tobytes() != self._own_write_pids:   # any entry another
            self.sem_write_pid[:] = self._pid                       # program set
        return cnt0

    def write(self, frame: np.ndarray, atime_ns: int | None = None,
              cnt1: int | None = None) -> int:
        """Write one frame (copied into the stream) and wake the readers.

        Raises
        ------
        StreamShapeError
            ``frame`` has another shape or datatype than the stream.
        """
        if frame.shape != self.layout.shape:
            raise StreamShapeError(self.name, f"frame shape {frame.shape} does not match "
                                              f"stream shape {self.layout.shape}")
        if frame.dtype != self.layout.dtype:
            raise StreamShapeError(self.name, f"frame dtype {frame.dtype} does not match "
                                              f"stream dtype {self.layout.dtype}")
        self._write[0] = 1
        np.copyto(self.data, frame)
        return self.end_write(atime_ns, cnt1)

    # ------------------------------------------------------------------ reading
    def reader(self, preferred: int | None = None) -> "Reader":
        """A :class:`~streams.reader.Reader` on this mapping."""
        from .reader import Reader
        return Reader(self, preferred=preferred)

    def copy_frame(self, out: np.ndarray | None = None, limit_s: float = 0.05):
        """Copy the current frame without tearing; return ``(array, cnt0)``.

        Copies while the write flag is clear and checks that cnt0 did not
        change across the copy, retrying for up to ``limit_s`` seconds when a
        writer interfered.
        """
        out, c, _, _ = self.copy_frame_labelled(out, limit_s)
        return out, c

    def copy_frame_labelled(self, out: np.ndarray | None = None, limit_s: float = 0.05):
        """As :meth:`copy_frame`, with the frame's own cnt1 and acquisition time:
        ``(array, cnt0, cnt1, atime_ns)``.

        Read inside the untorn copy (a writer sets cnt1 and atime before it
        moves cnt0): read after it, a frame written in between lent its labels
        to the one copied, which then came twice and the next one not at all.
        """
        if out is None:
            out = np.empty(self.layout.shape, self.layout.dtype)
        cnt, wflag, cnt1, atime = self._cnt0, self._write, self._cnt1, self._atime
        end = None
        while True:
            c = cnt[0]
            if not wflag[0]:
                np.copyto(out, self.data)
                label, s, ns = cnt1[0], atime[0], atime[1]
                if not wflag[0] and cnt[0] == c:
                    return out, int(c), int(label), int(s) * 1_000_000_000 + int(ns)
            if end is None:
                end = time.perf_counter() + limit_s
            elif time.perf_counter() > end:
                raise StreamError(self.name, f"could not copy an untorn frame in {limit_s:g} s: "
                                             "the writer never paused")

    def cb_slot(self, cnt0: int) -> int | None:
        """Circular-buffer slot holding frame ``cnt0``, or None when overwritten or unwritten."""
        if self.cb_records is None:
            raise StreamError(self.name, "stream has no circular buffer (CBsize = 0)")
        newest_slot = int(self._cbindex[0])
        newest = int(self.cb_records[newest_slot]["cnt0"])
        back = newest - int(cnt0)
        if not 0 <= back < self.layout.cbsize:
            return None
        slot = (newest_slot - back) % self.layout.cbsize
        return slot if int(self.cb_records[slot]["cnt0"]) == cnt0 else None

    def read_cb(self, cnt0: int, out: np.ndarray | None = None):
        """Untorn copy of frame ``cnt0`` and its own record from the circular buffer.

        Returns ``(frame, cnt1, atime_ns, writetime_ns)``, or None when the
        frame was overwritten (or not written yet).
        """
        slot = self.cb_slot(cnt0)
        if slot is None:
            return None
        if out is None:
            out = np.empty(self.layout.shape, self.layout.dtype)
        before, busy_before = int(self._cnt0[0]), int(self._write[0])
        c0, cnt1, at_s, at_ns, wt_s, wt_ns = L.CB_RECORD_STRUCT.unpack_from(
            self._mm, self.layout.cb_records + slot * L.CB_RECORD_SIZE)
        np.copyto(out, self.cb_data[slot])
        if c0 != cnt0 or int(self.cb_records[slot]["cnt0"]) != cnt0:
            return None  # overwritten
        # A writer fills the next slot before it publishes that frame's cnt0, so the frame
        # being written is at most cnt0 + 1: the record and the copy are untorn when that
        # frame does not go to this slot, or when no write overlapped them.
        after = int(self._cnt0[0])
        if after + 1 - cnt0 < self.layout.cbsize or \
                (not busy_before and not self._write[0] and after == before):
            return out, cnt1, at_s * 1_000_000_000 + at_ns, wt_s * 1_000_000_000 + wt_ns
        return None

    def copy_cb_frame(self, cnt0: int, out: np.ndarray | None = None) -> np.ndarray | None:
        """Untorn copy of frame ``cnt0`` from the circular buffer, or None when gone."""
        got = self.read_cb(cnt0, out)
        return None if got is None else got[0]

    # ------------------------------------------------------------------ lifetime
    def replaced(self) -> bool:
        """Whether the file at this stream's path is no longer the one mapped here: it
        was deleted, or another program created a new stream in its place (whose
        readers and writers then no longer meet this mapping)."""
        return self.is_stale()

    def header_problem(self) -> str | None:
        """What in the mapped header no longer matches this stream's layout (another
        program overwrote it), or None. Checked by the processes' stream watch once a
        second, with :meth:`replaced`."""
        h, lay = self.header, self.layout
        version = bytes(h["version"]).split(b"\0", 1)[0]
        if version != L.VERSION:
            return f"version string now {version[:16]!r}"
        naxis = int(h["naxis"])       # the size entries past naxis mean nothing (another
        #                               writer may leave 1 there, rtcd leaves 0)
        now = (naxis, tuple(int(x) for x in h["size"][:naxis]), int(h["sem"]),
               int(h["NBkw"]), int(h["CBsize"]))
        was = (lay.naxis, tuple(lay.size[:lay.naxis]), lay.nsem, lay.nbkw, lay.cbsize)
        if now != was or int(h["datatype"]) != L.datatype_code(lay.dtype):
            return (f"header now says naxis/size/sem/NBkw/CBsize {now} and datatype "
                    f"{int(h['datatype'])}; it was created {was}, {lay.dtype}")
        if self.truncated():
            return "the file was truncated"
        return None

    def reopen(self) -> "Stream":
        """The stream now at this one's name (after :meth:`replaced`), mapped anew; this
        mapping stays open. Raises StreamNotFound when it is gone, StreamShapeError
        when it was re-created with other frames (shape or dtype)."""
        new = Stream.open(self.name, self.path.parent)
        if new.shape != self.shape or new.dtype != self.dtype:
            new.close()
            raise StreamShapeError(self.name, f"re-created as {new.shape} {new.dtype}, was "
                                              f"{self.shape} {self.dtype}")
        return new

    def close(self) -> None:
        """Unmap the stream (the file stays)."""
        if self._closed:
            return
        self._closed = True
        for attr in ("header", "data", "_cnt0", "_cnt1", "_write", "_atime", "_writetime",
                     "_cbindex", "_cbcycle", "sem_read_pid", "sem_write_pid", "_kw",
                     "cb_data", "cb_records", "_buf"):
            setattr(self, attr, None)
        try:
            self._mm.close()
        except BufferError:
            pass  # a caller still holds a view of the frame; the GC unmaps it later
        try:
            os.close(self._fd)
        except OSError:
            pass

    def destroy(self) -> None:
        """Unmap and delete the stream file (only if it is still this stream's)."""
        try:
            now = os.stat(self.path)
            if (now.st_ino, now.st_dev) == (self.inode, self._dev):
                os.unlink(self.path)
        except FileNotFoundError:
            pass
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return (f"Stream({self.name!r}, shape={self.layout.shape}, dtype={self.layout.dtype}, "
                f"cnt0={self.cnt0 if not self._closed else '-'})")
