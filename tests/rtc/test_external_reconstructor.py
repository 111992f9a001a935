"""reconstructor.external: another program reconstructs, rtcd's controller integrates what
it writes; the loop closes only while it writes."""

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from rtc import protocol
from rtc.config import ConfigError, load_config

from rtc_helpers import wait_until, write_config

EXTERNAL = """
import sys
import time
import numpy as np
from models.linear import LinearModel
from rtc.external import ExternalReconstructor
from streams import StreamTimeout
config, model = sys.argv[1], sys.argv[2]
m = LinearModel.load(model)
out = np.empty(m.n_modes, np.float32)
with ExternalReconstructor(config, preprocess_like=model, timeout_s=20) as ext:
    print("ready", flush=True)
    while True:
        try:
            f = ext.next_frame(1.0)
        except StreamTimeout:
            continue
        image = ext.preprocess(f.data)
        m.apply(image, out)
        ext.write(out, tip_tilt=ext.tip_tilt(image))
"""


def _external_config(tmp_path, assets, **more):
    return write_config(tmp_path / "ext.yaml", assets,
                        reconstructor={"model": None, "external": True, **more})


@pytest.mark.parametrize("more, key", [
    ({"model": "MODEL"}, "reconstructor.model"),
    ({"dark": "DARK"}, "reconstructor.dark"),
])
def test_an_external_reconstructor_excludes_rtcd_s_own(tmp_path, assets, more, key):
    dark = tmp_path / "dark.npy"
    np.save(dark, np.zeros((120, 120), np.float32))
    more = {k: {"MODEL": assets["model"], "DARK": str(dark)}[v] for k, v in more.items()}
    with pytest.raises(ConfigError, match="with reconstructor.external: true") as e:
        load_config(_external_config(tmp_path, assets, **more))
    assert e.value.key == key
    path = write_config(tmp_path / "x.yaml", assets, reconstructor={"model": None,
                                                                    "external": True},
                        controller={"m2c": assets["m2c"], "enabled": False})
    with pytest.raises(ConfigError, match="controller.enabled"):
        load_config(path)


def _wait(cond, timeout=10.0):
    return wait_until(cond, timeout)


def test_the_loop_runs_on_another_program_s_modes(rtcd_factory, assets, tmp_path, rtc_env):
    config = _external_config(tmp_path, assets)
    d = rtcd_factory(config)
    st = d.wait_running()
    assert "reconstructor" not in st["processes"]
    assert st["reconstructor"] == "external (aol1_modevalWFS)"
    with pytest.raises(protocol.CommandError, match="external reconstructor has written no "
                                                    "frame to aol1_modevalWFS yet"):
        d.call("loop", state="close")
    with pytest.raises(protocol.CommandError, match="the reconstructor is external"):
        d.call("swap", path=assets["model"])
    ext = subprocess.Popen([sys.executable, "-c", EXTERNAL, config, assets["model"]],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env={**os.environ, "MILK_SHM_DIR": rtc_env["shm"]})
    try:
        assert ext.stdout.readline().strip() == "ready", ext.stderr.read()
        ctl = lambda: d.call("status")["processes"]["controller"]   # noqa: E731
        assert _wait(lambda: (ctl().get("seconds_since_input") or 99) < 0.5)
        d.call("loop", state="close")
        assert _wait(lambda: ctl()["command_rms_nm"] > 0)
        frame = ctl()["last_frame"]
        assert frame > 0          # the camera's frame numbers, carried by the modal frames
        from streams import Stream
        s = Stream.open("dm01disp03")
        try:
            assert np.abs(s.data).max() > 0 and s.cnt1 > 0
        finally:
            s.close()
    finally:
        ext.kill()
        ext.wait(10)
    d.call("loop", state="open")
    assert _wait(lambda: (ctl().get("seconds_since_input") or 0) > 2.5)
    with pytest.raises(protocol.CommandError, match="has written no frame to aol1_modevalWFS "
                                                    "for"):
        d.call("loop", state="close")


def _write(s, value, cnt1):
    s.write(np.full(s.shape, value, np.float32), cnt1=cnt1)


def test_each_camera_frame_is_integrated_once_and_a_stale_tip_tilt_not_again(
        rtcd_factory, assets, tmp_path):
    """Two programs writing the modal stream integrated each camera frame twice (double
    the gain); a tip-tilt signal written once was integrated on every frame (wind-up);
    with no frame numbers (cnt1 0) a scheduled close was accepted and never came."""
    from streams import Stream
    d = rtcd_factory(_external_config(tmp_path, assets))
    d.wait_running()
    modes, tt, woofer = (Stream.open(n) for n in ("aol1_modevalWFS", "aol1_ttWFS",
                                                  "dm00disp03"))
    ctl = lambda: d.call("status")["processes"]["controller"]   # noqa: E731
    try:
        _write(modes, 0.0, 5)
        assert _wait(lambda: ctl()["last_frame"] == 5)
        _write(modes, 0.0, 5)
        assert _wait(lambda: ctl()["duplicate_frames"] == 1)
        _write(modes, 0.0, 6)
        assert _wait(lambda: ctl()["last_frame"] == 6)
        d.call("loop", state="close")
        tt.write(np.array([0.05, -0.03], np.float32), cnt1=7)
        _write(modes, 0.0, 7)
        assert _wait(lambda: ctl()["last_frame"] == 7)
        first = np.abs(woofer.data).max()
        assert first > 0
        for k in range(8, 30):
            _write(modes, 0.0, k)
            time.sleep(0.005)
        assert _wait(lambda: ctl()["last_frame"] == 29)
        assert np.abs(woofer.data).max() == first        # not integrated again
        d.call("loop", state="open")
        for _ in range(3):
            _write(modes, 0.0, 0)
            time.sleep(0.02)
        assert _wait(lambda: ctl()["last_frame"] == 0)
        with pytest.raises(protocol.CommandError, match="carry no camera frame numbers"):
            d.call("loop", state="close", at_frame=100)
    finally:
        for s in (modes, tt, woofer):
            s.close()


