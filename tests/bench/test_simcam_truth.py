"""The simulated camera's ground truth (camera.sim.truth): every frame's residual in the
loop's modes, from the mirror shapes that made that frame."""

import os

import numpy as np
import pytest

from drivers.base import DriverError
from drivers.bench.modes import command_to_modes, make_fourier_modes
from drivers.simcam import SimCamera, bench_config_from
from streams import Stream

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
NAMES = {"woofer": "dm00disp", "tweeter": "dm01disp", "woofer_sources": "dm00disp_src",
         "tweeter_sources": "dm01disp_src", "ack": "aol1_loopack", "science": "camsci",
         "strehl": "strehl", "truth": "aol1_modevalTrue"}


@pytest.fixture(scope="module")
def modes60(mirrors, aperture):
    """60 modes made on the bench's own optics (the conftest's 60-px pupil)."""
    return make_fourier_modes(60, mirrors, aperture)


def test_a_combination_of_the_modes_gives_back_its_coefficients(modes60, mirrors, aperture):
    m2c = modes60.m2c[:40]
    woofer_map, tweeter_map = command_to_modes(m2c, mirrors, aperture)
    assert woofer_map.shape == (40, 121) and tweeter_map.shape == (40, 2500)
    coeffs = np.random.default_rng(1).normal(0, 20, 40)
    np.testing.assert_allclose(tweeter_map @ (coeffs @ m2c), coeffs, atol=1e-3)
    # a higher mode, orthogonal to these 40 on the pupil, is not mistaken for them
    np.testing.assert_allclose(tweeter_map @ (20 * modes60.m2c[50]), 0, atol=1e-3)
    # the woofer's wavefront counts too: a woofer tilt is mostly modes 0 and 1 (tip, tilt)
    ramp = np.tile(np.linspace(-1, 1, 11), (11, 1))
    from_woofer = woofer_map @ ramp.ravel()
    assert np.sum(from_woofer[:2] ** 2) > 0.95 * np.sum(from_woofer ** 2) > 0


def test_bad_mode_matrices_are_refused(modes60, mirrors, aperture):
    with pytest.raises(ValueError, match=r"m2c must be \(n_modes, 2500\)"):
        command_to_modes(np.zeros((5, 121)), mirrors, aperture)
    twice = np.vstack([modes60.m2c[:3], modes60.m2c[:1]])
    with pytest.raises(ValueError, match="4 modes of m2c are not independent"):
        command_to_modes(twice, mirrors, aperture)
    nan = modes60.m2c[:3].copy()
    nan[1, 7] = np.nan
    with pytest.raises(ValueError, match="NaN or Inf"):
        command_to_modes(nan, mirrors, aperture)


def test_the_truth_stream_holds_each_frames_residual_in_the_loops_modes(bench_streams, modes60):
    m2c = modes60.m2c[:40].astype(np.float32)
    config = bench_config_from({"turbulence_mode": "none", "seed": 1, "pupil_pixels": 60},
                               2000)
    cam = SimCamera(config, NAMES, "dm01", lockstep=False, truth_m2c=m2c)
    cam.open()
    try:
        assert cam.status()["truth_rms_nm"] == 0.0
        truth = Stream.open("aol1_modevalTrue")
        coeffs = np.zeros(40, np.float32)
        coeffs[[3, 17]] = [30.0, -12.0]
        bench_streams["dm01disp"].write((coeffs @ m2c).reshape(50, 50))
        frame = cam.read(1.0)
        got, _ = truth.copy_frame()
        assert truth.shape == (40,) and truth.cnt1 == frame.frame_number
        np.testing.assert_allclose(got, coeffs, atol=1e-3)
        assert cam.status()["truth_rms_nm"] == pytest.approx(np.hypot(30, 12), abs=1e-2)
        bench_streams["dm01disp"].write(np.zeros((50, 50), np.float32))   # the next frame's mirror
        cam.read(1.0)
        np.testing.assert_allclose(truth.copy_frame()[0], 0, atol=1e-4)
        truth.close()
    finally:
        cam.close()
        for name in ("camsci", "strehl", "aol1_modevalTrue"):
            Stream.open(name).destroy()


def test_without_truth_no_stream_is_made(bench_streams):
    config = bench_config_from({"turbulence_mode": "none", "seed": 1, "pupil_pixels": 60},
                               2000)
    cam = SimCamera(config, NAMES, "dm01", lockstep=False)
    cam.open()
    try:
        cam.read(1.0)
        assert cam.status()["truth_rms_nm"] is None
        assert not os.path.exists(os.path.join(os.environ["MILK_SHM_DIR"],
                                               "aol1_modevalTrue.im.shm"))
    finally:
        cam.close()
        for name in ("camsci", "strehl"):
            Stream.open(name).destroy()


