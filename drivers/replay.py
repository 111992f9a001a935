"""Replay camera: plays a cube of frames from a file at a fixed rate, looping."""

from __future__ import annotations

import time

import numpy as np

from .base import CameraDriver, CameraFrame, DriverError, frame_timeout_for


def load_cube(path: str) -> np.ndarray:
    """Read a frame cube (n, rows, cols) from a .npy or .fits file.

    Raises
    ------
    DriverError
        Unreadable file, unknown extension or not a 2-D/3-D array.
    """
    p = str(path)
    try:
        if p.endswith(".npy"):
            cube = np.load(p, allow_pickle=False)
        elif p.endswith((".fits", ".fit", ".fts")):
            from rtc.fits import read_fits
            hdus = [h for h in read_fits(p) if h[1] is not None]
            if not hdus:
                raise DriverError(f"replay file {p}: no image in the FITS file")
            cube = hdus[0][1]
        else:
            raise DriverError(f"replay file {p}: unknown type, expected .npy or .fits")
    except DriverError:
        raise
    except Exception as exc:  # noqa: BLE001 - any unreadable file
        raise DriverError(f"replay file {p}: cannot read it ({exc})") from None
    if cube.ndim == 2:
        cube = cube[None]
    if cube.ndim != 3 or cube.shape[0] < 1:
        raise DriverError(f"replay file {p}: expected a (n, rows, cols) cube, got shape "
                          f"{cube.shape}")
    return cube


def check_cube_values(cube: np.ndarray, dtype, name: str = "replay cube") -> None:
    """Refuse frames that the camera's datatype cannot hold as they are.

    A cast would wrap them silently (-3 -> 65533 and 70000 -> 4464 in uint16; NaN -> 0).
    """
    dtype = np.dtype(dtype)
    if cube.dtype.kind not in "biuf":
        raise DriverError(f"{name}: holds {cube.dtype}, not numbers")
    if cube.dtype.kind == "f" and dtype.kind != "f" and cube.size:
        bad = ~np.isfinite(cube)
        if bad.any():
            raise DriverError(f"{name}: {int(bad.sum())} NaN/Inf pixels (frame "
                              f"{np.argwhere(bad)[0][0]}) cannot become {dtype} counts")
    if dtype.kind in "iu" and cube.size:
        info = np.iinfo(dtype)
        low, high = cube.min(), cube.max()
        if low < info.min or high > info.max:
            raise DriverError(f"{name}: values from {low} to {high} do not fit the camera's "
                              f"{dtype} ({info.min}..{info.max}); they would wrap")


class ReplayCamera(CameraDriver):
    """Plays ``cube`` at ``rate_hz``, looping, as a camera.

    Frames are paced on the monotonic clock by sleeping (the OS wakes it up
    to ~0.1 ms late: the acquisition time is stamped when it does); a frame
    more than a period late does not cause a burst of catch-up frames, it is
    counted in ``late``.

    Parameters
    ----------
    cube : numpy.ndarray
        Frames (n, rows, cols), converted to ``dtype``.
    rate_hz : float
        Frame rate, Hz.
    dtype : numpy dtype
        Output datatype (the camera stream's); frames it cannot hold are refused.
    name : str
        What the cube is called in errors (its file).
    """

    def __init__(self, cube: np.ndarray, rate_hz: float, dtype=np.uint16,
                 name: str = "replay cube"):
        check_cube_values(cube, dtype, name)
        self.cube = np.ascontiguousarray(cube, dtype=dtype)
        self.shape = self.cube.shape[1:]
        self.dtype = np.dtype(dtype)
        self.period_s = 1.0 / float(rate_hz)
        self.frame_number = 0
        self.late = 0
        self._next = None

    @property
    def frame_timeout_s(self) -> float:
        """A few periods of the replay's rate (0.1 s from 60 Hz up)."""
        return frame_timeout_for(1.0 / self.period_s)

    def open(self) -> None:
        self._next = time.perf_counter()

    def read(self, timeout_s: float) -> CameraFrame:
        now = time.perf_counter()
        wait = self._next - now
        if wait > timeout_s:
            time.sleep(timeout_s)
            from .base import CameraTimeout
            raise CameraTimeout(f"replay camera: next frame in {wait:.3f} s")
        if wait > 0:
            time.sleep(wait)    # no busy-wait: a replay's period jitter matters to no one,
        now = time.perf_counter()   # and on few cores the spinning would slow the loop
        if now - self._next > self.period_s:
            self.late += 1
            self._next = now + self.period_s
        else:
            self._next += self.period_s
        k = self.frame_number % len(self.cube)
        self.frame_number += 1
        return CameraFrame(self.cube[k], time.clock_gettime_ns(time.CLOCK_REALTIME),
                           self.frame_number, 0)

    def close(self) -> None:
        pass

    def status(self) -> dict:
        return {"driver": "replay", "frames": self.frame_number, "cube_frames": len(self.cube),
                "rate_hz": 1.0 / self.period_s, "late": self.late}
