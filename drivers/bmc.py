"""Boston Micromachines 2K tweeter through the vendor's Python SDK ``bmc``.

The mapping image (actuator map) is an integer array with the shape of the
``dm01disp`` stream (50x50 for the 2K). Convention used here: a pixel holds
the **0-based** index of its actuator in the vector given to
``BmcDm.send_data``, and **-1** marks a pixel without an actuator. Vector
entries that no pixel maps to (the SDK may report more driver channels than
active actuators) are sent 0.

MEMS actuators move with the square of the voltage, so a displacement map in
micrometres of surface becomes a command as MagAO-X does it:
``sqrt(clip(disp * volume_factor / act_gain, 0, 1))``, with the actuators
outside [0, 1] before the square root counted as clipped.
"""

from __future__ import annotations

import importlib
import logging
import math
import time
from typing import Callable

import numpy as np

from drivers.base import (ABSURD_FULL_SCALES, CommandRefused, DMDriver, DriverError,
                          SaturationMonitor, check_calibration, missing_sdk,
                          released_on_failure)

log = logging.getLogger(__name__)

BMC2K_GRID_SIZE = 50
"""Actuators across the BMC 2K grid."""

BMC2K_N_ACTUATORS = 2040
"""Active actuators of the BMC 2K."""

BMC2K_APERTURE_RADIUS = 25.6
"""Radius, in actuator pitches from the grid centre, of the default 2K aperture."""

UNMAPPED = -1
"""Actuator-map value of a grid pixel without an actuator."""


def default_bmc2k_map() -> np.ndarray:
    """A geometric actuator map of the BMC 2K.

    The active actuators are the grid pixels whose centre lies within
    `BMC2K_APERTURE_RADIUS` pitches of the grid centre,
    ``hypot(x - 24.5, y - 24.5) < 25.6``: a disc that keeps 2040 of the 2500
    pixels and drops 460 in the four corners (row widths 14, 20, 24, ..., 50
    across the middle). Actuators are numbered 0..2039 in row-major order.
    The real DM's wiring may number them differently: pass the vendor's
    mapping image to `BmcDM` for the hardware.

    Returns
    -------
    numpy.ndarray of int32, shape (50, 50)
        Actuator index of each pixel, `UNMAPPED` (-1) outside the aperture.
    """
    y, x = np.mgrid[0:BMC2K_GRID_SIZE, 0:BMC2K_GRID_SIZE]
    centre = (BMC2K_GRID_SIZE - 1) / 2
    active = np.hypot(x - centre, y - centre) < BMC2K_APERTURE_RADIUS
    assert int(active.sum()) == BMC2K_N_ACTUATORS
    actuator_map = np.full(active.shape, UNMAPPED, dtype=np.int32)
    actuator_map[active] = np.arange(BMC2K_N_ACTUATORS, dtype=np.int32)
    return actuator_map


