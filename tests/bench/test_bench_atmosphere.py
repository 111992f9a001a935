"""Turbulence: r0 from seeing, Cn^2-weighted wind, lab-mode frozen flow and scaling."""

import numpy as np
import pytest

from drivers.bench.atmosphere import (LabTurbulence, fried_parameter_m, las_campanas_profile,
                                      layer_velocities)


def weighted_rms(values, weights):
    """RMS of ``values`` about their mean, weighted by the aperture transmission."""
    mean = weights @ values / weights.sum()
    return float(np.sqrt(weights @ (values - mean) ** 2 / weights.sum()))


def test_fried_parameter_from_seeing():
    # r0 = 0.98 lambda / seeing: 0.98 * 500e-9 / (0.7 / 206264.8) = 0.1444 m.
    assert fried_parameter_m(0.7) == pytest.approx(0.98 * 500e-9 / (0.7 / 206264.806), rel=1e-6)
    assert fried_parameter_m(0.55) / fried_parameter_m(1.1) == pytest.approx(2.0)


def test_las_campanas_profile_is_hcipys():
    profile = las_campanas_profile()
    assert profile["heights_m"].tolist() == [250, 500, 1000, 2000, 4000, 8000, 16000]
    assert profile["fractions"] == pytest.approx([0.42, 0.03, 0.06, 0.16, 0.11, 0.10, 0.12])
    assert profile["outer_scale_m"] == 25


@pytest.mark.parametrize("wind", [18.0, 36.0])
def test_cn2_weighted_wind_matches_the_request(wind):
    profile = las_campanas_profile()
    v = layer_velocities(wind, np.random.default_rng(0), profile)
    assert np.sum(profile["fractions"] * np.hypot(*v.T)) == pytest.approx(wind)


def test_lab_turbulence_is_frozen_when_there_is_no_wind():
    lab = LabTurbulence(0.7, 0.0, 2000, seed=1)
    assert np.array_equal(lab.step(), lab.step())


def test_lab_turbulence_change_per_frame_scales_with_wind():
    # Same seed: same screens and directions; in 0.5 ms a screen moves
    # v * 0.5 ms, and the frame-to-frame change is linear in that shift.
    slow, fast = LabTurbulence(0.7, 18.0, 2000, seed=2), LabTurbulence(0.7, 36.0, 2000, seed=2)
    d_slow = slow.command_at(5e-4) - slow.command_at(0.0)
    d_fast = fast.command_at(5e-4) - fast.command_at(0.0)
    assert np.std(d_fast) / np.std(d_slow) == pytest.approx(2.0, rel=0.02)


def test_lab_turbulence_strength_scales_as_r0_to_the_minus_5_6():
    good, bad = LabTurbulence(0.55, 18.0, 2000, seed=3), LabTurbulence(1.1, 18.0, 2000, seed=3)
    ratio = np.std(bad.command_at(0.0)) / np.std(good.command_at(0.0))
    assert ratio == pytest.approx(2.0 ** (5 / 6), rel=1e-4)


def test_lab_turbulence_has_more_modes_than_the_loop_controls(mirrors, aperture, modes1000):
    # Averaged over seeds: hundreds of nm at 0.7", most of it in the loop's
    # 1000 modes, and a residual beyond them (the paper's ~1000 extra modes).
    total, beyond = [], []
    w = modes1000.weights
    for seed in range(4):
        command = LabTurbulence(0.7, 18.0, 2000, seed=seed).command_at(0.0)
        opd_nm = 1e9 * mirrors.opd_m(np.zeros((11, 11)), command).ravel().astype(float)
        residual = opd_nm - modes1000.project(opd_nm) @ modes1000.modes_nm
        total.append(weighted_rms(opd_nm, w))
        beyond.append(weighted_rms(residual, w))
    assert 300 < np.mean(total) < 2000
    assert 20 < np.mean(beyond) < 0.2 * np.mean(total)


def test_lab_command_is_zero_outside_the_active_actuators():
    from drivers.bench.dms import tweeter_active_mask
    command = LabTurbulence(0.7, 18.0, 2000, seed=4).command_at(0.01)
    assert command.shape == (50, 50) and command.dtype == np.float32
    assert not np.any(command[~tweeter_active_mask()])
    assert command[tweeter_active_mask()].mean() == pytest.approx(0.0, abs=1e-6)


def test_subharmonics_add_tip_tilt_power(mirrors, modes1000):
    def tip_tilt_rms(subharmonics):
        values = []
        for seed in range(6):
            command = LabTurbulence(0.7, 18.0, 2000, seed=seed, subharmonics=subharmonics).command_at(0.0)
            opd_nm = 1e9 * mirrors.opd_m(np.zeros((11, 11)), command).ravel().astype(float)
            values.append(np.linalg.norm(modes1000.project(opd_nm)[:2]))
        return np.sqrt(np.mean(np.square(values)))

    # About 460 nm without them (the 1 cycle/pupil sinusoids carry tilt), 600 nm with.
    assert tip_tilt_rms(True) > 1.15 * tip_tilt_rms(False)
