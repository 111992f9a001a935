"""reconstructor.external: another program reconstructs, rtcd's controller integrates what
it writes; the loop closes only while it writes."""

import os
import subprocess
import sys

import numpy as np
import pytest

from rtc import protocol
from rtc.config import ConfigError, load_config

from rtc_helpers import wait_until, write_config

EXTERNAL = """
import sys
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
