"""A missing vendor SDK gives DriverUnavailable naming the module, the config key and the way out."""

import sys

import pytest

import drivers.ocam2k
from drivers.alpao import AlpaoDM
from drivers.base import DriverError, DriverUnavailable
from drivers.bmc import BmcDM
from drivers.ocam2k import OCAM2KCamera


def test_missing_asdk(monkeypatch):
    for name in ("asdk", "Lib64", "Lib64.asdk"):
        monkeypatch.setitem(sys.modules, name, None)      # makes `import name` fail
    dm = AlpaoDM("BAX150", max_stroke_um=1.0, volume_factor=1.0)
    with pytest.raises(DriverUnavailable) as info:
        dm.open()
    message = str(info.value)
    assert "'asdk'" in message and "Lib64.asdk" in message
    assert "dms.woofer.driver: sim" in message
    assert "rtcd start --simulate" in message


def test_missing_bmc(monkeypatch):
    monkeypatch.setitem(sys.modules, "bmc", None)
    dm = BmcDM("27BW007#081", act_gain_um=1.0, volume_factor=1.0)
    with pytest.raises(DriverUnavailable) as info:
        dm.open()
    message = str(info.value)
    assert "'bmc'" in message
    assert "dms.tweeter.driver: sim" in message
    assert "rtcd start --simulate" in message


def test_missing_libpdv(monkeypatch, tmp_path, doubles):
    def no_library(name, *args, **kwargs):
        raise OSError(f"{name}: cannot open shared object file: No such file or directory")

    monkeypatch.setattr(drivers.ocam2k.ctypes, "CDLL", no_library)
    table = doubles.make_table((120, 120), 62)
    (tmp_path / "t.txt").write_text(" ".join(map(str, table)))
    camera = OCAM2KCamera(descrambling_file=tmp_path / "t.txt", binning=2)
    with pytest.raises(DriverUnavailable) as info:
        camera.open()
    message = str(info.value)
    assert "libpdv" in message and "EDT PDV" in message
    assert "camera.driver: sim" in message
    assert "rtcd start --simulate" in message


def test_config_key_is_the_one_given(monkeypatch):
    monkeypatch.setitem(sys.modules, "bmc", None)
    dm = BmcDM("x", act_gain_um=1.0, volume_factor=1.0, config_key="dms.woofer2.driver")
    with pytest.raises(DriverUnavailable, match="dms.woofer2.driver: sim"):
        dm.open()


def test_driver_unavailable_is_a_driver_error():
    assert issubclass(DriverUnavailable, DriverError)


def test_constructing_a_driver_needs_no_sdk(monkeypatch):
    monkeypatch.setitem(sys.modules, "asdk", None)
    dm = AlpaoDM("BAX150", max_stroke_um=1.0, volume_factor=1.0)
    assert dm.shape == (11, 11)
    assert dm.n_actuators == 97


def test_rtcd_names_every_missing_sdk_once_with_one_way_out(monkeypatch, tmp_path, capsys):
    """`rtcd check` of the hardware configuration on a machine without any SDK: one line
    per driver, its key and why, then the way out once (not three times in one line)."""
    import os

    from rtc.cli import rtcd

    for name in ("asdk", "Lib64", "Lib64.asdk", "bmc"):
        monkeypatch.setitem(sys.modules, name, None)

    def no_library(name, *args, **kwargs):
        raise OSError(f"{name}: cannot open shared object file: No such file or directory")

    monkeypatch.setattr(drivers.ocam2k.ctypes, "CDLL", no_library)
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    config = os.path.join(os.path.dirname(__file__), "..", "..", "configs", "magaox.yaml")
    assert rtcd.main(["check", "--config", config]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith(f"rtcd: {config} cannot run here: 3 vendor SDKs are missing")
    assert err[1].startswith("  camera.driver: The EDT PDV C library") and "libpdv" in err[1]
    assert err[2].startswith("  dms.woofer.driver: The ALPAO SDK") and "'asdk'" in err[2]
    assert err[3].startswith("  dms.tweeter.driver: The Boston Micromachines SDK")
    assert "`camera.driver: sim`, `dms.woofer.driver: sim` and `dms.tweeter.driver: sim`" \
        in err[4]
    assert len(err) == 5 and sum("rtcd start --simulate" in line for line in err) == 1


def test_rtcd_gives_one_missing_sdk_whole(monkeypatch, tmp_path, capsys):
    """Only the tweeter on hardware: the driver's own message, as before."""
    import os

    from rtc.cli import rtcd

    monkeypatch.setitem(sys.modules, "bmc", None)
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    config = os.path.join(os.path.dirname(__file__), "..", "..", "configs", "magaox.yaml")
    assert rtcd.main(["check", "--config", config, "--set", "camera.driver=sim",
                      "--set", "dms.woofer.driver=sim"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "'bmc'" in err and "`dms.tweeter.driver: sim`" in err
