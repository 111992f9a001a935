"""OCAM2KCamera over a fake PdvChannel (the libpdv seam)."""

import ctypes
import json
import re

import numpy as np
import pytest

import drivers.ocam2k
from drivers.base import CameraTimeout, DriverError
from drivers.ocam2k import OCAM2KCamera, PdvChannel


def ocam_responder(command):
    """Replies of a well-behaved OCAM2K."""
    match = re.fullmatch(r"gain (\d+)", command)
    if match:
        return f"Gain set to {match.group(1)}\r\n"
    if command == "temp":
        return "Temperatures : CCD[-45.2] CPU[43] POWER[37] BIAS[44] WATER[20.5]\r\n"
    if command.startswith("fps"):
        return "fps set\r\n"
    if command == "protection reset":
        return "Protection reset done\r\n"
    return ""


@pytest.fixture
def rig(doubles, tmp_path):
    """A 2x2-binned camera, its fake channel and its descrambling table."""
    shape, raw_height = (120, 120), 62
    table = doubles.make_table(shape, raw_height, seed=11)
    table_file = tmp_path / "ocam2_descrambling_120.txt"
    table_file.write_text(" ".join(map(str, table)))
    channel = doubles.FakePdvChannel(image_size=1056 * raw_height, responder=ocam_responder)
    camera = OCAM2KCamera(descrambling_file=table_file, unit=1, channel=0, binning=2, sdk=lambda: channel)

    def frame(image, number, sec=100, nsec=250):
        channel.queue_frame(doubles.scramble(image, table, raw_height, number), sec, nsec)

    return camera, channel, frame


def test_binning_sets_the_shape(tmp_path):
    assert OCAM2KCamera(descrambling_file=tmp_path / "t", binning=1).shape == (240, 240)
    assert OCAM2KCamera(descrambling_file=tmp_path / "t", binning=2).shape == (120, 120)
    with pytest.raises(ValueError, match="binning"):
        OCAM2KCamera(descrambling_file=tmp_path / "t", binning=3)


def test_open_configures_the_frame_grabber(rig):
    camera, channel, _ = rig
    camera.open()
    assert channel.calls[0] == ("pdv_open_channel", "pdv", 1, 0)
    assert ("pdv_multibuf", 64) in channel.calls
    assert channel.calls[-1] == ("pdv_start_images", 64)


def test_read_returns_descrambled_frames_with_time_and_skips(rig):
    camera, channel, frame = rig
    rng = np.random.default_rng(5)
    images = [rng.integers(0, 16384, size=(120, 120), dtype=np.uint16) for _ in range(3)]
    frame(images[0], 41, sec=12, nsec=345)
    frame(images[1], 42)
    frame(images[2], 45)            # 43 and 44 missed
    camera.open()
    first = camera.read(0.01)
    np.testing.assert_array_equal(first.image, images[0])
    assert first.image.dtype == np.uint16
    assert first.acquisition_time_ns == 12_000_000_345
    assert (first.frame_number, first.skipped) == (41, 0)
    second = camera.read(0.01)
    assert (second.frame_number, second.skipped) == (42, 0)
    third = camera.read(0.01)
    np.testing.assert_array_equal(third.image, images[2])
    assert (third.frame_number, third.skipped) == (45, 2)
    status = json.loads(json.dumps(camera.status()))
    assert status["frames"] == 3 and status["skipped_total"] == 2
    assert status["mode"] == "120x120 (2x2 binning)"
    assert ("pdv_set_timeout", 10) in channel.calls


def test_no_frame_raises_camera_timeout(rig):
    camera, channel, frame = rig
    camera.open()
    with pytest.raises(CameraTimeout, match="no frame within 0.05 s"):
        camera.read(0.05)
    assert ("pdv_timeout_restart", 1) in channel.calls
    assert camera.status()["timeouts_total"] == 1
    frame(np.zeros((120, 120), dtype=np.uint16), 7)
    assert camera.read(0.05).frame_number == 7      # recovers after a timeout


