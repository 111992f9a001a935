"""Las Campanas turbulence for the simulated bench: full and lab mode.

Profile: HCIPy's ``make_las_campanas_atmospheric_layers`` (7 layers, 250 m
to 16 km, Cn^2 fractions .42 .03 .06 .16 .11 .10 .12, speeds 10-30 m/s,
outer scale 25 m; after Males et al. 2018). The seeing sets the Fried
parameter at 500 nm, ``r0 = 0.98 * 500 nm / seeing``. The layer speeds are
scaled by one factor so that their Cn^2-weighted mean ``sum(w |v|) / sum(w)``
equals the requested wind (the profile's own mean is 17.65 m/s, the paper's
"18 m/s median"); each layer blows in a seeded random direction. Time
advances by one frame period (0.5 ms at 2 kHz) per frame.

Two ways to put it on the bench:

- :class:`Atmosphere`: the seven HCIPy infinite phase screens on the pupil
  grid, OPD added in the pupil. Realistic (all spatial frequencies, no
  repeat) but 5-8 ms a frame.
- :class:`LabTurbulence`, the paper's lab mode: the turbulence as a tweeter
  command (``dm01disp10``), containing only what the tweeter can make. Each
  layer is a sum of sinusoids at the integer spatial frequencies (cycles
  per pupil) of the first ``n_modes`` raw tweeter Fourier modes (see
  :mod:`.modes`; 2000 by default, 1000 more than the loop controls), with
  von Karman amplitudes; optionally (``subharmonics=True``) plus three
  levels of subharmonics (frequencies 1/3, 1/9 and 1/27 cycles per pupil)
  that carry the large tip/tilt and low-order power a pupil-sized periodic
  screen lacks. The default leaves them out: the paper's Fourier basis had
  no explicit tip/tilt, and without them a plain linear loop on this bench
  reaches the paper's fitting-error Strehls (see ``BenchConfig``). Frozen flow of a sinusoid is a
  phase rotation of its coefficient, so a frame costs the rotations
  (7 x ~1000 complex exponentials) and one separable 50 x 47 x 47 synthesis
  on the actuator grid: about 0.2 ms instead of 5-8 ms, and exact at any
  time (no accumulated error, any frame can be computed directly). Trade-offs: each layer is periodic over one pupil, so the pupil
  sees the same 6.5 m x 6.5 m patch of each layer again after 6.5 m of wind
  (0.36 s at 18 m/s; the seven layers move in different directions at
  different speeds, so the sum does not repeat); spatial frequencies
  between the integer ones are represented only through their neighbours;
  and, as in the paper, the screen is sampled on the actuators without
  accounting for the influence functions (which then smooth the highest
  frequencies on the mirror). Nothing the tweeter cannot make is present,
  so this is the paper's "turbulence projected on the tweeter" set-up, not
  sky turbulence; use :class:`Atmosphere` for that.
"""

from __future__ import annotations

import numpy as np
import hcipy

from .dms import TWEETER_ACTUATORS, TWEETER_PITCH_M, actuator_positions_m, tweeter_active_mask
from .modes import fourier_mode_list
from .optics import TELESCOPE_DIAMETER_M

SEEING_WAVELENGTH_M = 500e-9
"""Wavelength at which the seeing and r0 are given."""

OUTER_SCALE_M = 25.0
"""Von Karman outer scale in metres (HCIPy's Las Campanas default)."""

ARCSEC_RAD = np.pi / 180 / 3600

SUBHARMONIC_LEVELS = 3


def fried_parameter_m(seeing_arcsec: float, wavelength: float = SEEING_WAVELENGTH_M) -> float:
    """Return the Fried parameter for a seeing FWHM.

    Parameters
    ----------
    seeing_arcsec : float
        Seeing FWHM in arcseconds at ``wavelength``.
    wavelength : float
        Wavelength in metres (500 nm by default).

    Returns
    -------
    float
        r0 in metres, ``0.98 * wavelength / seeing``.
    """
    if seeing_arcsec <= 0:
        raise ValueError(f"seeing_arcsec must be > 0, got {seeing_arcsec!r}")
    return 0.98 * wavelength / (seeing_arcsec * ARCSEC_RAD)


