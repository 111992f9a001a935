"""Frames dropped by a live reconstructor swap, and by rtcctl commands, against quiet windows.

Starts rtcd on a replay camera (the MagAO-X pupils in a 120x120 frame, 1000
modes, as ``loop_latency.py``), closes the loop and then runs a sequence of
equal windows, in turn:

- ``quiet``: nothing is asked of the daemon (the baseline: this machine drops
  a few frames without any command);
- ``swap``: one ``swap-reconstructor`` in the middle of the window, to the
  other file of a pair of the same kind, so the loop runs the same kind of
  model in every window: two 1000-mode linear models (``--rate``, 500 Hz by
  default) or two CNNs of the shipped network's size
  (``models/shipped/cnn.onnx`` stamped with this loop's modes; ``--cnn-rate``,
  250 Hz by default, as its 1.3-1.9 ms a frame here leaves no room at 500);
- ``rtcctl``: one ``rtcctl gain`` run as its own process (the Python start,
  imports and request of a user's command), in the middle of the window.

A window's dropped frames are the reconstructor's and controller's missed
counts over it. Prints one JSON object per pair: per kind the windows'
dropped frames (each window's, median, mean, max) and each process's total
over them (``dropped_by_process``), the swaps' reply times and warm-up
figures, and the camera rate.

    python benchmarks/swap_drops.py [--pairs linear cnn] [--windows 8] [--window-s 2]
    python benchmarks/swap_drops.py --pin --rt-priority 50   # as pinned on an instrument
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import _daemon  # noqa: E402

KINDS = ("quiet", "swap", "rtcctl")


def make_models(workdir: str, n_modes: int) -> dict:
    """The replay cube, m2c, two linear models and two CNNs of the shipped network for them."""
    from models.stamp import stamp_onnx
    from rtc.demo import make_assets
    adir = os.path.join(workdir, "assets")
    assets = make_assets(adir, n_modes=n_modes, n_frames=100, seed=0, fit_model=False)
    cnn = os.path.join(adir, "cnn.onnx")
    stamp_onnx(os.path.join(ROOT, "models", "shipped", "cnn.onnx"), cnn, assets["model"],
               m2c=np.load(assets["m2c"]),   # the demo's synthetic frames: timing, not optics
               allow_large_flat_output=True, allow_gain_mismatch=True)
    assets["pairs"] = {"linear": [assets["model"], os.path.join(adir, "linear_b.npz")],
                       "cnn": [cnn, os.path.join(adir, "cnn_b.onnx")]}
    for a, b in assets["pairs"].values():
        shutil.copyfile(a, b)
    return assets


LOOP = ("reconstructor", "controller")


def missed(status: dict) -> np.ndarray:
    """The reconstructor's and the controller's missed frames so far."""
    procs = status["processes"]
    return np.array([int(procs[p]["missed"] or 0) for p in LOOP])


def run_pair(workdir: str, assets: dict, kind_of_model: str, rate: float, args) -> dict:
    first, second = assets["pairs"][kind_of_model]
    shm = os.path.join(workdir, f"shm_{kind_of_model}")
    run = os.path.join(workdir, f"run_{kind_of_model}")
    os.makedirs(shm)
    os.makedirs(run)
    instance = f"swapbench{kind_of_model}"
    cfg = {
        "instance": instance, "stream_dir": shm, "runtime_dir": run,
        "camera": {"driver": "replay", "rate_hz": rate, "replay": {"file": assets["cube"]}},
        "reconstructor": {"model": first, "process": {"threads": 1},
                          "precision": args.precision if kind_of_model == "linear" else "float32"},
        "controller": {"m2c": assets["m2c"], "gain": 0.01, "precision": args.precision},
        "supervision": {"heartbeat_s": 0.5},
    }
    if args.pin:
        _daemon.pin_reconstructor(cfg, args.rt_priority)
    path = os.path.join(workdir, f"{instance}.yaml")
    with open(path, "w") as f:
        yaml.safe_dump(cfg, f)
    env = dict(os.environ, MILK_SHM_DIR=shm)
    proc, client, log = _daemon.start(["--config", path], env, instance, run,
                                      os.path.join(workdir, f"{instance}.log"), timeout_s=60)
    try:
        client.call("loop", state="close")
        time.sleep(2.0)                                    # warm up
        rtcctl = [sys.executable, "-m", "rtc.cli.rtcctl", "--instance", instance,
                  "--runtime-dir", run]
        drops = {k: [] for k in KINDS}
        by_process = {k: np.zeros(len(LOOP), int) for k in KINDS}
        swaps, rtcctl_s = [], []
        st0 = client.call("status")
        cam0 = st0["processes"]["camera"]["frames"]
        scheduler = st0["processes"]["reconstructor"]["realtime"].get("scheduler")
        t_start = time.monotonic()
        for _ in range(args.windows):
            for kind in KINDS:
                before = missed(client.call("status"))
                time.sleep(args.window_s / 2)
                if kind == "swap":
                    target = (second, first)[len(swaps) % 2]
                    t = time.monotonic()
                    r = client.call("swap", timeout_s=90, path=target, load_timeout_s=60.0)
                    swaps.append({"reply_s": round(time.monotonic() - t, 3),
                                  "warmup_ms_per_frame": round(r["warmup_ms_per_frame"], 3)})
                elif kind == "rtcctl":
                    t = time.monotonic()
                    subprocess.run(rtcctl + ["gain", "0.01"], env=env, check=True,
                                   stdout=subprocess.DEVNULL)
                    rtcctl_s.append(round(time.monotonic() - t, 3))
                time.sleep(args.window_s / 2)
                window = missed(client.call("status")) - before
                drops[kind].append(int(window.sum()))
                by_process[kind] += window
        st = client.call("status")
        measured = (st["processes"]["camera"]["frames"] - cam0) / (time.monotonic() - t_start)
    finally:
        _daemon.stop(proc, client, log)

    def summary(v):
        return {"windows": v, "median": float(np.median(v)), "mean": round(float(np.mean(v)), 2),
                "max": int(np.max(v))}
    return {"models": kind_of_model, "rate_hz": rate, "measured_rate_hz": round(measured, 1),
            "pinned": args.pin, "reconstructor_scheduler": scheduler,
            "window_s": args.window_s, "precision": args.precision,
            "dropped": {k: summary(v) for k, v in drops.items()},
            "dropped_by_process": {k: dict(zip(LOOP, map(int, v))) for k, v in by_process.items()},
            "swap_reply_s": [w["reply_s"] for w in swaps],
            "swap_warmup_ms_per_frame": [w["warmup_ms_per_frame"] for w in swaps],
            "rtcctl_s": rtcctl_s}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", nargs="+", default=["linear", "cnn"], choices=("linear", "cnn"))
    ap.add_argument("--rate", type=float, default=500.0, help="camera frames/s, linear pair")
    ap.add_argument("--cnn-rate", type=float, default=250.0, help="camera frames/s, CNN pair")
    ap.add_argument("--windows", type=int, default=8, help="windows of each kind")
    ap.add_argument("--window-s", type=float, default=2.0, help="length of a window, s")
    ap.add_argument("--precision", default="int8", choices=("float32", "int8"),
                    help="the linear models' and controller's MVM precision")
    ap.add_argument("--modes", type=int, default=1000)
    ap.add_argument("--pin", action="store_true",
                    help="the reconstructor alone on CPU 1, the other processes on CPU 0")
    ap.add_argument("--rt-priority", type=int, default=0,
                    help="with --pin: the reconstructor's SCHED_FIFO priority (needs root or "
                         "RLIMIT_RTPRIO; 0: none)")
    args = ap.parse_args(argv)
    workdir = _daemon.scratch_dir("rtcd-swapbench-")
    try:
        assets = make_models(workdir, args.modes)
        for pair in args.pairs:
            rate = args.rate if pair == "linear" else args.cnn_rate
            print(json.dumps(run_pair(workdir, assets, pair, rate, args)), flush=True)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
