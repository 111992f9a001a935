"""Closed-loop frames per second of rtcd on the simulated bench, in lockstep.

Runs ``rtcd start --config configs/magaox.yaml --simulate`` (the simulated
MagAO-X: lab turbulence, 1000-mode linear reconstructor, tip-tilt loop), closes
the loop, and counts camera frames over ``--seconds`` of wall time. In
lockstep every frame is a full round trip: bench step, reconstructor,
controller, both DM combiners. Component times are the medians the processes
report (bench step and the camera's wait for the loop, reconstruction MVM,
controller work, DM combination), and ``cpu_fraction`` the share of a core each
process used over the run; ``bench_components_ms`` is the bench's own
split (``drivers.bench.bench.time_components``) measured in this process
before the run.

Needs the simulated twin's calibration in build/sim (``make calibrate-sim``;
the script runs it when missing). Prints one JSON object
``{"frames_per_s": .., "components_ms": {...}, ...}``.

    python benchmarks/bench_throughput.py [--seconds 20]
    python benchmarks/bench_throughput.py --components-only --pupil-pixels 60 120 240

``--components-only`` skips the daemon and prints the bench's own split for
each pupil sampling (``BenchConfig.pupil_pixels``):
``{"bench_components_ms": {"<pixels>": {...}}}``; with ``--wfs-bandwidths``
for each sampling and WFS band (``BenchConfig.wfs_bandwidth``, 5
wavelengths), keyed ``"<pixels>px_band<bandwidth>"``.

    python benchmarks/bench_throughput.py --components-only --pupil-pixels 120 \
        --wfs-bandwidths 0 0.4
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "benchmarks")]      # the repository; _daemon, _machine

import _daemon  # noqa: E402
import _machine  # noqa: E402

CONFIG = os.path.join(ROOT, "configs", "magaox.yaml")


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process so far, from /proc (None when gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--components-only", action="store_true",
                    help="only time the bench's parts in this process, no daemon")
    ap.add_argument("--pupil-pixels", type=int, nargs="+", default=[60],
                    help="with --components-only: pupil samplings to time (60, 120, 240)")
    ap.add_argument("--wfs-bandwidths", type=float, nargs="+", default=[0.0],
                    help="with --components-only: WFS bands to time (BenchConfig.wfs_bandwidth, "
                         "5 wavelengths each; 0: monochromatic)")
    args = ap.parse_args(argv)
    if args.components_only:
        from drivers.bench.bench import BenchConfig, time_components
        parts = {}
        for n in args.pupil_pixels:
            for band in args.wfs_bandwidths:
                key = str(n) if args.wfs_bandwidths == [0.0] else f"{n}px_band{band:g}"
                parts[key] = time_components(100, BenchConfig(turbulence_mode="lab", pupil_pixels=n,
                                                              wfs_bandwidth=band))
        print(json.dumps({"bench_components_ms": parts, "machine": _machine.describe()}))
        return
    work = tempfile.mkdtemp(prefix="rtcd-throughput-",
                            dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
    env = dict(os.environ, MILK_SHM_DIR=os.path.join(work, "shm"),
               RTCD_RUNTIME_DIR=os.path.join(work, "run"))
    os.makedirs(env["MILK_SHM_DIR"])
    try:
        if not os.path.exists(os.path.join(ROOT, "build", "sim", "calibration.json")):
            subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", "calibrate", "--config", CONFIG,
                            "--simulate", "--out", os.path.join(ROOT, "build", "sim")],
                           env=env, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        from drivers.bench.bench import BenchConfig, time_components
        import yaml
        from drivers.simcam import bench_config_from
        with open(CONFIG) as f:
            camera = yaml.safe_load(f)["camera"]
        pixels = bench_config_from(camera.get("sim"), camera["rate_hz"]).pupil_pixels  # the daemon's
        bench_parts = time_components(200, BenchConfig(turbulence_mode="lab",
                                                       pupil_pixels=pixels))
        proc, client, log = _daemon.start(["--config", CONFIG, "--simulate"], env, "rtcd",
                                          env["RTCD_RUNTIME_DIR"],
                                          os.path.join(work, "rtcd.log"))
        try:
            client.call("loop", state="close")
            time.sleep(2.0)
            client.call("reset_stats")
            st0 = client.call("status")
            f0 = st0["processes"]["camera"]["frames"]
            pids = {n: q["pid"] for n, q in st0["processes"].items() if q.get("pid")}
            cpu0 = {n: cpu_seconds(pid) for n, pid in pids.items()}
            t0 = time.monotonic()
            time.sleep(args.seconds)
            st = client.call("status")
            dt = time.monotonic() - t0
            cpu1 = {n: cpu_seconds(pid) for n, pid in pids.items()}
        finally:
            _daemon.stop(proc, client, log)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    p = st["processes"]
    cam = p["camera"]["driver"]
    frames = p["camera"]["frames"] - f0

    def med(d, key):
        v = d.get(key) or {}
        return round(v["p50"] / 1e3, 3) if v.get("n") else None

    out = {
        "frames_per_s": round(frames / dt, 1),
        "frames": frames,
        "seconds": round(dt, 1),
        "components_ms": {
            "bench_step": round(cam["bench_step_ms_p50"], 3),
            "camera_wait_for_loop": round(cam["lockstep_wait_ms_p50"], 3),
            "reconstruction_mvm": med(p["reconstructor"], "compute_us"),
            "reconstructor_total": med(p["reconstructor"], "process_us"),
            "controller_total": med(p["controller"], "controller_us"),
            "tweeter_combine": med(p["tweeter"], "combine_us"),
            "woofer_combine": med(p["woofer"], "combine_us"),
        },
        "bench_components_ms": {k: round(v, 3) for k, v in bench_parts.items()
                                if k != "frames_per_s"},
        # share of one core each process used over the run
        "cpu_fraction": {n: round((cpu1[n] - cpu0[n]) / dt, 3) for n in pids
                         if cpu0[n] is not None and cpu1[n] is not None},
        "pupil_pixels": pixels,
        "loop": st["loop"], "lockstep_timeouts": cam["lockstep_timeouts"],
        "n_modes": p["reconstructor"].get("n_modes"),
    }
    out["machine"] = _machine.describe()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