def las_campanas_profile() -> dict:
    """Return the Las Campanas layer profile from HCIPy.

    Returns
    -------
    dict
        ``heights_m``, ``speeds_mps`` and ``fractions`` (Cn^2 weights summing
        to 1) of the 7 layers, and ``outer_scale_m``.
    """
    # The layers are only read: a small grid keeps their construction cheap.
    layers = hcipy.make_las_campanas_atmospheric_layers(
        hcipy.make_pupil_grid(8, 1.0), cn_squared=1e-13, outer_scale=OUTER_SCALE_M)
    cn2 = np.array([layer.Cn_squared for layer in layers])
    return {
        "heights_m": np.array([layer.height for layer in layers], dtype=float),
        "speeds_mps": np.array([np.hypot(*layer.velocity) for layer in layers], dtype=float),
        "fractions": cn2 / cn2.sum(),
        "outer_scale_m": float(layers[0].L0),
    }


def layer_velocities(wind_mps: float, rng: np.random.Generator, profile: dict | None = None) -> np.ndarray:
    """Return the layer velocity vectors for a Cn^2-weighted mean wind.

    Parameters
    ----------
    wind_mps : float
        Cn^2-weighted mean wind speed in m/s (18 median, 36 for the paper's
        strong-wind case).
    rng : numpy.random.Generator
        Draws the direction of each layer, uniform in [0, 2 pi).
    profile : dict, optional
        From :func:`las_campanas_profile`.

    Returns
    -------
    numpy.ndarray
        (n_layers, 2) velocities (vx, vy) in m/s.
    """
    profile = las_campanas_profile() if profile is None else profile
    speeds = profile["speeds_mps"]
    weighted_mean = np.sum(profile["fractions"] * speeds)
    scaled = speeds * (wind_mps / weighted_mean)
    angles = rng.uniform(0, 2 * np.pi, speeds.size)
    return scaled[:, None] * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def von_karman_phase_psd(f_cycles_per_m: np.ndarray, r0_m: float, outer_scale_m: float) -> np.ndarray:
    """Return the von Karman phase power spectral density.

    Parameters
    ----------
    f_cycles_per_m : numpy.ndarray
        Spatial frequency in cycles per metre.
    r0_m : float
        Fried parameter in metres at the wavelength of the phase.
    outer_scale_m : float
        Outer scale in metres.

    Returns
    -------
    numpy.ndarray
        ``0.023 r0^(-5/3) (f^2 + 1/L0^2)^(-11/6)`` in rad^2 m^2.
    """
    return 0.023 * r0_m ** (-5 / 3) * (f_cycles_per_m ** 2 + outer_scale_m ** -2) ** (-11 / 6)


