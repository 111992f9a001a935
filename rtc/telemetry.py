"""Record frames of shared-memory streams to a FITS file.

:func:`record` collects the next ``n_frames`` frames of each named stream,
one thread and one :class:`~streams.Reader` per stream, each frame an untorn
copy with its counters and timestamps, then writes them all to one FITS file
(see :func:`record` for the layout). Nothing is written when a stream is
missing or stops delivering frames.

Streams are recorded independently: each gets its own next ``n_frames``
frames, so streams running at different rates cover different time spans;
use the ``atime_ns`` / ``writetime_ns`` columns to line them up.

The collecting loop is Python (a few tens of microseconds per frame): at
multi-kHz rates, or with many streams on few cores, it may fall behind.
When the stream has a circular buffer (every loop stream rtcd creates has
``stream_cb_frames`` of them) the frames it fell behind on are taken back
from there (``recovered``), so nothing is lost unless it lags by more than
the buffer; frames that are lost anyway are counted (``missed``) and
visible as gaps in cnt0.
"""

from __future__ import annotations

import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from streams import Reader, StreamError, StreamNotFound, StreamTimeout, counter_as_int64, shm_dir

from .fits import format_card, write_fits

__all__ = ["record", "record_bytes", "memory_available_bytes", "TelemetryError",
           "RecordCancelled", "COLUMNS"]

COLUMNS = ("cnt0", "cnt1", "atime_ns", "writetime_ns")
"""Column order of the ``<NAME>_T`` timing extensions."""

_COLUMN_COMMENTS = (
    "frame counter of the stream",
    "cnt1 of the stream (writer-defined, e.g. slice index)",
    "acquisition time, ns since 1970-01-01 UTC (CLOCK_REALTIME)",
    "write time, ns since 1970-01-01 UTC (CLOCK_REALTIME)",
)
_MAX_STREAMS = 100  # primary keys STREAM0 .. STREAM99
_POLL_S = 0.1  # wait slice, so a failing stream stops the others promptly
_OWN_KEYS = {"STREAM", "DTYPE", "MISSED", "CBRECOV", "METARACE", "NFRAMES", "RECREATE"}


class TelemetryError(RuntimeError):
    """A stream could not be recorded (missing, timed out, changed shape, ...).

    Parameters
    ----------
    stream : str
        The stream's name.
    problem : str
        What went wrong, in words.
    """

    def __init__(self, stream: str, problem: str):
        self.stream = stream
        self.problem = problem
        super().__init__(f"telemetry: stream '{stream}': {problem}")


class RecordCancelled(TelemetryError):
    """The recording was cancelled (its ``cancel`` event set) before it finished."""

    def __init__(self, got: int, n_frames: int):
        self.stream = None
        self.got = got
        self.problem = f"recording cancelled after {got} of {n_frames} frames; nothing written"
        RuntimeError.__init__(self, f"telemetry: {self.problem}")


def record_bytes(stream_names: list, n_frames: int, directory=None) -> int:
    """Memory that :func:`record` would hold for ``n_frames`` frames of each stream
    (frames and timing columns), from the streams' current shapes and dtypes.

    Raises
    ------
    TelemetryError
        A stream does not exist or cannot be opened.
    """
    from streams import Stream
    total = 0
    for name in stream_names:
        try:
            s = Stream.open(name, directory=directory)
        except StreamNotFound:
            raise TelemetryError(name, "no such stream") from None
        except StreamError as exc:
            raise TelemetryError(name, f"cannot open: {exc.problem}") from None
        try:
            frame = int(np.prod(s.shape)) * np.dtype(s.dtype).itemsize
        finally:
            s.close()
        total += int(n_frames) * (frame + 8 * len(COLUMNS))
    return total


