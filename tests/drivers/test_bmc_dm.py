"""BmcDM against a fake `bmc` with the vendor's call signatures."""

import sys

import numpy as np
import pytest

from drivers.base import DriverError
from drivers.bmc import BmcDM, default_bmc2k_map, validate_actuator_map


def make_dm(doubles, num_actuators=2048, **kwargs):
    sdk = doubles.make_fake_bmc(num_actuators=num_actuators)
    kwargs.setdefault("act_gain_um", 2.0)
    kwargs.setdefault("volume_factor", 1.0)
    return BmcDM("27BW007#081", sdk=sdk, **kwargs), sdk


def test_default_map_has_2040_actuators_numbered_row_major():
    amap = default_bmc2k_map()
    assert amap.shape == (50, 50)
    mapped = amap[amap >= 0]
    assert mapped.size == 2040
    assert int((amap == -1).sum()) == 460
    np.testing.assert_array_equal(mapped, np.arange(2040))   # row-major order
    # row 0 spans columns 18..31 (14 actuators), row 1 columns 15..34
    assert amap[0, 17] == -1 and amap[0, 18] == 0 and amap[0, 31] == 13 and amap[0, 32] == -1
    assert amap[1, 15] == 14 and amap[1, 14] == -1
    assert amap[49, 31] == 2039
    assert amap[0, 0] == -1 and amap[49, 49] == -1 and amap[0, 49] == -1
    assert (amap[24] >= 0).all()                              # middle row full
    # symmetric under flips of the grid
    np.testing.assert_array_equal(amap >= 0, (amap >= 0)[::-1, :])
    np.testing.assert_array_equal(amap >= 0, (amap >= 0)[:, ::-1])


def test_command_is_sqrt_of_clipped_normalised_displacement(doubles):
    # volume_factor / act_gain = 1 / 2 = 0.5 per micrometre before the square root
    dm, sdk = make_dm(doubles)
    dm.open()
    disp = np.zeros((50, 50))
    disp[0, 18] = 0.5     # actuator 0:  0.25 -> 0.5
    disp[0, 19] = 1.0     # actuator 1:  0.5  -> 0.7071067811865476
    disp[0, 20] = 3.0     # actuator 2:  1.5  -> clipped to 1 -> 1.0
    disp[0, 21] = -1.0    # actuator 3: -0.5  -> clipped to 0 -> 0.0
    disp[0, 22] = 2.0     # actuator 4:  1.0  -> 1.0, at the limit, not clipped
    disp[0, 0] = 100.0    # no actuator: ignored
    assert dm.send(disp) is True
    (data,) = sdk.instances[0].sent
    assert data.shape == (2048,) and data.dtype == np.float64
    assert data[0] == pytest.approx(0.5)
    assert data[1] == pytest.approx(0.7071067811865476)
    assert data[2] == 1.0
    assert data[3] == 0.0
    assert data[4] == 1.0
    assert data[5] == 0.0
    assert (data[2040:] == 0.0).all()     # channels no pixel maps to send 0
    assert dm.saturated_last == 2


def test_volume_factor_scales_the_command(doubles):
    dm, sdk = make_dm(doubles, act_gain_um=1.0, volume_factor=0.25)
    dm.open()
    disp = np.zeros((50, 50))
    disp[24, 0] = 1.0     # 0.25 -> 0.5
    dm.send(disp)
    actuator = int(default_bmc2k_map()[24, 0])
    assert sdk.instances[0].sent[-1][actuator] == pytest.approx(0.5)


def test_custom_map_routes_pixels_to_vector_entries(doubles):
    amap = np.array([[2, -1], [0, 1]])
    dm, sdk = make_dm(doubles, num_actuators=4, actuator_map=amap, act_gain_um=1.0)
    assert dm.shape == (2, 2) and dm.n_actuators == 3
    dm.open()
    dm.send([[0.04, 9.0], [0.16, 0.36]])
    np.testing.assert_allclose(sdk.instances[0].sent[-1], [0.4, 0.6, 0.2, 0.0])
    assert dm.saturated_last == 0


def test_open_error_code_is_reported_with_error_string(doubles):
    sdk = doubles.make_fake_bmc(open_code=7)
    dm = BmcDM("NOPE", act_gain_um=1.0, volume_factor=1.0, sdk=sdk)
    with pytest.raises(DriverError, match=r"NOPE.*code 7.*Device not found"):
        dm.open()


def test_send_data_error_code_raises(doubles):
    dm, sdk = make_dm(doubles)
    dm.open()
    sdk.send_code = 9
    with pytest.raises(DriverError, match=r"send_data.*code 9.*USB transfer failed"):
        dm.send(np.zeros((50, 50)))


def test_map_larger_than_the_dm_is_rejected_at_open(doubles):
    dm, sdk = make_dm(doubles, num_actuators=1024)
    with pytest.raises(DriverError, match=r"1024 actuators.*index 2039"):
        dm.open()
    assert ("close_dm",) in sdk.calls