def validate_actuator_map(actuator_map: np.ndarray) -> np.ndarray:
    """Check an actuator map and return it as an int32 array.

    Parameters
    ----------
    actuator_map : array_like of int, 2-D
        Actuator index of each pixel (0-based), `UNMAPPED` (-1) elsewhere.

    Returns
    -------
    numpy.ndarray of int32
        The map.

    Raises
    ------
    ValueError
        Not 2-D, not integer, values below -1, no actuator, or an actuator
        index used by two pixels (see also `actuator_map_warning`).
    """
    arr = np.asarray(actuator_map)
    if arr.ndim != 2:
        raise ValueError(f"actuator map must be 2-D, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"actuator map must hold integers, got dtype {arr.dtype}")
    if (arr < UNMAPPED).any():
        raise ValueError(f"actuator map values must be >= {UNMAPPED} (-1 = no actuator), got {arr.min()}")
    mapped = arr[arr != UNMAPPED]
    if mapped.size == 0:
        raise ValueError("actuator map has no actuator (all pixels are -1)")
    if mapped.max() > np.iinfo(np.int32).max:
        raise ValueError(f"actuator map value {int(mapped.max())} is not an actuator index "
                         f"(at most {np.iinfo(np.int32).max})")
    values, counts = np.unique(mapped, return_counts=True)
    if (counts > 1).any():
        hint = ("; if 0 marks pixels without an actuator in this map, write -1 there (here 0 "
                "is the first actuator)" if values[0] == 0 and counts[0] > 1 else "")
        raise ValueError(f"actuator map uses actuator indices more than once: "
                         f"{values[counts > 1][:10].tolist()}{hint}")
    return arr.astype(np.int32)


def actuator_map_warning(actuator_map: np.ndarray) -> str | None:
    """A sentence when a (valid) map looks 1-based, else None.

    Every index 1..N once and no 0: with this driver's 0-based indices that
    drives each pixel's neighbour in the SDK's vector (the whole command
    shifted by one actuator). A map that leaves the vector's first entry
    unused on purpose is possible, so this warns rather than refuses.
    """
    mapped = np.asarray(actuator_map)
    mapped = mapped[mapped != UNMAPPED]
    if mapped.size and mapped.min() == 1 and mapped.max() == mapped.size:
        return (f"the actuator map holds the indices 1..{mapped.size} and no 0: a 1-based map? "
                "This driver takes 0-based indices (the position in the vector given to "
                "send_data): unless the vector's first entry is unused on purpose, subtract 1 "
                "from the mapped pixels")
    return None


def import_bmc(config_key: str = "dms.tweeter.driver"):
    """Import the BMC SDK module ``bmc``.

    Raises
    ------
    DriverUnavailable
        The module cannot be imported; the message names `config_key`.
    """
    try:
        return importlib.import_module("bmc")
    except ImportError as exc:
        raise missing_sdk("The Boston Micromachines SDK Python module 'bmc'", config_key, cause=exc) from exc


class BmcDM(DMDriver):
    """BMC 2K (or any BMC DM with a mapping image) driven through ``bmc.BmcDm``.

    Parameters
    ----------
    serial : str
        DM serial number, passed to ``BmcDm.open_dm``.
    act_gain_um : float
        Surface displacement in micrometres at a normalised command of 1
        (full voltage), i.e. displacement = act_gain_um * command**2.
    volume_factor : float
        Dimensionless volume factor of the calibration for this serial.
    actuator_map : array_like of int, optional
        Mapping image (see the module docstring); default `default_bmc2k_map`.
        Its shape is the DM's `shape`.
    sdk : module, optional
        Object with the ``bmc`` interface (``BmcDm``, ``NO_ERR``). Default:
        import ``bmc`` at `open`.
    config_key : str
        Configuration key that selects this driver, named in errors.
    saturation_monitor, clock
        As for `drivers.base.DMDriver`.
    """

    def __init__(
        self,
        serial: str,
        *,
        act_gain_um: float,
        volume_factor: float,
        actuator_map: np.ndarray | None = None,
        sdk=None,
        config_key: str = "dms.tweeter.driver",
        saturation_monitor: SaturationMonitor | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        check_calibration("act_gain_um", act_gain_um)
        check_calibration("volume_factor", volume_factor)
        if not 0 < volume_factor / act_gain_um < math.inf:
            raise ValueError(f"volume_factor / act_gain_um = {volume_factor} / {act_gain_um} "
                             f"is not a finite positive scale")
        amap = validate_actuator_map(default_bmc2k_map() if actuator_map is None else actuator_map)
        warning = actuator_map_warning(amap)
        if warning:
            log.warning("BMC DM %s: %s", serial, warning)
        self.actuator_map = amap
        self.actuator_mask = amap != UNMAPPED
        self._actuator_index = amap[self.actuator_mask]  # vector index, pixel (row-major) order
        super().__init__(
            amap.shape,
            int(self._actuator_index.size),
            saturation_monitor=saturation_monitor,
            clock=clock,
        )
        self.serial = serial
        self.act_gain_um = float(act_gain_um)
        self.volume_factor = float(volume_factor)
        self._sdk = sdk
        self._config_key = config_key
        self._bmc = None
        self._dm = None
        self._command = None

    def open(self) -> None:
        """Open the DM and check the map fits its actuator count.

        Raises
        ------
        DriverUnavailable
            The ``bmc`` module is missing.
        DriverError
            ``open_dm`` returned an error code (message from ``error_string``),
            or the map refers to actuators the DM does not have.
        """
        if self._dm is not None:
            return
        sdk = self._sdk if self._sdk is not None else import_bmc(self._config_key)
        dm = sdk.BmcDm()
        code = dm.open_dm(self.serial)
        if code != sdk.NO_ERR:
            raise DriverError(
                f"BMC DM {self.serial!r}: open_dm failed with code {code}: {dm.error_string(code)}"
            )
        with released_on_failure(dm.close_dm, f"BMC DM {self.serial}: close_dm()"):
            try:
                n_channels = int(dm.num_actuators())
            except Exception as exc:
                raise DriverError(f"BMC DM {self.serial!r}: num_actuators() failed: "
                                  f"{exc}") from exc
            if int(self._actuator_index.max()) >= n_channels:
                raise DriverError(
                    f"BMC DM {self.serial!r} has {n_channels} actuators but the actuator map "
                    f"refers to index {int(self._actuator_index.max())}: wrong map for this DM"
                )
        self._bmc, self._dm = sdk, dm
        self._command = np.zeros(n_channels, dtype=np.float64)
        log.info("BMC DM %s open, %d channels, %d mapped", self.serial, n_channels, self.n_actuators)

    def _send(self, displacement: np.ndarray) -> int:
        if self._dm is None:
            raise DriverError(f"BMC DM {self.serial!r}: send() before open()")
        squared = displacement[self.actuator_mask] * (self.volume_factor / self.act_gain_um)
        # two reductions, no temporary array; NaN (from an overflow) fails them too
        if not -ABSURD_FULL_SCALES <= squared.min() <= squared.max() <= ABSURD_FULL_SCALES:
            raise CommandRefused(f"an actuator beyond {ABSURD_FULL_SCALES:g} full strokes")
        n_clipped = int(np.count_nonzero((squared < 0.0) | (squared > 1.0)))
        np.clip(squared, 0.0, 1.0, out=squared)
        self._command[self._actuator_index] = np.sqrt(squared)
        try:
            code = self._dm.send_data(self._command)
        except Exception as exc:
            raise DriverError(f"BMC DM {self.serial!r}: send_data failed: {exc}") from exc
        self._check(code, "send_data")
        return n_clipped

    def _check(self, code, call: str) -> None:
        if code is not None and code != self._bmc.NO_ERR:
            raise DriverError(
                f"BMC DM {self.serial!r}: {call} failed with code {code}: {self._dm.error_string(code)}"
            )

    def close(self) -> None:
        """Send all actuators to 0 and close the DM."""
        dm, self._dm = self._dm, None
        if dm is None:
            return
        try:
            code = dm.send_data(np.zeros_like(self._command))
            if code is not None and code != self._bmc.NO_ERR:
                log.error("BMC DM %s: zeroing the actuators before closing failed with code "
                          "%s: %s; the mirror may hold its last shape", self.serial, code,
                          dm.error_string(code))
        finally:
            dm.close_dm()
        log.info("BMC DM %s closed", self.serial)

    def status(self) -> dict:
        """JSON-serialisable state, with serial and calibration."""
        return super().status() | {
            "serial": self.serial,
            "open": self._dm is not None,
            "act_gain_um": self.act_gain_um,
            "volume_factor": self.volume_factor,
        }