def memory_available_bytes() -> int | None:
    """The kernel's estimate of memory available to new allocations
    (``MemAvailable`` of /proc/meminfo), or None where there is none."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _utc_iso(t_ns: int | None = None) -> str:
    """FITS date string 'YYYY-MM-DDThh:mm:ss.sss' (UTC) of ``t_ns`` ns since the epoch."""
    t = time.time_ns() if t_ns is None else t_ns
    d = datetime.fromtimestamp(t / 1e9, tz=timezone.utc)
    return d.strftime("%Y-%m-%dT%H:%M:%S.") + f"{d.microsecond // 1000:03d}"


class _Collector:
    """Collects the next ``n`` frames of one stream (runs in its own thread)."""

    def __init__(self, name: str, reader: Reader, n: int, timeout_s: float):
        self.name = name
        self.reader = reader
        self.n = n
        self.timeout_s = timeout_s
        s = reader.stream
        self.shape = tuple(s.shape)
        self.dtype = np.dtype(s.dtype)
        self.keywords = dict(s.keywords)
        self.frames = np.empty((n,) + self.shape, self.dtype)
        self.meta = np.zeros((n, len(COLUMNS)), np.int64)
        self.got = 0
        self.missed = 0
        self.recovered = 0
        self.recreated = 0
        self.meta_races = 0
        self.error: TelemetryError | None = None

    def _read_one(self, out: np.ndarray | None, stop: threading.Event) -> bool:
        """Wait for the next frame and copy it (untorn) into ``out``, or only wait when
        ``out`` is None; False when told to stop."""
        deadline = time.monotonic() + self.timeout_s
        r = self.reader
        while True:
            if r.stream.truncated():   # reading its frames now would be a SIGBUS
                raise TelemetryError(self.name, f"the stream file was truncated by another "
                                                f"program (after {self.got} of {self.n} frames)")
            remaining = deadline - time.monotonic()
            try:
                limit = max(min(remaining, _POLL_S), 0.0)
                if out is None:
                    r.wait(limit)
                else:
                    r.read(limit, out=out)
                return True
            except StreamTimeout:
                if stop.is_set():
                    return False
                if time.monotonic() >= deadline:
                    raise TelemetryError(self.name, f"no new frame within {self.timeout_s:g} s "
                                                    f"(after {self.got} of {self.n} frames)"
                                         ) from None

    def _metadata(self, c: int):
        """(cnt1, atime_ns, writetime_ns, exact) of frame ``c`` (no circular buffer), just
        copied, from the stream header: a writer may update it for the next frame between
        the copy and this read, so the read is bracketed by checks of cnt0 and the write
        flag and ``exact`` is False when a newer frame's values may have been read.
        """
        s = self.reader.stream
        w0, c0 = s.writing, s.cnt0
        cnt1, at, wt = s.cnt1, s.atime_ns, s.writetime_ns
        exact = not w0 and c0 == c and not s.writing and s.cnt0 == c
        return cnt1, at, wt, exact

    def run(self, stop: threading.Event) -> None:
        try:
            self._run(stop)
        except TelemetryError as exc:
            self.error = exc
            stop.set()
        except (StreamError, ValueError, OSError) as exc:
            self.error = TelemetryError(self.name, f"{type(exc).__name__}: {exc} (after "
                                                   f"{self.got} of {self.n} frames)")
            stop.set()
        except BaseException as exc:  # never leave the main thread waiting on a silent death
            self.error = TelemetryError(self.name, f"unexpected {type(exc).__name__}: {exc}")
            stop.set()

    def _run(self, stop: threading.Event) -> None:
        if self.reader.stream.cb_records is not None:
            self._run_cb(stop)
        else:
            self._run_header(stop)
        cnt0 = self.meta[:self.got, 0].astype(np.int64)
        d = np.diff(cnt0)
        restarts = np.flatnonzero(d <= 0)         # a re-created stream counts from 1 again
        self.recreated = int(restarts.size)
        # forward gaps, and the new stream's frames before the first one taken
        self.missed = int(np.sum(d[d > 1] - 1) + np.sum(cnt0[restarts + 1] - 1))

    def _run_header(self, stop: threading.Event) -> None:
        r = self.reader
        for i in range(self.n):
            if stop.is_set() or not self._read_one(self.frames[i], stop):
                return
            self._check_shape(r.stream)
            c = r.last_cnt0                   # the cnt0 of the copy (Reader.read keeps it exact)
            cnt1, at, wt, exact = self._metadata(c)
            self.meta[i] = (counter_as_int64(c), counter_as_int64(cnt1), at, wt)
            if not exact:
                self.meta_races += 1
            self.got = i + 1

    def _run_cb(self, stop: threading.Event) -> None:
        """With a circular buffer every frame, and its own record, comes from the buffer:
        each wake-up collects all frames since the last one collected, so a collector
        that fell behind (by less than the buffer) loses nothing, and "the next n
        frames" counts from the moment the reader was made."""
        r = self.reader
        i, prev = 0, r.last_cnt0
        while i < self.n:
            if stop.is_set() or not self._read_one(None, stop):
                return
            s = r.stream
            self._check_shape(s)
            newest = r.last_cnt0
            if newest <= prev:           # the stream was re-created: its count restarted,
                prev = 0                 # and its first frames may still be in its buffer
            # frames older than the buffer are gone: counted as cnt0 gaps
            for k in range(max(prev + 1, newest - s.layout.cbsize + 1), newest + 1):
                if i == self.n:
                    return
                got = s.read_cb(k, out=self.frames[i])
                if got is None:
                    continue                 # overwritten before it was collected: lost
                self.meta[i] = (counter_as_int64(k), counter_as_int64(got[1])) + tuple(got[2:])
                if k < newest:
                    self.recovered += 1
                i += 1
                self.got = i
                prev = k

    def _check_shape(self, s) -> None:
        if tuple(s.shape) != self.shape or np.dtype(s.dtype) != self.dtype:
            raise TelemetryError(self.name, f"stream re-created with shape {s.shape} "
                                            f"{s.dtype} (was {self.shape} {self.dtype})")


