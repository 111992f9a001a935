"""rtcd end to end on a replay cube: loop, gain, swap, checked frame by frame."""

import os
import signal
import threading
import time

import numpy as np
import pytest

from models.linear import LinearModel
from models.preprocess import Preprocessor
from rtc.control import integrate, project
from rtc.fits import read_fits
from rtc.protocol import CommandError
from streams import Stream

from rtc_helpers import pid_alive, write_config


def _second_model(assets, path):
    m = LinearModel.load(assets["model"])
    m2 = LinearModel(m.R * np.float32(0.5), m.reference, m.valid_mask, m.preprocess_params,
                     m.modes, metadata={"note": "half the first model"})
    m2.save(path)
    return str(path)


def test_loop_gain_swap_match_numpy_reference_frame_by_frame(rtcd_factory, rtc_env, assets,
                                                              tmp_path):
    cfg = write_config(tmp_path / "rtcd.yaml", assets, controller={
        "m2c": assets["m2c"], "gain": 0.4, "leak": 0.01, "tip_tilt": {"enabled": True}})
    model2 = _second_model(assets, tmp_path / "linear2.npz")
    d = rtcd_factory(cfg)
    st = d.wait_running()
    assert st["loop"] == "open"
    out = str(tmp_path / "telemetry.fits")
    n_rec = 120
    result = {}
    rec = threading.Thread(target=lambda: result.update(d.client.call(
        "record", timeout_s=60, frames=n_rec, out=out,
        streams=["aol1_modevalWFS", "dm01disp03"])))
    recorded = [Stream.open(n, readonly=True) for n in ("aol1_modevalWFS", "dm01disp03")]
    readers = [len(st_.reader_pids()) for st_ in recorded]
    rec.start()
    # the recording takes the frames from its start on: close the loop once it reads
    # both streams (a fixed 0.3 s was too short on a loaded machine: 3 commands missed)
    deadline = time.monotonic() + 20
    while any(len(st_.reader_pids()) <= n for st_, n in zip(recorded, readers)):
        assert time.monotonic() < deadline, "the recording did not start"
        time.sleep(0.02)
    for st_ in recorded:
        st_.close()
    closed = d.call("loop", state="close")
    time.sleep(0.3)
    gain = d.call("gain", value=0.25)
    time.sleep(0.3)
    swap = d.call("swap", path=model2)
    rec.join(60)
    assert result.get("frames") == n_rec, result
    # the loop streams have circular buffers: a recorder that fell behind lost nothing
    assert all(v["missed"] == 0 for v in result["streams"].values()), result
    st = d.call("status")
    assert st["loop"] == "closed" and st["gain"] == 0.25
    assert st["reconstructor"] == model2

    hdus = {name: (data, hdr) for name, data, hdr in read_fits(out)}
    dm, dm_t = hdus["DM01DISP03"][0], hdus["DM01DISP03_T"][0]
    modes, modes_t = hdus["AOL1_MODEVALWFS"][0], hdus["AOL1_MODEVALWFS_T"][0]
    # the recorder saw every DM command from the first one on
    assert list(dm_t[:, 0]) == list(range(1, n_rec + 1))
    src = dm_t[:, 1]                            # camera frame behind each command
    assert src[0] > closed["applied_after_frame"]
    steps = np.diff(np.concatenate([[closed["applied_after_frame"]], src]))
    assert np.all(steps >= 1)
    # The loop works on the newest frame: a process that stalled for more than a frame
    # period (a loaded 2-core machine) skips a camera frame. Each skip must be counted
    # in the status of the process that made it; the reference below follows the frames
    # the controller really used.
    skipped = int(np.sum(steps - 1))
    assert skipped <= 5, f"the pipeline skipped {skipped} of {n_rec} frames"
    deadline = time.monotonic() + 3
    while True:
        procs = d.call("status")["processes"]
        counted = procs["reconstructor"]["missed"] + procs["controller"]["missed"]
        if counted >= skipped or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert counted >= skipped, f"{skipped} frames skipped, {counted} reported"

    cube = np.load(assets["cube"])
    m1, m2 = LinearModel.load(assets["model"]), LinearModel.load(model2)
    pre = Preprocessor(m1.preprocess_params, cube.shape[1:])
    m2c = np.load(assets["m2c"]).astype(np.float32)

    def y_of(frame, model):
        return model.apply(pre(cube[(frame - 1) % len(cube)].astype(cube.dtype)).copy())

    # the reconstructor's output equals the model applied to the replayed frame
    for k in range(len(modes)):
        f = int(modes_t[k, 1])
        model = m1 if f <= swap["applied_after_frame"] else m2
        np.testing.assert_allclose(modes[k], y_of(f, model), rtol=1e-4, atol=1e-3)

    c = np.zeros(m1.n_modes, np.float32)
    scratch = np.empty_like(c)
    cmd = np.empty(m2c.shape[1], np.float32)
    ones = np.ones(m1.n_modes, np.float32)
    changed_gain = swapped = False
    for j, f in enumerate(src):
        g = 0.4 if f <= gain["applied_after_frame"] else 0.25
        model = m1 if f <= swap["applied_after_frame"] else m2
        changed_gain |= g == 0.25
        swapped |= model is m2
        integrate(c, y_of(int(f), model), (np.float32(g) * ones).astype(np.float32), 0.99,
                  2000.0, scratch)
        project(c, m2c, cmd)
        np.testing.assert_allclose(dm[j].ravel(), cmd, rtol=1e-4,
                                   atol=1e-5 * float(np.abs(cmd).max()),
                                   err_msg=f"DM command {j} (camera frame {f})")
    assert changed_gain and swapped, "the recording did not cover the gain change and the swap"


