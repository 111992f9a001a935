"""The replay camera's frames and the stream DM's target: what a cast would wrap is refused."""

import numpy as np
import pytest

from drivers.base import DriverError
from drivers.foreign import StreamDM
from drivers.replay import ReplayCamera
from streams import Stream


@pytest.mark.parametrize("cube, words", [
    (np.array([[[-3.0, 70000.0]]]), "values from -3.0 to 70000.0 do not fit the camera's uint16"),
    (np.array([[[1.0, np.nan]]]), "1 NaN/Inf pixels (frame 0)"),
    (np.array([[["a", "b"]]]), "not numbers"),
    (np.array([[[-1, 5]]], np.int32), "values from -1 to 5"),
])
def test_a_replay_cube_the_camera_dtype_cannot_hold_is_refused(cube, words):
    with pytest.raises(DriverError, match="cube.npy") as e:
        ReplayCamera(cube, 100.0, np.uint16, name="camera.replay.file cube.npy")
    assert words in str(e.value)


def test_a_replay_cube_that_fits_plays_unchanged():
    cube = np.array([[[0.0, 65535.0]], [[7.0, 8.0]]])
    cam = ReplayCamera(cube, 1000.0, np.uint16)
    cam.open()
    np.testing.assert_array_equal(cam.read(1.0).image, [[0, 65535]])
    floats = ReplayCamera(np.array([[[-3.5, np.nan]]]), 100.0, np.float32)   # a float camera
    assert floats.cube.dtype == np.float32


def test_a_slow_replay_is_read_with_a_timeout_of_its_rate():
    """A replay at 5 Hz: every 0.1 s read of the camera process timed out, as for a slow
    OCAM2K; the timeout is a few of its periods (0.1 s from 60 Hz up)."""
    cube = np.zeros((2, 4, 4), np.uint16)
    assert ReplayCamera(cube, 5.0).frame_timeout_s == pytest.approx(0.65)
    assert ReplayCamera(cube, 100.0).frame_timeout_s == pytest.approx(0.1)


def test_a_stream_dm_refuses_an_integer_target(tmp_path):
    s = Stream.create("foreign_dm", (2, 2), np.uint16, directory=tmp_path)
    try:
        dm = StreamDM("foreign_dm", (2, 2), directory=tmp_path)
        with pytest.raises(DriverError, match="holds uint16; a DM command in micrometres needs "
                                              "a float stream"):
            dm.open()
    finally:
        s.destroy()
    f = Stream.create("float_dm", (2, 2), np.float32, directory=tmp_path)
    try:
        dm = StreamDM("float_dm", (2, 2), directory=tmp_path)
        dm.open()
        assert dm.send(np.full((2, 2), 0.25))
        np.testing.assert_array_equal(f.copy_frame()[0], np.full((2, 2), 0.25, np.float32))
        dm.close()
    finally:
        f.destroy()
