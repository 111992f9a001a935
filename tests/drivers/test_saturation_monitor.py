"""The MagAO-X saturation trip rule, fed with synthetic time stamps."""

import numpy as np
import pytest

from drivers.base import SaturationMonitor

N_ACT = 97          # ALPAO DM97: "more than a third" means 33 or more
SATURATED = 40      # actuators clipped in a saturated frame
UNSATURATED = 10    # actuators clipped in a frame that is not saturated


def feed_interval(monitor, k, n_saturated_frames, n_frames=100, interval_s=0.1):
    """Feed interval k: `n_saturated_frames` saturated frames, then unsaturated ones.

    Frames are 0.99 ms apart starting 0.5 ms into the interval, so every time
    stamp is at least 0.5 ms from an interval boundary. Returns the last
    value `update` returned.
    """
    times = k * interval_s + 0.0005 + np.arange(n_frames) * 0.00099
    result = None
    for j, t in enumerate(times):
        result = monitor.update(SATURATED if j < n_saturated_frames else UNSATURATED, float(t))
    return result


def test_trips_after_ten_saturated_intervals_not_after_nine():
    monitor = SaturationMonitor(N_ACT)
    for k in range(10):
        assert feed_interval(monitor, k, 100) is False
    # nine intervals are complete and the tenth is still running: not tripped
    assert monitor.consecutive_intervals == 9
    assert monitor.tripped is False
    # the first frame after the tenth interval judges it: tripped
    assert monitor.update(UNSATURATED, 1.0005) is True
    assert monitor.tripped is True


def test_nine_saturated_intervals_then_a_clean_one_do_not_trip():
    monitor = SaturationMonitor(N_ACT)
    for k in range(9):
        feed_interval(monitor, k, 100)
    feed_interval(monitor, 9, 0)
    assert monitor.update(SATURATED, 1.0005) is False
    assert monitor.consecutive_intervals == 0


def test_an_interval_with_six_percent_unsaturated_frames_restarts_the_count():
    monitor = SaturationMonitor(N_ACT)
    for k in range(9):
        feed_interval(monitor, k, 100)
    feed_interval(monitor, 9, 94)             # 94 % < 95 %: breaks the run
    for k in range(10, 19):
        feed_interval(monitor, k, 100)
    assert monitor.update(SATURATED, 1.9005) is False   # only 9 since the break
    feed_interval(monitor, 19, 100)
    assert monitor.update(SATURATED, 2.0005) is True


def test_ninety_five_percent_of_frames_is_enough():
    monitor = SaturationMonitor(N_ACT)
    for k in range(10):
        feed_interval(monitor, k, 95)
    assert monitor.update(SATURATED, 1.0005) is True


def test_more_than_a_third_of_actuators_means_strictly_more():
    # 97 actuators: 33 > 32.33 saturates a frame, 32 does not.
    for n_saturated, expect in ((33, True), (32, False)):
        monitor = SaturationMonitor(N_ACT, n_intervals=1)
        monitor.update(n_saturated, 0.05)
        assert monitor.update(0, 0.15) is expect, n_saturated
    # 99 actuators: exactly a third (33) is not "more than a third".
    for n_saturated, expect in ((34, True), (33, False)):
        monitor = SaturationMonitor(99, n_intervals=1)
        monitor.update(n_saturated, 0.05)
        assert monitor.update(0, 0.15) is expect, n_saturated


def test_trip_latches_until_reset():
    monitor = SaturationMonitor(N_ACT)
    for k in range(10):
        feed_interval(monitor, k, 100)
    feed_interval(monitor, 10, 0)
    feed_interval(monitor, 11, 0)
    assert monitor.tripped is True
    monitor.reset()
    assert monitor.tripped is False
    assert monitor.update(0, 1.2005) is False


def test_interval_without_frames_breaks_the_run():
    monitor = SaturationMonitor(N_ACT)
    for k in range(5):
        feed_interval(monitor, k, 100)
    for k in range(6, 11):                    # interval 5 had no frame
        feed_interval(monitor, k, 100)
    assert monitor.update(SATURATED, 1.1005) is False
    assert monitor.consecutive_intervals == 5


def test_parameters_are_honoured():
    monitor = SaturationMonitor(10, interval_s=1.0, n_intervals=2, actuator_fraction=0.5, frame_fraction=0.5)
    for k in range(2):
        for j in range(4):   # half the frames have 6 of 10 (> 0.5) clipped
            monitor.update(6 if j % 2 else 0, k + 0.1 + 0.2 * j)
    assert monitor.update(0, 2.1) is True


def test_time_going_back_an_interval_is_an_error():
    monitor = SaturationMonitor(N_ACT)
    monitor.update(0, 0.35)
    with pytest.raises(ValueError, match="backwards"):
        monitor.update(0, 0.25)


@pytest.mark.parametrize(
    "kwargs",
    [dict(n_actuators=0), dict(n_actuators=97, interval_s=0.0), dict(n_actuators=97, n_intervals=0),
     dict(n_actuators=97, actuator_fraction=1.0), dict(n_actuators=97, frame_fraction=0.0)],
)
def test_bad_parameters_are_rejected(kwargs):
    with pytest.raises(ValueError):
        SaturationMonitor(**kwargs)
