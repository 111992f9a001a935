"""First Light OCAM2K behind an EDT PDV frame grabber.

Raw frames arrive scrambled, 1056 bytes (528 little-endian uint16 pixels)
wide; their height tells the readout mode: 121 rows for 240x240, 62 rows for
2x2 binning (120x120). The camera's frame number is the int32 at byte offset
8 of each raw frame.

Descrambling uses the vendor's look-up table, ``image[i] = raw[table[i]]``,
in pure numpy (`Descrambler`), so the vendor's ``ocam2`` library is not
needed, only its table file. Assumed file format: whitespace-separated
decimal integers, one per image pixel in row-major order (57,600 for
240x240, 14,400 for 120x120), each a 0-based index of a uint16 pixel of the
raw frame. `load_descrambling_table` checks the count and the range and names
the file when either is wrong.

The EDT C library is reached through ctypes in `PdvChannel`, whose methods
carry the C functions' names and arguments (less the ``PdvDev *`` handle,
with out-parameters returned); tests replace that class.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import math
import os
import re
import time
from typing import Callable

import numpy as np

from drivers.base import CameraDriver, CameraFrame, CameraTimeout, DriverError, \
    frame_timeout_for, missing_sdk

log = logging.getLogger(__name__)

RAW_WIDTH_BYTES = 1056
"""Width of a raw OCAM2K frame in bytes."""

RAW_ROW_PIXELS = RAW_WIDTH_BYTES // 2
"""Width of a raw frame in uint16 pixels (528)."""

FRAME_NUMBER_BYTE_OFFSET = 8
"""Byte offset of the camera's int32 frame number in a raw frame."""

# binning -> (image shape (rows, cols), raw height in rows)
MODES = {
    1: ((240, 240), 121),
    2: ((120, 120), 62),
}

EM_GAIN_RANGE = (1, 600)
"""Allowed EM gain, inclusive."""

MAX_FPS = {1: 2100, 2: 3700}
"""The highest frame rate accepted for each binning, frames per second: a little above
the camera's documented maximum (about 2060 full frame, about 3620 in 2x2 binning);
the camera's own refusal of a rate it cannot reach is checked in the reply."""

MAX_SERIAL_REPLY = 4096
"""The longest serial reply read, in characters; the camera's replies are a line or two."""


def frame_number_from_raw(raw: np.ndarray) -> int:
    """The camera's frame number stored in a raw frame.

    Parameters
    ----------
    raw : numpy.ndarray of uint16, 1-D
        Raw frame as little-endian uint16 pixels.

    Returns
    -------
    int
        The int32 at byte offset 8 (uint16 pixels 4 and 5, low half first).
    """
    first = FRAME_NUMBER_BYTE_OFFSET // 2
    value = int(raw[first]) | (int(raw[first + 1]) << 16)
    return value - (1 << 32) if value >= (1 << 31) else value