def test_a_modal_stream_re_created_with_other_frames_is_not_integrated(
        rtcd_factory, assets, tmp_path, rtc_env):
    """Re-created as (1,) float32 its one value was broadcast into every mode; as (10,)
    it crashed the controller."""
    from streams import Stream
    d = rtcd_factory(_external_config(tmp_path, assets))
    d.wait_running()
    ctl = lambda: d.call("status")["processes"]["controller"]   # noqa: E731
    modes = Stream.open("aol1_modevalWFS")
    _write(modes, 0.0, 1)
    assert _wait(lambda: ctl()["last_frame"] == 1)
    d.call("loop", state="close")
    os.unlink(modes.path)
    modes.close()
    bad = Stream.create("aol1_modevalWFS", (1,), np.float32)
    try:
        for k in range(2, 40):
            _write(bad, 1.0, k)
            time.sleep(0.01)
        assert _wait(lambda: "re-created as (1,) float32" in (ctl().get("input_problem")
                                                              or ""))
        st = d.call("status")
        assert st["processes"]["controller"]["state"] == "running"
        assert st["processes"]["controller"]["command_rms_nm"] == 0
        assert _wait(lambda: d.call("status")["loop"] == "open")
    finally:
        bad.destroy()


def test_a_writer_that_sets_no_frame_number_or_leaves_its_write_flag_set(
        rtcd_factory, assets, tmp_path):
    """A writer keeping cnt1 (the format does not require one) had every frame taken for
    a duplicate ('no frame for 2.4 s' while it wrote at 300 Hz); a write flag left set
    stopped the controller ('the writer never paused')."""
    from streams import Stream
    d = rtcd_factory(_external_config(tmp_path, assets))
    d.wait_running()
    modes = Stream.open("aol1_modevalWFS")
    ctl = lambda: d.call("status")["processes"]["controller"]   # noqa: E731
    try:
        for _ in range(40):                      # the same cnt1, new frames
            _write(modes, 0.0, 42)
            time.sleep(0.005)
        assert _wait(lambda: ctl()["frames"] >= 20)
        assert "taken as frames without a camera frame number" in d.logs()
        time.sleep(1.0)                          # the status has caught up
        n = ctl()["frames"]
        _write(modes, 0.0, 42)
        assert _wait(lambda: ctl()["frames"] > n)   # integrated, not a duplicate
        with pytest.raises(protocol.CommandError, match="carry no camera frame numbers"):
            d.call("loop", state="close", at_frame=10 ** 6)
        # a write flag left set: frames skipped, the controller runs on
        modes._write[0] = 1                      # a new frame posted with the flag kept set
        modes._cnt1[0] = 43
        modes._cnt0[0] += 1
        modes.sems.post_below(10)
        assert _wait(lambda: ctl()["bad_inputs"] >= 1)
        st = ctl()
        assert st["state"] == "running" and "never paused" in (st["input_problem"] or "")
        modes._write[0] = 0
        _write(modes, 0.0, 44)
        assert _wait(lambda: ctl()["last_frame"] == 44 and not ctl()["input_problem"])
    finally:
        modes.close()


def test_status_with_a_stream_camera_and_an_external_reconstructor(rtcd_factory, assets,
                                                                   tmp_path):
    """No camera and no reconstructor process: the frame rate is the controller's (it
    showed none), and a dead controller shows no time since its last input."""
    import os
    import signal
    import threading

    from streams import Stream
    cfg = write_config(tmp_path / "ext.yaml", assets, camera={"driver": "stream"},
                       reconstructor={"model": None, "external": True})
    cam = Stream.create("camwfs", (120, 120), np.uint16)
    d = rtcd_factory(cfg)
    try:
        st = d.wait_running()
        modes = Stream.open("aol1_modevalWFS")
        stop = threading.Event()

        def writer():
            k = 0
            while not stop.is_set():
                k += 1
                _write(modes, 0.0, k)
                time.sleep(0.01)
        t = threading.Thread(target=writer)
        t.start()
        try:
            assert _wait(lambda: (d.call("status")["frame_rate_hz"] or 0) > 20)
            assert d.call("status")["seconds_since_frame"] is not None
            os.kill(st["processes"]["controller"]["pid"], signal.SIGKILL)
            assert _wait(lambda: d.call("status")["processes"]["controller"]["state"]
                         == "crashed")
            assert d.call("status")["seconds_since_frame"] is None
            assert d.call("status")["frame_rate_hz"] is None
        finally:
            stop.set()
            t.join(5)
            modes.close()
    finally:
        d.stop()
        cam.destroy()
