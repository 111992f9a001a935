"""Woofer and tweeter: actuator maps, units and sign conventions."""

import numpy as np
import pytest

from drivers.bench.dms import (TWEETER_PITCH_M, WOOFER_PITCH_M, gaussian_influence_functions,
                               tweeter_active_mask, woofer_active_mask)
from drivers.bench.science import ScienceCamera


def test_actuator_maps_have_2040_and_97_actuators():
    assert tweeter_active_mask().sum() == 2040
    woofer = woofer_active_mask()
    assert woofer.sum() == 97
    assert woofer.sum(axis=1).tolist() == [5, 7, 9, 11, 11, 11, 11, 11, 9, 7, 5]
    # The tweeter's inactive actuators are the corners of the 50 x 50 grid.
    tweeter = tweeter_active_mask()
    assert not tweeter[0, 0] and not tweeter[-1, -1] and tweeter[25, 0] and tweeter[0, 25]


@pytest.mark.parametrize("num_across, pitch_m, crosstalk", [
    (11, WOOFER_PITCH_M, 0.30),               # the woofer as it is
    (12, TWEETER_PITCH_M, 0.15),              # the tweeter's functions, fewer of them
    (9, 0.9, 0.15),                           # actuators past the grid's edge
])
def test_influence_functions_are_hcipys_to_the_bit(pupil_grid, num_across, pitch_m, crosstalk):
    import hcipy
    import scipy.sparse
    ours = gaussian_influence_functions(pupil_grid, num_across, pitch_m, crosstalk, 3)
    theirs = scipy.sparse.csr_matrix(hcipy.make_gaussian_influence_functions(
        pupil_grid, num_across, pitch_m, crosstalk=crosstalk, cutoff=3).transformation_matrix)
    assert ours.shape == theirs.shape == (pupil_grid.size, num_across ** 2)
    assert ours.nnz == theirs.nnz and (ours != theirs).nnz == 0


def test_influence_functions_refuse_an_unseparated_grid(pupil_grid):
    import hcipy
    grid = hcipy.CartesianGrid(hcipy.UnstructuredCoords([pupil_grid.x, pupil_grid.y]))
    with pytest.raises(ValueError, match="separated Cartesian"):
        gaussian_influence_functions(grid, 11, WOOFER_PITCH_M, 0.3, 3)


def test_positive_tweeter_push_gives_a_positive_surface_at_the_actuator(mirrors, pupil_grid):
    command = np.zeros((50, 50))
    command[25, 30] = 0.5  # um
    surface = mirrors.surface_m(np.zeros((11, 11)), command)
    peak = np.unravel_index(np.argmax(surface), surface.shape)
    x = pupil_grid.x.reshape(pupil_grid.shape)[peak]
    y = pupil_grid.y.reshape(pupil_grid.shape)[peak]
    # Actuator (row 25, column 30) sits at x = 5.5 pitches, y = 0.5 pitch.
    assert x == pytest.approx(5.5 * TWEETER_PITCH_M, abs=pupil_grid.delta[0])
    assert y == pytest.approx(0.5 * TWEETER_PITCH_M, abs=pupil_grid.delta[0])
    assert surface.min() >= 0
    assert 0.1e-6 < surface.max() < 0.5e-6


def test_uniform_command_of_1um_gives_1um_of_surface(mirrors, aperture):
    inside = aperture > 0.99
    tweeter = mirrors.surface_m(np.zeros((11, 11)), np.ones((50, 50)))
    assert tweeter[inside].mean() == pytest.approx(1e-6, rel=0.01)
    woofer = mirrors.surface_m(np.ones((11, 11)), np.zeros((50, 50)))
    assert woofer[inside].mean() == pytest.approx(1e-6, rel=0.01)


def test_inactive_tweeter_corners_are_ignored(mirrors):
    command = np.zeros((50, 50))
    command[0, 0] = command[-1, 0] = 3.0
    assert not np.any(mirrors.surface_m(np.zeros((11, 11)), command))


def test_opd_is_twice_the_surface_of_both_mirrors_in_series(mirrors):
    rng = np.random.default_rng(0)
    woofer, tweeter = rng.normal(0, 0.1, (11, 11)), rng.normal(0, 0.05, (50, 50))
    opd = mirrors.opd_m(woofer, tweeter)
    assert np.allclose(opd, 2 * mirrors.surface_m(woofer, tweeter))
    both = mirrors.surface_m(woofer, np.zeros((50, 50))) + mirrors.surface_m(np.zeros((11, 11)), tweeter)
    assert np.allclose(mirrors.surface_m(woofer, tweeter), both, atol=1e-12)


def test_phase_is_2_surface_times_2pi_over_lambda(mirrors, pupil_grid, aperture):
    camera = ScienceCamera(pupil_grid, aperture, wavelength=875e-9)
    command = np.zeros((50, 50))
    command[25, 40] = 0.1  # um, in the annulus; a small push: no phase wrapping
    surface = mirrors.surface_m(np.zeros((11, 11)), command)
    field = camera.pupil_field(mirrors.opd_m(np.zeros((11, 11)), command))
    inside = aperture > 0.5
    expected = 2 * surface[inside] * 2 * np.pi / 875e-9
    assert np.allclose(np.angle(field[inside]), expected, atol=1e-5)
    assert np.angle(field[inside]).max() > 0.1


def test_wrong_command_shapes_are_refused(mirrors):
    with pytest.raises(ValueError, match="50x50"):
        mirrors.opd_m(np.zeros((11, 11)), np.zeros((48, 48)))
    with pytest.raises(ValueError, match="11x11"):
        mirrors.opd_m(np.zeros(97), np.zeros((50, 50)))
