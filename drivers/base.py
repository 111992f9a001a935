"""Driver interfaces the daemon is written against.

A camera driver delivers descrambled frames with their acquisition time and
the number of frames missed since the previous read. A deformable-mirror
driver accepts a displacement map in micrometres of DM surface (the MagAO-X
``dmXXdisp`` convention), refuses non-finite commands, and keeps the
saturation statistics from which the daemon decides to open the loop.

Vendor SDKs are imported lazily by each driver's ``open()``; when one is
missing the driver raises `DriverUnavailable` with a message built by
`missing_sdk`.
"""

from __future__ import annotations

import abc
import contextlib
import logging
import math
import numbers
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

log = logging.getLogger(__name__)


class DriverError(Exception):
    """A hardware driver failed: the device, its SDK or its configuration."""


def worth_logging(count: int) -> bool:
    """Whether the ``count``-th occurrence of a recurring problem is logged: the 1st,
    10th and 100th, then every 1000th, so a persistent one neither floods the log
    nor goes quiet."""
    return count in (1, 10, 100) or count % 1000 == 0


class CommandRefused(DriverError):
    """A DM command the driver will not send (its reason in the message); the mirror
    holds its last good shape, as for NaN."""


ABSURD_FULL_SCALES = 10.0
"""A DM command further than this many times its full range from anything the mirror
can do is refused rather than clipped: no servo asks for it, and clipping one such value
after the ALPAO's mean removal would drive every other actuator to its stop."""


@contextlib.contextmanager
def released_on_failure(release: Callable[[], object], what: str):
    """Run the block; if it fails, call ``release()`` (the SDK's close of a handle just
    opened), log a failure of that too, and re-raise the first."""
    try:
        yield
    except BaseException:
        try:
            release()
        except Exception as exc:  # noqa: BLE001 - the first failure is the one raised
            log.error("%s after a failed open failed too: %s", what, exc)
        raise