def _check_args(stream_names, n_frames, timeout_s):
    if isinstance(stream_names, str):
        raise ValueError("stream_names must be a list of names, not a str")
    names = list(stream_names)
    if not names:
        raise ValueError("stream_names is empty")
    if len(names) > _MAX_STREAMS:
        raise ValueError(f"{len(names)} streams; at most {_MAX_STREAMS} per file")
    if len(set(names)) != len(names):
        raise ValueError(f"stream_names has duplicates: {names}")
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
        raise ValueError(f"n_frames must be a positive int, got {n_frames!r}")
    if not timeout_s > 0:
        raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
    extnames = {}
    for name in names:
        if not isinstance(name, str):
            raise ValueError(f"stream name {name!r} is not a str")
        ext = name.upper()
        try:
            format_card("STREAM", name)
            format_card("STREAM", ext + "_T")  # the longest extension name as a string value
        except ValueError as exc:
            raise TelemetryError(name, f"name cannot be stored in a FITS header: {exc}") from None
        for e in (ext, ext + "_T"):
            if e in extnames:
                raise TelemetryError(name, f"extension name {e} would clash with stream "
                                           f"'{extnames[e]}'")
            extnames[e] = name
    return names


def _fits_image(frames: np.ndarray) -> np.ndarray:
    """The frame cube in a FITS pixel type: float16 -> float32 (exact), complex ->
    float with a last axis of 2 (real, imaginary)."""
    if frames.dtype.kind == "c":
        real = np.dtype(f"f{frames.dtype.itemsize // 2}")
        return frames.view(real).reshape(frames.shape + (2,))
    if frames.dtype == np.float16:
        return frames.astype(np.float32)
    return frames


