"""The tweeter's Fourier basis: orthonormal on the pupil, sorted, well conditioned."""

import numpy as np
import pytest

from drivers.bench.modes import fourier_mode_list, make_fourier_modes


def gram(modes):
    w = modes.weights
    return (modes.modes_nm * w) @ modes.modes_nm.T / w.sum()


def test_1000_modes_are_orthonormal_on_the_pupil_with_1nm_rms(modes1000):
    g = gram(modes1000)
    assert modes1000.n_modes == 1000
    assert np.max(np.abs(np.diag(g) - 1)) < 1e-6  # 1 nm RMS each
    assert np.max(np.abs(g - np.eye(1000))) < 1e-6
    w = modes1000.weights
    assert np.max(np.abs(modes1000.modes_nm @ w / w.sum())) < 1e-9  # no piston


def test_m2c_commands_make_the_pupil_modes(modes1000, mirrors):
    w = modes1000.weights
    wavefronts = 2000.0 * (mirrors.tweeter_influence @ modes1000.m2c.T).T  # nm
    wavefronts -= (wavefronts @ w / w.sum())[:, None]
    assert np.allclose(wavefronts, modes1000.modes_nm, atol=1e-9)
    assert modes1000.m2c.shape == (1000, 2500)
    # A 1 nm RMS mode needs nanometres of stroke, not micrometres.
    assert np.abs(modes1000.m2c).max() < 0.02


def test_tip_and_tilt_come_first_then_increasing_frequency(modes1000, pupil_grid):
    assert modes1000.kinds[:2] == ("tip", "tilt")
    w = modes1000.weights
    for mode, coordinate in zip(modes1000.modes_nm[:2], (pupil_grid.x, pupil_grid.y)):
        ramp = coordinate - (w @ coordinate) / w.sum()
        correlation = (w @ (mode * ramp)) / np.sqrt((w @ mode ** 2) * (w @ ramp ** 2))
        assert correlation > 0.99  # positive tip: wavefront ahead at +x
    k = np.hypot(*modes1000.frequencies[2:].T)
    assert np.all(np.diff(k) >= 0)
    assert k[0] == 1 and 17 < k[-1] < 19


def test_project_recovers_coefficients(modes1000):
    rng = np.random.default_rng(3)
    coefficients = rng.normal(0, 10, 1000)
    opd = coefficients @ modes1000.modes_nm + 123.0  # piston is ignored
    assert np.allclose(modes1000.project(opd), coefficients, atol=1e-8)
    assert modes1000.command_um(coefficients).shape == (50, 50)


def test_mode_list_pairs_cosines_and_sines():
    freqs, kinds = fourier_mode_list(10)
    assert kinds == ("tip", "tilt") + ("cos", "sin") * 4
    # |k| = 1 then sqrt(2); ties by the angle of k.
    assert freqs.tolist() == [[0, 0], [0, 0], [1, 0], [1, 0], [0, 1], [0, 1],
                              [1, -1], [1, -1], [1, 1], [1, 1]]


def test_too_many_modes_is_refused(mirrors, aperture):
    with pytest.raises(ValueError, match="independent modes"):
        make_fourier_modes(1800, mirrors, aperture)
