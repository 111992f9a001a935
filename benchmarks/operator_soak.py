"""A night's operating, compressed: the simulated MagAO-X loop driven as an operator would.

Starts ``rtcd start --config configs/magaox.yaml --simulate`` (its calibration in
``build/sim``: ``make calibrate-sim``) in a scratch folder of its own (streams and
runtime directory), closes the loop, lets it settle, and then every ``--every-s``
seconds for ``--minutes`` runs one ``rtcctl`` command, each a process of its own as a
user's: gain, leak and tip-tilt gain changes, modal gains (blocks and files), a loop
open and close, swaps between the three shipped models (``cnn.onnx``,
``cnn_faint.onnx``, ``linear.npz``), a 300-frame ``record``, ``status``, and once
each: a swap to a file of random bytes and to a truncated copy of the CNN (both must
be refused, the loop unharmed), a ``reset-stats``, and a ``restart`` of each process
of ``--restarts`` (followed by a ``loop close``: a restart opens the loop).

Meanwhile it reads ``status`` every second (frames, drops, Strehl, timings) and every
``--sample-s`` each process's /proc (RSS and its anonymous part, open file
descriptors, threads, memory mappings), the stream and runtime folders' files and
the daemon's zombie children. After ``rtcctl stop`` it checks that no process, stream
or runtime file is left. Prints one JSON object:

- ``processes``: per process (and per PID, a restart starting a new one) RSS, fds,
  threads and maps at its first and last sample, and the RSS slope in MB per hour
  over the samples after ``--warmup-s`` and over the last half of them (a leak keeps
  its slope; a process settling in loses it);
- ``commands``: per command its count, reply times (median, max), the unexpected
  exit statuses and the hung ones (no reply in 120 s), and ``failures`` listing them;
- ``drops``: per command kind, the frames the reconstructor and controller missed
  and the camera skipped between the poll before it and 3 s after its reply, and the
  simulated bench's lockstep timeouts; ``status`` is the baseline (a command that
  asks nothing of the loop);
- ``strehl``: the 875 nm Strehl ratio (measured) in closed loop per model, settled
  (5 s after any command), and after each swap back to ``cnn.onnx``, loop close and
  restart the seconds until it is back within 0.05 of the CNN's settled median;
- ``latency_us``: per model the reconstructor's compute p50 and p99 and the
  controller's frame-to-command latency p50 and p99 (medians over the model's runs);
- ``leftovers``, ``log`` (rtcd's warning and error lines, counted by kind).

By default the bench runs in lockstep (``configs/magaox.yaml``: each frame waits for
the loop's answer, so nothing can be dropped and a slow moment slows the bench).
``--free-run-hz R`` runs the camera on the wall clock at R frames/s instead, with
the wind and the star's magnitude scaled so that each frame sees the turbulence move
and the photons of the configuration's 2000 Hz: the frames a swap or a command drops
then show.

    python benchmarks/operator_soak.py [--minutes 25] [--free-run-hz 50] [--restarts camera,tweeter]
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.dirname(os.path.abspath(__file__))]   # benchmarks/_daemon

import _daemon  # noqa: E402

SHIPPED = os.path.join(ROOT, "models", "shipped")
MODELS = {"cnn": os.path.join(SHIPPED, "cnn.onnx"),
          "cnn_faint": os.path.join(SHIPPED, "cnn_faint.onnx"),
          "linear": os.path.join(SHIPPED, "linear.npz")}
CONFIG_RATE_HZ = 2000.0     # camera.rate_hz of configs/magaox.yaml
CONFIG_WIND_MPS = 18.0      # camera.sim.wind_mps
HUNG_S = 120.0
SETTLED_S = 5.0             # Strehl polls this long after a command are not "settled"
RECOVERED_WITHIN = 0.05
DROP_KEYS = ("reconstructor_missed", "controller_missed", "camera_skipped",
             "lockstep_timeouts")


def cycle(files: dict) -> list:
    """The operator's round of commands (rtcctl arguments; LOOP: open, 3 s, close)."""
    return [("gain", "0.3"), ("status",), ("swap-reconstructor", MODELS["cnn_faint"]),
            ("gain", "0.5"), ("modal-gains", "--blocks", "0:100=1,100:=0.6"), ("RECORD",),
            ("swap-reconstructor", MODELS["cnn"]), ("tt-gain", "0.25"), ("gain", "0.4"),
            ("LOOP",), ("modal-gains", files["ramp"]), ("leak", "0.02"), ("status",),
            ("swap-reconstructor", MODELS["linear"]), ("swap-reconstructor", MODELS["cnn"]),
            ("modal-gains", files["ones"]), ("tt-gain", "0.2"), ("leak", "0.01"),
            ("RECORD",), ("status",)]


