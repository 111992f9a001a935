"""What keeps live commands (a swap, an rtcctl call) off the loop's back: the control
thread below the hot loop, the heap frozen after a load, rtcctl light and nice.
(The frames they cost are measured by benchmarks/swap_drops.py, not here.)"""

import gc
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from models.linear import LinearModel
from rtc.worker import like_the_hot_loop, settle_heap, thread_ids

from rtc_helpers import wait_until, write_config


def _task_stat(pid, tid):
    """(nice, scheduling policy) of one thread, from /proc/PID/task/TID/stat."""
    with open(f"/proc/{pid}/task/{tid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    # fields after the name start at field 3 (state): nice is field 19, policy field 41
    return int(fields[19 - 3]), int(fields[41 - 3])


def _threads(pid):
    return {int(t): _task_stat(pid, t) for t in os.listdir(f"/proc/{pid}/task")}


def test_control_threads_run_below_the_hot_loop_and_a_swap_keeps_them_there(
        rtcd_factory, assets, tmp_path):
    m = LinearModel.load(assets["model"])
    other = str(tmp_path / "other.npz")
    LinearModel(m.R * np.float32(0.5), m.reference, m.valid_mask, m.preprocess_params,
                m.modes).save(other)
    cfg = write_config(tmp_path / "rtcd.yaml", assets,
                       reconstructor={"model": assets["model"],
                                      "process": {"rt_priority": 1, "threads": 1}})
    d = rtcd_factory(cfg)
    st = d.wait_running()
    rec = st["processes"]["reconstructor"]
    pid, rt = rec["pid"], rec["realtime"]
    main_nice, main_policy = _task_stat(pid, pid)
    ctl = rt["control_thread"]
    assert ctl["scheduler"] == "SCHED_OTHER", ctl
    assert ctl["nice"] == main_nice, (ctl, main_nice)
    # the hot loop (the process's main thread) kept what it was given
    if rt["scheduler"].startswith("SCHED_FIFO"):      # granted here (root or RLIMIT_RTPRIO)
        assert main_policy == os.SCHED_FIFO
    if main_policy == os.SCHED_FIFO:       # the control thread did not inherit it
        assert any(policy == os.SCHED_OTHER for tid, (nice, policy) in _threads(pid).items()
                   if tid != pid)
    assert rt["frozen_objects"] > 1000        # numpy, zmq and the model, out of the collector
    frozen = rt["frozen_objects"]
    r = d.call("swap", path=other)
    st = d.call("status")
    rec = st["processes"]["reconstructor"]
    assert st["reconstructor"] == other
    # logged by the control thread after the swap, not by the hot loop between two frames
    line = f"reconstructor swapped to {other} at frame {r['applied_after_frame']}"
    assert wait_until(lambda: line in d.logs(), 5), d.logs()[-2000:]
    assert _task_stat(pid, pid) == (main_nice, main_policy)
    assert rec["realtime"]["frozen_objects"] >= frozen
    # every other process's control thread is below its hot loop too
    for name, p in st["processes"].items():
        if p.get("realtime"):
            assert p["realtime"]["control_thread"]["scheduler"] == "SCHED_OTHER", name


def test_settle_heap_takes_what_exists_out_of_the_collector():
    class Node:
        pass
    a = Node()
    a.me = a                     # a cycle: tracked by the collector
    try:
        n = settle_heap()
        assert n >= 1 and gc.get_freeze_count() == n
        assert not any(o is a for o in gc.get_objects())
        b = Node()
        b.me = b
        assert any(o is b for o in gc.get_objects())     # what comes after is collected
    finally:
        gc.unfreeze()


def test_threads_a_load_makes_are_given_the_hot_loop_s_scheduling():
    if os.geteuid() != 0:
        import pytest
        pytest.skip("raising a thread's priority back needs root or CAP_SYS_NICE")
    hot = threading.get_native_id()
    started, done = threading.Event(), threading.Event()
    box = {}

    def worker():
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, hot) + 7)
        box["tid"] = tid
        started.set()
        done.wait(5)

    before = thread_ids()
    t = threading.Thread(target=worker)
    t.start()
    started.wait(5)
    new = thread_ids() - before
    assert box["tid"] in new
    assert like_the_hot_loop(new, hot) == len(new)
    assert os.getpriority(os.PRIO_PROCESS, box["tid"]) == os.getpriority(os.PRIO_PROCESS, hot)
    done.set()
    t.join()