def test_status_reports_every_process(rtcd_factory, assets, tmp_path):
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    st = d.wait_running()
    assert set(st["processes"]) == {"camera", "reconstructor", "controller", "woofer",
                                    "tweeter"}
    time.sleep(0.5)
    st = d.call("status")
    assert st["frame_rate_hz"] == pytest.approx(100, rel=0.3)
    assert st["reconstructor"] == assets["model"]
    rec = st["processes"]["reconstructor"]
    assert rec["n_modes"] == 20 and rec["realtime"]["threads"] == 1
    assert st["processes"]["tweeter"]["driver"]["driver"] == "SimDMDriver"
    # nothing restarted: the night's count is the processes' own
    assert st["dropped_total"] == st["dropped"] and st["dropped"]["controller"] is not None


def test_dropped_frames_are_totalled_over_restarts_and_resets():
    """status's counts of dropped frames start again at 0 with each restart and
    `rtcctl reset-stats`; dropped_total keeps them over the night."""
    from rtc.supervisor import Child
    c = Child("reconstructor", "reconstructor", {})
    assert c.counter_total("missed") is None
    for missed in (0, 3, 5):
        c.note_counters({"missed": missed})
    c.note_counters({"missed": 0})            # restarted (or reset-stats)
    c.note_counters({"missed": 2, "frames": 10, "skipped": True})
    assert c.counter_total("missed") == 7 and c.counter_total("skipped") is None
    c.note_counters({"missed": 1})
    assert c.counter_total("missed") == 8


def test_bad_model_refused_on_swap_and_loop_keeps_running(rtcd_factory, assets, tmp_path):
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    d.wait_running()
    d.call("loop", state="close")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a model at all")
    with pytest.raises(CommandError, match="refused .*garbage.onnx") as e:
        d.call("swap", path=str(garbage))
    assert e.value.code == "bad_value"
    with pytest.raises(CommandError, match="not found"):
        d.call("swap", path=str(tmp_path / "missing.npz"))
    with pytest.raises(CommandError, match="/dev/null is not a regular file"):   # was "not found"
        d.call("swap", path="/dev/null")
    # a valid file with the wrong number of modes
    from rtc.demo import make_assets
    other = make_assets(str(tmp_path / "other"), n_modes=7, n_frames=4, seed=1)
    with pytest.raises(CommandError, match="7 modes, the loop controls 20") as e:
        d.call("swap", path=other["model"])
    assert str(e.value).count(other["model"]) == 1      # the path said once
    before = d.call("status")["processes"]["controller"]["frames"]
    time.sleep(0.3)
    st = d.call("status")
    assert st["reconstructor"] == assets["model"]
    assert st["loop"] == "closed"
    assert st["processes"]["controller"]["frames"] > before
    # each refusal is in rtcd's log, the one a process answered as the daemon's own
    log = d.logs()
    assert "command swap refused (bad_value): " in log and "garbage.onnx" in log, log
    assert "7 modes, the loop controls 20" in log and "/dev/null is not a regular" in log