def load_descrambling_table(path: str | os.PathLike, n_pixels: int, raw_pixels: int) -> np.ndarray:
    """Read and check the vendor's descrambling table.

    Parameters
    ----------
    path : str or path-like
        Text file of whitespace-separated integers (see the module docstring).
    n_pixels : int
        Pixels in the descrambled image (57,600 or 14,400).
    raw_pixels : int
        uint16 pixels in a raw frame; every index must be below it.

    Returns
    -------
    numpy.ndarray of intp, shape (n_pixels,)
        ``table[i]`` is the raw pixel of image pixel ``i``.

    Raises
    ------
    DriverError
        The file is unreadable, holds a non-integer, has the wrong number of
        entries, or an index outside [0, raw_pixels).
    """
    try:
        with open(path, encoding="ascii") as f:
            tokens = f.read().split()
    except (OSError, UnicodeDecodeError) as exc:
        raise DriverError(f"OCAM2K descrambling table {os.fspath(path)!r} cannot be read: {exc}") from exc
    try:
        table = np.array([int(t) for t in tokens], dtype=np.int64)
    except ValueError:
        bad = next(i for i, t in enumerate(tokens) if not re.fullmatch(r"[+-]?\d+", t))
        raise DriverError(
            f"OCAM2K descrambling table {os.fspath(path)!r}: entry {bad} is {tokens[bad]!r}, "
            f"not an integer"
        ) from None
    if table.size != n_pixels:
        raise DriverError(
            f"OCAM2K descrambling table {os.fspath(path)!r} has {table.size} entries, expected "
            f"{n_pixels} for this mode: wrong file for the binning?"
        )
    bad = np.flatnonzero((table < 0) | (table >= raw_pixels))
    if bad.size:
        raise DriverError(
            f"OCAM2K descrambling table {os.fspath(path)!r}: entry {bad[0]} is {table[bad[0]]}, "
            f"outside the raw frame's {raw_pixels} pixels (0..{raw_pixels - 1}); "
            f"{bad.size} entries out of range"
        )
    first = FRAME_NUMBER_BYTE_OFFSET // 2
    bad = np.flatnonzero((table == first) | (table == first + 1))
    if bad.size:
        raise DriverError(
            f"OCAM2K descrambling table {os.fspath(path)!r}: entry {bad[0]} is {table[bad[0]]}, "
            f"a raw pixel of the frame number ({first} and {first + 1}), not of the image"
        )
    values, first_at, counts = np.unique(table, return_index=True, return_counts=True)
    if values.size != table.size:
        repeated = np.flatnonzero(counts > 1)
        dup = int(values[repeated[0]])
        where = np.flatnonzero(table == dup)[:2]
        raise DriverError(
            f"OCAM2K descrambling table {os.fspath(path)!r}: raw pixel {dup} is given to image "
            f"pixels {where[0]} and {where[1]}; {table.size - values.size} entries repeat an "
            f"earlier one (every image pixel needs its own raw pixel: a corrupt file?)"
        )
    return table.astype(np.intp)


