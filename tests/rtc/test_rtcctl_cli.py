"""rtcctl against a running rtcd: commands, exit codes, --json, events on the PUB socket."""

import json
import subprocess
import sys

import numpy as np
import zmq

from rtc import protocol
from rtc.paths import endpoints

from rtc_helpers import write_config


def rtcctl(*args):
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcctl", "--instance", "test", *args],
                       capture_output=True, text=True, timeout=60)
    return r.returncode, r.stdout, r.stderr


def test_rtcctl_commands_and_exit_codes(rtcd_factory, assets, tmp_path):
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    d.wait_running()
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"event")
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(endpoints("test")["publish"])

    code, out, _ = rtcctl("--json", "status")
    assert code == 0 and json.loads(out)["loop"] == "open"
    code, out, err = rtcctl("loop", "close", "--at-frame", "1")
    assert code == 3 and "already at frame" in err
    code, out, _ = rtcctl("--json", "loop", "close", "--at-frame", "1000000")
    assert code == 0 and json.loads(out)["at_frame"] == 1000000
    assert rtcctl("loop", "close")[0] == 0              # now: the scheduled one is cancelled
    code, out, _ = rtcctl("gain", "0.3")
    assert code == 0 and "gain=0.3" in out
    code, out, err = rtcctl("gain", "-1")
    assert code == 3 and "gain must be a number" in err
    code, _, err = rtcctl("gain", "fast")
    assert code == 2                                  # usage error from argparse
    code, out, _ = rtcctl("modal-gains", "--blocks", "0:10=0.5,10:=0.2")
    assert code == 0
    gains = np.full(20, 0.2)
    gains[:10] = 0.5
    np.save(tmp_path / "g.npy", gains)
    assert rtcctl("modal-gains", str(tmp_path / "g.npy"))[0] == 0
    assert rtcctl("modal-gains", "--blocks", "0:99=1")[0] == 2   # outside the 20 modes
    st = json.loads(rtcctl("--json", "status")[1])
    assert abs(st["processes"]["controller"]["modal_gains_mean"] - 0.35) < 1e-6
    code, out, _ = rtcctl("record", "20", "--out", str(tmp_path / "t.fits"))
    assert code == 0 and (tmp_path / "t.fits").exists()
    assert rtcctl("zero")[0] == 0
    assert rtcctl("swap-reconstructor", str(tmp_path / "missing.npz"))[0] == 3
    code, out, _ = rtcctl("streams")
    assert code == 0 and "camwfs" in out and "aol1_modevalWFS" in out
    code, out, _ = rtcctl("stream", "camwfs")
    assert code == 0 and "cnt0" in out
    # the crash of a process is published as an event
    import os
    import signal
    os.kill(st["processes"]["camera"]["pid"], signal.SIGKILL)
    events = []
    poller_deadline = 50
    while poller_deadline and not any(e.get("event") == "process_exited" for e in events):
        if sub.poll(100):
            events.append(protocol.decode(sub.recv_multipart()[1]))
        poller_deadline -= 1
    sub.close()
    assert any(e["event"] == "process_exited" and e["name"] == "camera" for e in events)
    assert rtcctl("restart", "camera")[0] == 0
    d.wait_running()
    assert rtcctl("stop")[0] == 0
    d.proc.wait(20)
    code, _, err = rtcctl("status")
    assert code == 1 and "no rtcd running" in err


def test_poking_commands_refuse_a_closed_loop(rtcd_factory, assets, tmp_path):
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    d.wait_running()
    d.call("loop", state="close")
    for cmd in (["calibrate", "--out", str(tmp_path / "cal")],
                ["dataset", "--out", str(tmp_path / "data"), "--frames", "10"]):
        code, _, err = rtcctl(*cmd)
        assert code == 3 and "open the loop first" in err, (cmd, err)
    assert not (tmp_path / "cal").exists() and not (tmp_path / "data").exists()
