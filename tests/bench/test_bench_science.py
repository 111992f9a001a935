"""Science camera at 875 nm: PSF normalisation and the two Strehl ratios."""

import hcipy
import numpy as np
import pytest

from drivers.bench.science import ScienceCamera

WAVELENGTH = 875e-9


@pytest.fixture(scope="module")
def camera(pupil_grid, aperture):
    return ScienceCamera(pupil_grid, aperture, wavelength=WAVELENGTH)


def random_aberration_nm(modes, rms_nm, first, seed):
    """A wavefront of ``rms_nm`` in modes ``first``.. of the basis (mid/high frequencies)."""
    coefficients = np.zeros(modes.n_modes)
    rng = np.random.default_rng(seed)
    coefficients[first:] = rng.standard_normal(modes.n_modes - first)
    coefficients *= rms_nm / np.linalg.norm(coefficients)
    return (coefficients @ modes.modes_nm).reshape(60, 60)


def test_flat_wavefront_has_strehl_one(camera):
    field = camera.pupil_field(np.zeros((60, 60), dtype=np.float32))
    psf = camera.psf(field)
    assert camera.strehl_exact(field) == pytest.approx(1.0, abs=1e-3)
    assert camera.strehl_measured(psf) == pytest.approx(1.0, abs=1e-3)
    assert psf.max() == pytest.approx(1.0, rel=1e-5)
    # The peak is on the optical axis, the centre pixel of the 64 x 64 image.
    assert np.unravel_index(np.argmax(psf), psf.shape) == (32, 32)


def test_psf_pixels_hold_fractions_of_the_pupil_power(camera):
    # At 4 px per lambda/D over +-8 lambda/D most of the light of a perfect PSF is in the image.
    assert camera.psf(camera.pupil_field(np.zeros((60, 60)))).shape == (64, 64)
    assert 0.95 < camera.reference_psf.sum() < 1.0


@pytest.mark.parametrize("rms_nm", [15.0, 30.0])
def test_small_aberration_follows_marechal(camera, modes1000, rms_nm):
    opd = random_aberration_nm(modes1000, rms_nm, first=100, seed=4) * 1e-9
    field = camera.pupil_field(opd)
    marechal = np.exp(-(2 * np.pi * rms_nm * 1e-9 / WAVELENGTH) ** 2)
    assert camera.strehl_exact(field) == pytest.approx(marechal, rel=0.02)
    assert camera.strehl_measured(camera.psf(field)) == pytest.approx(marechal, rel=0.03)
    assert camera.strehl_exact(field) < 1 - 0.5 * (1 - marechal)


def test_exact_strehl_agrees_with_hcipy(camera, modes1000, aperture, pupil_grid):
    opd = random_aberration_nm(modes1000, 60.0, first=2, seed=5) * 1e-9
    phase = 2 * np.pi / WAVELENGTH * opd
    field = hcipy.Field((aperture * np.exp(1j * phase)).ravel(), pupil_grid)
    reference = hcipy.Field(aperture.ravel().astype(complex), pupil_grid)
    expected = hcipy.get_strehl_from_pupil(field, reference)
    assert camera.strehl_exact(camera.pupil_field(opd)) == pytest.approx(expected, rel=1e-4)


def test_tip_leaves_the_measured_strehl_but_not_the_exact_one(camera, pupil_grid):
    # 1.5 lambda/D of tip: the PSF moves, its core is intact; the on-axis
    # (exact) Strehl drops while the paper's peak-centred measurement does not.
    x = pupil_grid.x.reshape(60, 60)
    opd = 1.5 * WAVELENGTH / 6.5 * x
    field = camera.pupil_field(opd)
    psf = camera.psf(field)
    assert camera.strehl_exact(field) < 0.2
    assert camera.strehl_measured(psf) == pytest.approx(1.0, abs=0.03)
    peak = np.unravel_index(np.argmax(psf), psf.shape)
    assert peak == (32, 32 + 6)  # +x tip -> +x in the image, 4 px per lambda/D
