"""Listing the streams of a directory, like milk-streamCTRL's table."""

from __future__ import annotations

import time
from pathlib import Path

from .errors import StreamError
from .stream import SUFFIX, Stream, shm_dir


def stream_summary(stream: Stream, rate_window_s: float = 0.0) -> dict:
    """Name, shape, dtype, cnt0, frame rate (Hz) and reader count of a stream.

    The frame rate is measured by sampling cnt0 over ``rate_window_s``
    seconds; with 0 it is ``None``.
    """
    return {
        "name": stream.name,
        "shape": list(stream.shape),
        "dtype": str(stream.dtype),
        "cnt0": stream.cnt0,
        "rate_hz": None,
        "readers": len(stream.reader_pids()),
        "cbsize": stream.layout.cbsize,
        "keywords": len(stream.keywords),
    }


def list_streams(directory=None, rate_window_s: float = 0.2) -> list:
    """Summaries of every ``*.im.shm`` stream in ``directory``.

    Files that are not valid streams are listed with an ``error`` entry
    instead of being skipped silently. The frame rate of all streams is
    measured over one common window of ``rate_window_s`` seconds.
    """
    directory = Path(directory or shm_dir())
    rows, opened = [], []
    for path in sorted(directory.glob(f"*{SUFFIX}")):
        name = path.name[: -len(SUFFIX)]
        try:
            s = Stream.open(name, directory, readonly=True)
        except (StreamError, OSError) as exc:
            rows.append({"name": name, "error": str(exc)})
            continue
        try:
            summary = stream_summary(s)
        except Exception as exc:  # noqa: BLE001 - one odd file must not hide the others
            s.close()
            rows.append({"name": name, "error": f"stream '{name}': unreadable header "
                                                f"({type(exc).__name__}: {exc})"})
            continue
        opened.append((s, len(rows), s.cnt0))
        rows.append(summary)
    if opened and rate_window_s > 0:
        t0 = time.monotonic()
        time.sleep(rate_window_s)
        dt = time.monotonic() - t0
        for s, i, c0 in opened:
            if s.truncated():    # cut short during the window: its pages are gone
                rows[i] = {"name": s.name, "error": f"stream '{s.name}': the file was "
                                                    "truncated while being listed"}
                continue
            rows[i]["cnt0"] = s.cnt0
            rows[i]["rate_hz"] = (s.cnt0 - c0) / dt
    for s, _, _ in opened:
        s.close()
    return rows