def test_bad_commands_are_refused_with_reasons(rtcd_factory, assets, tmp_path):
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    d.wait_running()
    with pytest.raises(CommandError, match=r"gain must be a number in \[0.0, 2.0\]"):
        d.call("gain", value=-0.4)
    with pytest.raises(CommandError, match="loop state must be 'close' or 'open'"):
        d.call("loop", state="sideways")
    with pytest.raises(CommandError, match="modal gains must be 20"):
        d.call("modal_gains", gains=[1.0, 2.0])
    with pytest.raises(CommandError, match="unknown command 'dance'"):
        d.call("dance")
    assert d.call("status")["gain"] == 0.4


def test_killed_child_is_reported_loop_opened_and_restarted(rtcd_factory, assets, tmp_path):
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    st = d.wait_running()
    d.call("loop", state="close")
    time.sleep(0.3)
    pid = st["processes"]["reconstructor"]["pid"]
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        st = d.call("status")
        if st["processes"]["reconstructor"]["state"] == "crashed":
            break
        time.sleep(0.05)
    assert st["processes"]["reconstructor"]["state"] == "crashed"
    assert st["processes"]["reconstructor"]["exit_code"] == -signal.SIGKILL
    time.sleep(0.3)
    st = d.call("status")
    assert st["loop"] == "open"
    assert any(e["event"] == "loop_opened" for e in st["events"])
    res = d.call("restart", name="reconstructor")
    assert res["pid"] != pid
    # answered once the new process is ready: the loop closes at once, no waiting
    assert res["ready"] is True and res["ready_s"] > 0
    assert d.call("status")["processes"]["reconstructor"]["state"] == "running"
    assert d.call("loop", state="close")["closed"] is True
    st = d.wait_running()
    assert st["processes"]["reconstructor"]["restarts"] == 1


def test_a_restart_whose_new_process_fails_is_answered_with_the_failure(rtcd_factory, assets,
                                                                        tmp_path):
    """The model file is gone when the reconstructor restarts: the new process dies in
    its setup, and rtcctl restart says so (it used to answer as soon as it was spawned)."""
    import shutil
    model = tmp_path / "model.npz"
    shutil.copy(assets["model"], model)
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets,
                                  reconstructor={"model": str(model)}))
    d.wait_running()
    model.unlink()
    with pytest.raises(CommandError, match=r"the new reconstructor process \(pid \d+\) "
                                           r"crashed before it was ready"):
        d.call("restart", name="reconstructor")
    st = d.call("status")
    assert st["processes"]["reconstructor"]["state"] == "crashed"
    with pytest.raises(CommandError, match="rtcctl restart reconstructor"):
        d.call("loop", state="close")
    # the same bytes back: it runs again. A swapped-in file rewritten meanwhile is refused
    # by name (a restart used to run whatever was there, unchecked, under the same name)
    from models.linear import LinearModel
    from models.metadata import file_sha256
    shutil.copy(assets["model"], model)
    assert d.call("restart", name="reconstructor")["ready"] is True
    mine = tmp_path / "mine.npz"
    other = LinearModel.load(assets["model"])
    other.metadata["run"] = 1
    other.save(mine)
    assert d.call("swap", path=str(mine))["model_sha256"] == file_sha256(mine)
    kept = mine.read_bytes()
    other.metadata["run"] = 2
    other.save(mine)
    with pytest.raises(CommandError, match="crashed before it was ready"):
        d.call("restart", name="reconstructor")
    assert "mine.npz: changed on disk since the loop loaded it" in \
        d.call("status")["processes"]["reconstructor"]["error"]
    mine.write_bytes(kept)
    assert d.call("restart", name="reconstructor")["ready"] is True
    st = d.call("status")
    assert st["reconstructor"] == str(mine)
    assert st["processes"]["reconstructor"]["model_sha256"] == file_sha256(mine)