def _stream_header(col: _Collector) -> dict:
    h = {
        "STREAM": (col.name, "stream name"),
        "DTYPE": (col.dtype.name, "stream dtype (complex: last axis is re, im)"),
        "NFRAMES": (col.n, "frames recorded"),
        "MISSED": (int(col.missed), "frames skipped between the first and last recorded"),
        "CBRECOV": (int(col.recovered), "frames taken back from the circular buffer"),
        "METARACE": (int(col.meta_races), "frames whose _T values may be of a newer frame"),
        "RECREATE": (int(col.recreated), "times the stream was re-created while recorded"),
    }
    for key, value in col.keywords.items():  # the stream's own keywords, where FITS allows
        k = str(key).upper()
        if k in h or k in _OWN_KEYS:
            continue
        try:
            format_card(k, value)
        except ValueError:
            continue
        h[k] = value
    return h


def _timing_header(col: _Collector) -> dict:
    h = {"STREAM": (col.name, "stream name"),
         "NFRAMES": (col.n, "rows: one per recorded frame")}
    for i, (name, comment) in enumerate(zip(COLUMNS, _COLUMN_COMMENTS)):
        h[f"COL{i}"] = (name, comment)
    return h


def record(stream_names: list, n_frames: int, out_path, directory=None,
           timeout_s: float = 5.0, cancel: threading.Event | None = None) -> dict:
    """Record the next ``n_frames`` frames of each stream into one FITS file.

    Every stream is opened (and its reader's semaphore claimed) before any
    collection starts; then one thread per stream copies its next
    ``n_frames`` frames (untorn, via :meth:`streams.Reader.read`) into a
    preallocated ``(n_frames, *shape)`` array, with per frame cnt0, cnt1,
    atime and writetime. The file is written (atomically) only when every
    stream delivered all its frames.

    File layout:

    * primary HDU, no data: ``DATE`` (file written, UTC ISO), ``DATE-BEG``
      and ``DATE-END`` (recording start and end, UTC), ``NFRAMES``,
      ``NSTREAMS`` and ``STREAM0`` .. ``STREAMk`` (the stream names);
    * per stream, an IMAGE extension ``EXTNAME = NAME`` (the stream name
      upper-cased) holding the frame cube in the stream's dtype, numpy shape
      ``(n_frames, *shape)`` (float16 is stored as float32, complex as
      float32/float64 with a last axis of 2: real, imaginary); keys
      ``STREAM`` (the real name), ``DTYPE`` (the stream's dtype),
      ``NFRAMES``, ``MISSED``, ``CBRECOV``, ``METARACE`` and the stream's own
      keywords whose upper-cased names and values are valid FITS (others
      skipped);
    * per stream, an int64 IMAGE extension ``NAME_T`` of numpy shape
      ``(n_frames, 4)`` whose columns are named by keys ``COL0`` .. ``COL3``:
      cnt0, cnt1, atime_ns, writetime_ns (times in ns since 1970-01-01 UTC,
      CLOCK_REALTIME; the counters, uint64 in the streams, as the int64 of the
      same bits: a value past 2^63 - 1 reads negative, ``.view(np.uint64)``
      gives it back).

    The cnt0 of each frame is exact (the reader's count for the copy it
    made). cnt1 and the timestamps are read right after the copy: from the
    circular buffer record of that frame when the stream has one (exact),
    else from the stream header, where a writer publishing the next frame in
    between would leave the newer frame's values (about one frame period
    later). Such reads are detected and counted in ``METARACE`` /
    ``meta_races``; they keep the newer values.

    Parameters
    ----------
    stream_names : list of str
        Streams to record (at most 100, no duplicates, names distinct once
        upper-cased).
    n_frames : int
        Frames per stream (>= 1). Memory used: ``n_frames`` frames per
        stream, held until the file is written.
    out_path : str or os.PathLike
        The FITS file to write (replaced when it exists).
    directory : path, optional
        Stream directory (default ``$MILK_SHM_DIR``, see
        :func:`streams.shm_dir`).
    timeout_s : float
        Longest wait for any one frame, in seconds (not for the whole
        recording).
    cancel : threading.Event, optional
        Set from another thread to stop the recording early: it then raises
        :class:`RecordCancelled` within about 0.1 s and writes nothing.

    Returns
    -------
    dict
        ``{"path": str, "frames": n_frames, "streams": {name: {"shape":
        tuple, "dtype": str, "missed": int, "recovered": int, "meta_races":
        int}}}``, where ``recovered`` counts the frames read back from the
        stream's circular buffer after the collector fell behind, ``missed``
        the frames the writer published between the first and the last
        recorded frame that were not recorded (cnt0 gaps), and
        ``meta_races`` the frames whose cnt1/timestamps may be a newer
        frame's.

    Raises
    ------
    TelemetryError
        A stream does not exist, cannot be opened, delivers no frame within
        ``timeout_s`` or is re-created with another shape or dtype; the
        message names it. Nothing is written. :class:`RecordCancelled` (a
        TelemetryError) when ``cancel`` was set.
    ValueError
        Bad arguments.
    FileNotFoundError
        The directory of ``out_path`` does not exist (checked before
        recording).
    """
    names = _check_args(stream_names, n_frames, timeout_s)
    n_frames = int(n_frames)
    out_path = Path(out_path)
    if not out_path.parent.is_dir():
        raise FileNotFoundError(f"telemetry: output directory {out_path.parent} does not exist")
    stream_dir = directory if directory is not None else shm_dir()

    readers = []
    try:
        for name in names:
            try:
                readers.append(Reader(name, directory=directory))
            except StreamNotFound:
                raise TelemetryError(name, f"no such stream in {stream_dir}") from None
            except StreamError as exc:
                raise TelemetryError(name, f"cannot open: {exc.problem}") from None
        collectors = [_Collector(n, r, n_frames, timeout_s) for n, r in zip(names, readers)]
        stop = threading.Event()
        threads = [threading.Thread(target=c.run, args=(stop,), name=f"telemetry-{c.name}",
                                    daemon=True) for c in collectors]
        t_begin = time.time_ns()
        try:
            for t in threads:
                t.start()
            for t in threads:
                while t.is_alive():
                    t.join(_POLL_S)
                    if cancel is not None and cancel.is_set():
                        stop.set()
        except BaseException:
            stop.set()
            for t in threads:
                t.join()
            raise
        t_end = time.time_ns()
    finally:
        for r in readers:
            r.close()

    if cancel is not None and cancel.is_set():
        raise RecordCancelled(min(c.got for c in collectors), n_frames)
    errors = [c.error for c in collectors if c.error is not None]
    if errors:
        first = errors[0]
        if len(errors) > 1:
            others = ", ".join(f"'{e.stream}'" for e in errors[1:])
            raise TelemetryError(first.stream, f"{first.problem}; also failed: {others}")
        raise first

    primary = {
        "DATE": (_utc_iso(), "file written (UTC)"),
        "DATE-BEG": (_utc_iso(t_begin), "recording start (UTC)"),
        "DATE-END": (_utc_iso(t_end), "recording end (UTC)"),
        "ORIGIN": ("rtcd telemetry", "rtc.telemetry.record"),
        "NFRAMES": (n_frames, "frames recorded per stream"),
        "NSTREAMS": (len(names), "streams recorded"),
    }
    for i, name in enumerate(names):
        primary[f"STREAM{i}"] = (name, f"extensions {name.upper()} and {name.upper()}_T")
    hdus = [(None, None, primary)]
    for c in collectors:
        hdus.append((c.name.upper(), _fits_image(c.frames), _stream_header(c)))
        hdus.append((c.name.upper() + "_T", c.meta, _timing_header(c)))
    write_fits(out_path, hdus)
    return {
        "path": str(out_path),
        "frames": n_frames,
        "streams": {c.name: {"shape": c.shape, "dtype": str(c.dtype), "missed": int(c.missed),
                             "recovered": int(c.recovered), "meta_races": int(c.meta_races),
                             "recreated": int(c.recreated)}
                    for c in collectors},
    }