# ------------------------------------------------------------------ /proc
def proc_sample(pid: int) -> dict | None:
    """RSS and RssAnon (kB), threads, open fds and memory mappings of ``pid``."""
    d = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "RssAnon", "Threads"):
                    d[key] = int(value.split()[0])
        d["fds"] = len(os.listdir(f"/proc/{pid}/fd"))
        with open(f"/proc/{pid}/maps") as f:
            d["maps"] = sum(1 for _ in f)
    except (OSError, ValueError, IndexError):
        return None
    return d if len(d) == 5 else None


def zombie_children(parent: int) -> list:
    """PIDs of ``parent``'s children that have exited and were not reaped."""
    out = []
    for p in os.listdir("/proc"):
        if not p.isdigit():
            continue
        try:
            with open(f"/proc/{p}/stat") as f:
                s = f.read()
            state, ppid = s[s.rindex(")") + 2:].split()[:2]
        except (OSError, ValueError):
            continue
        if int(ppid) == parent and state == "Z":
            out.append(int(p))
    return out


# ------------------------------------------------------------------ analysis
def slope_per_hour(t_s: list, values: list) -> float | None:
    """Least-squares slope of ``values`` against time, per hour; None under 3 points."""
    if len(t_s) < 3:
        return None
    t = np.asarray(t_s, float) / 3600.0
    return float(np.polyfit(t - t.mean(), np.asarray(values, float), 1)[0])