def test_restarting_a_process_that_ignores_sigterm_keeps_the_daemon_serving(
        rtcd_factory, assets, tmp_path):
    """A stopped process (SIGSTOP: SIGTERM stays pending, as for one stuck in a vendor
    call) is killed after the 3 s grace; rtcd answers status meanwhile (it used to block
    in the wait) and refuses a second restart of it."""
    from rtc.client import Client
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    st = d.wait_running()
    pid = st["processes"]["reconstructor"]["pid"]
    os.kill(pid, signal.SIGSTOP)
    replies = []

    def restart():
        t = time.monotonic()
        replies.append((Client(instance="test", timeout_s=10).call("restart",
                                                                    name="reconstructor"),
                        time.monotonic() - t))

    th = threading.Thread(target=restart)
    th.start()
    try:
        time.sleep(0.5)
        assert d.call("status")["processes"]["reconstructor"]["state"] == "stopping"
        with pytest.raises(CommandError, match="being restarted already"):
            d.call("restart", name="reconstructor")      # 2.5 s before the kill
        with pytest.raises(CommandError, match=r"is stopping \(wait until it runs"):
            d.call("loop", state="close")
        slowest, states = 0.0, set()
        while th.is_alive():
            t = time.monotonic()
            states.add(d.call("status")["processes"]["reconstructor"]["state"])
            slowest = max(slowest, time.monotonic() - t)
            time.sleep(0.1)
    finally:
        th.join(15)
        if pid_alive(pid):
            os.kill(pid, signal.SIGKILL)
    res, took = replies[0]
    d.pids.add(res["pid"])
    assert "stopping" in states and slowest < 1.0, (states, slowest)
    assert 2.5 < took < 8.0 and res["pid"] != pid and res["ready"] is True
    assert not pid_alive(pid)
    assert "reconstructor did not stop in 3.0 s: killing it" in d.logs()
    st = d.wait_running()
    assert st["processes"]["reconstructor"]["restarts"] == 1


def test_restart_policy_on_failure(rtcd_factory, assets, tmp_path):
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets,
                                  supervision={"heartbeat_s": 0.1, "restart": "on-failure"}))
    st = d.wait_running()
    pid = st["processes"]["camera"]["pid"]
    os.kill(pid, signal.SIGKILL)
    time.sleep(0.5)
    st = d.wait_running()
    assert st["processes"]["camera"]["pid"] != pid
    assert st["processes"]["camera"]["restarts"] == 1


def test_int8_precision_runs_the_loop_close_to_float32(rtcd_factory, assets, tmp_path):
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets,
                                  reconstructor={"model": assets["model"], "precision": "int8"},
                                  controller={"m2c": assets["m2c"], "precision": "int8"}))
    d.wait_running()
    d.call("loop", state="close")
    time.sleep(0.5)
    st = d.call("status")
    assert st["loop"] == "closed"
    assert st["processes"]["controller"]["projection_us"]["n"] > 10
    assert 0 < st["processes"]["controller"]["command_rms_nm"] < 2000


def test_loop_closes_on_the_scheduled_frame(rtcd_factory, assets, tmp_path):
    """``loop close --at-frame K``: the command computed from frame K is the first one."""
    from streams import Stream
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    d.wait_running()
    with pytest.raises(CommandError, match="at_frame must be a camera frame number") as e:
        d.call("loop", state="close", at_frame=0)
    assert e.value.code == "bad_value"
    with pytest.raises(CommandError, match="already at frame") as e:
        d.call("loop", state="close", at_frame=1)
    assert e.value.code == "too_late"
    with Stream.open("dm01disp03") as loop_channel:
        before = loop_channel.cnt0
        # status comes with the heartbeats; a staged change's reply has the current frame
        last = d.call("gain", value=0.4)["applied_after_frame"]
        k = last + 60                                      # 0.6 s ahead at 100 Hz
        res = d.call("loop", state="close", at_frame=k)
        assert res["scheduled"] == "close" and res["at_frame"] == k and res["last_frame"] < k
        deadline = time.monotonic() + 5
        while d.call("status")["processes"]["controller"].get("loop_scheduled") is None \
                and time.monotonic() < deadline:
            time.sleep(0.02)
        st = d.call("status")
        assert st["processes"]["controller"]["loop_scheduled"] == {"state": "close",
                                                                   "at_frame": k}
        assert st["loop"] == "open"
        deadline = time.monotonic() + 10
        while d.call("status")["loop"] != "closed" and time.monotonic() < deadline:
            time.sleep(0.05)
        st = d.call("status")
        assert st["loop"] == "closed" and st["processes"]["controller"]["loop_scheduled"] is None
        first = loop_channel.read_cb(before + 1)
        assert first is not None
        # the first closed-loop command answers frame k (a later one only if k was skipped)
        assert first[1] == k or (first[1] > k and st["processes"]["controller"]["missed"] > 0)
    # an immediate change cancels a scheduled one: the loop stays open past that frame
    d.call("loop", state="open")
    k = d.call("gain", value=0.4)["applied_after_frame"] + 20
    d.call("loop", state="close", at_frame=k)
    d.call("loop", state="open")
    deadline = time.monotonic() + 10
    while d.call("gain", value=0.4)["applied_after_frame"] <= k + 5 and \
            time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)                                        # a fresh heartbeat
    st = d.call("status")
    assert st["loop"] == "open" and st["processes"]["controller"]["loop_scheduled"] is None