class Atmosphere:
    """The 7-layer Las Campanas atmosphere on the pupil grid (HCIPy screens).

    Parameters
    ----------
    pupil_grid : hcipy.Grid
        The pupil grid in metres.
    seeing_arcsec : float
        Seeing FWHM at 500 nm in arcseconds.
    wind_mps : float
        Cn^2-weighted mean wind speed in m/s.
    frame_rate_hz : float
        Frames per second; :meth:`step` advances 1 / frame_rate_hz seconds.
    seed : numpy.random.SeedSequence or int
        Seeds the directions and every layer's screen.
    """

    def __init__(self, pupil_grid: hcipy.Grid, seeing_arcsec: float, wind_mps: float,
                 frame_rate_hz: float, seed):
        seeds = np.random.SeedSequence(seed) if not isinstance(seed, np.random.SeedSequence) else seed
        direction_seed, *layer_seeds = seeds.spawn(8)
        profile = las_campanas_profile()
        r0 = fried_parameter_m(seeing_arcsec)
        cn2_total = hcipy.Cn_squared_from_fried_parameter(r0, SEEING_WAVELENGTH_M)
        velocities = layer_velocities(wind_mps, np.random.default_rng(direction_seed), profile)
        self.velocities_mps = velocities
        self.frame_period_s = 1.0 / frame_rate_hz
        self.shape = tuple(pupil_grid.shape)
        self.layers = [
            hcipy.InfiniteAtmosphericLayer(pupil_grid, cn2_total * fraction, profile["outer_scale_m"],
                                           velocity, height, seed=layer_seed)
            for fraction, velocity, height, layer_seed in zip(
                profile["fractions"], velocities, profile["heights_m"], layer_seeds)
        ]
        self.frame = 0

    def reset(self) -> None:
        """Go back to t = 0 with the same screens."""
        for layer in self.layers:
            layer.reset()
        self.frame = 0

    def opd_at(self, t_s: float) -> np.ndarray:
        """Return the atmospheric OPD at time ``t_s``.

        Parameters
        ----------
        t_s : float
            Time in seconds since t = 0; HCIPy's screens only move forward,
            so successive calls need non-decreasing times (or a reset).

        Returns
        -------
        numpy.ndarray
            float64 (60, 60), metres of optical path (achromatic).
        """
        for layer in self.layers:
            layer.t = t_s
        phase = sum(np.asarray(layer.phase_for(SEEING_WAVELENGTH_M)) for layer in self.layers)
        return (phase * (SEEING_WAVELENGTH_M / (2 * np.pi))).reshape(self.shape)

    def step(self) -> np.ndarray:
        """Return the OPD of the current frame, then advance one frame period.

        Returns
        -------
        numpy.ndarray
            (60, 60) OPD in metres.
        """
        opd = self.opd_at(self.frame * self.frame_period_s)
        self.frame += 1
        return opd