def test_the_truth_refuses_a_turbulence_it_cannot_know_and_a_bad_m2c():
    atmosphere = bench_config_from({"turbulence_mode": "atmosphere"}, 2000)
    with pytest.raises(DriverError, match="'atmosphere' turbulence is not a DM command"):
        SimCamera(atmosphere, NAMES, "dm01", truth_m2c=np.zeros((10, 2500), np.float32))
    lab = bench_config_from({"turbulence_mode": "lab"}, 2000)
    with pytest.raises(DriverError, match=r"must be \(n_modes, 2500\).*got \(10, 121\)"):
        SimCamera(lab, NAMES, "dm01", truth_m2c=np.zeros((10, 121), np.float32))


def test_the_configuration_names_what_the_truth_needs():
    from rtc.config import load_config
    cfg = os.path.join(ROOT, "configs", "magaox.yaml")

    def load(sim, **extra):
        return load_config(cfg, simulate_hardware=True, check_files=False,
                           overrides={"camera": {"sim": sim}, **extra})

    from drivers.simcam import check_sim_camera
    for sim, extra, why in (
            ({"truth": "yes"}, {}, "camera.sim.truth.*true or false"),
            ({"truth": True, "turbulence_mode": "atmosphere"}, {}, "'lab' or 'none'"),
            ({"truth": True}, {"controller": {"m2c": None}}, "controller.m2c set")):
        with pytest.raises(DriverError, match=why):
            check_sim_camera(load(sim, **extra))
    assert check_sim_camera(load({"truth": True})).turbulence_mode == "lab"


def test_the_pupil_fit_matches_the_command_fit_and_a_wrap_keeps_what_the_wfs_sees(
        modes60, mirrors, aperture):
    from drivers.bench.modes import pupil_to_modes, wrap_to_wave
    m2c = modes60.m2c[:40]
    woofer_map, tweeter_map = command_to_modes(m2c, mirrors, aperture)
    pixel_map, inside = pupil_to_modes(m2c, mirrors, aperture)
    assert pixel_map.shape == (40, int(inside.sum())) and inside.shape == (60 * 60,)
    rng = np.random.default_rng(3)
    woofer, tweeter = rng.normal(0, 0.05, (11, 11)), rng.normal(0, 0.05, (50, 50))
    opd_nm = mirrors.opd_m(woofer.astype(np.float32), tweeter.astype(np.float32)).ravel() * 1e9
    np.testing.assert_allclose(pixel_map @ opd_nm[inside],
                               woofer_map @ woofer.ravel() + tweeter_map @ tweeter.ravel(),
                               atol=0.05)
    # within half a wave of its mean a wavefront comes back as it was, but for piston
    small = opd_nm[inside] + 300.0
    assert np.abs(small - small.mean()).max() < 400
    kept = wrap_to_wave(small, 842.0)
    np.testing.assert_allclose(kept - kept.mean(), small - small.mean(), atol=1e-3)
    # a patch one wave up, and another two waves down, are gone; other wavelengths see them
    steps = small.copy()
    steps[:100] += 842.0
    steps[200:260] -= 2 * 842.0
    wrapped = wrap_to_wave(steps, 842.0)
    np.testing.assert_allclose(wrapped - wrapped.mean(), small - small.mean(), atol=1e-3)
    other = wrap_to_wave(steps, 875.0)
    assert np.std(other - wrapped) > 10


