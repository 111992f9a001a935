"""Lockstep time and seeded reproducibility of the whole bench."""

import numpy as np
import pytest

from drivers.bench.bench import Bench, BenchConfig, time_components

NOISY_LAB = dict(turbulence_mode="lab", seeing_arcsec=0.7, wind_mps=18.0, emccd_gain=100.0,
                 read_noise_e=0.3, static_aberration_nm_rms=20.0)


def run(bench, n=20):
    woofer, tweeter = np.zeros((11, 11)), np.zeros((50, 50))
    return [bench.step(woofer, tweeter) for _ in range(n)]


@pytest.fixture(scope="module")
def frames_seed7():
    return run(Bench(BenchConfig(seed=7, **NOISY_LAB)))


def test_same_seed_gives_bit_identical_frames(frames_seed7):
    again = run(Bench(BenchConfig(seed=7, **NOISY_LAB)))
    for a, b in zip(frames_seed7, again):
        assert np.array_equal(a.wfs, b.wfs)
        assert np.array_equal(a.psf, b.psf)
        assert a.strehl_exact == b.strehl_exact and a.strehl_measured == b.strehl_measured


def test_different_seed_gives_different_frames(frames_seed7):
    other = run(Bench(BenchConfig(seed=8, **NOISY_LAB)), n=2)
    assert not np.array_equal(frames_seed7[0].wfs, other[0].wfs)
    assert not np.array_equal(frames_seed7[0].turbulence_um, other[0].turbulence_um)


def test_time_advances_one_frame_period_per_step(frames_seed7):
    times = np.array([f.time_s for f in frames_seed7])
    assert times[0] == 0.0
    assert np.allclose(np.diff(times), 1 / 2000, rtol=0, atol=1e-15)


def test_turbulence_moves_between_frames(frames_seed7):
    first, second = frames_seed7[0].turbulence_um, frames_seed7[1].turbulence_um
    assert 0 < np.std(second - first) < 0.1 * np.std(first)


def test_reset_replays_the_same_frames():
    bench = Bench(BenchConfig(seed=3, **NOISY_LAB))
    first = run(bench, 3)
    bench.reset()
    second = run(bench, 3)
    for a, b in zip(first, second):
        assert np.array_equal(a.wfs, b.wfs) and a.time_s == b.time_s


def test_atmosphere_mode_is_reproducible():
    config = BenchConfig(seed=11, turbulence_mode="atmosphere", photon_noise=True)
    a, b = run(Bench(config), 3), run(Bench(config), 3)
    for fa, fb in zip(a, b):
        assert np.array_equal(fa.wfs, fb.wfs)
    assert a[2].strehl_exact < 0.5  # 0.7" seeing, open loop


def test_config_errors_name_the_key_and_the_expectation():
    with pytest.raises(ValueError, match=r"turbulence_mode = 'sky'.*one of"):
        BenchConfig(turbulence_mode="sky")
    with pytest.raises(ValueError, match=r"nd = -2"):
        BenchConfig(nd=-2)


def test_time_components_reports_every_part():
    result = time_components(n=5)
    for key in ("lab_turbulence", "pupil_opd", "wfs_propagation", "wfs_noise", "science_psf",
                "strehl", "step"):
        assert result[key] > 0
    assert result["frames_per_s"] == pytest.approx(1e3 / result["step"])