def test_same_frame_number_again_is_a_timeout(rig):
    camera, channel, frame = rig
    image = np.ones((120, 120), dtype=np.uint16)
    frame(image, 9)
    frame(image, 9)
    camera.open()
    camera.read(0.01)
    with pytest.raises(CameraTimeout, match="frame number 9 again"):
        camera.read(0.01)


def test_frame_grabber_in_the_wrong_mode_is_rejected(doubles, tmp_path):
    table = doubles.make_table((240, 240), 121)
    (tmp_path / "t.txt").write_text(" ".join(map(str, table)))
    channel = doubles.FakePdvChannel(image_size=1056 * 62)        # configured for binning 2
    camera = OCAM2KCamera(descrambling_file=tmp_path / "t.txt", binning=1, sdk=lambda: channel)
    with pytest.raises(DriverError, match=r"65472-byte frames.*1056 x 121 = 127776"):
        camera.open()
    assert channel.calls[-1] == ("pdv_close",)


def test_bad_table_file_fails_open_before_touching_the_grabber(doubles, tmp_path):
    (tmp_path / "short.txt").write_text("1 2 3")
    opened = []
    camera = OCAM2KCamera(descrambling_file=tmp_path / "short.txt", binning=2, sdk=lambda: opened.append(1))
    with pytest.raises(DriverError, match=r"short\.txt.*3 entries, expected 14400"):
        camera.open()
    assert opened == []


def test_em_gain_reply_is_checked(rig):
    camera, channel, _ = rig
    camera.open()
    camera.set_em_gain(100)
    assert channel.commands[-1] == "gain 100"
    assert camera.em_gain == 100
    channel.responder = lambda command: "Gain set to 50\r\n"
    with pytest.raises(DriverError, match=r"did not confirm EM gain 120: reply 'Gain set to 50\\r\\n'"):
        camera.set_em_gain(120)
    channel.responder = lambda command: "Error: protection active\r\n"
    with pytest.raises(DriverError, match="protection active"):
        camera.set_em_gain(120)
    assert camera.em_gain == 100


@pytest.mark.parametrize("gain", [0, 601, 2.5, "100"])
def test_em_gain_out_of_range_sends_nothing(rig, gain):
    camera, channel, _ = rig
    camera.open()
    with pytest.raises(ValueError, match="1..600"):
        camera.set_em_gain(gain)
    assert channel.commands == []


def test_em_gain_and_fps_from_the_constructor_are_sent_at_open(doubles, tmp_path):
    table = doubles.make_table((120, 120), 62)
    (tmp_path / "t.txt").write_text(" ".join(map(str, table)))
    channel = doubles.FakePdvChannel(image_size=1056 * 62, responder=ocam_responder)
    camera = OCAM2KCamera(descrambling_file=tmp_path / "t.txt", binning=2, fps=3000, em_gain=300,
                          sdk=lambda: channel)
    camera.open()
    assert channel.commands == ["fps 3000", "gain 300"]


def test_no_serial_reply_is_an_error(rig):
    camera, channel, _ = rig
    camera.open()
    channel.responder = lambda command: ""
    with pytest.raises(DriverError, match="no reply to 'temp'"):
        camera.temperature()


def test_temperature_parses_named_readings(rig):
    camera, _, _ = rig
    camera.open()
    temps = camera.temperature()
    assert temps == {"ccd": -45.2, "cpu": 43.0, "power": 37.0, "bias": 44.0, "water": 20.5}


def test_protection_reset_sends_the_command(rig):
    camera, channel, _ = rig
    camera.open()
    assert camera.protection_reset() == "Protection reset done\r\n"
    assert channel.commands[-1] == "protection reset"


def test_capture_dark_is_the_mean_of_n_frames(rig):
    camera, _, frame = rig
    for number, level in enumerate((10, 20, 60)):
        frame(np.full((120, 120), level, dtype=np.uint16), number)
    camera.open()
    dark = camera.capture_dark(3, timeout_s=0.01)
    assert dark.dtype == np.float64
    np.testing.assert_array_equal(dark, np.full((120, 120), 30.0))