def test_the_wrapped_truth_drops_a_whole_wave_the_truth_counts(bench_streams, modes60):
    m2c = modes60.m2c[:40].astype(np.float32)
    config = bench_config_from({"turbulence_mode": "none", "seed": 1, "pupil_pixels": 60},
                               2000)
    names = {**NAMES, "truth_wrapped": "aol1_modevalTrueWrapped"}
    cam = SimCamera(config, names, "dm01", lockstep=False, truth_m2c=m2c, truth_wrapped=True)
    cam.open()
    try:
        truth = Stream.open("aol1_modevalTrue")
        wrapped = Stream.open("aol1_modevalTrueWrapped")
        coeffs = np.zeros(40, np.float32)
        coeffs[[3, 17]] = [30.0, -12.0]        # well under half a wave: the two agree
        bench_streams["dm01disp"].write((coeffs @ m2c).reshape(50, 50))
        frame = cam.read(1.0)
        assert wrapped.shape == (40,) and wrapped.cnt1 == frame.frame_number
        np.testing.assert_allclose(wrapped.copy_frame()[0], truth.copy_frame()[0], atol=0.05)
        # a 20x20-actuator block one wave high (a surface of half the WFS wavelength)
        wave_um = config.wavelength_wfs * 1e6 / 2
        block = np.zeros((50, 50), np.float32)
        block[15:35, 15:35] = wave_um
        bench_streams["dm01disp"].write(block)
        cam.read(1.0)
        got_truth, got_wrapped = truth.copy_frame()[0], wrapped.copy_frame()[0]
        assert np.linalg.norm(got_truth) > 100
        assert np.linalg.norm(got_wrapped) < 0.5 * np.linalg.norm(got_truth)
        truth.close()
        wrapped.close()
    finally:
        cam.close()
        for name in ("camsci", "strehl", "aol1_modevalTrue", "aol1_modevalTrueWrapped"):
            Stream.open(name).destroy()


def test_the_wrapped_truth_needs_the_truth():
    from rtc.config import load_config, loop_streams
    from drivers.simcam import check_sim_camera
    cfg = os.path.join(ROOT, "configs", "magaox.yaml")

    def load(sim):
        return load_config(cfg, simulate_hardware=True, check_files=False,
                           overrides={"camera": {"sim": sim}})

    with pytest.raises(DriverError, match="camera.sim.truth_wrapped.*camera.sim.truth: true"):
        check_sim_camera(load({"truth_wrapped": True}))
    with pytest.raises(DriverError, match="camera.sim.truth_wrapped.*true, false or rim"):
        check_sim_camera(load({"truth": True, "truth_wrapped": 1}))
    lab = bench_config_from({"turbulence_mode": "lab"}, 2000)
    with pytest.raises(DriverError, match="truth_wrapped needs camera.sim.truth"):
        SimCamera(lab, NAMES, "dm01", truth_wrapped=True)
    with pytest.raises(DriverError, match="camera.sim.truth_wrapped.*false with a WFS band"):
        check_sim_camera(load({"truth": True, "truth_wrapped": "rim", "wfs_bandwidth": 0.4}))
    band = bench_config_from({"turbulence_mode": "lab", "wfs_bandwidth": 0.2}, 2000)
    with pytest.raises(DriverError, match="truth_wrapped must be false with a WFS band"):
        SimCamera(band, NAMES, "dm01", truth_m2c=np.zeros((3, 2500)), truth_wrapped=True)
    both = load({"truth": True, "truth_wrapped": True})
    check_sim_camera(both)
    assert loop_streams(both)["truth_wrapped"] == "aol1_modevalTrueWrapped"
    assert "truth_wrapped" not in loop_streams(load({"truth": True}))


def test_only_the_rims_islands_of_whole_waves_are_removed(aperture):
    from drivers.bench.modes import remove_rim_islands, rim_mask
    inside = np.asarray(aperture) > 0
    rim = rim_mask(aperture)
    assert rim.any() and (rim <= inside).all() and rim.sum() < 0.5 * inside.sum()
    yy, xx = np.indices(inside.shape)
    rng = np.random.default_rng(5)
    smooth = 40.0 * np.sin(xx / 7.0) + rng.normal(0, 5, inside.shape)   # nm, < half a wave
    opd = smooth.copy()
    # an island of two waves on rim points only, and a wave-high patch reaching inside
    island = rim & (yy < inside.shape[0] // 2) & (xx < inside.shape[1] // 3)
    island &= np.cumsum(island.ravel()).reshape(island.shape) <= 12
    patch = inside & ~rim & ((yy - 30) ** 2 + (xx - 42) ** 2 < 16)
    assert island.sum() == 12 and patch.sum() > 20
    opd[island] += 2 * 842.0
    opd[patch] += 842.0
    out = remove_rim_islands(opd[inside], 842.0, inside, rim)
    back = np.zeros(inside.shape)
    back[inside] = out
    np.testing.assert_allclose(back[island], smooth[island], atol=1e-9)     # removed
    np.testing.assert_allclose(back[patch], opd[patch], atol=1e-9)          # kept
    np.testing.assert_allclose(back[inside & ~island], opd[inside & ~island], atol=1e-9)
    # nothing a wave off: nothing changes
    np.testing.assert_array_equal(remove_rim_islands(smooth[inside], 842.0, inside, rim),
                                  smooth[inside])