def test_rtcctl_imports_no_numpy_for_a_command():
    code = ("import sys, rtc.cli.rtcctl, rtc.client, rtc.protocol; "
            "print('numpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"


def test_rtcctl_lowers_its_own_priority(monkeypatch, tmp_path, capsys):
    from rtc.cli import rtcctl
    calls = []
    monkeypatch.setattr(os, "nice", lambda inc: calls.append(inc) or 0)
    code = rtcctl.main(["--endpoint", f"ipc://{tmp_path}/nobody.ctl", "--timeout", "0.2",
                        "gain", "0.1"])
    assert code == 1                       # no daemon there: a transport error
    assert calls == [rtcctl.NICE]
    assert "rtcctl" in capsys.readouterr().err


def test_a_process_waiting_for_its_input_stops_at_once_when_restarted(rtcd_factory, assets,
                                                                      tmp_path):
    # a foreign camera stream nobody writes: the reconstructor waits for it in its setup
    cfg = write_config(tmp_path / "rtcd.yaml", assets, camera={"driver": "stream"},
                       supervision={"heartbeat_s": 0.1, "start_timeout_s": 30,
                                    "restart_ready_wait_s": 0.5})
    d = rtcd_factory(cfg)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            rec = d.call("status")["processes"]["reconstructor"]
            # its control thread reports (so its setup runs), and it has no frame yet
            if rec.get("pid") and rec["state"] == "starting" and rec.get("uptime_s"):
                break
        except Exception:  # noqa: BLE001 - the daemon is still starting
            pass
        time.sleep(0.1)
    else:
        raise AssertionError(d.logs())
    time.sleep(0.3)                               # inside its wait for camwfs
    # its housekeeping ran during setup, before setup had made what it tidies: an
    # AttributeError traceback every 10 ms while the model loaded or the camera waited
    assert "housekeeping failed" not in d.logs(), d.logs()[-3000:]
    d.pids.add(rec["pid"])
    r = d.call("restart", name="reconstructor")
    d.pids.add(r["pid"])
    # its successor waits for camwfs too: answered after restart_ready_wait_s, not ready
    assert r["ready"] is False and r["ready_s"] >= 0.5, r
    logs = d.logs()
    assert "reconstructor: stopped while starting" in logs, logs
    assert "did not stop in" not in logs          # not killed after the grace period


def test_a_heartbeat_sent_before_the_daemon_s_open_does_not_show_the_loop_closed(
        assets, tmp_path, monkeypatch, rtc_env):
    """The daemon opens the loop itself (a crash, a trip, rtcctl restart): a controller
    heartbeat already on its way says "closed"; status showed that for a heartbeat."""
    from rtc import protocol
    from rtc.config import load_config
    from rtc.daemon import Daemon
    d = Daemon(load_config(write_config(tmp_path / "rtcd.yaml", assets)))
    sent = []
    monkeypatch.setattr(d, "_send_worker", lambda name, msg: sent.append((name, msg)))
    monkeypatch.setattr(d, "event", lambda kind, **fields: None)     # no sockets here
    ctl = d.sup.children["controller"]

    class Running:
        pid = 4242

        def poll(self):
            return None
    ctl.popen, ctl.state = Running(), "running"

    def heartbeat(loop):
        d._on_worker(b"controller", protocol.encode(
            {"v": 1, "type": "status", "name": "controller", "pid": 4242, "frames": 10,
             "loop": loop, "loop_scheduled": None}))
    heartbeat("closed")
    assert ctl.last_status["loop"] == "closed"
    d._open_loop("the camera process exited")
    assert sent and sent[-1][1]["args"] == {"state": "open"}
    heartbeat("closed")                       # sent before the controller applied it
    assert ctl.last_status["loop"] == "open"
    d._on_worker(b"controller", protocol.encode(     # the controller's answer to the open
        {"v": 1, "id": sent[-1][1]["id"], "ok": True, "result": {"closed": False}}))
    heartbeat("closed")                       # closed again after that (rtcctl loop close)
    assert ctl.last_status["loop"] == "closed"


def test_closing_names_a_starting_process_and_a_dead_one_with_what_to_do(
        assets, tmp_path, monkeypatch, rtc_env):
    """A process still starting: wait (it will run); a process that is not alive: restart."""
    from rtc import protocol
    from rtc.config import load_config
    from rtc.daemon import Daemon
    d = Daemon(load_config(write_config(tmp_path / "rtcd.yaml", assets)))

    class Alive:
        pid = 4242

        def poll(self):
            return None

    class Dead(Alive):
        def poll(self):
            return 1
    for c in d.sup.children.values():
        c.popen, c.state = Alive(), "running"
    rec = d.sup.children["reconstructor"]
    rec.state = "starting"
    with pytest.raises(protocol.CommandError, match=r"the reconstructor process is starting "
                       r"\(wait until it runs \(rtcctl status\)\)"):
        d._check_loop_can_close()
    rec.popen = Dead()                      # starting, but gone: waiting would not help
    with pytest.raises(protocol.CommandError, match=r"is starting \(rtcctl restart "
                       r"reconstructor\)"):
        d._check_loop_can_close()
    rec.popen, rec.state = Alive(), "running"
    d.sup.children["woofer"].state = "failed"
    with pytest.raises(protocol.CommandError, match=r"the woofer process is failed "
                       r"\(rtcctl restart woofer\)"):
        d._check_loop_can_close()


def test_status_without_a_controller_says_there_is_no_loop(capsys):
    from rtc.cli.rtcctl import _print_status
    st = {"instance": "cam-only", "config": "c.yaml", "frame_rate_hz": 100.0,
          "reconstructor": "none", "seconds_since_frame": 0.01, "dropped": 0,
          "processes": {"camera": {"state": "running", "pid": 11, "frames": 5,
                                   "restarts": 0}}}
    _print_status(st)
    out = capsys.readouterr().out
    assert "no controller (no loop)  frame rate 100.0 Hz" in out, out
    assert "gain" not in out.split("\n")[1]
    st["processes"]["controller"] = {"state": "running", "pid": 12, "frames": 5, "restarts": 0,
                                     "tt_leak": 0.05, "modal_gains_mean": 1.0,
                                     "modal_gains_min": 1.0, "modal_gains_max": 1.0,
                                     "n_modes": 20}
    st.update(loop="open", gain=0.4, leak=0.01, tt_gain=0.2)
    _print_status(st)
    out = capsys.readouterr().out
    assert "loop open  gain 0.4  leak 0.01  tt-gain 0.2  tt-leak 0.05  frame rate 100.0 Hz" \
        in out, out
    assert "modal gains" not in out                    # all 1: nothing to say
    st["processes"]["controller"].update(modal_gains_mean=0.6, modal_gains_min=0.2)
    _print_status(st)
    assert "modal gains mean 0.6  min 0.2  max 1  (20 modes)" in capsys.readouterr().out
    st["reconstructor"] = None                      # crashed: it reports no model
    st["processes"]["reconstructor"] = {"state": "failed", "pid": None, "restarts": 3}
    _print_status(st)
    assert "reconstructor: no model reported (process failed)" in capsys.readouterr().out
    # what a dataset would be recorded against, which only --json showed
    st["setup"] = {"dark": {"path": "/calib/dark.npy", "sha256": "ab"},
                   "camera": {"driver": "ocam2k", "frame_rate_hz": 2000, "em_gain": 50,
                              "binning": 2, "photons_per_count": None},
                   "flats": {"woofer": None, "tweeter": {"path": "/calib/bmc_flat.npy"}}}
    _print_status(st)
    assert "setup: dark /calib/dark.npy  2000 frames/s  EM gain 50  binning 2  photons/count " \
        "not set (camera.photons_per_count)  flats woofer none, tweeter /calib/bmc_flat.npy" \
        in capsys.readouterr().out
    st["dropped_total"] = {"reconstructor": 4}          # a restart since: both said
    _print_status(st)
    assert "dropped 0  since rtcd started {'reconstructor': 4}" in capsys.readouterr().out


def test_status_shows_the_simulated_bench_s_strehl(capsys):
    from rtc.cli.rtcctl import _print_status
    cam = {"state": "running", "pid": 11, "frames": 5, "restarts": 0,
           "driver": {"driver": "sim", "strehl": {"exact": 0.8123, "measured": 0.8456,
                                                  "frames": 200}}}
    st = {"instance": "sim", "config": "c.yaml", "frame_rate_hz": 90.0, "reconstructor": "x",
          "seconds_since_frame": 0.01, "dropped": 0, "processes": {"camera": cam}}
    _print_status(st)
    assert "Strehl 0.846 at 875 nm (exact 0.812; mean of 200 frames)" in \
        capsys.readouterr().out
    for driver in ({"driver": "ocam2k"}, {"driver": "sim", "strehl": None}, None):
        cam["driver"] = driver                       # a real camera, or no frame yet
        _print_status(st)
        assert "Strehl" not in capsys.readouterr().out


def test_the_daemon_removes_the_half_built_stream_files_of_its_processes_only(
        assets, tmp_path, monkeypatch, rtc_env):
    """A process killed between building a stream file and renaming it left
    .dm00disp10.im.shm.<pid>.tmp in the stream folder after rtcd stopped."""
    from rtc.config import load_config
    from rtc.daemon import Daemon
    from streams.stream import stream_path, temporary_path
    d = Daemon(load_config(write_config(tmp_path / "rtcd.yaml", assets)))
    monkeypatch.setattr(d.sup, "all_pids", lambda: {4242})
    d._stale_pids = {4343}                 # a previous rtcd's process, dead
    mine = temporary_path(stream_path("dm00disp10"), 4242)
    stale = temporary_path(stream_path("camwfs"), 4343)
    foreign = temporary_path(stream_path("dm00disp10"), 1)
    unrelated = temporary_path(stream_path("someone_elses"), 4242)
    for p in (mine, stale, foreign, unrelated):
        open(p, "w").close()
    d._remove_streams()
    assert not mine.exists() and not stale.exists()
    assert foreign.exists() and unrelated.exists()


def test_rtcctl_record_warns_of_lost_frames(monkeypatch, capsys, tmp_path):
    """A recording that lost frames said so only in its FITS header (MISSED)."""
    import rtc.client
    from rtc.cli import rtcctl
    result = {"out": str(tmp_path / "t.fits"), "frames": 10,
              "streams": {"camwfs": {"missed": 120, "recovered": 3},
                          "aol1_modevalWFS": {"missed": 0, "recovered": 0}}}

    class FakeClient:
        def __init__(self, *a, **kw):
            pass
    monkeypatch.setattr(rtc.client, "Client", FakeClient)
    monkeypatch.setattr(rtcctl, "_instance_default", lambda *a: "test")
    monkeypatch.setattr(rtcctl, "_record", lambda client, args: result)
    assert rtcctl.main(["record", "10", "--out", str(tmp_path / "t.fits")]) == 0
    err = capsys.readouterr().err
    assert "rtcctl: record: warning: frames lost (MISSED in the FITS header): camwfs 120" \
        in err and "aol1_modevalWFS" not in err, err
    result["streams"]["camwfs"]["missed"] = 0
    assert rtcctl.main(["record", "10", "--out", str(tmp_path / "t.fits")]) == 0
    assert "warning" not in capsys.readouterr().err


def test_rtcctl_warns_of_a_loop_gain_above_one(monkeypatch, capsys):
    """`rtcctl gain 1.5` (a slip for 0.15) was applied without a word."""
    import rtc.client
    from rtc.cli import rtcctl
    sent = []

    class FakeClient:
        def __init__(self, *a, **kw):
            pass

        def call(self, cmd, **args):
            sent.append((cmd, args))
            return {cmd: args["value"], "applied_after_frame": 7}
    monkeypatch.setattr(rtc.client, "Client", FakeClient)
    monkeypatch.setattr(rtcctl, "_instance_default", lambda *a: "test")
    for cmd, value, warned in (("gain", "1.5", True), ("tt-gain", "1.2", True),
                               ("gain", "1", False), ("leak", "1", False)):
        assert rtcctl.main([cmd, value]) == 0
        err = capsys.readouterr().err
        assert (f"rtcctl: warning: {cmd} {float(value):g} is above 1" in err) is warned, err
    assert sent[0] == ("gain", {"value": 1.5})
