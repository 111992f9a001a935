"""The simulated MagAO-X bench: DM commands in, WFS frame and PSF out.

One :meth:`Bench.step` is one camera frame in lockstep: it reads the woofer
and tweeter commands (the ``dm00disp`` and ``dm01disp`` arrays, micrometres
of surface), applies them with the turbulence and static aberration of the
current time, returns the 120 x 120 pyramid WFS frame, the 875 nm PSF and
its Strehl ratios, and advances the bench time by exactly one frame period.
Loop delay is the caller's business. Every random element (camera noise,
turbulence, static aberration) is drawn from generators seeded by
``BenchConfig.seed``: two benches with the same configuration return
bit-identical frames.

The per-frame path reads top to bottom in :meth:`Bench.step`:
lab turbulence -> DM and aberration OPD -> pupil fields -> pyramid ->
camera noise -> science PSF -> Strehl.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields

import numpy as np

from .atmosphere import Atmosphere, LabTurbulence
from .config import BenchConfig
from .dms import TWEETER_ACTUATORS, WOOFER_ACTUATORS, DeformableMirrors
from .modes import make_fourier_modes
from .optics import (PyramidOptics, WfsCamera, make_magaox_aperture, make_magaox_pupil_grid,
                     photons_per_frame)
from .science import ScienceCamera

STATIC_ABERRATION_MODES = 1000
"""The static aberration lives in the loop's 1000 Fourier modes (correctable)."""


@dataclass
class BenchFrame:
    """What the bench returns for one frame.

    Attributes
    ----------
    wfs : numpy.ndarray
        (120, 120) WFS camera frame, photo-electrons (float32) or counts
        (uint16).
    psf : numpy.ndarray
        (64, 64) float32 science image at 875 nm, 4 px per lambda/D,
        normalised so that the perfect PSF peaks at 1.
    strehl_exact : float
        ``|<E>|^2 / <|E|>^2`` from the pupil field.
    strehl_measured : float
        Energy within 1 lambda/D of the peak relative to the perfect PSF.
    time_s : float
        Bench time of this frame in seconds (frame index / frame rate).
    turbulence_um : numpy.ndarray or None
        In lab mode, the (50, 50) turbulence command in micrometres that the
        bench added to the tweeter for this frame (for telemetry: do not
        inject it again through ``dm01disp10``).
    """

    wfs: np.ndarray
    psf: np.ndarray
    strehl_exact: float
    strehl_measured: float
    time_s: float
    turbulence_um: np.ndarray | None = None


class _BlasThreads:
    """Limit BLAS threads around the bench's work (threadpoolctl, when installed).

    The controller is built once (0.25 ms); entering a limit costs ~10 us.
    Nothing is changed process-wide outside the ``with`` blocks, and no
    environment variable is touched. Without threadpoolctl (an optional
    dependency) the limit is silently not applied.
    """

    def __init__(self, threads: int):
        self.threads = int(threads)
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # pragma: no cover - threadpoolctl is optional
            self._controller = None
        else:
            self._controller = ThreadpoolController()

    def __enter__(self):
        self._limit = None
        if self._controller is not None:
            self._limit = self._controller.limit(limits=self.threads, user_api="blas")
        return self

    def __exit__(self, *exc):
        if self._limit is not None:
            self._limit.restore_original_limits()
        return False