class LabTurbulence:
    """The paper's lab-mode turbulence: a frozen-flow tweeter command.

    See the module docstring for the model and its trade-offs.

    Parameters
    ----------
    seeing_arcsec : float
        Seeing FWHM at 500 nm in arcseconds.
    wind_mps : float
        Cn^2-weighted mean wind speed in m/s.
    frame_rate_hz : float
        Frames per second; one :meth:`step` is 1 / frame_rate_hz seconds.
    seed : numpy.random.SeedSequence or int
        Seeds the layer directions and the sinusoid amplitudes.
    n_modes : int
        The screen uses the spatial frequencies of the first ``n_modes``
        raw tweeter Fourier modes (sub-pupil tip/tilt power comes only
        from the subharmonics).
    subharmonics : bool
        Add the three subharmonic levels (sub-pupil tip/tilt and low-order
        power); off by default, as in the paper's set-up.

    Attributes
    ----------
    velocities_mps : numpy.ndarray
        (7, 2) layer velocities in m/s.
    """

    def __init__(self, seeing_arcsec: float, wind_mps: float, frame_rate_hz: float, seed,
                 n_modes: int = 2000, subharmonics: bool = False):
        seeds = np.random.SeedSequence(seed) if not isinstance(seed, np.random.SeedSequence) else seed
        direction_seed, amplitude_seed = seeds.spawn(2)
        profile = las_campanas_profile()
        self.velocities_mps = layer_velocities(wind_mps, np.random.default_rng(direction_seed), profile)
        self.frame_period_s = 1.0 / frame_rate_hz
        self.frame = 0
        r0 = fried_parameter_m(seeing_arcsec)
        outer_scale = profile["outer_scale_m"]
        # Tweeter command in um per radian of phase at 500 nm: OPD / 2 (surface).
        um_per_rad = SEEING_WAVELENGTH_M / (2 * np.pi) / 2 * 1e6
        diameter = TELESCOPE_DIAMETER_M

        # Integer frequencies (cycles per pupil) of the raw Fourier modes, one per +-k pair.
        freqs, kinds = fourier_mode_list(n_modes)
        sinusoid = np.array([kind in ("cos", "sin") for kind in kinds])
        grid_k = np.unique(freqs[sinusoid], axis=0).astype(int)
        # Subharmonic frequencies: level p has spacing 1/(3^p D), half plane of a 3x3 grid.
        sub_k, sub_df = [], []
        if subharmonics:
            for p in range(1, SUBHARMONIC_LEVELS + 1):
                for a, b in ((1, -1), (1, 0), (1, 1), (0, 1)):
                    sub_k.append((a / 3 ** p, b / 3 ** p))
                    sub_df.append(1 / 3 ** p)
        sub_k = np.array(sub_k, dtype=float).reshape(-1, 2)
        sub_df = np.array(sub_df, dtype=float)

        k_all = np.vstack([grid_k.astype(float), sub_k]) / diameter  # cycles per metre
        df_all = np.concatenate([np.ones(len(grid_k)), sub_df]) / diameter
        f = np.hypot(k_all[:, 0], k_all[:, 1])
        rng = np.random.default_rng(amplitude_seed)
        fractions = profile["fractions"]
        # Coefficient of Re(C exp(2 pi i f.x)); E|C|^2 = 4 PSD df^2 (a +-f pair).
        sigma = np.sqrt(2 * von_karman_phase_psd(f, r0, outer_scale) * df_all ** 2) * um_per_rad
        normal = rng.standard_normal((fractions.size, f.size, 2))
        self._c0 = (np.sqrt(fractions)[:, None] * sigma[None, :]
                    * (normal[..., 0] + 1j * normal[..., 1]))
        # Phase advance per second of each (layer, frequency): 2 pi f.v.
        self._omega = 2 * np.pi * (self.velocities_mps @ k_all.T)
        self._n_grid = len(grid_k)

        x, y = actuator_positions_m(TWEETER_ACTUATORS, TWEETER_PITCH_M)
        x_axis = x[:TWEETER_ACTUATORS]
        y_axis = y[::TWEETER_ACTUATORS]
        kmax = int(np.abs(grid_k).max()) if len(grid_k) else 0
        k_axis = np.arange(-kmax, kmax + 1)
        self._ey = np.exp(2j * np.pi * np.outer(y_axis, k_axis) / diameter)
        self._ex_t = np.exp(2j * np.pi * np.outer(k_axis, x_axis) / diameter)
        self._grid = np.zeros((k_axis.size, k_axis.size), dtype=complex)
        self._grid_index = ((grid_k[:, 1] + kmax) * k_axis.size + grid_k[:, 0] + kmax)
        self._e_sub = np.exp(2j * np.pi * (np.outer(x, sub_k[:, 0]) + np.outer(y, sub_k[:, 1])) / diameter)
        self._active = tweeter_active_mask()
        self._n_active = self._active.sum()

    def reset(self) -> None:
        """Go back to t = 0 (same screen)."""
        self.frame = 0

    def command_at(self, t_s: float) -> np.ndarray:
        """Return the turbulence command at time ``t_s``.

        Parameters
        ----------
        t_s : float
            Time in seconds since t = 0.

        Returns
        -------
        numpy.ndarray
            float32 (50, 50) tweeter command in micrometres of surface, zero
            outside the active actuators, mean over the active actuators
            removed (piston has no optical effect).
        """
        c = np.sum(self._c0 * np.exp(-1j * self._omega * t_s), axis=0)
        n = self._n_grid
        self._grid.flat[self._grid_index] = c[:n]
        screen = (self._ey @ self._grid @ self._ex_t).real
        if c.size > n:
            screen += (self._e_sub @ c[n:]).real.reshape(screen.shape)
        screen = np.where(self._active, screen, 0.0)
        screen[self._active] -= screen[self._active].mean()
        return screen.astype(np.float32)

    def step(self) -> np.ndarray:
        """Return the command of the current frame, then advance one frame.

        Returns
        -------
        numpy.ndarray
            float32 (50, 50) tweeter command in micrometres of surface.
        """
        command = self.command_at(self.frame * self.frame_period_s)
        self.frame += 1
        return command