def test_close_closes_the_channel_once(rig):
    camera, channel, _ = rig
    with camera:
        pass
    camera.close()
    assert channel.calls.count(("pdv_close",)) == 1
    with pytest.raises(DriverError, match="not open"):
        camera.read(0.01)


class FakeLibpdv:
    """Stands in for ctypes.CDLL('libpdv.so'): plain functions with the C arguments."""

    HANDLE = 0xED7

    def __init__(self, image):
        self.image = (ctypes.c_ubyte * len(image)).from_buffer_copy(bytes(image))
        self.serial_out = []
        lib = self

        def pdv_open_channel(devname, unit, channel):
            lib.opened_with = (devname, unit, channel)
            return lib.HANDLE

        def pdv_get_imagesize(dev):
            return len(lib.image)

        def pdv_wait_last_image_timed(dev, timep):
            timep[0], timep[1] = 7, 500
            return ctypes.addressof(lib.image)

        def pdv_serial_command(dev, cmd):
            lib.serial_out.append((dev, cmd))
            return 0

        def pdv_serial_read(dev, buf, size):
            reply = b"Gain set to 5"[:size]
            ctypes.memmove(buf, reply, len(reply))
            return len(reply)

        def pdv_close(dev):
            lib.closed = dev
            return 0

        self.functions = {f.__name__: f for f in (
            pdv_open_channel, pdv_get_imagesize, pdv_wait_last_image_timed,
            pdv_serial_command, pdv_serial_read, pdv_close)}

    def __getattr__(self, name):
        if name in self.__dict__.get("functions", {}):
            return self.functions[name]
        if name.startswith("pdv_"):
            return lambda *args: 0
        raise AttributeError(name)


def test_pdv_channel_marshals_the_c_calls(monkeypatch):
    lib = FakeLibpdv(image=range(16))
    monkeypatch.setattr(drivers.ocam2k.ctypes, "CDLL", lambda name: lib)
    channel = PdvChannel()
    channel.pdv_open_channel("pdv", 2, 1)
    assert lib.opened_with == (b"pdv", 2, 1)
    data, timep = channel.pdv_wait_last_image_timed()
    assert timep == (7, 500)
    np.testing.assert_array_equal(data, np.arange(16, dtype=np.uint8))
    assert channel.pdv_serial_command("gain 5") == 0
    assert lib.serial_out == [(FakeLibpdv.HANDLE, b"gain 5")]
    assert channel.pdv_serial_read(64) == "Gain set to 5"
    channel.pdv_close()
    assert lib.closed == FakeLibpdv.HANDLE
    with pytest.raises(DriverError, match="not open"):
        channel.pdv_timeouts()


def test_pdv_channel_reports_a_failed_open(monkeypatch):
    lib = FakeLibpdv(image=range(4))
    lib.functions["pdv_open_channel"] = lambda devname, unit, channel: None
    monkeypatch.setattr(drivers.ocam2k.ctypes, "CDLL", lambda name: lib)
    with pytest.raises(DriverError, match=r"pdv_open_channel\('pdv', unit=3, channel=0\) failed"):
        PdvChannel().pdv_open_channel("pdv", 3, 0)


def _camera_process(rig, tmp_path, monkeypatch):
    """The camera process's worker on the rig's OCAM2K, set up on a private stream folder;
    returns it and the rig's frame-queueing function."""
    import rtc.procs.camera as camproc
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path / "shm"))
    (tmp_path / "shm").mkdir()
    camera, _, frame = rig
    monkeypatch.setattr(camproc, "make_camera_driver", lambda cfg: camera)
    cfg = {"camera": {"stream": "camwfs", "shape": [120, 120], "dtype": "uint16", "cbsize": 0},
           "stream_mode": 0o660}
    worker = camproc.CameraWorker({"config": cfg, "name": "camera", "daemon_pid": 1})
    worker.setup()
    return worker, frame