class Bench:
    """The simulated MagAO-X bench.

    Parameters
    ----------
    config : BenchConfig
        The configuration; the bench keeps its own copy.

    Attributes
    ----------
    pupil_grid : hcipy.CartesianGrid
        The 60 x 60 pupil grid in metres.
    aperture : numpy.ndarray
        (60, 60) aperture transmission.
    mirrors : DeformableMirrors
        The woofer and tweeter.
    pyramid : PyramidOptics
        The WFS optics.
    science : ScienceCamera
        The 875 nm camera.
    photons_per_frame : float
        Photons entering the WFS each frame.
    """

    def __init__(self, config: BenchConfig):
        self.config = BenchConfig(**{f.name: getattr(config, f.name) for f in fields(BenchConfig)})
        self._blas = _BlasThreads(self.config.threads)
        with self._blas:
            self._build()

    def _build(self):
        cfg = self.config
        self.pupil_grid = make_magaox_pupil_grid(cfg.pupil_pixels)
        self.aperture = make_magaox_aperture(self.pupil_grid)
        self.mirrors = DeformableMirrors(self.pupil_grid)
        self.wfs_wavelengths = wfs_band(cfg.wavelength_wfs, cfg.wfs_bandwidth, cfg.wfs_wavelengths)
        self._pyramids = [PyramidOptics(self.pupil_grid, lam, q=cfg.q, field_stop=cfg.field_stop,
                                        edge_rounding=cfg.pyramid_edge_rounding)
                          for lam in self.wfs_wavelengths]
        self.pyramid = (self._pyramids[0] if len(self._pyramids) == 1 else
                        PyramidOptics(self.pupil_grid, cfg.wavelength_wfs, q=cfg.q,
                                      field_stop=cfg.field_stop,
                                      edge_rounding=cfg.pyramid_edge_rounding))
        self.science = ScienceCamera(self.pupil_grid, self.aperture, wavelength=cfg.wavelength_sci)
        self.photons_per_frame = photons_per_frame(cfg.magnitude, cfg.nd, cfg.frame_rate_hz)
        amplitude = self.aperture / np.sqrt(np.sum(self.aperture ** 2))
        self._wfs_amplitude = (np.sqrt(self.photons_per_frame) * amplitude).astype(np.float32)
        self._k_wfs = 2 * np.pi / cfg.wavelength_wfs
        # each wavelength of a band carries an equal share of the photons
        self._band_amplitude = (self._wfs_amplitude / np.sqrt(len(self.wfs_wavelengths))
                                ).astype(np.float32)
        self._band_k = [2 * np.pi / lam for lam in self.wfs_wavelengths]
        seeds = np.random.SeedSequence(cfg.seed).spawn(4)
        self._noise_seed, turbulence_seed, static_seed = seeds[0], seeds[1], seeds[2]
        self.atmosphere = None
        self.lab_turbulence = None
        if cfg.turbulence_mode == "atmosphere":
            self.atmosphere = Atmosphere(self.pupil_grid, cfg.seeing_arcsec, cfg.wind_mps,
                                         cfg.frame_rate_hz, turbulence_seed)
        elif cfg.turbulence_mode == "lab":
            self.lab_turbulence = LabTurbulence(cfg.seeing_arcsec, cfg.wind_mps, cfg.frame_rate_hz,
                                                turbulence_seed, n_modes=cfg.lab_modes,
                                                subharmonics=cfg.lab_subharmonics)
        self.static_opd_m = self._make_static_aberration(static_seed)
        self._woofer_zero = np.zeros((WOOFER_ACTUATORS, WOOFER_ACTUATORS), dtype=np.float32)
        self._tweeter_zero = np.zeros((TWEETER_ACTUATORS, TWEETER_ACTUATORS), dtype=np.float32)
        self.reset()

    def _make_static_aberration(self, seed) -> np.ndarray | None:
        rms_nm = self.config.static_aberration_nm_rms
        if rms_nm == 0:
            return None
        basis = make_fourier_modes(STATIC_ABERRATION_MODES, self.mirrors, self.aperture)
        k = np.maximum(np.hypot(*basis.frequencies.T), 1.0)
        coefficients = np.random.default_rng(seed).standard_normal(basis.n_modes) / k
        coefficients *= rms_nm / np.linalg.norm(coefficients)
        return (1e-9 * (coefficients @ basis.modes_nm)).reshape(self.aperture.shape).astype(np.float32)

    # -- state -------------------------------------------------------------------------

    def reset(self) -> None:
        """Go back to frame 0: time, turbulence and noise generator as after construction."""
        self.frame_index = 0
        self.camera = WfsCamera(np.random.default_rng(self._noise_seed), self.config.photon_noise,
                                self.config.emccd_gain, self.config.read_noise_e, self.config.wfs_dtype)
        if self.atmosphere is not None:
            self.atmosphere.reset()
        if self.lab_turbulence is not None:
            self.lab_turbulence.reset()

    @property
    def time_s(self) -> float:
        """Bench time of the next frame in seconds."""
        return self.frame_index / self.config.frame_rate_hz

    # -- the per-frame path ------------------------------------------------------------

    def step(self, woofer_um: np.ndarray, tweeter_um: np.ndarray) -> BenchFrame:
        """Return one frame for the given DM commands and advance one frame period.

        Parameters
        ----------
        woofer_um : numpy.ndarray
            (11, 11) woofer command, micrometres of surface (``dm00disp``).
        tweeter_um : numpy.ndarray
            (50, 50) tweeter command, micrometres of surface (``dm01disp``).

        Returns
        -------
        BenchFrame
            WFS frame, PSF, Strehl ratios and the time of this frame.
        """
        time_s = self.time_s
        with self._blas:
            turbulence_um = self.lab_turbulence_command()
            if turbulence_um is not None:
                tweeter_um = tweeter_um + turbulence_um
            opd = self.opd_m(woofer_um, tweeter_um)
            wfs = self.wfs_frame(opd)
            field = self.science.pupil_field(opd)
            psf = self.science.psf(field)
            strehl_exact = self.science.strehl_exact(field)
            strehl_measured = self.science.strehl_measured(psf)
        self.frame_index += 1
        return BenchFrame(wfs=wfs, psf=psf, strehl_exact=strehl_exact,
                          strehl_measured=strehl_measured, time_s=time_s, turbulence_um=turbulence_um)

    def lab_turbulence_command(self) -> np.ndarray | None:
        """Return the lab-mode turbulence command of the current frame.

        Returns
        -------
        numpy.ndarray or None
            (50, 50) micrometres of tweeter surface, or None outside lab mode.
        """
        if self.lab_turbulence is None:
            return None
        return self.lab_turbulence.command_at(self.time_s)

    def opd_m(self, woofer_um: np.ndarray, tweeter_um: np.ndarray) -> np.ndarray:
        """Return the pupil OPD of the current frame: DMs + atmosphere + static.

        Parameters
        ----------
        woofer_um, tweeter_um : numpy.ndarray
            (11, 11) and (50, 50) commands in micrometres of surface.

        Returns
        -------
        numpy.ndarray
            float32 (60, 60) optical path difference in metres.
        """
        opd = self.mirrors.opd_m(woofer_um, tweeter_um)
        if self.static_opd_m is not None:
            opd += self.static_opd_m
        if self.atmosphere is not None:
            opd += self.atmosphere.opd_at(self.time_s).astype(np.float32)
        return opd

    def wfs_frame(self, opd_m: np.ndarray) -> np.ndarray:
        """Return the noisy WFS camera frame for a pupil OPD.

        Parameters
        ----------
        opd_m : numpy.ndarray
            (60, 60) OPD in metres.

        Returns
        -------
        numpy.ndarray
            (120, 120) frame (photo-electrons or counts).
        """
        return self.camera.read(self.wfs_intensity(opd_m))

    def wfs_pupil_field(self, opd_m: np.ndarray) -> np.ndarray:
        """Return the complex WFS pupil field (sqrt(photons) per pixel) for a pupil OPD:
        the source's amplitude on the aperture times ``exp(i 2 pi OPD / lambda_wfs)``
        (all the photons at the band's centre; :meth:`wfs_intensity` spreads them over
        a band of ``wfs_bandwidth`` > 0)."""
        phase = (self._k_wfs * opd_m).astype(np.float32)
        return self._wfs_amplitude * (np.cos(phase) + 1j * np.sin(phase))

    def wfs_intensity(self, opd_m: np.ndarray) -> np.ndarray:
        """Return the noiseless WFS image for a pupil OPD.

        Parameters
        ----------
        opd_m : numpy.ndarray
            (60, 60) OPD in metres.

        Returns
        -------
        numpy.ndarray
            float32 (120, 120) expected photons per pixel.
        """
        if len(self._pyramids) == 1:
            return self.pyramid.intensity(self.wfs_pupil_field(opd_m))
        total = None
        for k, pyramid in zip(self._band_k, self._pyramids):
            phase = (k * opd_m).astype(np.float32)
            image = pyramid.intensity(self._band_amplitude * (np.cos(phase) + 1j * np.sin(phase)))
            total = image if total is None else np.add(total, image, out=total)
        return total

    def reference_frame(self) -> np.ndarray:
        """Return the noiseless WFS image of a flat wavefront (no DM, no aberration).

        Returns
        -------
        numpy.ndarray
            float32 (120, 120) expected photons per pixel.
        """
        return self.wfs_intensity(np.zeros(self.aperture.shape, dtype=np.float32))