def test_a_crash_cancels_a_scheduled_close(rtcd_factory, assets, tmp_path):
    """The daemon opens the loop when a child dies; a close scheduled for later is
    cancelled, even one scheduled a moment before the crash."""
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    st = d.wait_running()
    k = d.call("gain", value=0.4)["applied_after_frame"] + 500        # 5 s ahead at 100 Hz
    d.call("loop", state="close", at_frame=k)
    # at once, before the controller's next heartbeat could tell the daemon of the schedule
    os.kill(st["processes"]["reconstructor"]["pid"], signal.SIGKILL)
    deadline = time.monotonic() + 5
    while not any(e["event"] == "loop_opened" for e in d.call("status")["events"]) \
            and time.monotonic() < deadline:
        time.sleep(0.05)
    assert any(e["event"] == "loop_opened" for e in d.call("status")["events"])
    time.sleep(0.8)                                                   # a fresh heartbeat
    st = d.call("status")
    assert st["loop"] == "open" and st["processes"]["controller"]["loop_scheduled"] is None


def test_processes_stop_when_the_daemon_is_killed(rtc_env, assets, tmp_path):
    """SIGKILL to rtcd: nothing can stop its children, so each one notices and stops."""
    from rtc_helpers import Rtcd, pid_alive
    d = Rtcd(write_config(tmp_path / "rtcd.yaml", assets), rtc_env)
    try:
        st = d.wait_running()
        pids = {name: p["pid"] for name, p in st["processes"].items()}
        assert len(pids) >= 3
        d.call("loop", state="close")
        d.proc.kill()
        d.proc.wait(5)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(pid_alive(p) for p in pids.values()):
            time.sleep(0.05)
        left = {n: p for n, p in pids.items() if pid_alive(p)}
        assert not left, f"still running after the daemon died: {left}"
        log = d.logs()
        for name in pids:
            assert f"{name}: the daemon (pid {d.proc.pid}) is gone" in log, log
    finally:
        for p in pids.values() if "pids" in locals() else ():
            if pid_alive(p):
                os.kill(p, signal.SIGKILL)
        d.log.close()


def test_a_swap_starts_the_reconstructor_timings_afresh(rtcd_factory, assets, tmp_path):
    """The old model's compute_us p50/p99 stayed in status after a swap until
    `rtcctl reset-stats`, as if the new model took that long."""
    d = rtcd_factory(write_config(tmp_path / "rtcd.yaml", assets))
    d.wait_running()

    def timed():
        return d.call("status")["processes"]["reconstructor"]["compute_us"]["n"]
    deadline = time.monotonic() + 30
    while timed() < 200 and time.monotonic() < deadline:
        time.sleep(0.1)
    before = timed()
    assert before >= 200
    assert "warning" not in d.call("swap", path=assets["model"])   # fast enough: no word
    deadline = time.monotonic() + 5                      # status is the next heartbeat's
    while timed() >= before / 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert timed() < before / 2


def test_a_swap_to_a_model_slower_than_the_camera_says_so():
    """An 18 ms model swapped into a 500 Hz loop was applied with its warm-up time alone;
    the reconstructor then answered one frame in nine, seen only in `dropped`."""
    from rtc.daemon import slow_model_warning
    line = slow_model_warning("/m/slow.onnx", 18.4, 477.0)
    assert line.startswith("/m/slow.onnx took 18.4 ms a frame in its warm-up, longer than "
                           "the 2.1 ms between the camera's frames (477 Hz)")
    assert "one frame in about 9" in line and "dropped" in line
    assert slow_model_warning("/m/fast.onnx", 1.5, 477.0) is None
    assert slow_model_warning("/m/slow.onnx", 18.4, None) is None      # no rate yet