def check_calibration(name: str, value) -> float:
    """A DM calibration constant (stroke, gain, volume factor): a finite positive number."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) \
            or not 0 < value < math.inf:
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    return float(value)


class DriverUnavailable(DriverError):
    """The vendor SDK a driver needs cannot be imported or loaded.

    Built by :func:`missing_sdk`: ``problem`` is what is missing and why
    (without the way out), ``config_key`` the key that selects the driver.
    """

    def __init__(self, message: str, problem: str | None = None, config_key: str | None = None):
        super().__init__(message)
        self.problem = problem if problem is not None else message
        self.config_key = config_key


class CameraTimeout(DriverError):
    """No new camera frame arrived within the requested time."""


def missing_sdk(what: str, config_key: str, cause: BaseException | None = None) -> DriverUnavailable:
    """Build the error raised when a vendor SDK is missing.

    Parameters
    ----------
    what : str
        The SDK and how it was looked for, e.g. ``"ALPAO SDK Python module
        'asdk' (also tried 'Lib64.asdk')"``.
    config_key : str
        The configuration key that selects this driver, e.g.
        ``"dms.woofer.driver"``.
    cause : BaseException, optional
        The import or load error, quoted in the message.

    Returns
    -------
    DriverUnavailable
        The error, to be raised by the caller.
    """
    reason = f": {cause}" if cause is not None else ""
    problem = f"{what} is not available{reason}"
    return DriverUnavailable(
        f"{problem}. It ships with the hardware and cannot be installed from a package "
        f"registry; install it on the RTC computer, or use the simulated driver: "
        f"{simulate_hint([config_key])}.", problem=problem, config_key=config_key)


def simulate_hint(config_keys) -> str:
    """How to run on simulated drivers instead of those behind ``config_keys``."""
    keys = [f"`{k}: sim`" for k in config_keys]
    keys = keys[0] if len(keys) == 1 else ", ".join(keys[:-1]) + " and " + keys[-1]
    return (f"set {keys} in the configuration, or add `--simulate` to the rtcd command "
            f"(`rtcd start --simulate`, `rtcd calibrate --simulate`, `rtcd dataset "
            f"--simulate`)")


@dataclass
class CameraFrame:
    """One camera frame.

    Attributes
    ----------
    image : numpy.ndarray
        The descrambled image, shape ``CameraDriver.shape``, in camera counts
        (ADU).
    acquisition_time_ns : int
        Acquisition time stamp in nanoseconds, as reported by the frame
        grabber (or the clock of a simulated camera).
    frame_number : int
        The camera's own frame counter.
    skipped : int
        Frames missed since the previous read, from gaps in the camera's frame
        numbers (0 for the first frame read).
    sequence : int, optional
        The frame number as a count that never decreases and never wraps
        (written to the stream's cnt1); default `frame_number`, for cameras
        whose counter already is one.
    """

    image: np.ndarray
    acquisition_time_ns: int
    frame_number: int
    skipped: int
    sequence: int | None = None


FRAME_TIMEOUT_PERIODS = 3
"""The camera process waits this many frame periods for a frame before it calls it a
timeout (the OCAM2K delivers a frame 1-2 frame times after its exposure ends) ..."""
FRAME_TIMEOUT_MARGIN_S = 0.05
"""... plus this margin (the scheduler, the frame grabber's DMA), s ..."""
FRAME_TIMEOUT_FLOOR_S = 0.1
"""... and never less than this, s: at kHz rates a stalled camera is reported within a
tenth of a second, as it was before the timeout followed the frame rate ..."""
FRAME_TIMEOUT_CAP_S = 1.5
"""... nor more than this, s: a read blocks the camera process's stop for that long, and
the daemon kills a process that has not stopped 3 s after SIGTERM (at 1 frame/s, the
slowest the OCAM2K takes, this is 1.5 frame periods)."""


def frame_timeout_for(rate_hz: float | None) -> float:
    """The longest wait for one frame of a camera running at ``rate_hz`` frames/s, s:
    :data:`FRAME_TIMEOUT_PERIODS` periods plus :data:`FRAME_TIMEOUT_MARGIN_S`, within
    :data:`FRAME_TIMEOUT_FLOOR_S` .. :data:`FRAME_TIMEOUT_CAP_S`; the cap when the rate
    is not known (None)."""
    if rate_hz is None or not rate_hz > 0:
        return FRAME_TIMEOUT_CAP_S
    wait = FRAME_TIMEOUT_PERIODS / float(rate_hz) + FRAME_TIMEOUT_MARGIN_S
    return min(FRAME_TIMEOUT_CAP_S, max(FRAME_TIMEOUT_FLOOR_S, wait))


class CameraDriver(abc.ABC):
    """A camera that delivers frames one at a time.

    Attributes
    ----------
    shape : tuple of int
        Image shape (rows, columns) in pixels.
    dtype : numpy.dtype
        Pixel type of `CameraFrame.image`.
    """

    shape: tuple[int, int]
    dtype: np.dtype

    @property
    def frame_timeout_s(self) -> float:
        """The timeout the camera process gives each :meth:`read`, s: a few frame periods
        of a driver that knows its frame rate (:func:`frame_timeout_for`), else
        :data:`FRAME_TIMEOUT_FLOOR_S`. Read before every frame, so it follows a frame
        rate changed at run time."""
        return FRAME_TIMEOUT_FLOOR_S

    @abc.abstractmethod
    def open(self) -> None:
        """Connect to the camera and start acquisition."""

    @abc.abstractmethod
    def read(self, timeout_s: float) -> CameraFrame:
        """Block until the next frame.

        Parameters
        ----------
        timeout_s : float
            Longest wait for a new frame, in seconds.

        Returns
        -------
        CameraFrame
            The newest frame.

        Raises
        ------
        CameraTimeout
            No new frame arrived within `timeout_s`.
        """

    @abc.abstractmethod
    def close(self) -> None:
        """Stop acquisition and release the camera. Safe to call twice."""

    @abc.abstractmethod
    def status(self) -> dict:
        """JSON-serialisable state: frame counts, skipped frames, mode."""

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


class SaturationMonitor:
    """The MagAO-X rule for opening the loop on persistent DM saturation.

    Time is cut into consecutive intervals ``[k * interval_s, (k + 1) *
    interval_s)`` of the clock that `update` is given; the first interval
    after a reset may therefore be partial, and it is judged like the others.
    A frame is *saturated* when more than `actuator_fraction` of the actuators
    were clipped. An interval is *saturated* when at least `frame_fraction` of
    its frames were. After `n_intervals` consecutive saturated intervals the
    monitor trips, and stays tripped until `reset`.

    An interval is judged when it ends, i.e. at the first update that falls in
    a later interval; an interval without any frame breaks the run.

    Parameters
    ----------
    n_actuators : int
        Number of actuators of the DM.
    interval_s : float
        Interval length in seconds.
    n_intervals : int
        Number of consecutive saturated intervals that trip the monitor.
    actuator_fraction : float
        A frame is saturated when strictly more than this fraction of the
        actuators were clipped.
    frame_fraction : float
        An interval is saturated when at least this fraction of its frames
        were saturated.
    """

    def __init__(
        self,
        n_actuators: int,
        interval_s: float = 0.1,
        n_intervals: int = 10,
        actuator_fraction: float = 1.0 / 3.0,
        frame_fraction: float = 0.95,
    ):
        if n_actuators < 1:
            raise ValueError(f"n_actuators must be at least 1, got {n_actuators}")
        if not interval_s > 0:
            raise ValueError(f"interval_s must be positive, got {interval_s}")
        if n_intervals < 1:
            raise ValueError(f"n_intervals must be at least 1, got {n_intervals}")
        if not 0 <= actuator_fraction < 1:
            raise ValueError(f"actuator_fraction must be in [0, 1), got {actuator_fraction}")
        if not 0 < frame_fraction <= 1:
            raise ValueError(f"frame_fraction must be in (0, 1], got {frame_fraction}")
        self.n_actuators = int(n_actuators)
        self.interval_s = float(interval_s)
        self.n_intervals = int(n_intervals)
        self.actuator_fraction = float(actuator_fraction)
        self.frame_fraction = float(frame_fraction)
        # "More than a third of 99" must not count 33: compare with a margin
        # well below one actuator so that rounding in the product cannot decide.
        self._actuator_threshold = self.actuator_fraction * self.n_actuators + 1e-9
        self.reset()

    def reset(self) -> None:
        """Forget all history and clear the trip."""
        self._interval_index: int | None = None
        self._frames = 0
        self._saturated_frames = 0
        self.consecutive_intervals = 0
        self.tripped = False

    def update(self, n_saturated: int, now_s: float) -> bool:
        """Account for one DM command.

        Parameters
        ----------
        n_saturated : int
            Number of actuators clipped in this command.
        now_s : float
            Time of the command in seconds, from a monotonic clock.

        Returns
        -------
        bool
            Whether the monitor is tripped.

        Raises
        ------
        ValueError
            `now_s` falls in an interval before the current one.
        """
        index = math.floor(now_s / self.interval_s)
        if self._interval_index is None:
            self._interval_index = index
        elif index < self._interval_index:
            raise ValueError(
                f"time went backwards: now_s={now_s} is before the current saturation "
                f"interval (started at {self._interval_index * self.interval_s} s)"
            )
        elif index > self._interval_index:
            self._close_interval()
            if index > self._interval_index + 1:
                self.consecutive_intervals = 0  # intervals without frames in between
            self._interval_index = index
        self._frames += 1
        if n_saturated > self._actuator_threshold:
            self._saturated_frames += 1
        return self.tripped

    def _close_interval(self) -> None:
        saturated = self._frames > 0 and (
            self._saturated_frames >= self.frame_fraction * self._frames - 1e-9
        )
        self.consecutive_intervals = self.consecutive_intervals + 1 if saturated else 0
        if self.consecutive_intervals >= self.n_intervals:
            self.tripped = True
        self._frames = 0
        self._saturated_frames = 0


class DMDriver(abc.ABC):
    """A deformable mirror commanded in micrometres of surface displacement.

    `send` is implemented here: it refuses non-finite commands and keeps
    saturation statistics; subclasses implement `_send`, which converts the
    displacement to the vendor's command, sends it and returns the number of
    clipped actuators.

    Parameters
    ----------
    shape : tuple of int
        Shape of the displacement map (the ``dmXXdisp`` stream), e.g. (11, 11).
    n_actuators : int
        Number of active actuators.
    saturation_monitor : SaturationMonitor, optional
        The trip rule; default the MagAO-X rule for `n_actuators`.
    clock : callable, optional
        Returns the time in seconds for the saturation monitor; default
        `time.monotonic`.

    Attributes
    ----------
    sent_total : int
        Commands sent to the DM.
    refused_total : int
        Commands refused because they contained NaN or Inf.
    saturated_last : int
        Actuators clipped in the last command sent.
    saturated_frames_total : int
        Commands sent in which at least one actuator was clipped.
    """

    shape: tuple[int, int]
    n_actuators: int

    def __init__(
        self,
        shape: tuple[int, int],
        n_actuators: int,
        *,
        saturation_monitor: SaturationMonitor | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.shape = tuple(int(n) for n in shape)
        self.n_actuators = int(n_actuators)
        self.saturation_monitor = (
            saturation_monitor if saturation_monitor is not None else SaturationMonitor(self.n_actuators)
        )
        self._clock = clock
        self.sent_total = 0
        self.refused_total = 0
        self.saturated_last = 0
        self.saturated_frames_total = 0
        self._refused_in_burst = 0

    @abc.abstractmethod
    def open(self) -> None:
        """Connect to the DM."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the DM (vendor reset/zero, then disconnect). Safe to call twice."""

    @abc.abstractmethod
    def _send(self, displacement: np.ndarray) -> int:
        """Convert and send one finite displacement map.

        Parameters
        ----------
        displacement : numpy.ndarray
            Surface displacement in micrometres, float64, shape `shape`. Must
            not be modified.

        Returns
        -------
        int
            Number of actuators clipped to the DM's range.
        """

    @property
    def tripped(self) -> bool:
        """Whether persistent saturation tripped the monitor (the loop should open)."""
        return self.saturation_monitor.tripped

    def reset_trip(self) -> None:
        """Clear the saturation trip and its history."""
        self.saturation_monitor.reset()

    def send(self, displacement: np.ndarray) -> bool:
        """Send a displacement map unless it contains NaN or Inf.

        Parameters
        ----------
        displacement : numpy.ndarray
            Surface displacement in micrometres, shape `shape`.

        Returns
        -------
        bool
            True if sent; False if refused (non-finite values, or the driver's
            own refusal, `CommandRefused`: an absurd value), in which case the
            DM holds its last good shape.

        Raises
        ------
        ValueError
            `displacement` does not have shape `shape`.
        """
        displacement = np.asarray(displacement, dtype=np.float64)
        if displacement.shape != self.shape:
            raise ValueError(
                f"{type(self).__name__}: displacement has shape {displacement.shape}, "
                f"expected {self.shape}"
            )
        # one reduction, no temporary array: the sum is finite exactly when every value is
        # (for displacements far below the float64 overflow)
        if not math.isfinite(float(np.add.reduce(displacement, axis=None))):
            n_bad = displacement.size - int(np.count_nonzero(np.isfinite(displacement)))
            return self._refuse(f"{n_bad} non-finite values (NaN/Inf)" if n_bad else
                                "values whose sum overflows (beyond 1e300 um)")
        try:
            n_saturated = int(self._send(displacement))
        except CommandRefused as exc:
            return self._refuse(str(exc))
        if self._refused_in_burst:
            log.warning(
                "%s: accepting commands again after refusing %d",
                type(self).__name__,
                self._refused_in_burst,
            )
            self._refused_in_burst = 0
        self.sent_total += 1
        self.saturated_last = n_saturated
        if n_saturated:
            self.saturated_frames_total += 1
        was_tripped = self.saturation_monitor.tripped
        if self.saturation_monitor.update(n_saturated, self._clock()) and not was_tripped:
            log.error(
                "%s: saturation trip: more than %.3g of the actuators saturated in %.3g of "
                "the frames for %d consecutive %.3g s intervals",
                type(self).__name__,
                self.saturation_monitor.actuator_fraction,
                self.saturation_monitor.frame_fraction,
                self.saturation_monitor.n_intervals,
                self.saturation_monitor.interval_s,
            )
        return True

    def _refuse(self, why: str) -> bool:
        self.refused_total += 1
        self._refused_in_burst += 1
        if self._refused_in_burst == 1:
            log.warning("%s: refused a command with %s; holding the last good shape",
                        type(self).__name__, why)
        return False

    def status(self) -> dict:
        """JSON-serialisable state: command counts, saturation, trip."""
        return {
            "driver": type(self).__name__,
            "shape": list(self.shape),
            "n_actuators": self.n_actuators,
            "sent_total": self.sent_total,
            "refused_total": self.refused_total,
            "saturated_last": self.saturated_last,
            "saturated_frames_total": self.saturated_frames_total,
            "tripped": self.tripped,
        }

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


class SimDMDriver(DMDriver):
    """A simulated DM that keeps the last shape it was sent.

    Parameters
    ----------
    shape : tuple of int
        Shape of the displacement map, e.g. (11, 11) or (50, 50).
    actuator_mask : numpy.ndarray of bool, optional
        Active actuators, shape `shape`; default all pixels. Inactive pixels
        read 0 in `shape_um` and never count as saturated.
    max_stroke_um : float, optional
        Displacements are clipped to [-max_stroke_um, +max_stroke_um]
        micrometres and the clipped actuators counted; default no clipping.
    saturation_monitor, clock
        As for `DMDriver`.

    Attributes
    ----------
    shape_um : numpy.ndarray
        The last shape applied, in micrometres of surface, shape `shape`.
    """

    def __init__(
        self,
        shape: tuple[int, int],
        *,
        actuator_mask: np.ndarray | None = None,
        max_stroke_um: float | None = None,
        saturation_monitor: SaturationMonitor | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        shape = tuple(int(n) for n in shape)
        if actuator_mask is None:
            mask = np.ones(shape, dtype=bool)
        else:
            mask = np.asarray(actuator_mask, dtype=bool)
            if mask.shape != shape:
                raise ValueError(f"actuator_mask has shape {mask.shape}, expected {shape}")
        if max_stroke_um is not None and not max_stroke_um > 0:
            raise ValueError(f"max_stroke_um must be positive or None, got {max_stroke_um}")
        super().__init__(
            shape, int(np.count_nonzero(mask)), saturation_monitor=saturation_monitor, clock=clock
        )
        self.actuator_mask = mask
        self.max_stroke_um = max_stroke_um
        self.shape_um = np.zeros(shape, dtype=np.float64)
        self._open = False

    def open(self) -> None:
        """Start accepting commands."""
        self._open = True

    def close(self) -> None:
        """Stop accepting commands; `shape_um` keeps the last shape."""
        self._open = False

    def _send(self, displacement: np.ndarray) -> int:
        if not self._open:
            raise DriverError("SimDMDriver: send() before open()")
        applied = np.where(self.actuator_mask, displacement, 0.0)
        n_saturated = 0
        if self.max_stroke_um is not None:
            n_saturated = int(np.count_nonzero(np.abs(applied) > self.max_stroke_um))
            np.clip(applied, -self.max_stroke_um, self.max_stroke_um, out=applied)
        self.shape_um = applied
        return n_saturated

    def status(self) -> dict:
        """JSON-serialisable state, with the stroke limit."""
        return super().status() | {"open": self._open, "max_stroke_um": self.max_stroke_um}
