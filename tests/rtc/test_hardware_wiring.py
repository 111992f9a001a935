"""The daemon drives the ALPAO and BMC drivers (SDK test doubles) and opens the loop
on the MagAO-X saturation trip."""

import os
import time

from rtc_helpers import write_config

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SHIM = '''
import importlib.util, sys
_spec = importlib.util.spec_from_file_location("rtcd_sdk_doubles", {doubles!r})
_d = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_d)
globals().update(vars(_d.{factory}()))
'''


def _fake_sdks(tmp_path, monkeypatch):
    doubles = os.path.join(ROOT, "tests", "drivers", "doubles.py")
    sdk = tmp_path / "sdk"
    sdk.mkdir()
    (sdk / "asdk.py").write_text(SHIM.format(doubles=doubles, factory="make_fake_asdk"))
    (sdk / "bmc.py").write_text(SHIM.format(doubles=doubles, factory="make_fake_bmc"))
    monkeypatch.setenv("PYTHONPATH", str(sdk) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def test_alpao_and_bmc_drivers_run_under_the_daemon(rtcd_factory, assets, tmp_path,
                                                     monkeypatch):
    import numpy as np
    from streams import Stream
    _fake_sdks(tmp_path, monkeypatch)
    # the MEMS only pushes: a flat on channel 00 keeps the sum positive, as on MagAO-X
    # (dms.tweeter.flat: nothing used to write one, so every negative command clipped)
    np.save(tmp_path / "bmc_flat.npy", np.full((50, 50), 2.0))
    cfg = write_config(tmp_path / "hw.yaml", assets, controller={"m2c": assets["m2c"],
                                                                 "gain": 0.01}, dms={
        "woofer": {"driver": "alpao",
                   "alpao": {"serial": "BAX000", "max_stroke_um": 30.0, "volume_factor": 1.0}},
        "tweeter": {"driver": "bmc", "flat": "bmc_flat.npy",
                    "bmc": {"serial": "FAKE", "act_gain_um": 10.0, "volume_factor": 1.0}}})
    d = rtcd_factory(cfg)
    st = d.wait_running()
    assert st["processes"]["woofer"]["driver"]["driver"] == "AlpaoDM"
    assert st["processes"]["tweeter"]["driver"]["driver"] == "BmcDM"
    flat = Stream.open("dm01disp00")
    assert np.all(flat.data == 2.0)
    flat.close()
    d.call("loop", state="close")
    time.sleep(1.5)
    st = d.call("status")
    assert st["processes"]["woofer"]["driver"]["sent_total"] > 20
    assert st["processes"]["tweeter"]["driver"]["sent_total"] > 20
    assert st["loop"] == "closed"
    # a dataset job on the instrument: the frames whose screen the BMC's stroke clipped
    # are flagged (they were labelled with the screen asked for, as if it had been applied)
    d.call("loop", state="open")
    _record_clips_flagged(tmp_path / "data", flat_um=2.0)


def _record_clips_flagged(out, flat_um):
    """``record`` through the running daemon with screens that push some actuators below
    the BMC's 0: each chunk's ``clipped`` counts them, frame by frame."""
    import numpy as np
    from rtc.calibrate import Poker
    from rtc.dataset import draw_screens, record
    poker = Poker("camwfs", "dm01", "dm00", settle=0)
    try:
        assert poker.measure(np.full((50, 50), -3.0)) is not None and poker.clipped == 2040
        poker.measure(np.full((50, 50), 1.0))
        assert poker.clipped == 0 and poker.pokes_clipped == 1
    finally:
        poker.close()
    m2c = np.full((2, 2500), -0.02, np.float32)     # 2 modes: -0.02 um each per nm
    res = record(str(out), 12, m2c, np.array([1.0, 2.0]), 2, 1.0, {"basis": "test"},
                 settle=0, progress=False, chunk=12)
    with np.load(out / "chunk_00000.npz") as z:
        coeffs, clipped = z["coeffs"], z["clipped"]
    from drivers.bmc import default_bmc2k_map
    shape = (coeffs @ m2c)[:, default_bmc2k_map().ravel() >= 0] + flat_um
    assert np.array_equal(clipped, np.count_nonzero(shape < 0, axis=1))
    rng = np.random.default_rng(np.random.SeedSequence([0, 0]).generate_state(1)[0])
    assert np.allclose(coeffs, draw_screens(rng, np.array([1.0, 2.0]), 12)[0])
    assert 0 < np.count_nonzero(clipped) < 12 and res["frames_clipped"] == np.count_nonzero(
        clipped)


def test_saturation_trip_opens_the_loop(rtcd_factory, assets, tmp_path, monkeypatch):
    _fake_sdks(tmp_path, monkeypatch)
    # no flat on the one-sided BMC: every actuator with a negative command clips at 0
    cfg = write_config(tmp_path / "hw.yaml", assets, controller={"m2c": assets["m2c"]}, dms={
        "tweeter": {"driver": "bmc",
                    "bmc": {"serial": "FAKE", "act_gain_um": 1.0, "volume_factor": 1.0}}})
    d = rtcd_factory(cfg)
    d.wait_running()
    d.call("loop", state="close")
    seen_closed = False
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        st = d.call("status")
        seen_closed |= st["loop"] == "closed"
        if seen_closed and st["loop"] == "open":
            break
        time.sleep(0.1)
    assert st["loop"] == "open"
    assert st["processes"]["tweeter"]["tripped"] is True, (
        [e for e in st["events"] if e["event"] != "process_ready"], st["processes"]["tweeter"])
    assert any(e["event"] == "loop_opened" and "saturation" in e["reason"]
               for e in st["events"])
    # the loop's commands, which saturate the mirror, are zeroed: they used to stay on the
    # loop channel, and a restart of the tweeter (which clears the trip) sent them again
    import numpy as np
    from streams import Stream
    loop = Stream.open("dm01disp03")
    deadline = time.monotonic() + 5
    while np.any(loop.data) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not np.any(loop.data), float(np.abs(loop.data).max())
    loop.close()
    # closing again is refused, and the refusal says how to clear the trip
    from rtc import protocol
    try:
        d.call("loop", state="close")
    except protocol.CommandError as exc:
        assert "rtcctl restart tweeter clears it" in str(exc)
    else:
        raise AssertionError("the loop closed on a tripped tweeter")


def test_the_daemon_reports_the_ocam2ks_settings_a_dataset_records():
    """rtcctl dataset records the camera's settings as the OCAM2K driver reports them (the
    configured ones before it has), the conversion to photons and each DM's flat."""
    from rtc.daemon import Daemon
    d = Daemon.__new__(Daemon)
    d.cfg = {"camera": {"driver": "ocam2k", "rate_hz": 1000.0, "photons_per_count": 0.02,
                        "ocam2k": {"fps": 2000, "em_gain": 50, "binning": 2}},
             "reconstructor": {"dark": "/calib/dark.npy"},
             "dms": {"woofer": {"name": "dm00", "flat": None},
                     "tweeter": {"name": "dm01", "flat": "/calib/flat.npy"}}}
    procs = {"camera": {"driver": {"driver": "OCAM2KCamera", "fps": 1500, "em_gain": 100,
                                   "binning": 2}},
             "reconstructor": {"dark_sha256": "ab" * 32}, "tweeter": {"flat_sha256": "cd" * 32}}
    setup = d._setup(procs)
    assert setup == {"dark": {"path": "/calib/dark.npy", "sha256": "ab" * 32},
                     "camera": {"driver": "ocam2k", "frame_rate_hz": 1500, "em_gain": 100,
                                "binning": 2, "photons_per_count": 0.02},
                     "flats": {"woofer": None, "tweeter": {"dm": "dm01", "path": "/calib/flat.npy",
                                                           "sha256": "cd" * 32}}}
    early = d._setup({})
    assert early["camera"]["em_gain"] == 50 and early["dark"]["sha256"] is None
