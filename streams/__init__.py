"""Shared-memory image streams in the ImageStreamIO 2.00 format (milk, CACAO, MagAO-X).

``Stream.create`` / ``Stream.open`` map a ``<dir>/<NAME>.im.shm`` file;
``Stream.write`` publishes a frame; ``Reader`` waits for frames. The package
knows nothing of optics or control.
"""

from .errors import (StreamError, StreamFormatError, StreamNotFound, StreamShapeError,
                     StreamTimeout, TooManyReaders)
from .layout import DATATYPES, compute_layout
from .reader import Reader
from .stream import Stream, counter_as_int64, pid_alive, shm_dir, stream_path
from .listing import list_streams, stream_summary

__all__ = [
    "Stream", "Reader", "counter_as_int64", "pid_alive", "shm_dir", "stream_path",
    "list_streams", "stream_summary",
    "compute_layout", "DATATYPES", "StreamError", "StreamFormatError", "StreamNotFound",
    "StreamShapeError", "StreamTimeout", "TooManyReaders",
]
