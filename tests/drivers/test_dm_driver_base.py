"""DMDriver.send (the template method) and SimDMDriver."""

import json
import logging

import numpy as np
import pytest

from drivers.base import DMDriver, DriverError, SaturationMonitor, SimDMDriver


class FakeClock:
    def __init__(self, t=0.0005):
        self.t = t

    def __call__(self):
        return self.t


def test_sim_keeps_the_last_shape_sent():
    dm = SimDMDriver((4, 4))
    dm.open()
    shape = np.arange(16.0).reshape(4, 4) * 0.01
    assert dm.send(shape) is True
    np.testing.assert_array_equal(dm.shape_um, shape)
    assert dm.sent_total == 1
    assert dm.saturated_last == 0


def test_sim_clips_to_stroke_and_counts_saturation():
    dm = SimDMDriver((2, 3), max_stroke_um=1.5)
    dm.open()
    assert dm.send([[0.5, 2.0, -1.5], [-3.0, 1.4, 0.0]]) is True
    np.testing.assert_array_equal(dm.shape_um, [[0.5, 1.5, -1.5], [-1.5, 1.4, 0.0]])
    assert dm.saturated_last == 2             # 2.0 and -3.0; -1.5 is at the limit, not beyond
    assert dm.saturated_frames_total == 1
    dm.send(np.zeros((2, 3)))
    assert dm.saturated_last == 0
    assert dm.saturated_frames_total == 1


def test_sim_mask_zeroes_inactive_pixels_and_sets_actuator_count():
    mask = np.array([[True, False], [True, True]])
    dm = SimDMDriver((2, 2), actuator_mask=mask, max_stroke_um=1.0)
    assert dm.n_actuators == 3
    dm.open()
    dm.send([[0.5, 9.0], [0.25, 2.0]])
    np.testing.assert_array_equal(dm.shape_um, [[0.5, 0.0], [0.25, 1.0]])
    assert dm.saturated_last == 1             # the 9.0 is outside the mask


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_command_is_refused_and_the_last_shape_held(bad):
    dm = SimDMDriver((3, 3))
    dm.open()
    good = np.full((3, 3), 0.2)
    dm.send(good)
    command = good * 2
    command[1, 2] = bad
    assert dm.send(command) is False
    np.testing.assert_array_equal(dm.shape_um, good)
    assert dm.refused_total == 1
    assert dm.sent_total == 1


def test_refusal_warns_once_per_burst(caplog):
    dm = SimDMDriver((2, 2))
    dm.open()
    nan = np.full((2, 2), np.nan)
    with caplog.at_level(logging.WARNING, logger="drivers.base"):
        for _ in range(3):
            dm.send(nan)
        refusals = [r for r in caplog.records if "refused a command" in r.getMessage()]
        assert len(refusals) == 1
        dm.send(np.zeros((2, 2)))
        dm.send(nan)
        refusals = [r for r in caplog.records if "refused a command" in r.getMessage()]
        assert len(refusals) == 2
    assert dm.refused_total == 4


class RecordingDM(DMDriver):
    """Minimal subclass: records what the base class passes to _send."""

    def __init__(self, n_saturated=0, **kwargs):
        super().__init__((2, 2), 4, **kwargs)
        self.n_saturated = n_saturated
        self.received = []

    def open(self):
        pass

    def close(self):
        pass

    def _send(self, displacement):
        self.received.append(displacement.copy())
        return self.n_saturated


def test_send_passes_float64_and_skips_send_on_refusal():
    dm = RecordingDM()
    dm.send(np.ones((2, 2), dtype=np.float32))
    dm.send([[np.nan, 0.0], [0.0, 0.0]])
    assert len(dm.received) == 1
    assert dm.received[0].dtype == np.float64


def test_wrong_shape_is_an_error_naming_both_shapes():
    dm = RecordingDM()
    with pytest.raises(ValueError, match=r"\(3, 3\).*\(2, 2\)"):
        dm.send(np.zeros((3, 3)))


def test_persistent_saturation_trips_the_driver():
    clock = FakeClock()
    dm = RecordingDM(n_saturated=4, clock=clock)   # all 4 actuators clipped
    for k in range(10):
        for j in range(10):
            clock.t = k * 0.1 + 0.0005 + j * 0.009
            dm.send(np.zeros((2, 2)))
    assert dm.tripped is False
    clock.t = 1.0005
    dm.send(np.zeros((2, 2)))
    assert dm.tripped is True
    assert dm.status()["tripped"] is True
    assert dm.saturated_frames_total == 101
    dm.reset_trip()
    assert dm.tripped is False


def test_custom_monitor_is_used():
    monitor = SaturationMonitor(4, n_intervals=1)
    clock = FakeClock(0.05)
    dm = RecordingDM(n_saturated=2, saturation_monitor=monitor, clock=clock)
    dm.send(np.zeros((2, 2)))
    clock.t = 0.15
    dm.send(np.zeros((2, 2)))
    assert dm.tripped is True


def test_status_is_json_serialisable():
    dm = SimDMDriver((2, 2), max_stroke_um=1.0)
    with dm:
        dm.send(np.full((2, 2), 5.0))
        status = json.loads(json.dumps(dm.status()))
    assert status["saturated_last"] == 4
    assert status["shape"] == [2, 2]
    assert status["open"] is True
    assert dm.status()["open"] is False


def test_sim_send_before_open_is_an_error():
    dm = SimDMDriver((2, 2))
    with pytest.raises(DriverError, match="before open"):
        dm.send(np.zeros((2, 2)))


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_values_whose_sum_overflows_are_refused_with_their_reason(caplog):
    from drivers.base import SimDMDriver
    dm = SimDMDriver((1, 2))
    dm.open()
    assert not dm.send(np.array([[1e308, 1e308]]))
    assert "sum overflows" in caplog.text and dm.refused_total == 1
