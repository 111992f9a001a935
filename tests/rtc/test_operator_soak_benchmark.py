"""benchmarks/operator_soak.py: its accounting of memory, drops and Strehl (no daemon)."""

from bench_scripts import load_benchmark


def _soak():
    return load_benchmark("operator_soak")


def _row(pid, rss_mb, fds=20):
    return {"pid": pid, "VmRSS": rss_mb * 1024, "RssAnon": rss_mb * 512, "Threads": 4,
            "fds": fds, "maps": 300}


def test_memory_is_reported_per_pid_and_a_leak_keeps_its_slope():
    # a process growing 1 MB a minute, restarted at minute 5 (a new PID, from 50 MB)
    samples = [{"t": 60.0 * m, "procs": {"p": _row(10 if m < 5 else 11, 50 + m % 5)}}
               for m in range(10)]
    runs = _soak().memory_report(samples, warmup_s=0)["p"]
    assert [r["pid"] for r in runs] == [10, 11]
    assert runs[0]["rss_mb"] == [50.0, 54.0]
    assert abs(runs[0]["slope_mb_per_h"] - 60) < 1e-6
    assert abs(runs[0]["slope_mb_per_h_last_half"] - 60) < 1e-6


def test_drops_are_counted_per_command_and_a_reset_window_is_left_out():
    soak = _soak()

    def poll(t, rec, ctl=0):
        return {"t": t, "dropped": {"reconstructor": rec, "controller": ctl,
                                    "camera_skipped": 0}, "lockstep_timeouts": 0}
    polls = [poll(0, 0), poll(1, 0), poll(5, 2), poll(6, 2), poll(10, 0), poll(20, 0)]
    actions = [{"t0": 0.5, "t1": 1.5, "argv": ["swap-reconstructor", "/m/cnn.onnx"]},
               {"t0": 5.5, "t1": 6.5, "argv": ["restart", "reconstructor"]},
               {"t0": 10.5, "t1": 11.0, "argv": ["status"]}]
    d = soak.drops_report(polls, actions)
    assert d["swap cnn.onnx"]["reconstructor_missed"] == 2
    assert d["swap cnn.onnx"]["windows_with_drops"] == 1
    assert d["restart reconstructor"] == {**d["restart reconstructor"], "windows": 0,
                                          "windows_reset": 1}
    assert d["status"]["reconstructor_missed"] == 0 and d["status"]["windows"] == 1


def test_strehl_recovery_is_timed_from_the_reply_to_the_cnn_s_settled_level():
    soak = _soak()
    polls = [{"t": float(t), "loop": "closed", "model": "/m/cnn.onnx",
              "strehl": 0.9 if t < 20 or t >= 24 else 0.2} for t in range(40)]
    actions = [{"t0": 20.0, "t1": 21.0, "argv": ["loop", "close"], "rc": 0}]
    s = soak.strehl_report(polls, actions)
    assert s["settled_by_model"]["cnn.onnx"]["median"] == 0.9
    assert s["recovery"]["loop close"] == {"n": 1, "recovered": 1, "seconds_median": 3.0,
                                           "seconds_max": 3.0}


def test_the_logs_refusals_are_counted_apart_from_its_warnings(tmp_path):
    """rtcd logs each refused command; the soak's deliberate bad swaps are not warnings
    of trouble."""
    log = tmp_path / "rtcd.log"
    log.write_text("2026-12-25 10:00:00 WARNING rtcd: command swap refused (bad_value): x.onnx\n"
                   "2026-12-25 10:00:01 INFO rtcd: gain 0.4\n"
                   "2026-12-25 10:00:02 WARNING rtcd.camera: no camera frame for 1.0 s\n")
    got = _soak().log_report(str(log))
    assert got["refused_command_lines"] == 1 and got["warning_or_error_lines"] == 1
    assert "no camera frame" in got["kinds"][0]["first"]