def wfs_band(wavelength_m: float, bandwidth: float, samples: int) -> list[float]:
    """The wavelengths (m) that sample a WFS band: ``[wavelength_m]`` for a bandwidth
    of 0, else ``samples`` evenly spaced from ``(1 - bandwidth / 2)`` to
    ``(1 + bandwidth / 2)`` times ``wavelength_m``."""
    if bandwidth == 0:
        return [float(wavelength_m)]
    return [float(x) for x in np.linspace(wavelength_m * (1 - bandwidth / 2),
                                          wavelength_m * (1 + bandwidth / 2), samples)]


def time_components(n: int = 200, config: BenchConfig | None = None) -> dict:
    """Return the median cost of each part of a bench step.

    Parameters
    ----------
    n : int
        Repetitions of each part.
    config : BenchConfig, optional
        The bench to time; lab-mode turbulence at 0.7", 18 m/s, EMCCD noise,
        1 BLAS thread by default.

    Returns
    -------
    dict
        Median milliseconds per call for 'lab_turbulence' (the lab-mode
        command), 'pupil_opd' (DM surfaces as one sparse product, plus the
        static aberration and, in 'atmosphere' mode, the 7 HCIPy layers),
        'wfs_propagation' (pyramid), 'wfs_noise' (photon, EMCCD and read
        noise), 'science_psf' (875 nm field and PSF), 'strehl' (both ratios)
        and 'step' (the whole frame), and 'frames_per_s' = 1000 / step.
    """
    if config is None:
        config = BenchConfig(turbulence_mode="lab", emccd_gain=100.0, read_noise_e=0.3)
    bench = Bench(config)
    woofer = np.zeros((WOOFER_ACTUATORS, WOOFER_ACTUATORS), dtype=np.float32)
    tweeter = np.zeros((TWEETER_ACTUATORS, TWEETER_ACTUATORS), dtype=np.float32)
    turbulence = bench.lab_turbulence_command()
    if turbulence is not None:
        tweeter = tweeter + turbulence
    opd = bench.opd_m(woofer, tweeter)
    intensity = bench.wfs_intensity(opd)
    field = bench.science.pupil_field(opd)
    psf = bench.science.psf(field)

    def strehl():
        bench.science.strehl_exact(field)
        bench.science.strehl_measured(psf)

    parts = {
        "lab_turbulence": bench.lab_turbulence_command,
        "pupil_opd": lambda: bench.opd_m(woofer, tweeter),
        "wfs_propagation": lambda: bench.wfs_intensity(opd),
        "wfs_noise": lambda: bench.camera.read(intensity),
        "science_psf": lambda: bench.science.psf(bench.science.pupil_field(opd)),
        "strehl": strehl,
        "step": lambda: bench.step(woofer, tweeter),
    }
    with _BlasThreads(config.threads):
        result = {}
        for name, call in parts.items():
            samples = np.empty(n)
            for i in range(n):
                start = time.perf_counter()
                call()
                samples[i] = time.perf_counter() - start
            result[name] = float(np.median(samples) * 1e3)
    result["frames_per_s"] = 1e3 / result["step"]
    return result
