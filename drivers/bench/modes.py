"""Fourier modal basis of the tweeter, orthonormal on the pupil.

The paper reconstructs and controls 1000 Fourier modes of the BMC 2K. Here a
mode is built in three steps:

1. a raw command: tip (x ramp), tilt (y ramp), then cosines and sines
   ``cos/sin(2 pi (kx x + ky y) / D)`` for integer (kx, ky) in cycles per
   6.5 m pupil, one of each +-k pair, with ``|kx|, |ky| <= 23`` (below the
   tweeter's Nyquist of 24 cycles/pupil, so no two raw commands alias),
   sorted by spatial frequency ``|k|`` (ties by the angle of k, cosine
   before sine), sampled on the tweeter actuators that the pupil sees
   (at least half of the actuator's influence function falls inside the
   aperture: 1660 of the 2040 active ones), zero on the others;
2. the wavefront it makes through the influence functions (2 x surface),
   sampled on the 60 x 60 pupil grid;
3. Gram-Schmidt, in that order, of the piston-removed wavefronts for the
   inner product ``<a, b> = sum(w a b) / sum(w)`` with w the aperture
   transmission; a raw mode whose new part is under 10 % of its norm (nearly a
   combination of the lower ones) is skipped.

Mode j therefore has zero mean and 1 nm RMS on the pupil and is orthogonal
to every other mode. (The DM also adds a fraction of a nm of piston, which
``modes_nm`` leaves out: piston has no optical effect.) Piston is excluded; tip and tilt are modes 0 and 1.

Why the two restrictions: integer-frequency sinusoids are orthogonal on a
square, not on the obscured disc, where only about pi/4 x 0.92 of them are
independent, and actuators outside the beam or behind the secondary are
almost invisible. Plain Gram-Schmidt of all of them (tried) gives modes whose
commands reach 700 um per nm RMS by mode 1000, all of it in actuators the
pupil does not see. With both restrictions every mode's command stays under
about 0.015 um of surface per nm RMS, and mode 1000 sits at |k| = 18
cycles/pupil. The tweeter shows the pupil 1660 degrees of freedom: that is
the largest basis this function can return.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dms import (TWEETER_ACTUATORS, TWEETER_PITCH_M, DeformableMirrors,
                  actuator_positions_m, tweeter_active_mask)
from .optics import TELESCOPE_DIAMETER_M, make_magaox_aperture, make_magaox_pupil_grid

MAX_FREQUENCY_CYCLES = 23
"""Largest |kx| or |ky| of a raw Fourier command, in cycles per pupil."""

VISIBLE_FRACTION = 0.5
"""An actuator is seen by the pupil when this fraction of its influence
function falls inside the aperture (transmission-weighted)."""

REJECTION_THRESHOLD = 0.1
"""A raw mode is skipped when the part of its pupil wavefront orthogonal to
the modes before it is below this fraction of its norm."""


@dataclass(frozen=True)
class FourierModes:
    """A Fourier modal basis of the tweeter.

    Attributes
    ----------
    m2c : numpy.ndarray
        (n_modes, 2500) mode-to-command matrix: micrometres of tweeter
        surface per nm RMS of wavefront; row j reshaped to (50, 50) is the
        ``dm01disp`` command of 1 nm RMS of mode j. Inactive actuators are 0.
    modes_nm : numpy.ndarray
        (n_modes, 3600): wavefront in nm on the 60 x 60 pupil grid (flat
        ``[y, x]`` order) of one unit of each mode, piston removed.
    weights : numpy.ndarray
        (3600,) aperture transmission used as the inner-product weight.
    frequencies : numpy.ndarray
        (n_modes, 2) spatial frequency (kx, ky) in cycles per pupil
        diameter; (0, 0) for tip and tilt.
    kinds : tuple of str
        'tip', 'tilt', 'cos' or 'sin' for each mode.
    """

    m2c: np.ndarray
    modes_nm: np.ndarray
    weights: np.ndarray
    frequencies: np.ndarray
    kinds: tuple

    @property
    def n_modes(self) -> int:
        """Number of modes."""
        return self.m2c.shape[0]

    def project(self, opd_nm: np.ndarray) -> np.ndarray:
        """Return the modal coefficients of a pupil wavefront.

        Parameters
        ----------
        opd_nm : numpy.ndarray
            Wavefront in nm on the pupil grid, shape (60, 60) or (3600,).

        Returns
        -------
        numpy.ndarray
            (n_modes,) coefficients in nm RMS (the inner product with each
            mode); exact for a wavefront in the span of the modes.
        """
        w = self.weights
        return self.modes_nm @ (w * np.ravel(opd_nm)) / w.sum()

    def command_um(self, coefficients_nm: np.ndarray) -> np.ndarray:
        """Return the tweeter command of a set of modal coefficients.

        Parameters
        ----------
        coefficients_nm : numpy.ndarray
            (n_modes,) coefficients in nm RMS of wavefront.

        Returns
        -------
        numpy.ndarray
            (50, 50) command in micrometres of surface.
        """
        return (np.asarray(coefficients_nm) @ self.m2c).reshape(TWEETER_ACTUATORS, TWEETER_ACTUATORS)


def fourier_mode_list(n_modes: int) -> tuple[np.ndarray, tuple]:
    """Return the frequencies and kinds of the first ``n_modes`` modes.

    Parameters
    ----------
    n_modes : int
        Number of modes, tip and tilt included (2 .. 2 + 2 * 1104).

    Returns
    -------
    frequencies : numpy.ndarray
        (n_modes, 2) integer (kx, ky) in cycles per pupil diameter.
    kinds : tuple of str
        'tip', 'tilt', 'cos' or 'sin'.
    """
    k = np.arange(-MAX_FREQUENCY_CYCLES, MAX_FREQUENCY_CYCLES + 1)
    kx, ky = np.meshgrid(k, k)
    kx, ky = kx.ravel(), ky.ravel()
    half = (kx > 0) | ((kx == 0) & (ky > 0))
    kx, ky = kx[half], ky[half]
    angle = np.arctan2(ky, kx)
    order = np.lexsort((angle, kx * kx + ky * ky))
    max_modes = 2 + 2 * order.size
    if not 2 <= n_modes <= max_modes:
        raise ValueError(f"n_modes must be in [2, {max_modes}], got {n_modes}")
    freqs = [(0, 0), (0, 0)]
    kinds = ["tip", "tilt"]
    for i in order:
        for kind in ("cos", "sin"):
            freqs.append((kx[i], ky[i]))
            kinds.append(kind)
    return np.array(freqs[:n_modes], dtype=np.float64), tuple(kinds[:n_modes])


def raw_fourier_commands(frequencies: np.ndarray, kinds: tuple) -> np.ndarray:
    """Return the raw (not orthonormalised) tweeter commands of the modes.

    Parameters
    ----------
    frequencies : numpy.ndarray
        (n, 2) (kx, ky) in cycles per pupil diameter.
    kinds : tuple of str
        'piston', 'tip', 'tilt', 'cos' or 'sin' for each row.

    Returns
    -------
    numpy.ndarray
        (n, 2500) commands in micrometres (unit amplitude: a ramp of +-1 um
        across the pupil for tip/tilt, cosines of 1 um amplitude), zero on
        inactive actuators.
    """
    x, y = actuator_positions_m(TWEETER_ACTUATORS, TWEETER_PITCH_M)
    active = tweeter_active_mask().ravel()
    radius = TELESCOPE_DIAMETER_M / 2
    out = np.empty((len(kinds), x.size))
    for j, (kind, (kx, ky)) in enumerate(zip(kinds, frequencies)):
        arg = 2 * np.pi * (kx * x + ky * y) / TELESCOPE_DIAMETER_M
        if kind == "piston":
            out[j] = 1.0
        elif kind == "tip":
            out[j] = x / radius
        elif kind == "tilt":
            out[j] = y / radius
        elif kind == "cos":
            out[j] = np.cos(arg)
        elif kind == "sin":
            out[j] = np.sin(arg)
        else:
            raise ValueError(f"unknown mode kind {kind!r}")
    return out * active


def visible_actuators(mirrors: DeformableMirrors, aperture: np.ndarray) -> np.ndarray:
    """Return the tweeter actuators the pupil sees.

    Parameters
    ----------
    mirrors : DeformableMirrors
        Source of the tweeter influence functions.
    aperture : numpy.ndarray
        (60, 60) aperture transmission.

    Returns
    -------
    numpy.ndarray
        bool (2500,): active actuators with at least
        :data:`VISIBLE_FRACTION` of their influence inside the aperture.
    """
    influence = mirrors.tweeter_influence
    inside = influence.T @ np.ravel(aperture)
    total = influence.T @ np.ones(influence.shape[0])
    return (total > 0) & (inside >= VISIBLE_FRACTION * np.maximum(total, 1e-300))


def _gram_schmidt_with_rejection(wavefronts: np.ndarray, commands: np.ndarray, n_keep: int,
                                 threshold: float, block: int = 64):
    """Orthonormalise columns in order, skipping nearly dependent ones.

    Classical Gram-Schmidt applied twice (CGS2) against the kept vectors,
    by blocks of ``block`` candidates; the commands follow the same linear
    combinations as the wavefronts.

    Returns
    -------
    q : numpy.ndarray
        (pixels, k) orthonormal columns.
    m : numpy.ndarray
        (actuators, k) the commands that make them.
    kept : numpy.ndarray
        (k,) indices of the candidates kept, k <= n_keep.
    """
    n_pix, n_cand = wavefronts.shape
    q = np.zeros((n_pix, n_keep))
    m = np.zeros((commands.shape[0], n_keep))
    norms = np.linalg.norm(wavefronts, axis=0)
    kept = []
    k = 0
    for start in range(0, n_cand, block):
        if k == n_keep:
            break
        xb = wavefronts[:, start:start + block].copy()
        cb = commands[:, start:start + block].copy()
        for _ in range(2):
            h = q[:, :k].T @ xb
            xb -= q[:, :k] @ h
            cb -= m[:, :k] @ h
        k_block = k
        for j in range(xb.shape[1]):
            if k == n_keep:
                break
            v, c = xb[:, j], cb[:, j]
            for _ in range(2):
                h = q[:, k_block:k].T @ v
                v = v - q[:, k_block:k] @ h
                c = c - m[:, k_block:k] @ h
            r = np.linalg.norm(v)
            if r > threshold * norms[start + j]:
                q[:, k] = v / r
                m[:, k] = c / r
                kept.append(start + j)
                k += 1
    return q[:, :k], m[:, :k], np.array(kept, dtype=int)


def make_fourier_modes(n_modes: int = 1000, mirrors: DeformableMirrors | None = None,
                       aperture: np.ndarray | None = None) -> FourierModes:
    """Return the first ``n_modes`` Fourier modes, orthonormal on the pupil.

    Parameters
    ----------
    n_modes : int
        Number of modes, piston excluded, tip and tilt included (the
        paper's loop uses 1000; at most about 1650).
    mirrors : DeformableMirrors, optional
        Reuse the influence functions of an existing bench (building them
        costs about 0.2 s).
    aperture : numpy.ndarray, optional
        (60, 60) aperture transmission; the Magellan pupil by default.

    Returns
    -------
    FourierModes
        The mode-to-command matrix (um of surface per nm RMS) and the
        pupil-sampled modes (nm), see :class:`FourierModes`.

    Raises
    ------
    ValueError
        If the tweeter cannot make ``n_modes`` independent modes on the pupil.
    """
    if mirrors is None:
        mirrors = DeformableMirrors(make_magaox_pupil_grid())
    if aperture is None:
        aperture = make_magaox_aperture(make_magaox_pupil_grid())
    if n_modes < 1:
        raise ValueError(f"n_modes must be >= 1, got {n_modes}")
    n_candidates = 2 + 2 * ((2 * MAX_FREQUENCY_CYCLES + 1) ** 2 - 1) // 2
    frequencies, kinds = fourier_mode_list(n_candidates)
    commands = raw_fourier_commands(frequencies, kinds) * visible_actuators(mirrors, aperture)
    w = np.ravel(aperture).astype(np.float64)
    # Wavefront in nm per um of command: 2 x surface, 1 um = 1000 nm; piston removed.
    wavefronts = _remove_piston(2000.0 * (mirrors.tweeter_influence @ commands.T), w)
    inside = w > 0
    sqrt_w = np.sqrt(w[inside] / w.sum())
    _, m, kept = _gram_schmidt_with_rejection(
        sqrt_w[:, None] * wavefronts[inside], commands.T, n_modes, REJECTION_THRESHOLD)
    if kept.size < n_modes:
        raise ValueError(f"the tweeter makes only {kept.size} independent modes on the pupil, "
                         f"{n_modes} asked")
    m2c = m.T
    modes = _remove_piston(2000.0 * (mirrors.tweeter_influence @ m), w).T
    # One Cholesky pass takes the Gram matrix from ~1e-8 to ~1e-14 of identity.
    gram = (modes * w) @ modes.T / w.sum()
    chol = np.linalg.cholesky(gram)
    m2c = np.linalg.solve(chol, m2c)
    modes = np.linalg.solve(chol, modes)
    return FourierModes(m2c=m2c, modes_nm=modes, weights=w,
                        frequencies=frequencies[kept], kinds=tuple(kinds[i] for i in kept))


def _remove_piston(wavefronts: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Return ``wavefronts`` (pixels, n) minus their weighted mean over the pupil."""
    return wavefronts - (weights @ wavefronts) / weights.sum()


def command_to_modes(m2c: np.ndarray, mirrors: DeformableMirrors,
                     aperture: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The linear maps from the two DMs' commands to coefficients on the modes of ``m2c``.

    A coefficient is the least-squares fit, for the inner product the modes are
    orthonormal under (``sum(w a b)``, w the aperture transmission), of the
    wavefront the commands make on the pupil, piston removed, by the modes'
    own wavefronts (``m2c`` through the tweeter's influence functions). A
    tweeter command that is a combination of the modes gives back its
    coefficients exactly; anything else (the woofer's shape, higher tweeter
    modes) its projection, as the loop's reconstructor should estimate it.

    Parameters
    ----------
    m2c : numpy.ndarray
        (n_modes, 2500) mode-to-command matrix, micrometres of tweeter surface
        per nm RMS of mode (the loop's ``controller.m2c``).
    mirrors : DeformableMirrors
        The bench's DM model, on its pupil grid.
    aperture : numpy.ndarray
        The aperture transmission on the same grid.

    Returns
    -------
    (woofer_map, tweeter_map) : numpy.ndarray, float32
        Shapes (n_modes, 121) and (n_modes, 2500): nm of mode per micrometre of
        command on each actuator (row-major), so the coefficients of a pair of
        commands are ``woofer_map @ w.ravel() + tweeter_map @ t.ravel()``.

    Raises
    ------
    ValueError
        ``m2c`` has the wrong shape or is not finite, or its modes are not
        independent on the pupil.
    """
    import scipy.linalg
    factor, weighted = _mode_fit(m2c, mirrors, aperture)
    woofer = 2000.0 * mirrors.woofer_influence         # nm of wavefront per um of command
    tweeter = 2000.0 * mirrors.tweeter_influence
    # basis has no piston, so the commands' piston drops out of basis.T @ W @ wavefront
    maps = [scipy.linalg.cho_solve(factor, np.asarray(dm.T @ weighted).T)
            for dm in (woofer, tweeter)]
    return maps[0].astype(np.float32), maps[1].astype(np.float32)


def pupil_to_modes(m2c: np.ndarray, mirrors: DeformableMirrors,
                   aperture: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The linear map from a wavefront on the pupil to coefficients on the modes of ``m2c``.

    The same least-squares fit as :func:`command_to_modes`, applied to any
    wavefront sampled on the pupil grid rather than to DM commands: for the
    wavefront the commands make, ``pixel_map @ wavefront[inside]`` equals
    their coefficients from :func:`command_to_modes`.

    Returns
    -------
    (pixel_map, inside) : numpy.ndarray
        float32 (n_modes, n_inside), nm of mode per nm of wavefront on each
        pupil point where the aperture transmits, and the boolean mask of
        those points on the raveled grid.

    Raises
    ------
    ValueError
        As :func:`command_to_modes`.
    """
    import scipy.linalg
    factor, weighted = _mode_fit(m2c, mirrors, aperture)
    inside = np.ravel(aperture) > 0
    return scipy.linalg.cho_solve(factor, weighted[inside].T).astype(np.float32), inside


def wrap_to_wave(opd_nm: np.ndarray, wavelength_nm: float,
                 weights: np.ndarray | None = None) -> np.ndarray:
    """A wavefront (nm) brought to within half a wave of ``wavelength_nm`` about its
    mean phase (the phase of the weighted mean of its phasor): the representative
    of the light's phase closest to flat, which is all a monochromatic sensor at
    that wavelength can see. A wavefront already within half a wave of its mean
    comes back unchanged but for piston."""
    opd = np.asarray(opd_nm, dtype=np.float64)
    phasor = np.exp((2j * np.pi / wavelength_nm) * opd)
    mean = phasor.mean() if weights is None else (weights * phasor).sum()
    phasor *= np.exp(-1j * np.angle(mean))
    return np.angle(phasor) * (wavelength_nm / (2 * np.pi))


RIM_PX = 3.0
"""Pupil pixels from the aperture's boundary (its rim, the central obscuration and the
spiders) that :func:`remove_rim_islands` counts as the rim."""


def rim_mask(aperture: np.ndarray, rim_px: float = RIM_PX) -> np.ndarray:
    """Boolean grid of the transmitting points (``aperture > 0``; a boolean grid
    will do) within ``rim_px`` pixels of the aperture's boundary."""
    from scipy.ndimage import distance_transform_edt
    inside = np.asarray(aperture) > 0
    return inside & (distance_transform_edt(inside) <= rim_px)


def remove_rim_islands(opd_nm: np.ndarray, wavelength_nm: float, inside: np.ndarray,
                       rim: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """A pupil wavefront (nm, the ``inside`` points of a grid, in grid order) with the
    whole waves removed from every island of points that lies within the rim.

    The whole waves of a point are the integer number of waves between it and
    the wavefront wrapped about its mean phase (:func:`wrap_to_wave`). Points
    with the same non-zero count that touch form an island; an island all of
    whose points are in ``rim`` (a grid mask, :func:`rim_mask`) is brought back
    by its whole waves, any other is left as it is. The actuators the pupil's
    edges half hide can so hold islands of whole waves that no frame shows;
    a region of whole waves that reaches into the pupil is smooth there and
    stays the sensor's to see, as a large wavefront is."""
    from scipy.ndimage import label
    opd = np.asarray(opd_nm, dtype=np.float64)
    waves = np.rint((opd - wrap_to_wave(opd, wavelength_nm, weights)) / wavelength_nm)
    waves -= np.median(waves)
    if not waves.any():
        return opd
    grid = np.zeros(inside.shape, np.int64)
    grid[inside] = waves
    correction = np.zeros(inside.shape)
    for count in np.unique(waves[waves != 0]):
        islands, _ = label(grid == count)
        reaching_in = np.unique(islands[(islands > 0) & ~rim])
        confined = (islands > 0) & np.isin(islands, reaching_in, invert=True)
        correction[confined] = count * wavelength_nm
    return opd - correction[inside]


def _mode_fit(m2c: np.ndarray, mirrors: DeformableMirrors, aperture: np.ndarray):
    """Cholesky factor of the modes' Gram matrix on the pupil and the modes' weighted
    wavefronts, (pixels, n_modes): the two halves of the least-squares fit."""
    import scipy.linalg
    m2c = np.asarray(m2c, dtype=np.float64)
    if m2c.ndim != 2 or m2c.shape[1] != TWEETER_ACTUATORS ** 2 or not m2c.shape[0]:
        raise ValueError(f"m2c must be (n_modes, {TWEETER_ACTUATORS ** 2}), got {m2c.shape}")
    if not np.all(np.isfinite(m2c)):
        raise ValueError("m2c holds NaN or Inf")
    w = np.ravel(aperture).astype(np.float64)
    tweeter = 2000.0 * mirrors.tweeter_influence       # nm of wavefront per um of command
    basis = _remove_piston(np.asarray(tweeter @ m2c.T, dtype=np.float64), w)
    weighted = basis * w[:, None]
    try:
        factor = scipy.linalg.cho_factor(basis.T @ weighted)
    except np.linalg.LinAlgError:
        raise ValueError(f"the {m2c.shape[0]} modes of m2c are not independent on the "
                         f"pupil") from None
    return factor, weighted