def test_frames_flow_across_the_int32_wrap_of_the_frame_number(rig, tmp_path, monkeypatch):
    """The camera's int32 counter goes negative after 2^31 frames (6.9 days at 3620/s):
    the stream's cnt1 goes on counting (the camera process crashed on a negative cnt1,
    leaving camwfs with its write flag set)."""
    from streams import Stream
    worker, frame = _camera_process(rig, tmp_path, monkeypatch)
    try:
        image = np.full((120, 120), 100, np.uint16)
        for number in (2 ** 31 - 2, 2 ** 31 - 1, -2 ** 31, -2 ** 31 + 2):
            frame(image, number)
        out = Stream.open("camwfs")
        cnt1 = []
        for _ in range(4):
            worker.step()
            cnt1.append(out.cnt1)
        assert cnt1 == [2 ** 31 - 2, 2 ** 31 - 1, 2 ** 31, 2 ** 31 + 2]
        assert worker.skipped == 1 and not out.writing
        np.testing.assert_array_equal(out.copy_frame()[0], image)
        out.close()
    finally:
        worker.teardown()


def test_the_camera_process_logs_frame_grabber_timeouts(rig, tmp_path, monkeypatch, caplog):
    """A camera that stopped sending frames: the camera process counted its timeouts and
    said nothing (only the reconstructor's 'no camera frame on camwfs' told of it)."""
    import logging
    worker, frame = _camera_process(rig, tmp_path, monkeypatch)
    caplog.set_level(logging.INFO, logger="rtcd.camera")
    try:
        for _ in range(12):               # no frame queued: the frame grabber times out
            worker.step()
        frame(np.zeros((120, 120), np.uint16), 7)
        worker.step()
    finally:
        worker.teardown()
    lines = [r.getMessage() for r in caplog.records if r.name == "rtcd.camera"]
    # the rig's camera has no fps: its rate is not known, so the longest timeout
    assert lines == ["OCAM2K (EDT unit 1 channel 0): no frame within 1.5 s (1 timeouts in a row)",
                     "OCAM2K (EDT unit 1 channel 0): no frame within 1.5 s (10 timeouts in a "
                     "row)", "camera frames again after 12 timeouts"], lines
    assert worker.stalls == 12 and worker.frames == 1


def test_a_camera_restart_or_garbled_number_is_a_jump_not_skipped_frames(rig, caplog):
    camera, channel, frame = rig
    image = np.zeros((120, 120), np.uint16)
    for number in (1000, 1001, 5, 6, 6 + 2 ** 30, 7 + 2 ** 30):
        frame(image, number)
    camera.open()
    seq = [camera.read(0.01) for _ in range(6)]
    assert [f.skipped for f in seq] == [0] * 6
    assert [f.sequence for f in seq] == [1000, 1001, 1002, 1003, 1004, 1005]   # never back
    st = camera.status()
    assert st["skipped_total"] == 0 and st["frame_number_jumps"] == 2
    assert "jumped from 1001 to 5" in caplog.text and "jumped from 6 to" in caplog.text


def test_a_stream_refuses_a_cnt1_it_cannot_hold_and_is_not_left_mid_write(tmp_path,
                                                                         monkeypatch):
    from streams import Stream
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    s = Stream.create("s", (2, 2), np.uint16)
    try:
        for bad in (-1, 2 ** 64, 1.5):
            with pytest.raises(ValueError, match="cnt1 must be an integer"):
                s.write(np.ones((2, 2), np.uint16), cnt1=bad)
            assert not s.writing and s.cnt0 == 0
        s.write(np.ones((2, 2), np.uint16), cnt1=2 ** 64 - 1)
        assert s.cnt1 == 2 ** 64 - 1 and s.cnt0 == 1
    finally:
        s.destroy()


