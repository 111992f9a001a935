"""A DM driver that writes its command into a stream another program owns.

Used to hand the combined command to MagAO-X's own DM apps (or any CACAO
process) instead of a vendor SDK: the stream must exist, with the DM's shape.
"""

from __future__ import annotations

import numpy as np

from streams import Stream, StreamError

from .base import DMDriver, DriverError


class StreamDM(DMDriver):
    """Writes each command to the existing stream ``target``.

    Parameters
    ----------
    target : str
        Name of the foreign stream (e.g. ``dm01disp03`` of a MagAO-X DM).
    shape : tuple of int
        Expected shape of the stream.
    """

    def __init__(self, target: str, shape, directory=None):
        super().__init__(tuple(shape), int(np.prod(shape)))
        self.target = target
        self._directory = directory
        self._stream = None
        self._buf = None

    def open(self) -> None:
        try:
            self._stream = Stream.open(self.target, self._directory)
        except StreamError as exc:
            raise DriverError(f"stream DM driver: {exc}; the target stream must exist "
                              "(key dms.<dm>.target)") from None
        if self._stream.shape != self.shape:
            raise DriverError(f"stream DM driver: target '{self.target}' has shape "
                              f"{self._stream.shape}, expected {self.shape}")
        if self._stream.dtype.kind != "f":
            dtype = self._stream.dtype
            self.close()
            raise DriverError(f"stream DM driver: target '{self.target}' holds {dtype}; a "
                              f"DM command in micrometres needs a float stream (it would be "
                              f"wrapped and truncated)")
        self._buf = np.empty(self.shape, self._stream.dtype)

    def _send(self, displacement: np.ndarray) -> int:
        if self._stream.is_stale():
            self._stream.close()
            self.open()
        np.copyto(self._buf, displacement, casting="unsafe")
        self._stream.write(self._buf)
        return 0

    def close(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def status(self) -> dict:
        return {**super().status(), "target": self.target}