class Descrambler:
    """Reorders raw OCAM2K pixels into the image: ``image[i] = raw[table[i]]``.

    Parameters
    ----------
    table : array_like of int, 1-D
        Raw pixel index of each image pixel, row-major.
    shape : tuple of int
        Image shape (rows, cols); its size must equal the table's length.
    """

    def __init__(self, table: np.ndarray, shape: tuple[int, int]):
        table = np.asarray(table)
        if table.ndim != 1 or not np.issubdtype(table.dtype, np.integer):
            raise ValueError(f"descrambling table must be a 1-D integer array, got {table.dtype} {table.shape}")
        shape = tuple(int(n) for n in shape)
        if table.size != math.prod(shape):
            raise ValueError(f"descrambling table has {table.size} entries, image {shape} has {math.prod(shape)}")
        if table.size and table.min() < 0:
            raise ValueError(f"descrambling table has a negative index {int(table.min())}")
        self.table = table.astype(np.intp)
        self.shape = shape
        self.min_raw_pixels = max(int(self.table.max()) + 1, FRAME_NUMBER_BYTE_OFFSET // 2 + 2)

    def descramble(self, raw: np.ndarray, out: np.ndarray) -> int:
        """Descramble one raw frame.

        Parameters
        ----------
        raw : numpy.ndarray of uint16, 1-D
            Raw frame pixels.
        out : numpy.ndarray of uint16, C-contiguous, shape `shape`
            Receives the image.

        Returns
        -------
        int
            The camera's frame number read from the raw frame.
        """
        if raw.ndim != 1 or raw.size < self.min_raw_pixels:
            raise ValueError(
                f"raw frame must be 1-D with at least {self.min_raw_pixels} pixels, got shape {raw.shape}"
            )
        if out.shape != self.shape or out.dtype != raw.dtype or not out.flags.c_contiguous:
            raise ValueError(
                f"out must be a C-contiguous {raw.dtype} array of shape {self.shape}, "
                f"got {out.dtype} {out.shape}"
            )
        # Indices were checked against the raw size above, so 'clip' never clips;
        # it avoids the temporary copy that mode='raise' makes with out=.
        np.take(raw, self.table, out=out.reshape(-1), mode="clip")
        return frame_number_from_raw(raw)


class FrameCounter:
    """Turns the camera's frame numbers into counts of skipped frames.

    The first frame skips nothing. A step of *d* frames forward (modulo 2**32,
    so the int32 wrap from 2**31 - 1 to -2**31 is a step of 1) skipped
    *d - 1* frames. A repeated number skips nothing and counts in `repeats`;
    a step backwards (a camera restart) resynchronises and counts in
    `resyncs`.

    Attributes
    ----------
    frames : int
        Frame numbers seen.
    skipped_total : int
        Frames skipped in all.
    last : int or None
        The last frame number seen.
    """

    def __init__(self):
        self.reset()

    MAX_GAP = 1 << 24
    """A forward step longer than this (77 minutes at 3620 frames/s) is not a gap."""

    def reset(self) -> None:
        """Forget the history: the next frame is a first frame."""
        self.last: int | None = None
        self.sequence: int | None = None
        self.frames = 0
        self.skipped_total = 0
        self.repeats = 0
        self.resyncs = 0

    def update(self, frame_number: int) -> int:
        """Account for one frame.

        Parameters
        ----------
        frame_number : int
            The camera's (int32) frame number.

        Returns
        -------
        int
            Frames skipped between the previous frame and this one.

        Notes
        -----
        `sequence` is the frame number continued as a 64-bit count: equal to
        the camera's number (as unsigned 32-bit) from the first frame, it
        goes on past the int32 wrap (2^31 frames: 6.9 days at 3620 frames/s)
        and never goes back. A step back (the camera restarted its count)
        or forward by more than `MAX_GAP` (a garbled number) is a resync:
        no frame counted as skipped, and `sequence` moves on by one.
        """
        self.frames += 1
        previous, self.last = self.last, int(frame_number)
        if previous is None:
            self.sequence = self.last & 0xFFFFFFFF
            return 0
        step = (self.last - previous) % (1 << 32)
        if step == 0:
            self.repeats += 1
            return 0
        if step > self.MAX_GAP:
            self.resyncs += 1
            self.sequence += 1
            return 0
        self.sequence += step
        self.skipped_total += step - 1
        return step - 1


class PdvChannel:
    """Thin ctypes wrapper of the EDT PDV C library (libpdv) for one channel.

    Each method is the C function of the same name applied to this channel's
    ``PdvDev *`` handle; out-parameters are returned instead.

    Parameters
    ----------
    library : str
        Shared library to load.
    config_key : str
        Configuration key that selects the camera driver, named in errors.

    Raises
    ------
    DriverUnavailable
        The library cannot be loaded.
    """

    def __init__(self, library: str = "libpdv.so", config_key: str = "camera.driver"):
        try:
            lib = ctypes.CDLL(library)
        except OSError as exc:
            raise missing_sdk(f"The EDT PDV C library {library!r} (libpdv, EDT PDV)", config_key, cause=exc) from exc
        p = ctypes.c_void_p
        signatures = {
            "pdv_open_channel": (p, [ctypes.c_char_p, ctypes.c_int, ctypes.c_int]),
            "pdv_get_imagesize": (ctypes.c_int, [p]),
            "pdv_multibuf": (ctypes.c_int, [p, ctypes.c_int]),
            "pdv_set_timeout": (ctypes.c_int, [p, ctypes.c_int]),
            "pdv_start_images": (None, [p, ctypes.c_int]),
            "pdv_start_image": (None, [p]),
            "pdv_wait_last_image_timed": (p, [p, ctypes.POINTER(ctypes.c_uint)]),
            "pdv_timeouts": (ctypes.c_int, [p]),
            "pdv_timeout_restart": (ctypes.c_int, [p, ctypes.c_int]),
            "pdv_serial_command": (ctypes.c_int, [p, ctypes.c_char_p]),
            "pdv_serial_read": (ctypes.c_int, [p, ctypes.c_char_p, ctypes.c_int]),
            "pdv_serial_wait": (ctypes.c_int, [p, ctypes.c_int, ctypes.c_int]),
            "pdv_close": (ctypes.c_int, [p]),
        }
        for name, (restype, argtypes) in signatures.items():
            try:
                fn = getattr(lib, name)
            except AttributeError as exc:
                raise missing_sdk(
                    f"The EDT PDV C library {library!r} (libpdv, EDT PDV) without {name}", config_key, cause=exc
                ) from exc
            fn.restype, fn.argtypes = restype, argtypes
        self._lib = lib
        self._dev = None
        self._image_size = 0

    def _handle(self):
        if self._dev is None:
            raise DriverError("EDT PDV channel is not open")
        return self._dev

    def pdv_open_channel(self, edt_devname: str, unit: int, channel: int) -> None:
        """Open ``edt_devname`` unit/channel; raises DriverError on failure."""
        dev = self._lib.pdv_open_channel(edt_devname.encode("ascii"), unit, channel)
        if not dev:
            raise DriverError(
                f"pdv_open_channel({edt_devname!r}, unit={unit}, channel={channel}) failed: "
                f"is the frame grabber present and configured (initcam)?"
            )
        self._dev = dev
        self._image_size = self._lib.pdv_get_imagesize(dev)

    def pdv_get_imagesize(self) -> int:
        """Bytes per image, as configured in the frame grabber."""
        return self._lib.pdv_get_imagesize(self._handle())

    def pdv_multibuf(self, numbufs: int) -> int:
        """Allocate `numbufs` ring buffers; 0 on success."""
        return self._lib.pdv_multibuf(self._handle(), numbufs)

    def pdv_set_timeout(self, value: int) -> int:
        """Set the image timeout in milliseconds."""
        return self._lib.pdv_set_timeout(self._handle(), value)

    def pdv_start_images(self, count: int) -> None:
        """Queue `count` image acquisitions."""
        self._lib.pdv_start_images(self._handle(), count)

    def pdv_start_image(self) -> None:
        """Queue one image acquisition."""
        self._lib.pdv_start_image(self._handle())

    def pdv_wait_last_image_timed(self) -> tuple[np.ndarray, tuple[int, int]]:
        """Wait for the newest image.

        Returns
        -------
        image : numpy.ndarray of uint8
            The image bytes, a view of the frame grabber's ring buffer (valid
            until that buffer is reused).
        timep : tuple of int
            DMA time stamp (seconds, nanoseconds).
        """
        timep = (ctypes.c_uint * 2)()
        ptr = self._lib.pdv_wait_last_image_timed(self._handle(), timep)
        if not ptr:
            raise DriverError("pdv_wait_last_image_timed returned NULL")
        buf = (ctypes.c_ubyte * self._image_size).from_address(ptr)
        return np.frombuffer(buf, dtype=np.uint8), (int(timep[0]), int(timep[1]))

    def pdv_timeouts(self) -> int:
        """Number of image timeouts since the channel was opened."""
        return self._lib.pdv_timeouts(self._handle())

    def pdv_timeout_restart(self, restart: int) -> int:
        """Clean up after a timeout, restarting acquisition if `restart`."""
        return self._lib.pdv_timeout_restart(self._handle(), restart)

    def pdv_serial_command(self, cmd: str) -> int:
        """Send an ASCII command to the camera; negative on error."""
        return self._lib.pdv_serial_command(self._handle(), cmd.encode("ascii"))

    def pdv_serial_read(self, size: int) -> str:
        """Read up to `size` bytes of serial reply (returned as text)."""
        buf = ctypes.create_string_buffer(size + 1)
        n = self._lib.pdv_serial_read(self._handle(), buf, size)
        return buf.raw[: max(n, 0)].decode("ascii", errors="replace")

    def pdv_serial_wait(self, msecs: int, count: int) -> int:
        """Wait up to `msecs` ms for `count` bytes; returns the bytes available."""
        return self._lib.pdv_serial_wait(self._handle(), msecs, count)

    def pdv_close(self) -> int:
        """Close the channel."""
        dev, self._dev = self._dev, None
        return self._lib.pdv_close(dev) if dev is not None else 0


class OCAM2KCamera(CameraDriver):
    """OCAM2K WFS camera read through an EDT PDV frame grabber.

    Parameters
    ----------
    descrambling_file : str or path-like
        The vendor's descrambling table for this `binning`.
    unit, channel : int
        EDT frame-grabber unit and channel.
    binning : {1, 2}
        1: 240x240 pixels (raw height 121); 2: 2x2 binning, 120x120 (raw height 62).
        The EDT configuration loaded in the frame grabber must match.
    num_buffers : int
        Frame-grabber ring buffers.
    fps : int, optional
        Frame rate in frames per second, sent with ``fps N`` at `open`.
    em_gain : int, optional
        EM gain (1..600), sent with ``gain N`` at `open`.
    serial_timeout_s : float
        Longest wait for the first byte of a serial reply, in seconds.
    serial_gap_s : float
        A serial reply is complete when no byte arrives for this long, in seconds.
    sdk : callable, optional
        Returns a `PdvChannel`-like object; default `PdvChannel` (loads libpdv).
    config_key : str
        Configuration key that selects this driver, named in errors.
    edt_devname : str
        EDT device name given to ``pdv_open_channel``.
    """

    dtype = np.dtype(np.uint16)

    def __init__(
        self,
        *,
        descrambling_file: str | os.PathLike,
        unit: int = 0,
        channel: int = 0,
        binning: int = 1,
        num_buffers: int = 64,
        fps: int | None = None,
        em_gain: int | None = None,
        serial_timeout_s: float = 1.0,
        serial_gap_s: float = 0.05,
        sdk: Callable[[], PdvChannel] | None = None,
        config_key: str = "camera.driver",
        edt_devname: str = "pdv",
    ):
        if binning not in MODES:
            raise ValueError(f"OCAM2K binning must be one of {sorted(MODES)}, got {binning!r}")
        if num_buffers < 1:
            raise ValueError(f"num_buffers must be at least 1, got {num_buffers}")
        if em_gain is not None:
            self._check_em_gain(em_gain)
        if fps is not None:
            self._check_fps(fps, binning)
        self.shape, self.raw_height = MODES[binning]
        self.raw_pixels = RAW_ROW_PIXELS * self.raw_height
        self.descrambling_file = os.fspath(descrambling_file)
        self.unit, self.channel, self.binning = int(unit), int(channel), int(binning)
        self.num_buffers = int(num_buffers)
        self.fps = fps
        self.em_gain = em_gain
        self.serial_timeout_s = float(serial_timeout_s)
        self.serial_gap_s = float(serial_gap_s)
        self._sdk = sdk if sdk is not None else functools.partial(PdvChannel, config_key=config_key)
        self._edt_devname = edt_devname
        self._pdv = None
        self._descrambler: Descrambler | None = None
        self._timeout_ms: int | None = None
        self._timeouts_seen = 0
        self.timeouts_total = 0
        self.counter = FrameCounter()
        self._last_gap_log_s = -math.inf
        self._gaps_unlogged = 0

    # --- connection -----------------------------------------------------

    def open(self) -> None:
        """Load the descrambling table, open the frame grabber, set fps and gain, start.

        Raises
        ------
        DriverUnavailable
            libpdv cannot be loaded.
        DriverError
            Bad table file, frame grabber not configured for this mode, or a
            serial command failed.
        """
        if self._pdv is not None:
            return
        table = load_descrambling_table(self.descrambling_file, math.prod(self.shape), self.raw_pixels)
        self._descrambler = Descrambler(table, self.shape)
        pdv = self._sdk()
        pdv.pdv_open_channel(self._edt_devname, self.unit, self.channel)
        self._pdv = pdv
        try:
            size = pdv.pdv_get_imagesize()
            if size != RAW_WIDTH_BYTES * self.raw_height:
                raise DriverError(
                    f"EDT unit {self.unit} channel {self.channel} is configured for {size}-byte frames; "
                    f"OCAM2K binning {self.binning} needs {RAW_WIDTH_BYTES} x {self.raw_height} = "
                    f"{RAW_WIDTH_BYTES * self.raw_height} bytes: load the matching EDT camera config"
                )
            if pdv.pdv_multibuf(self.num_buffers) != 0:
                raise DriverError(f"pdv_multibuf({self.num_buffers}) failed on EDT unit {self.unit}")
            self._timeouts_seen = pdv.pdv_timeouts()
            self._timeout_ms = None
            if self.fps is not None:
                self.set_fps(self.fps)
            if self.em_gain is not None:
                self.set_em_gain(self.em_gain)
            self.counter.reset()
            pdv.pdv_start_images(self.num_buffers)
        except BaseException:
            self.close()
            raise
        log.info("OCAM2K open: EDT unit %d channel %d, %dx%d", self.unit, self.channel, *self.shape)

    def close(self) -> None:
        """Close the frame-grabber channel."""
        pdv, self._pdv = self._pdv, None
        if pdv is not None:
            pdv.pdv_close()

    def _channel(self):
        if self._pdv is None:
            raise DriverError("OCAM2K camera is not open")
        return self._pdv

    # --- frames ---------------------------------------------------------

    @property
    def frame_timeout_s(self) -> float:
        """A few frame periods at `fps` (:func:`drivers.base.frame_timeout_for`: 0.1 s at
        kHz rates, 0.35 s at 10 frames/s, 1.5 s at 1 or 2), recomputed when `set_fps`
        changes it; 1.5 s, the most, when `fps` is not known (the camera's own rate is
        left). A fixed 0.1 s timed out every read of a camera run slower than 10
        frames/s, as for an alignment."""
        return frame_timeout_for(self.fps)

    def read(self, timeout_s: float) -> CameraFrame:
        """Block for the newest frame and descramble it.

        Parameters
        ----------
        timeout_s : float
            Longest wait in seconds (rounded up to whole milliseconds).

        Returns
        -------
        CameraFrame
            A new uint16 image (not shared with later reads), the DMA time
            stamp in ns, the camera's frame number and the frames skipped.

        Raises
        ------
        CameraTimeout
            The frame grabber timed out, or returned the previous frame again.
        """
        pdv = self._channel()
        timeout_ms = max(1, math.ceil(timeout_s * 1000))
        if timeout_ms != self._timeout_ms:
            pdv.pdv_set_timeout(timeout_ms)
            self._timeout_ms = timeout_ms
        data, (seconds, nanoseconds) = pdv.pdv_wait_last_image_timed()
        pdv.pdv_start_image()
        timeouts = pdv.pdv_timeouts()
        if timeouts != self._timeouts_seen:
            self._timeouts_seen = timeouts
            self.timeouts_total += 1
            pdv.pdv_timeout_restart(1)
            raise CameraTimeout(
                f"OCAM2K (EDT unit {self.unit} channel {self.channel}): no frame within "
                f"{timeout_s:.3g} s" + ("" if self.fps is None else f" at {self.fps} frames/s")
            )
        try:
            raw = np.frombuffer(data, dtype="<u2", count=self.raw_pixels)
        except ValueError:
            raise DriverError(
                f"OCAM2K (EDT unit {self.unit} channel {self.channel}): the frame grabber gave "
                f"a {len(data)}-byte buffer, a raw frame is {2 * self.raw_pixels} bytes"
            ) from None
        frame_number = frame_number_from_raw(raw)
        if frame_number == self.counter.last:
            raise CameraTimeout(
                f"OCAM2K (EDT unit {self.unit} channel {self.channel}): no new frame within "
                f"{timeout_s:.3g} s (frame number {frame_number} again)"
            )
        image = np.empty(self.shape, dtype=self.dtype)
        self._descrambler.descramble(raw, image)
        previous, resyncs = self.counter.last, self.counter.resyncs
        skipped = self.counter.update(frame_number)
        if skipped:
            self._log_gap(frame_number, skipped)
        elif self.counter.resyncs != resyncs:
            log.warning("OCAM2K frame number jumped from %d to %d: not counted as skipped "
                        "frames (camera restarted, or a garbled frame header); %d such jumps",
                        previous, frame_number, self.counter.resyncs)
        return CameraFrame(
            image=image,
            acquisition_time_ns=seconds * 1_000_000_000 + nanoseconds,
            frame_number=frame_number,
            skipped=skipped,
            sequence=self.counter.sequence,
        )

    def _log_gap(self, frame_number: int, skipped: int) -> None:
        # At kHz rates a bad link could log thousands of lines a second: one line
        # per second at most, with the count of gaps not logged in between.
        now = time.monotonic()
        if now - self._last_gap_log_s >= 1.0:
            log.warning(
                "OCAM2K skipped %d frame(s) before frame %d (%d earlier gaps not logged; %d skipped in all)",
                skipped, frame_number, self._gaps_unlogged, self.counter.skipped_total,
            )
            self._last_gap_log_s = now
            self._gaps_unlogged = 0
        else:
            self._gaps_unlogged += 1

    def capture_dark(self, n_frames: int, timeout_s: float | None = None) -> np.ndarray:
        """Average `n_frames` frames (block the light first: the OCAM2K has no shutter).

        Parameters
        ----------
        n_frames : int
            Frames to average.
        timeout_s : float, optional
            Timeout for each frame in seconds; default `frame_timeout_s` (it was 1 s,
            short of a frame at 1 frame/s).

        Returns
        -------
        numpy.ndarray of float64, shape `shape`
            Mean frame in ADU.
        """
        if n_frames < 1:
            raise ValueError(f"n_frames must be at least 1, got {n_frames}")
        if timeout_s is None:
            timeout_s = self.frame_timeout_s
        total = np.zeros(self.shape, dtype=np.float64)
        for _ in range(n_frames):
            total += self.read(timeout_s).image
        return total / n_frames

    # --- serial commands ------------------------------------------------

    def serial_command(self, command: str) -> str:
        """Send a serial command to the camera and return its reply text.

        Raises
        ------
        DriverError
            The command could not be sent or no reply arrived within
            `serial_timeout_s`.
        """
        pdv = self._channel()
        pdv.pdv_serial_read(512)  # drop anything left from an earlier exchange
        if pdv.pdv_serial_command(command) < 0:
            raise DriverError(f"OCAM2K: pdv_serial_command({command!r}) failed")
        available = pdv.pdv_serial_wait(max(1, round(self.serial_timeout_s * 1000)), 1)
        if available <= 0:
            raise DriverError(f"OCAM2K: no reply to {command!r} within {self.serial_timeout_s} s")
        # a reply ends at a pause; a line that never pauses (noise, a stuck UART) must not
        # hold the camera's start for ever
        deadline = time.monotonic() + self.serial_timeout_s + 1.0
        reply, size = [], 0
        while available > 0:
            part = pdv.pdv_serial_read(max(available, 1))
            reply.append(part)
            size += len(part)
            if size > MAX_SERIAL_REPLY or time.monotonic() > deadline:
                text = "".join(reply)
                raise DriverError(
                    f"OCAM2K: the reply to {command!r} did not end ({size} characters in "
                    f"{self.serial_timeout_s + 1.0:.1f} s, no pause of {self.serial_gap_s} s): "
                    f"{text[:120]!r}..."
                )
            available = pdv.pdv_serial_wait(max(1, round(self.serial_gap_s * 1000)), 1)
        return "".join(reply)

    def set_fps(self, fps: int) -> str:
        """Set the frame rate with ``fps N``.

        Parameters
        ----------
        fps : int
            Frames per second, positive.

        Returns
        -------
        str
            The camera's reply (not parsed: its format is not documented here).
        """
        fps = self._check_fps(fps, self.binning)
        reply = self.serial_command(f"fps {fps}")
        if re.search(r"error|invalid|out of range|unknown", reply, re.IGNORECASE):
            raise DriverError(f"OCAM2K refused fps {fps}: reply {reply!r}")
        self.fps = fps
        return reply

    @staticmethod
    def _check_fps(fps, binning: int) -> int:
        high = MAX_FPS[binning]
        try:
            valid = int(fps) == fps and 1 <= fps <= high
        except (TypeError, ValueError, OverflowError):
            valid = False
        if not valid:
            raise ValueError(f"OCAM2K fps must be an integer in 1..{high} with binning "
                             f"{binning}, got {fps!r}")
        return int(fps)

    @staticmethod
    def _check_em_gain(gain) -> int:
        low, high = EM_GAIN_RANGE
        try:
            valid = int(gain) == gain and low <= gain <= high
        except (TypeError, ValueError):
            valid = False
        if not valid:
            raise ValueError(f"OCAM2K EM gain must be an integer in {low}..{high}, got {gain!r}")
        return int(gain)

    def set_em_gain(self, gain: int) -> None:
        """Set the EM gain with ``gain N`` and check the reply ``Gain set to N``.

        Parameters
        ----------
        gain : int
            EM gain, 1..600.

        Raises
        ------
        ValueError
            `gain` out of range (nothing is sent).
        DriverError
            The reply does not confirm `gain`; the message quotes it.
        """
        gain = self._check_em_gain(gain)
        reply = self.serial_command(f"gain {gain}")
        confirmed = re.findall(r"Gain set to\s+(-?\d+)", reply)
        if not confirmed or int(confirmed[-1]) != gain:
            raise DriverError(f"OCAM2K did not confirm EM gain {gain}: reply {reply!r}")
        self.em_gain = gain

    def temperature(self) -> dict[str, float]:
        """Read the camera temperatures with ``temp``.

        Assumes the reply lists readings as ``NAME[value]`` (e.g.
        ``CCD[-45.2] CPU[43]``); values are returned as the camera reports
        them, keyed by lower-case name, without unit conversion.

        Raises
        ------
        DriverError
            No ``NAME[value]`` reading in the reply; the message quotes it.
        """
        reply = self.serial_command("temp")
        readings = {
            name.lower(): float(value)
            for name, value in re.findall(r"([A-Za-z_]+)\s*\[\s*([-+]?\d+(?:\.\d*)?)\s*\]", reply)
        }
        if not readings:
            raise DriverError(f"OCAM2K: no temperature readings in reply to 'temp': {reply!r}")
        return readings

    def protection_reset(self) -> str:
        """Clear the camera's EM protection with ``protection reset``; returns the reply."""
        return self.serial_command("protection reset")

    # --- status ---------------------------------------------------------

    def status(self) -> dict:
        """JSON-serialisable state: frames, skipped frames, timeouts, mode."""
        return {
            "driver": type(self).__name__,
            "open": self._pdv is not None,
            "mode": f"{self.shape[0]}x{self.shape[1]}" + (" (2x2 binning)" if self.binning == 2 else ""),
            "binning": self.binning,
            "unit": self.unit,
            "channel": self.channel,
            "fps": self.fps,
            "em_gain": self.em_gain,
            "frames": self.counter.frames,
            "skipped_total": self.counter.skipped_total,
            "frame_number_jumps": self.counter.resyncs,
            "repeated_frames": self.counter.repeats,
            "timeouts_total": self.timeouts_total,
            "frame_timeout_s": self.frame_timeout_s,
            "last_frame_number": self.counter.last,
        }