def memory_report(samples: list, warmup_s: float) -> dict:
    """Per process, per PID: first and last sample, slopes (MB/h) after the warm-up and
    over the last half of those samples."""
    out = {}
    for name in dict.fromkeys(n for s in samples for n in s["procs"]):
        runs = []
        for s in samples:
            d = s["procs"].get(name)
            if d is None:
                continue
            if not runs or runs[-1]["pid"] != d["pid"]:
                runs.append({"pid": d["pid"], "rows": []})
            runs[-1]["rows"].append((s["t"], d))
        out[name] = []
        for r in runs:
            rows = r["rows"]
            used = [x for x in rows if x[0] - rows[0][0] >= warmup_s]
            used = used if len(used) >= 3 else rows
            half = used[len(used) // 2:]

            def slope(part, key="VmRSS"):
                v = slope_per_hour([x[0] for x in part], [x[1][key] / 1024 for x in part])
                return None if v is None else round(v, 2)
            a, b = rows[0][1], rows[-1][1]
            out[name].append({
                "pid": r["pid"], "minutes": [round(rows[0][0] / 60, 1), round(rows[-1][0] / 60, 1)],
                "rss_mb": [round(a["VmRSS"] / 1024, 1), round(b["VmRSS"] / 1024, 1)],
                "rss_anon_mb": [round(a["RssAnon"] / 1024, 1), round(b["RssAnon"] / 1024, 1)],
                "slope_mb_per_h": slope(used), "slope_mb_per_h_last_half": slope(half),
                "anon_slope_mb_per_h": slope(used, "RssAnon"),
                "fds": [a["fds"], b["fds"]], "threads": [a["Threads"], b["Threads"]],
                "maps": [a["maps"], b["maps"]]})
    return out


def counters(poll: dict) -> np.ndarray:
    """The drop counters of one status poll, in DROP_KEYS order."""
    d = poll.get("dropped") or {}
    return np.array([d.get("reconstructor") or 0, d.get("controller") or 0,
                     d.get("camera_skipped") or 0, poll.get("lockstep_timeouts") or 0], float)


def command_kind(argv: list) -> str:
    if argv[0] == "swap-reconstructor":
        return "swap " + os.path.basename(argv[1])
    if argv[0] in ("loop", "restart"):
        return f"{argv[0]} {argv[1]}"
    return argv[0]


def drops_report(polls: list, actions: list, after_s: float = 3.0) -> dict:
    """Per command kind, the counters' change from the last poll before each command to
    the first poll ``after_s`` after its reply. A window in which a counter went down
    (a restart or reset-stats began it again) is left out of the sums and counted in
    ``windows_reset``."""
    out = {}
    for a in actions:
        before = [p for p in polls if p["t"] < a["t0"]]
        after = [p for p in polls if p["t"] >= a["t1"] + after_s]
        if not before or not after:
            continue
        diff = counters(after[0]) - counters(before[-1])
        e = out.setdefault(command_kind(a["argv"]), {"windows": 0, "windows_reset": 0,
                                                      **{k: 0 for k in DROP_KEYS},
                                                      "windows_with_drops": 0})
        if (diff < 0).any():
            e["windows_reset"] += 1
            continue
        e["windows"] += 1
        for k, v in zip(DROP_KEYS, diff):
            e[k] += int(v)
        e["windows_with_drops"] += int(diff[:3].sum() > 0)
    return out


def strehl_report(polls: list, actions: list) -> dict:
    """Closed-loop Strehl per model (polls SETTLED_S or more after any command), and the
    time back to the CNN's settled median after the events that return to it."""
    starts = np.array([a["t0"] for a in actions]) if actions else np.zeros(0)
    ends = np.array([a["t1"] for a in actions]) if actions else np.zeros(0)
    settled = collections.defaultdict(list)
    for p in polls:
        if p.get("loop") != "closed" or p.get("strehl") is None:
            continue
        busy = ((starts <= p["t"]) & (p["t"] < ends + SETTLED_S)).any()
        if not busy:
            settled[os.path.basename(p.get("model") or "?")].append(p["strehl"])
    per_model = {m: {"median": round(float(np.median(v)), 3),
                     "p5": round(float(np.percentile(v, 5)), 3), "polls": len(v)}
                 for m, v in settled.items()}
    ref = per_model.get("cnn.onnx", {}).get("median")
    events = collections.defaultdict(list)
    for i, a in enumerate(actions):
        kind = command_kind(a["argv"])
        if kind not in ("swap cnn.onnx", "loop close") and not kind.startswith("restart"):
            continue
        if a["rc"] != 0 or ref is None:
            continue
        # the events to time are those that end on the CNN with the loop closed
        back = None
        for p in polls:
            if p["t"] <= a["t1"] or p["t"] > a["t1"] + 60:
                continue
            if p.get("loop") == "closed" and os.path.basename(p.get("model") or "") == \
                    "cnn.onnx" and p.get("strehl") is not None and \
                    p["strehl"] >= ref - RECOVERED_WITHIN:
                back = p["t"] - a["t1"]
                break
        events[kind].append(back)
    recovery = {}
    for kind, backs in events.items():
        got = [b for b in backs if b is not None]
        recovery[kind] = {"n": len(backs), "recovered": len(got),
                          "seconds_median": round(float(np.median(got)), 1) if got else None,
                          "seconds_max": round(float(max(got)), 1) if got else None}
    return {"settled_by_model": per_model, "recovery": recovery,
            "recovered_within": RECOVERED_WITHIN}


def latency_report(polls: list) -> dict:
    """Per model, medians over its runs (the timing rings restart at each swap) of the
    last poll of each run."""
    runs, last = [], None
    for p in polls:
        if last is not None and (p.get("model") != last.get("model")
                                 or p.get("swaps") != last.get("swaps")):
            runs.append(last)
        last = p
    if last is not None:
        runs.append(last)
    out = collections.defaultdict(lambda: collections.defaultdict(list))
    for p in runs:
        if not p.get("model"):          # a reconstructor restarting reports none
            continue
        m = os.path.basename(p["model"])
        for key in ("compute_us", "latency_us"):
            v = p.get(key)
            if v and v[0] >= 50:         # n, p50, p99
                out[m][key + "_p50"].append(v[1])
                out[m][key + "_p99"].append(v[2])
    return {m: {k: round(float(np.median(v)), 0) for k, v in d.items()} | {"runs": len(
        d.get("compute_us_p50", []))} for m, d in out.items()}


def log_report(path: str) -> dict:
    """rtcd's WARNING/ERROR/Traceback lines, counted by their text with numbers as N;
    the refused commands' lines (rtcd logs each refusal: the run's bad-file swaps
    among them) apart, as ``refused_command_lines``."""
    kinds = collections.Counter()
    first = {}
    refused = 0
    with open(path, errors="replace") as f:
        for line in f:
            if not re.search(r" (WARNING|ERROR|CRITICAL) |Traceback", line):
                continue
            if re.search(r" WARNING .*command \S+ refused \(", line):
                refused += 1
                continue
            text = line.strip().split(" ", 2)[-1]
            key = re.sub(r"\d+(\.\d+)?", "N", text)[:200]
            kinds[key] += 1
            first.setdefault(key, text[:300])
    return {"warning_or_error_lines": sum(kinds.values()), "refused_command_lines": refused,
            "kinds": [{"count": n, "first": first[k]} for k, n in kinds.most_common()]}


# ------------------------------------------------------------------ the run
def compact(st: dict, t: float) -> dict:
    procs = st.get("processes") or {}
    rec, ctl, cam = (procs.get(n) or {} for n in ("reconstructor", "controller", "camera"))
    drv = cam.get("driver") if isinstance(cam.get("driver"), dict) else {}
    strehl = drv.get("strehl") or {}

    def ring(p, key):
        v = p.get(key)
        return [v["n"], round(v["p50"], 1), round(v["p99"], 1)] if isinstance(v, dict) \
            and v.get("n") else None
    return {"t": round(t, 2), "loop": st.get("loop"), "model": st.get("reconstructor"),
            "rate": st.get("frame_rate_hz"), "dropped": st.get("dropped"),
            "lockstep_timeouts": drv.get("lockstep_timeouts"), "strehl": strehl.get("measured"),
            "camera_frames": drv.get("frames"), "swaps": rec.get("swaps"),
            "compute_us": ring(rec, "compute_us"), "latency_us": ring(ctl, "latency_us"),
            "settings": [st.get("gain"), st.get("leak"), st.get("tt_gain"),
                         ctl.get("modal_gains_mean")],
            "pids": {n: p.get("pid") for n, p in procs.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=25.0)
    ap.add_argument("--every-s", type=float, default=6.0, help="seconds between commands")
    ap.add_argument("--sample-s", type=float, default=60.0,
                    help="seconds between the /proc samples")
    ap.add_argument("--warmup-s", type=float, default=120.0,
                    help="a process's samples before this are left out of its slopes")
    ap.add_argument("--settle-s", type=float, default=40.0,
                    help="closed loop before the first command, s")
    ap.add_argument("--free-run-hz", type=float, default=None,
                    help="free-running camera at this rate (default: lockstep)")
    ap.add_argument("--restarts", default="reconstructor,controller",
                    help="processes restarted once each, comma-separated ('' for none)")
    args = ap.parse_args(argv)
    if not os.path.exists(os.path.join(ROOT, "build", "sim", "calibration.json")):
        print("operator_soak: no build/sim calibration: run `make calibrate-sim` first",
              file=sys.stderr)
        return 2
    work = _daemon.scratch_dir("rtcd-opsoak-")
    shm, run = os.path.join(work, "shm"), os.path.join(work, "run")
    os.makedirs(shm)
    os.makedirs(run, mode=0o700)
    env = dict(os.environ, MILK_SHM_DIR=shm, PYTHONPATH=ROOT)
    env.pop("RTCD_INSTANCE", None)
    sets = [f"stream_dir={shm}", f"runtime_dir={run}"]
    if args.free_run_hz:
        scale = args.free_run_hz / CONFIG_RATE_HZ
        sets += ["camera.sim.lockstep=false", f"camera.rate_hz={args.free_run_hz:g}",
                 f"camera.sim.wind_mps={CONFIG_WIND_MPS * scale:.6g}",
                 # photons per frame as at 2000 Hz: magnitude up by 2.5 log10(2000 / R)
                 f"camera.sim.magnitude={-2.5 * math.log10(scale):.4f}"]
    start_args = ["--config", os.path.join(ROOT, "configs", "magaox.yaml"), "--simulate"]
    for s in sets:
        start_args += ["--set", s]
    log_path = os.path.join(work, "rtcd.log")
    files = {"ones": os.path.join(work, "ones.npy"), "ramp": os.path.join(work, "ramp.npy"),
             "bad": os.path.join(work, "random_bytes.onnx"),
             "truncated": os.path.join(work, "truncated.onnx")}
    with open(files["bad"], "wb") as f:
        f.write(np.random.default_rng(0).bytes(4096))
    with open(MODELS["cnn"], "rb") as f:
        data = f.read()
    with open(files["truncated"], "wb") as f:
        f.write(data[:len(data) // 2])
    polls, samples, actions = [], [], []
    stop = threading.Event()
    try:
        t_start = time.monotonic()
        proc, client, log = _daemon.start(start_args, env, "rtcd", run, log_path,
                                          timeout_s=300)
        start_s = time.monotonic() - t_start
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    try:
        st0 = client.call("status")
        n_modes = st0["processes"]["controller"].get("n_modes") or 1000
        np.save(files["ones"], np.ones(n_modes, np.float32))
        np.save(files["ramp"], np.linspace(1.0, 0.5, n_modes).astype(np.float32))
        T0 = time.monotonic()
        latest = {"st": st0}

        def watch():
            next_sample = 0.0
            while not stop.is_set():
                t = time.monotonic() - T0
                try:
                    latest["st"] = client.call("status", timeout_s=5)
                    polls.append(compact(latest["st"], t))
                except Exception as exc:  # noqa: BLE001 - a status that hangs is a finding
                    polls.append({"t": round(t, 2), "poll_error": repr(exc)[:200]})
                if t >= next_sample:
                    row = {"t": round(t, 1), "procs": {}}
                    pids = {"daemon": proc.pid, **{n: p.get("pid") for n, p in
                                                   latest["st"]["processes"].items()}}
                    for name, pid in pids.items():
                        d = proc_sample(pid) if pid else None
                        if d is not None:
                            row["procs"][name] = {"pid": pid, **d}
                    row["zombies"] = zombie_children(proc.pid)
                    row["shm_files"] = len(os.listdir(shm))
                    row["runtime_files"] = len(os.listdir(run))
                    samples.append(row)
                    next_sample = t + args.sample_s
                stop.wait(max(0.0, 1.0 - (time.monotonic() - T0 - t)))

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        rtcctl = [sys.executable, "-m", "rtc.cli.rtcctl", "--runtime-dir", run]

        def command(*a, expect=0):
            t0 = time.monotonic() - T0
            try:
                r = subprocess.run(rtcctl + list(a), capture_output=True, text=True,
                                   timeout=HUNG_S, env=env, cwd=work)
                rc, err = r.returncode, r.stderr.strip()
                out = r.stdout
            except subprocess.TimeoutExpired:
                rc, err, out = "hung", "", ""
            row = {"t0": round(t0, 2), "t1": round(time.monotonic() - T0, 2),
                   "argv": [os.path.basename(x) if x.startswith(work) else x for x in a],
                   "rc": rc, "expected": expect, "stderr": err[:400]}
            actions.append(row)
            return row, out

        command("loop", "close")
        time.sleep(args.settle_s)
        rounds = cycle(files)
        end = T0 + args.minutes * 60
        span = end - T0
        restarts = [n for n in args.restarts.split(",") if n]
        once = [(span * (k + 1) / (len(restarts) + 1), ("RESTART", n))
                for k, n in enumerate(restarts)]
        once += [(span * 0.25, ("BAD", files["bad"])), (span * 0.55, ("BAD", files["truncated"])),
                 (span * 0.45, ("reset-stats",))]
        once.sort()
        restart_checks, bad_checks = [], []
        i = n_rec = 0
        while time.monotonic() < end - 5:
            due = time.monotonic() + args.every_s
            if once and time.monotonic() - T0 >= once[0][0]:
                act = once.pop(0)[1]
            else:
                act = rounds[i % len(rounds)]
                i += 1
            if act[0] == "RESTART":
                before = polls[-1] if polls else {}
                row, out = command("restart", act[1])
                time.sleep(2)
                command("loop", "close")
                time.sleep(3)
                after = polls[-1] if polls else {}
                restart_checks.append({
                    "name": act[1], "rc": row["rc"], "reply_s": round(row["t1"] - row["t0"], 2),
                    "ready_s": float(m.group(1)) if (m := re.search(r"ready_s=([\d.]+)", out))
                    else None,
                    "settings_kept": before.get("settings") == after.get("settings"),
                    "model_kept": before.get("model") == after.get("model"),
                    "loop_closed_after": after.get("loop") == "closed"})
            elif act[0] == "BAD":
                before = polls[-1] if polls else {}
                row, _ = command("swap-reconstructor", act[1], expect=3)
                time.sleep(2)
                after = polls[-1] if polls else {}
                bad_checks.append({
                    "file": os.path.basename(act[1]), "rc": row["rc"],
                    "refusal": row["stderr"][:300],
                    "loop_unharmed": after.get("loop") == before.get("loop") == "closed"
                    and after.get("model") == before.get("model")
                    and (after.get("camera_frames") or 0) > (before.get("camera_frames") or 0)})
            elif act[0] == "LOOP":
                command("loop", "open")
                time.sleep(3)
                command("loop", "close")
            elif act[0] == "RECORD":
                n_rec += 1
                out_file = os.path.join(work, f"record{n_rec}.fits")
                command("record", "300", "--out", out_file)
                if os.path.exists(out_file):
                    os.unlink(out_file)
            else:
                command(*act)
            time.sleep(max(0.0, due - time.monotonic()))
        stop.set()
        watcher.join(10)
        stop_row, _ = command("stop")
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            pass
        _daemon.stop(proc, client, log)
        time.sleep(0.5)
        seen = {pid for p in polls for pid in (p.get("pids") or {}).values() if pid}
        after_stop = {"rtcd_exit_code": proc.returncode,
                      "processes_left": sorted(p for p in seen if os.path.exists(f"/proc/{p}")),
                      "stream_files_left": sorted(os.listdir(shm)),
                      "runtime_files_left": sorted(os.listdir(run))}
        good = [p for p in polls if "poll_error" not in p]
        by_cmd = collections.defaultdict(list)
        for a in actions:
            by_cmd[command_kind(a["argv"])].append(a)
        commands = {k: {"n": len(v),
                        "seconds_median": round(float(np.median([a["t1"] - a["t0"]
                                                                 for a in v])), 2),
                        "seconds_max": round(max(a["t1"] - a["t0"] for a in v), 2),
                        "unexpected_rc": sum(a["rc"] != a["expected"] for a in v),
                        "hung": sum(a["rc"] == "hung" for a in v),
                        "stderr_on_success": sum(bool(a["stderr"]) and a["rc"] == 0 for a in v)}
                    for k, v in sorted(by_cmd.items())}
        rates = [p["rate"] for p in good if p.get("rate")]
        result = {
            "minutes": args.minutes, "every_s": args.every_s,
            "camera": (f"free-run {args.free_run_hz:g} Hz" if args.free_run_hz else "lockstep"),
            "sets": sets[2:], "start_s": round(start_s, 1),
            "camera_frames": (good[-1].get("camera_frames") if good else None),
            "frame_rate_hz": ({"median": round(float(np.median(rates)), 1),
                               "p5": round(float(np.percentile(rates, 5)), 1),
                               "p95": round(float(np.percentile(rates, 95)), 1)}
                              if rates else None),
            "status_polls": len(polls), "status_poll_failures": len(polls) - len(good),
            "processes": memory_report(samples, args.warmup_s),
            "commands": commands,
            "failures": [a for a in actions if a["rc"] != a["expected"]],
            "restarts": restart_checks, "bad_files": bad_checks,
            "drops": drops_report(good, actions),
            "strehl": strehl_report(good, actions),
            "latency_us": latency_report(good),
            "leftovers": {"stream_files": [s["shm_files"] for s in samples[:1] + samples[-1:]],
                          "stream_files_max": max((s["shm_files"] for s in samples), default=None),
                          "runtime_files": [s["runtime_files"] for s in samples[:1] + samples[-1:]],
                          "zombies_seen": sorted({z for s in samples for z in s["zombies"]}),
                          **after_stop},
            "log": log_report(log_path)}
    finally:
        stop.set()
        _daemon.stop(proc, client, log)     # at once when it has stopped already
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
