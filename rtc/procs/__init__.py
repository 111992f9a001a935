"""The rtcd processes: camera, reconstructor, controller, DM combiner/driver."""

import logging

import numpy as np

from streams import Stream, StreamError, StreamNotFound

log = logging.getLogger("rtcd.procs")


def attach_or_create(name: str, shape: tuple, dtype, mode: int, cbsize: int = 0,
                     who: str = "the reconstructor") -> Stream:
    """The output stream: an existing one of that shape (another program's, e.g. the
    stream CACAO's modal filter reads) is written in place; otherwise it is created."""
    try:
        s = Stream.open(name)
    except StreamNotFound:
        return Stream.create(name, shape, dtype, mode=mode, cbsize=cbsize)
    except StreamError as exc:   # a corrupt file, or another library's format: say so
        log.warning("replacing %s, not a valid stream: %s", name, exc.problem)
        return Stream.create(name, shape, dtype, mode=mode, cbsize=cbsize)
    if s.shape != tuple(shape) or s.dtype != np.dtype(dtype):
        s.close()
        raise RuntimeError(f"existing stream {name} has shape {s.shape} {s.dtype}; {who} "
                           f"writes {tuple(shape)} {np.dtype(dtype)}")
    log.info("writing the existing stream %s (created by PID %d)", name,
             int(s.header["creatorPID"]))
    return s
