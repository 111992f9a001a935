"""The simulated camera across restarts of its neighbours: a re-created mirror stream is
followed, a previous camera's loop answer is not taken for this one's."""

import numpy as np
import pytest

from drivers.simcam import SimCamera, bench_config_from
from streams import Stream

NAMES = {"woofer": "dm00disp", "tweeter": "dm01disp", "woofer_sources": "dm00disp_src",
         "tweeter_sources": "dm01disp_src", "ack": "aol1_loopack", "science": "camsci",
         "strehl": "strehl"}


@pytest.fixture
def mirrors(bench_streams):
    """The mirror streams (the conftest's), under the name these tests give them."""
    return bench_streams


def _camera(**kw):
    config = bench_config_from({"turbulence_mode": "none", "seed": 1, "pupil_pixels": 60},
                               2000)
    cam = SimCamera(config, NAMES, "dm01", **kw)
    cam.open()
    return cam


def test_a_re_created_tweeter_stream_is_followed(mirrors):
    """rtcctl restart tweeter re-creates dm01disp; the bench read the deleted file for
    ever (a frozen mirror) until the camera was restarted too."""
    import time
    cam = _camera(lockstep=False)
    try:
        cam.read(1.0)
        assert cam.strehl[0] > 0.99        # the exact (noise-free) Strehl of a flat mirror
        poke = np.zeros((50, 50), np.float32)
        poke[::2, :] = 0.2              # rows: a high-order pattern (no piston)
        mirrors["dm01disp"].destroy()
        mirrors["dm01disp"] = Stream.create("dm01disp", (50, 50))   # a restarted DM
        mirrors["dm01disp"].write(poke)
        time.sleep(0.15)                                              # > FOLLOW_EVERY_S
        cam.read(1.0)
        assert cam.strehl[0] < 0.9         # the optics see the new stream's poke
    finally:
        cam.close()
        for s in (cam.psf_stream, cam.strehl_stream):
            s.destroy()


def test_a_previous_cameras_answer_is_not_taken_for_this_ones(mirrors):
    """After rtcctl restart camera the loop ack still held the old camera's frame number
    (~670): lockstep let the new camera's frames through unanswered."""
    ack = Stream.create("aol1_loopack", (3,), np.int64)
    ack.write(np.array([670, 0, 0], np.int64))
    cam = _camera(lockstep=True, lockstep_timeout_s=0.05)
    try:
        cam.read(1.0)                       # frame 1: nothing to wait for
        cam.read(1.0)                       # frame 2 waits for an answer to frame 1
        assert cam.lockstep_timeouts == 1
        ack.write(np.array([2, 0, 0], np.int64))
        cam.read(1.0)                       # frame 3: the answer to 2 is there
        assert cam.lockstep_timeouts == 1
    finally:
        cam.close()
        ack.destroy()
        for s in (cam.psf_stream, cam.strehl_stream):
            s.destroy()


def test_a_frame_the_reconstructor_skipped_does_not_stall_the_lockstep(mirrors):
    """A frame without flux or saturated gets no answer (the loop holds): the bench waited
    out its timeout on each (1 frame/s at magnitude 19 or ND0)."""
    names = dict(NAMES, recon_time="aol1_recontime")
    ack = Stream.create("aol1_loopack", (3,), np.int64)
    timing = Stream.create("aol1_recontime", (1,), np.float32)
    config = bench_config_from({"turbulence_mode": "none", "seed": 1, "pupil_pixels": 60},
                               2000)
    cam = SimCamera(config, names, "dm01", lockstep=True, lockstep_timeout_s=0.05)
    cam.open()
    try:
        cam.read(1.0)                                        # frame 1
        timing.write(np.array([np.nan], np.float32), cnt1=1)   # the reconstructor skipped it
        cam.read(1.0)                                        # frame 2: no wait for 1
        assert cam.lockstep_timeouts == 0
        timing.write(np.array([250.0], np.float32), cnt1=2)  # frame 2 was reconstructed...
        cam.read(1.0)                                        # ...but not answered yet
        assert cam.lockstep_timeouts == 1
    finally:
        cam.close()
        for s in (ack, timing, cam.psf_stream, cam.strehl_stream):
            s.destroy()


def test_a_slow_free_running_bench_returns_within_the_read_timeout(mirrors):
    """At frame_rate_hz 0.01 the camera slept through the whole 100 s period and rtcctl
    stop had to kill it."""
    import time
    from drivers.base import CameraTimeout
    config = bench_config_from({"turbulence_mode": "none", "seed": 1, "pupil_pixels": 60,
                                "frame_rate_hz": 0.01}, 2000)
    cam = SimCamera(config, NAMES, "dm01", lockstep=False)
    cam.open()
    try:
        cam.read(0.1)                                  # the first frame at once
        t0 = time.monotonic()
        with pytest.raises(CameraTimeout, match="next frame in"):
            cam.read(0.1)
        assert time.monotonic() - t0 < 1.0
    finally:
        cam.close()
        for s in (cam.psf_stream, cam.strehl_stream):
            s.destroy()


def test_status_gives_the_strehl_ratio_of_the_last_frames(mirrors):
    """rtcctl status shows the simulated bench's Strehl: the mean over the last
    STREHL_STATUS_S of bench time, so a poke shows within that many frames."""
    from drivers.simcam import STREHL_STATUS_S
    cam = _camera(lockstep=False)
    try:
        assert cam.status()["strehl"] is None          # no frame yet
        cam.period_s = STREHL_STATUS_S / 2             # a mean of the last 2 frames
        for _ in range(3):
            cam.read(1.0)
        flat = cam.status()["strehl"]
        assert flat["frames"] == 2 and flat["exact"] > 0.99 and flat["measured"] > 0.9
        poke = np.zeros((50, 50), np.float32)
        poke[::2, :] = 0.2
        mirrors["dm01disp"].write(poke)
        cam.read(1.0)
        last = float(cam.strehl[0])
        st = cam.status()["strehl"]
        assert last < 0.9 and st["frames"] == 2
        assert st["exact"] == pytest.approx((flat["exact"] + last) / 2, abs=1e-3)
        cam.read(1.0)                                  # the flat frames have gone out
        assert cam.status()["strehl"]["exact"] == pytest.approx(last, abs=1e-3)
    finally:
        cam.close()
        for s in (cam.psf_stream, cam.strehl_stream):
            s.destroy()