def test_a_serial_line_that_never_pauses_fails_open_instead_of_hanging(doubles, tmp_path):
    table = doubles.make_table((120, 120), 62)
    (tmp_path / "t.txt").write_text(" ".join(map(str, table)))

    class Chatty(doubles.FakePdvChannel):
        def pdv_serial_wait(self, msecs, count):
            return 1

        def pdv_serial_read(self, size):
            return "x"

    channel = Chatty(image_size=1056 * 62)
    camera = OCAM2KCamera(descrambling_file=tmp_path / "t.txt", binning=2, em_gain=5,
                          serial_timeout_s=0.05, sdk=lambda: channel)
    with pytest.raises(DriverError, match="reply to 'gain 5' did not end"):
        camera.open()
    assert not channel.opened           # closed again


def test_fps_is_checked_against_the_mode_and_the_camera_reply(doubles, tmp_path, rig):
    for fps, binning in ((0, 2), (100000, 2), (3000, 1), (2.5, 2), ("fast", 2)):
        with pytest.raises(ValueError, match="fps must be an integer in 1.."):
            OCAM2KCamera(descrambling_file=tmp_path / "t", binning=binning, fps=fps)
    camera, channel, _ = rig
    camera.open()
    channel.responder = lambda command: "ERROR: fps out of range\r\n"
    with pytest.raises(DriverError, match="refused fps 3500"):
        camera.set_fps(3500)
    assert camera.fps is None
    with pytest.raises(ValueError):
        camera.set_fps(5000)
    assert channel.commands == ["fps 3500"]


def test_a_short_frame_grabber_buffer_is_a_driver_error(rig):
    camera, channel, _ = rig
    channel.queue_frame(np.zeros(100, np.uint16), 1, 0)
    camera.open()
    with pytest.raises(DriverError, match="200-byte buffer, a raw frame is 65472 bytes"):
        camera.read(0.01)


def test_the_read_timeout_follows_the_frame_rate(rig, tmp_path, monkeypatch, caplog):
    """A camera run at 5 frames/s (an alignment): the camera process's fixed 0.1 s timeout
    timed out every read and logged it. It is a few frame periods of the configured rate,
    and follows set_fps at run time."""
    import logging
    camera, channel, frame = rig
    camera.fps = 5                      # as camera.ocam2k.fps: 5 sends it at open
    channel.period_s = 0.2              # the camera's frames, on the channel's clock
    worker, _ = _camera_process(rig, tmp_path, monkeypatch)
    caplog.set_level(logging.INFO, logger="rtcd.camera")
    try:
        image = np.zeros((120, 120), np.uint16)
        for number in range(1, 6):
            frame(image, number)
        for _ in range(5):
            worker.step()
        assert worker.frames == 5 and worker.stalls == 0 and camera.timeouts_total == 0
        assert ("pdv_set_timeout", 650) in channel.calls        # 3 periods + 0.05 s
        assert camera.status()["frame_timeout_s"] == pytest.approx(0.65)
        worker.step()                       # the camera stops: one timeout, named
        assert worker.stalls == 1
        assert "no frame within 0.65 s at 5 frames/s (1 timeouts in a row)" in caplog.text
        camera.set_fps(2000)                # back to the loop's rate: a tenth of a second
        channel.period_s = 1 / 2000
        frame(image, 6)
        worker.step()
        assert [c for c in channel.calls if c[0] == "pdv_set_timeout"][-1] == \
            ("pdv_set_timeout", 100)
        assert worker.frames == 6 and camera.frame_timeout_s == pytest.approx(0.1)
    finally:
        worker.teardown()


@pytest.mark.parametrize("fps, timeout_s", [(None, 1.5), (1, 1.5), (10, 0.35), (30, 0.15),
                                            (100, 0.1), (3620, 0.1)])
def test_the_frame_timeout_for_each_rate(tmp_path, fps, timeout_s):
    """Three periods plus 0.05 s, at least 0.1 s (a stalled loop camera is reported as
    soon as before), at most 1.5 s (a read holds the process's stop that long); the
    most when the rate is the camera's own, not known."""
    camera = OCAM2KCamera(descrambling_file=tmp_path / "t", binning=2, fps=fps)
    assert camera.frame_timeout_s == pytest.approx(timeout_s)
