"""Science camera at 875 nm (MagAO-X CH4 filter): PSF and Strehl ratio.

The PSF is the Fraunhofer image of the pupil field on a small focal grid
(``make_focal_grid``: 4 pixels per lambda/D, the MagAO-X science camera's
3 pixels per lambda/D at H-alpha scaled to 875 nm, over +-8 lambda/D, 64 x 64
pixels, the origin on a pixel). As for the WFS, the per-frame path is two
complex matrix products (``M_y E M_x^T``) with matrices built from the grid.

Two Strehl ratios:

- exact: ``|sum(A exp(i phi))|^2 / sum(A)^2`` over the pupil (A the
  aperture transmission), i.e. ``|<E>|^2 / <|E|>^2``, the on-axis intensity
  relative to the perfect PSF (as HCIPy's ``get_strehl_from_pupil``);
- measured, as in the paper (section 4): the energy within 1 lambda/D of the
  brightest pixel, divided by the same quantity for the unaberrated PSF
  (the paper's no-turbulence reference; in simulation the reference is the
  perfect flat wavefront). The energy is a fraction of the total power
  entering the pupil, which is what an image normalised by its total flux
  on a large detector gives.
"""

from __future__ import annotations

import numpy as np
import hcipy

from .optics import TELESCOPE_DIAMETER_M, fourier_matrix

SCIENCE_WAVELENGTH_M = 875e-9
PIXELS_PER_LAMBDA_OVER_D = 4
FIELD_RADIUS_LAMBDA_OVER_D = 8
ENCIRCLED_ENERGY_RADIUS_LAMBDA_OVER_D = 1.0


class ScienceCamera:
    """Noiseless science camera: PSF and the two Strehl ratios.

    Parameters
    ----------
    pupil_grid : hcipy.CartesianGrid
        The pupil grid in metres.
    aperture : numpy.ndarray
        (60, 60) aperture transmission.
    wavelength : float
        Science wavelength in metres (875 nm).
    q : float
        Pixels per lambda/D.
    num_airy : float
        Half-width of the image in lambda/D.

    Attributes
    ----------
    focal_grid : hcipy.CartesianGrid
        The focal grid in radians.
    reference_psf : numpy.ndarray
        The unaberrated PSF, fraction of the pupil power per pixel.
    """

    def __init__(self, pupil_grid: hcipy.CartesianGrid, aperture: np.ndarray,
                 wavelength: float = SCIENCE_WAVELENGTH_M, q: float = PIXELS_PER_LAMBDA_OVER_D,
                 num_airy: float = FIELD_RADIUS_LAMBDA_OVER_D):
        self.wavelength = float(wavelength)
        self.aperture = np.asarray(aperture, dtype=np.float64).reshape(pupil_grid.shape)
        resolution = self.wavelength / TELESCOPE_DIAMETER_M
        self.focal_grid = hcipy.make_focal_grid(q, num_airy, spatial_resolution=resolution)
        self.shape = tuple(self.focal_grid.shape)
        x = pupil_grid.x.reshape(pupil_grid.shape)[0]
        theta = self.focal_grid.x.reshape(self.shape)[0]
        m = fourier_matrix(x, theta, self.wavelength, pupil_grid.delta[0], self.focal_grid.delta[0])
        self._m = m.astype(np.complex64)
        self._mt = np.ascontiguousarray(self._m.T)
        # Pupil field with unit total power; the exact Strehl uses sum(A).
        self._amplitude = (self.aperture / np.sqrt(np.sum(self.aperture ** 2))).astype(np.float32)
        self._sum_amplitude = float(np.sum(self._amplitude))
        self._k = 2 * np.pi / self.wavelength
        # Pixel offsets within the encircled-energy radius.
        radius_px = ENCIRCLED_ENERGY_RADIUS_LAMBDA_OVER_D * q
        r = int(np.ceil(radius_px))
        dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
        inside = np.hypot(dx, dy) <= radius_px + 1e-9
        self._pad = r
        self._offsets = (dy[inside], dx[inside])
        self._padded = np.zeros((self.shape[0] + 2 * r, self.shape[1] + 2 * r), dtype=np.float32)
        self.reference_psf = self._psf_from_field(self._amplitude.astype(np.complex64))
        self.reference_peak = float(self.reference_psf.max())
        self.reference_encircled_energy = self.encircled_energy(self.reference_psf)

    def pupil_field(self, opd_m: np.ndarray) -> np.ndarray:
        """Return the unit-power pupil field for an OPD map.

        Parameters
        ----------
        opd_m : numpy.ndarray
            (60, 60) optical path difference in metres.

        Returns
        -------
        numpy.ndarray
            complex64 (60, 60), sum of |field|^2 = 1.
        """
        phase = (self._k * opd_m).astype(np.float32)
        return self._amplitude * (np.cos(phase) + 1j * np.sin(phase))

    def _psf_from_field(self, field: np.ndarray) -> np.ndarray:
        focal = self._m @ field @ self._mt
        return focal.real ** 2 + focal.imag ** 2

    def psf(self, field: np.ndarray) -> np.ndarray:
        """Return the PSF normalised to the unaberrated peak.

        Parameters
        ----------
        field : numpy.ndarray
            Unit-power pupil field from :meth:`pupil_field`.

        Returns
        -------
        numpy.ndarray
            float32 (64, 64) intensity; the perfect PSF peaks at 1.
        """
        return self._psf_from_field(field) / np.float32(self.reference_peak)

    def strehl_exact(self, field: np.ndarray) -> float:
        """Return ``|<E>|^2 / <|E|>^2`` over the pupil.

        Parameters
        ----------
        field : numpy.ndarray
            Pupil field from :meth:`pupil_field`.

        Returns
        -------
        float
            Strehl ratio in [0, 1].
        """
        total = np.sum(field, dtype=np.complex128)
        return float(abs(total) ** 2 / self._sum_amplitude ** 2)

    def encircled_energy(self, psf: np.ndarray) -> float:
        """Return the PSF's energy within 1 lambda/D of its brightest pixel.

        Parameters
        ----------
        psf : numpy.ndarray
            (64, 64) image, any normalisation.

        Returns
        -------
        float
            Sum of the pixels within 1 lambda/D (4 pixels) of the peak, in
            the image's units; pixels beyond the image edge count as zero.
        """
        r = self._pad
        iy, ix = np.unravel_index(np.argmax(psf), psf.shape)
        self._padded[r:-r, r:-r] = psf
        return float(np.sum(self._padded[self._offsets[0] + iy + r, self._offsets[1] + ix + r],
                            dtype=np.float64))

    def strehl_measured(self, psf: np.ndarray) -> float:
        """Return the paper's Strehl: encircled energy relative to the reference.

        Parameters
        ----------
        psf : numpy.ndarray
            Image from :meth:`psf` (normalised to the unaberrated peak).

        Returns
        -------
        float
            Energy within 1 lambda/D of the peak over the same for the
            unaberrated PSF.
        """
        return self.encircled_energy(psf) * self.reference_peak / self.reference_encircled_energy
