"""Loop latency of the running daemon: camera frame written -> DM command written.

Starts rtcd on a replay camera with a 1000-mode linear reconstructor over the
MagAO-X pupils (four 56 px annular pupils in a 120x120 frame, ~9,000 valid
pixels; a random matrix: only the timing matters), closes the loop, clears
the statistics, runs for ``--seconds`` at each rate, and reads the per-frame
timings the processes keep:

- latency: CLOCK_REALTIME at the tweeter command write minus the camera
  frame's acquisition time (the replay driver stamps it just before writing
  ``camwfs``);
- compute: the reconstruction itself (model.apply: the MVM);
- projection: the controller's modal-to-actuator MVM (1000 x 2500), in the same
  precision as the reconstruction MVM;
- overhead: latency minus those two matrix products (stream hops, frame copy,
  preprocessing, integrator, writes).

Runs the float32 MVM (the baseline) and the int8 one in the same invocation.
Prints one JSON object per rate and precision:
``{"rate_hz", "frames", "dropped", "latency_us": {"p50","p99","max"}, "compute_us": {...},
"overhead_us": {...}}``.

    python benchmarks/loop_latency.py [--rates 500 1000] [--seconds 60] [--modes 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import _daemon  # noqa: E402


def _pick(summary: dict) -> dict:
    return {k: round(summary[k], 1) for k in ("p50", "p99", "max") if k in summary}


def run_rate(workdir: str, assets: dict, rate: float, seconds: float, threads: int,
             spin_us: float, precision: str, pin: bool = False) -> dict:
    tag = f"{int(rate)}{precision}"
    shm = os.path.join(workdir, f"shm{tag}")
    run = os.path.join(workdir, f"run{tag}")
    os.makedirs(shm)
    os.makedirs(run)
    cfg = {
        "instance": "bench",
        "stream_dir": shm,
        "runtime_dir": run,
        "camera": {"driver": "replay", "rate_hz": rate, "replay": {"file": assets["cube"]}},
        "reconstructor": {"model": assets["model"], "precision": precision,
                          "process": {"threads": threads, "spin_us": spin_us}},
        "controller": {"m2c": assets["m2c"], "gain": 0.01, "precision": precision,
                       "process": {"spin_us": spin_us}},
        "supervision": {"heartbeat_s": 0.5},
    }
    if pin:
        _daemon.pin_reconstructor(cfg)
    path = os.path.join(workdir, f"bench{tag}.yaml")
    with open(path, "w") as f:
        yaml.safe_dump(cfg, f)
    env = dict(os.environ, MILK_SHM_DIR=shm)
    proc, client, log = _daemon.start(["--config", path], env, "bench", run,
                                      os.path.join(workdir, f"rtcd{tag}.log"), timeout_s=60)
    try:
        client.call("loop", state="close")
        time.sleep(2.0)                       # warm up
        client.call("reset_stats")
        time.sleep(0.5)
        st0 = client.call("status")
        cam0 = st0["processes"]["camera"]["frames"]
        time.sleep(seconds)
        st = client.call("status")
    finally:
        _daemon.stop(proc, client, log)
    procs = st["processes"]
    ctl, rec, cam = procs["controller"], procs["reconstructor"], procs["camera"]
    frames = cam["frames"] - cam0
    dropped = int(rec["missed"] or 0) + int(ctl["missed"] or 0)
    return {"rate_hz": rate, "frames": frames, "dropped": dropped,
            "dropped_by": {"reconstructor": rec["missed"], "controller": ctl["missed"],
                           "camera_late": cam["driver"].get("late")},
            "seconds": seconds,
            "latency_us": _pick(ctl["latency_us"]), "compute_us": _pick(rec["compute_us"]),
            "projection_us": _pick(ctl["projection_us"]),
            "overhead_us": _pick(ctl["overhead_us"]),
            "reconstructor_process_us": _pick(rec["process_us"]),
            "controller_process_us": _pick(ctl["controller_us"]),
            "n_modes": rec["n_modes"], "precision": precision, "pinned": pin,
            "reconstructor_threads": threads, "spin_us": spin_us}


def in_process(assets: dict, precision: str, n: int = 2000) -> dict:
    """Per-frame work of the reconstructor and controller in one process, no stream hops:
    the floor the loop's overhead would reach on cores of its own."""
    import numpy as np

    from models.onnx_backend import load_reconstructor
    from models.preprocess import Preprocessor, pupil_fluxes
    from rtc.control import integrate, project
    model = load_reconstructor(assets["model"], precision=precision)
    cube = np.load(assets["cube"])
    m2c = np.load(assets["m2c"]).astype(np.float32)
    pre = Preprocessor(model.preprocess_params, cube.shape[1:])
    img = np.empty((4, 64, 64), np.float32)
    y = np.empty(model.n_modes, np.float32)
    c = np.zeros_like(y)
    sc = np.empty_like(y)
    gy = np.full_like(y, 0.01)
    cmd = np.empty(m2c.shape[1], np.float32)
    fl = np.empty(4, np.float32)
    t = {"preprocess": [], "mvm": [], "integrate": [], "projection": []}
    for k in range(n):
        frame = cube[k % len(cube)]
        t0 = time.perf_counter()
        pre(frame, out=img)
        pupil_fluxes(img, out=fl)
        t1 = time.perf_counter()
        model.apply(img, out=y)
        t2 = time.perf_counter()
        integrate(c, y, gy, 0.99, 2000.0, sc)
        t3 = time.perf_counter()
        project(c, m2c, cmd)
        t4 = time.perf_counter()
        for key, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            t[key].append(dt * 1e6)
    return {k: round(float(np.median(v)), 1) for k, v in t.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--modes", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=1, help="reconstructor BLAS threads")
    ap.add_argument("--precision", nargs="+", default=["float32", "int8"],
                    choices=("float32", "int8"), help="linear MVM precisions to run")
    ap.add_argument("--pin", action="store_true",
                    help="reconstructor on CPU 1, the other processes on CPU 0")
    ap.add_argument("--spin-us", type=float, default=0.0,
                    help="processes poll their input this long before blocking")
    args = ap.parse_args(argv)
    workdir = _daemon.scratch_dir("rtcd-loopbench-")
    try:
        from rtc.demo import make_assets
        assets = make_assets(os.path.join(workdir, "assets"), n_modes=args.modes, n_frames=100,
                             seed=0, fit_model=False)
        for precision in args.precision:
            print(json.dumps({"in_process_median_us": in_process(assets, precision),
                              "precision": precision, "n_modes": args.modes}), flush=True)
            for rate in args.rates:
                print(json.dumps(run_rate(workdir, assets, rate, args.seconds, args.threads,
                                          args.spin_us, precision, args.pin)), flush=True)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    main()
