"""Woofer (ALPAO 97) and tweeter (BMC 2K) deformable mirrors in series.

Commands are the DM stream arrays: an 11 x 11 array for the woofer
(``dm00disp``) and a 50 x 50 array for the tweeter (``dm01disp``), in
MICROMETRES OF SURFACE, indexed ``[y, x]``. Actuators outside the active
maps are ignored. A positive command gives a positive surface height
(HCIPy's ``DeformableMirror`` convention); the optical path difference is
twice the surface (reflection), so the phase added to the beam is
``+2 * surface * 2 pi / wavelength``.

Influence functions are HCIPy's Gaussians
(``make_gaussian_influence_functions``, evaluated here actuator by actuator on
its own pixels: the same values, 30 times faster), rescaled so that a uniform command
of 1 um on a full grid makes a 1 um surface (a Gaussian with nearest
neighbour coupling c on a square lattice sums to pi / -ln(c)), which is what
"micrometres of surface" means for a calibrated MagAO-X DM. The surface of
both mirrors is one sparse matrix-vector product.

Geometry (assumptions, documented here once):

- Tweeter: 50 x 50 actuators, 48 across the 6.5 m pupil (pitch D/48; this
  reproduces the paper's fitting-error Strehls of 95/92/85 % at 875 nm),
  crosstalk 0.15 (HCIPy's value for Boston Micromachines MEMS). Active
  actuators: the 2040 grid points within 25.58 pitches of the grid centre
  (a disc that gives exactly 2040; the vendor's corner map may differ by a
  few actuators).
- Woofer: 11 x 11 actuators, active disc ``hypot(x-5, y-5) < 5.5`` (97),
  9 pitches across the pupil (ALPAO DM97-15: 13.5 mm pupil, 1.5 mm pitch,
  so the outer ring sits just outside the beam), crosstalk 0.30 (the broad
  influence functions of magnetic ALPAO mirrors; an assumption, not a
  measurement).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import hcipy

from .optics import TELESCOPE_DIAMETER_M

TWEETER_ACTUATORS = 50
TWEETER_ACTUATORS_ACROSS_PUPIL = 48
TWEETER_PITCH_M = TELESCOPE_DIAMETER_M / TWEETER_ACTUATORS_ACROSS_PUPIL
TWEETER_CROSSTALK = 0.15
TWEETER_ACTIVE_RADIUS = 25.58
"""Radius in pitches, from the grid centre, of the active tweeter actuators."""

WOOFER_ACTUATORS = 11
WOOFER_ACTUATORS_ACROSS_PUPIL = 9
WOOFER_PITCH_M = TELESCOPE_DIAMETER_M / WOOFER_ACTUATORS_ACROSS_PUPIL
WOOFER_CROSSTALK = 0.30
WOOFER_ACTIVE_RADIUS = 5.5

INFLUENCE_CUTOFF = 3
"""Influence functions are truncated 3 pitches from their actuator."""


def tweeter_active_mask() -> np.ndarray:
    """Return the map of the 2040 active tweeter actuators.

    Returns
    -------
    numpy.ndarray
        bool, shape (50, 50), ``[y, x]``.
    """
    y, x = np.mgrid[:TWEETER_ACTUATORS, :TWEETER_ACTUATORS]
    c = (TWEETER_ACTUATORS - 1) / 2
    return np.hypot(x - c, y - c) < TWEETER_ACTIVE_RADIUS


def woofer_active_mask() -> np.ndarray:
    """Return the map of the 97 active woofer actuators.

    Returns
    -------
    numpy.ndarray
        bool, shape (11, 11), ``[y, x]``: ``hypot(x - 5, y - 5) < 5.5``.
    """
    y, x = np.mgrid[:WOOFER_ACTUATORS, :WOOFER_ACTUATORS]
    c = (WOOFER_ACTUATORS - 1) / 2
    return np.hypot(x - c, y - c) < WOOFER_ACTIVE_RADIUS


def actuator_positions_m(num_across: int, pitch_m: float) -> np.ndarray:
    """Return the actuator positions of a square DM grid.

    Parameters
    ----------
    num_across : int
        Actuators along each axis.
    pitch_m : float
        Actuator pitch in metres (projected on the telescope pupil).

    Returns
    -------
    numpy.ndarray
        Shape (2, num_across**2): x and y in metres, x varying fastest
        (flat index = row * num_across + column).
    """
    positions = hcipy.make_actuator_positions(num_across, pitch_m)
    return np.array([positions.x, positions.y])


def gaussian_influence_functions(pupil_grid: hcipy.Grid, num_across: int, pitch_m: float,
                                 crosstalk: float, cutoff: float) -> scipy.sparse.csr_matrix:
    """Return HCIPy's truncated Gaussian influence functions as one sparse matrix.

    The same functions as ``hcipy.make_gaussian_influence_functions(pupil_grid,
    num_across, pitch_m, crosstalk=crosstalk, cutoff=cutoff)`` (no tilt, no
    oversampling), evaluated pixel by pixel with the same arithmetic: a Gaussian of
    value ``crosstalk`` one pitch away, minus its value at ``cutoff`` pitches, zero
    beyond. HCIPy evaluates each actuator on the whole grid (3.4 s for the two
    mirrors on the 60-pixel pupil); here each actuator sees only the pixels of its
    square of side 2 * cutoff pitches, on the grid's separated axes (0.1 s).

    Parameters
    ----------
    pupil_grid : hcipy.Grid
        A separated Cartesian grid (``hcipy.make_pupil_grid``), x varying fastest.
    num_across : int
        Actuators along each axis.
    pitch_m : float
        Actuator pitch on the pupil, metres.
    crosstalk : float
        Influence at the nearest neighbour, as a fraction of the peak.
    cutoff : float
        Truncation radius in pitches.

    Returns
    -------
    scipy.sparse.csr_matrix
        float64 (pupil pixels, num_across**2), column k for actuator k (x fastest).
    """
    if not (pupil_grid.is_('cartesian') and pupil_grid.is_separated):
        raise ValueError("the influence functions need a separated Cartesian pupil grid")
    x_axis, y_axis = (np.asarray(c, dtype=np.float64) for c in pupil_grid.separated_coords)
    positions = hcipy.make_actuator_positions(num_across, pitch_m)
    sigma = pitch_m / np.sqrt(-2 * np.log(crosstalk))
    cutoff_sigmas = pitch_m / sigma * cutoff
    limit = (cutoff_sigmas * sigma) ** 2
    floor = np.exp(-0.5 * cutoff_sigmas ** 2)
    rows, cols, vals = [], [], []
    nx = x_axis.size
    for k, (mx, my) in enumerate(zip(positions.x, positions.y)):
        dx2 = (x_axis - mx) ** 2
        dy2 = (y_axis - my) ** 2
        ix = np.flatnonzero(dx2 <= limit)
        iy = np.flatnonzero(dy2 <= limit)
        if ix.size == 0 or iy.size == 0:
            continue
        r2 = dy2[iy][:, None] + dx2[ix][None, :]
        value = np.exp(-0.5 * r2 / sigma ** 2) - floor
        keep = (r2 <= limit) & (value != 0)
        jy, jx = np.nonzero(keep)
        rows.append(iy[jy] * nx + ix[jx])
        cols.append(np.full(jy.size, k))
        vals.append(value[keep])
    shape = (pupil_grid.size, positions.size)
    if not rows:
        return scipy.sparse.csr_matrix(shape, dtype=np.float64)
    return scipy.sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=shape)


def make_influence_matrix(pupil_grid: hcipy.Grid, num_across: int, pitch_m: float,
                          crosstalk: float, active: np.ndarray) -> scipy.sparse.csr_matrix:
    """Return the sparse influence matrix of one DM on the pupil grid.

    Parameters
    ----------
    pupil_grid : hcipy.Grid
        Pupil grid in metres.
    num_across : int
        Actuators along each axis of the DM grid.
    pitch_m : float
        Actuator pitch projected on the pupil, in metres.
    crosstalk : float
        Influence at the nearest neighbour, as a fraction of the peak.
    active : numpy.ndarray
        bool (num_across, num_across): columns of inactive actuators are zero.

    Returns
    -------
    scipy.sparse.csr_matrix
        Shape (pupil pixels, num_across**2): metres of surface per metre of
        command; a uniform command on the full grid gives a uniform surface
        of the same height.
    """
    matrix = gaussian_influence_functions(pupil_grid, num_across, pitch_m, crosstalk,
                                          INFLUENCE_CUTOFF)
    lattice_sum = np.pi / -np.log(crosstalk)
    keep = scipy.sparse.diags(active.ravel().astype(np.float64) / lattice_sum)
    matrix = (matrix @ keep).tocsr()
    matrix.eliminate_zeros()
    return matrix


class DeformableMirrors:
    """The woofer and the tweeter in series, as one sparse operator.

    Parameters
    ----------
    pupil_grid : hcipy.Grid
        The pupil grid (60 x 60) in metres.

    Attributes
    ----------
    woofer_influence, tweeter_influence : scipy.sparse.csr_matrix
        Metres of surface on the pupil grid per metre of command,
        shapes (3600, 121) and (3600, 2500).
    """

    def __init__(self, pupil_grid: hcipy.Grid):
        self.pupil_shape = tuple(pupil_grid.shape)
        self.woofer_active = woofer_active_mask()
        self.tweeter_active = tweeter_active_mask()
        self.woofer_influence = make_influence_matrix(
            pupil_grid, WOOFER_ACTUATORS, WOOFER_PITCH_M, WOOFER_CROSSTALK, self.woofer_active)
        self.tweeter_influence = make_influence_matrix(
            pupil_grid, TWEETER_ACTUATORS, TWEETER_PITCH_M, TWEETER_CROSSTALK, self.tweeter_active)
        # One matrix: OPD in metres from both commands in micrometres.
        both = scipy.sparse.hstack([self.woofer_influence, self.tweeter_influence])
        self._opd_per_um = (2e-6 * both).tocsr().astype(np.float32)
        self._commands_um = np.zeros(both.shape[1], dtype=np.float32)
        self._n_woofer = WOOFER_ACTUATORS ** 2

    def tweeter_opd_matrix(self) -> "scipy.sparse.csr_matrix":
        """The tweeter's linear map: OPD in metres on the pupil grid (pixels,) per
        micrometre of command on each of its 50 x 50 actuators (pixels, 2500)."""
        return self._opd_per_um[:, self._n_woofer:]

    def opd_m(self, woofer_um: np.ndarray, tweeter_um: np.ndarray) -> np.ndarray:
        """Return the optical path difference the two DMs add to the beam.

        Parameters
        ----------
        woofer_um : numpy.ndarray
            Woofer command (11, 11), micrometres of surface.
        tweeter_um : numpy.ndarray
            Tweeter command (50, 50), micrometres of surface.

        Returns
        -------
        numpy.ndarray
            float32 (60, 60): OPD in metres, twice the summed surfaces.
        """
        n = self._n_woofer
        if np.shape(woofer_um) != (WOOFER_ACTUATORS, WOOFER_ACTUATORS):
            raise ValueError(f"woofer command must be 11x11, got {np.shape(woofer_um)}")
        if np.shape(tweeter_um) != (TWEETER_ACTUATORS, TWEETER_ACTUATORS):
            raise ValueError(f"tweeter command must be 50x50, got {np.shape(tweeter_um)}")
        self._commands_um[:n] = np.ravel(woofer_um)
        self._commands_um[n:] = np.ravel(tweeter_um)
        return (self._opd_per_um @ self._commands_um).reshape(self.pupil_shape)

    def surface_m(self, woofer_um: np.ndarray, tweeter_um: np.ndarray) -> np.ndarray:
        """Return the summed surface of the two DMs on the pupil grid.

        Parameters
        ----------
        woofer_um, tweeter_um : numpy.ndarray
            Commands (11, 11) and (50, 50) in micrometres of surface.

        Returns
        -------
        numpy.ndarray
            float32 (60, 60), metres of surface (half the OPD).
        """
        return 0.5 * self.opd_m(woofer_um, tweeter_um)