@pytest.mark.parametrize(
    "amap, message",
    [
        (np.zeros(4, dtype=int), "2-D"),
        (np.zeros((2, 2)), "integers"),
        (np.array([[0, -2], [1, 2]]), ">= -1"),
        (np.array([[0, 0], [1, 2]]), "more than once"),
        (np.full((2, 2), -1), "no actuator"),
        (np.array([[0, 0], [0, 1]]), "if 0 marks pixels without an actuator"),
    ],
)
def test_bad_actuator_maps_are_rejected(amap, message):
    with pytest.raises(ValueError, match=message):
        validate_actuator_map(amap)


def test_a_1_based_map_is_accepted_with_a_warning(doubles, caplog):
    """Every index 1..N and no 0 shifts each actuator by one if the map was meant
    1-based; a map that leaves the first channel unused on purpose is possible."""
    from drivers.bmc import actuator_map_warning
    one_based = np.where(default_bmc2k_map() >= 0, default_bmc2k_map() + 1, -1)
    assert validate_actuator_map(one_based).dtype == np.int32
    assert "holds the indices 1..2040 and no 0: a 1-based map?" in actuator_map_warning(one_based)
    assert actuator_map_warning(default_bmc2k_map()) is None
    assert actuator_map_warning(np.array([[-1, 2], [3, 5]])) is None   # unused channels
    assert actuator_map_warning(np.array([[-1, 0], [1, 2]])) is None
    with caplog.at_level("WARNING"):
        BmcDM("27BW007#081", act_gain_um=1.0, volume_factor=1.0, actuator_map=one_based,
              sdk=doubles.make_fake_bmc())
    assert "BMC DM 27BW007#081: the actuator map holds the indices 1..2040" in caplog.text


def test_close_zeroes_then_close_dm(doubles):
    dm, sdk = make_dm(doubles)
    dm.open()
    dm.send(np.full((50, 50), 1.0))
    dm.close()
    assert sdk.calls[-2:] == [("send_data",), ("close_dm",)]
    assert (sdk.instances[0].sent[-1] == 0.0).all()
    dm.close()
    assert sdk.calls.count(("close_dm",)) == 1


def test_inf_is_refused_without_calling_send_data(doubles):
    dm, sdk = make_dm(doubles)
    dm.open()
    bad = np.zeros((50, 50))
    bad[10, 10] = np.inf
    assert dm.send(bad) is False
    assert ("send_data",) not in sdk.calls
    assert dm.refused_total == 1


def test_sdk_is_imported_lazily_from_sys_modules(doubles, monkeypatch):
    fake = doubles.make_fake_bmc()
    monkeypatch.setitem(sys.modules, "bmc", fake)
    dm = BmcDM("27BW007#081", act_gain_um=1.0, volume_factor=1.0)
    assert fake.calls == []
    dm.open()
    assert fake.calls == [("open_dm", "27BW007#081")]


def test_saturation_counts_toward_the_trip(doubles):
    clock_t = [0.0005]
    dm, _ = make_dm(doubles, clock=lambda: clock_t[0])
    dm.open()
    everything_high = np.full((50, 50), 10.0)   # every actuator beyond full stroke
    for k in range(11):
        clock_t[0] = k * 0.1 + 0.0005
        dm.send(everything_high)
    assert dm.saturated_last == 2040
    assert dm.tripped is True


def test_a_map_value_beyond_int32_is_refused_not_wrapped():
    amap = default_bmc2k_map().astype(np.int64)
    amap[25, 25] = 2 ** 32 + 5          # would wrap onto actuator 5
    with pytest.raises(ValueError, match="4294967301 is not an actuator index"):
        validate_actuator_map(amap)


def test_a_failing_actuator_count_releases_the_dm(doubles):
    dm, sdk = make_dm(doubles)

    def broken(self):
        raise RuntimeError("driver not loaded")
    sdk.BmcDm.num_actuators = broken
    with pytest.raises(DriverError, match="BMC DM '27BW007#081': num_actuators"):
        dm.open()
    assert sdk.calls[-1] == ("close_dm",)


def test_zeroing_at_close_that_fails_is_logged_and_the_dm_still_closed(doubles, caplog):
    dm, sdk = make_dm(doubles)
    dm.open()
    sdk.send_code = 9
    dm.close()
    assert sdk.calls[-1] == ("close_dm",)
    assert "zeroing the actuators before closing failed with code 9" in caplog.text


def test_an_absurd_value_is_refused_and_the_mirror_holds(doubles):
    dm, sdk = make_dm(doubles)
    dm.open()
    good = np.full((50, 50), 0.5)
    assert dm.send(good)
    bad = good.copy()
    bad[25, 25] = 3e38
    assert not dm.send(bad) and dm.refused_total == 1
    assert len(sdk.instances[0].sent) == 1
    for kwargs in ({"act_gain_um": float("inf")}, {"act_gain_um": 1e-300, "volume_factor": 1e300}):
        with pytest.raises(ValueError, match="finite positive"):
            make_dm(doubles, **kwargs)
