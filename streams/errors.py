"""Typed errors of the streams package; every message names the stream."""


class StreamError(Exception):
    """A stream could not be created, opened, read or written.

    Parameters
    ----------
    name : str
        The stream's name (or path when the name is unknown).
    problem : str
        What was wrong, in words.
    """

    def __init__(self, name: str, problem: str):
        self.stream = name
        self.problem = problem
        super().__init__(f"stream '{name}': {problem}")


class StreamNotFound(StreamError, FileNotFoundError):
    """The stream file does not exist."""


class StreamFormatError(StreamError):
    """The file is not a valid ImageStreamIO 2.00 stream."""


class StreamShapeError(StreamError, ValueError):
    """A frame written does not match the stream's shape or datatype."""


class StreamTimeout(StreamError, TimeoutError):
    """No new frame arrived within the timeout."""


class TooManyReaders(StreamError):
    """Every semaphore of the stream is already claimed by a live reader."""
