"""Memory and drops of a loop left running: does any process grow?

Starts rtcd on the replay camera (the MagAO-X pupils in a 120x120 frame, a
1000-mode linear reconstructor, as ``swap_drops.py``), closes the loop, and
every ``--every-s`` seconds for ``--minutes`` reads each process's resident
memory (``/proc/PID/statm``) and the loop's frame and miss counts from
``status``. Prints one JSON object: per process (and the daemon) the RSS at
the first sample after ``--warmup-s``, at the end, and the least-squares
slope in KB per minute over the samples after the warm-up, with the frames,
drops and restarts over the run, the slope of each half of the samples
after the warm-up (a leak keeps its slope; a process settling in loses it),
the slopes of its anonymous, file and shared-memory parts (RssAnon, RssFile,
RssShmem: only the first is a heap), and its open file descriptors and
memory mappings at both ends. A steady process has a slope within the
noise of the page accounting (a few KB/min either way); a leak of one small
object per frame at 500 Hz would show as hundreds.

    python benchmarks/soak.py [--minutes 10] [--rate 500] [--every-s 10] [--malloc-arenas N]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

import numpy as np
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import _daemon  # noqa: E402


def rss_parts_kb(pid: int) -> dict:
    """RssAnon (the heaps: a leak grows it), RssFile and RssShmem (pages of mapped files
    and of the tmpfs streams, which grow as they are first touched) of ``pid``."""
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("RssAnon:", "RssFile:", "RssShmem:")):
                    key, value = line.split(":", 1)
                    out[key] = int(value.split()[0])
    except (OSError, ValueError):
        pass
    return out


def fds_and_maps(pid: int) -> tuple[int, int] | None:
    """Open file descriptors and memory mappings of ``pid`` (a leak of either shows)."""
    try:
        return len(os.listdir(f"/proc/{pid}/fd")), sum(1 for _ in open(f"/proc/{pid}/maps"))
    except OSError:
        return None


def slope_kb_per_min(t_s: list, kb: list) -> float | None:
    """Least-squares slope of ``kb`` against time, in KB per minute."""
    if len(t_s) < 3:
        return None
    t = np.asarray(t_s, float) / 60.0
    return float(np.polyfit(t - t.mean(), np.asarray(kb, float), 1)[0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=500.0, help="camera frames/s")
    ap.add_argument("--every-s", type=float, default=10.0, help="seconds between samples")
    ap.add_argument("--warmup-s", type=float, default=30.0,
                    help="samples before this are not used for the slope")
    ap.add_argument("--precision", default="int8", choices=("float32", "int8"))
    ap.add_argument("--modes", type=int, default=1000)
    ap.add_argument("--malloc-arenas", type=int, default=None,
                    help="MALLOC_ARENA_MAX for rtcd and its processes (default: glibc's, "
                         "8 per core)")
    args = ap.parse_args(argv)
    from rtc.demo import make_assets
    work = _daemon.scratch_dir("rtcd-soak-")
    try:
        assets = make_assets(os.path.join(work, "assets"), n_modes=args.modes, n_frames=100,
                             seed=0, fit_model=False)
        shm, run = os.path.join(work, "shm"), os.path.join(work, "run")
        os.makedirs(shm)
        os.makedirs(run)
        cfg = {"instance": "soak", "stream_dir": shm, "runtime_dir": run,
               "camera": {"driver": "replay", "rate_hz": args.rate,
                          "replay": {"file": assets["cube"]}},
               "reconstructor": {"model": assets["model"], "process": {"threads": 1},
                                 "precision": args.precision},
               "controller": {"m2c": assets["m2c"], "gain": 0.01,
                              "precision": args.precision},
               "supervision": {"heartbeat_s": 0.5}}
        path = os.path.join(work, "soak.yaml")
        with open(path, "w") as f:
            yaml.safe_dump(cfg, f)
        env = dict(os.environ, MILK_SHM_DIR=shm)
        env.pop("MALLOC_ARENA_MAX", None)
        if args.malloc_arenas is not None:
            env["MALLOC_ARENA_MAX"] = str(args.malloc_arenas)
        proc, client, log = _daemon.start(["--config", path], env, "soak", run,
                                          os.path.join(work, "soak.log"), timeout_s=60)
        samples = {}
        try:
            client.call("loop", state="close")
            st0 = client.call("status")
            pids = {name: p["pid"] for name, p in st0["processes"].items()}
            pids["daemon"] = proc.pid
            t0 = time.monotonic()
            first = {name: (p.get("frames") or 0, p.get("missed") or 0, p.get("restarts") or 0)
                     for name, p in st0["processes"].items()}
            while True:
                now = time.monotonic() - t0
                for name, pid in pids.items():
                    counts, parts = fds_and_maps(pid), rss_parts_kb(pid)
                    if counts is not None and len(parts) == 3:   # RSS = the three parts
                        samples.setdefault(name, []).append(
                            (now, sum(parts.values()), *counts, parts["RssAnon"],
                             parts["RssFile"], parts["RssShmem"]))
                if now >= args.minutes * 60:
                    break
                time.sleep(min(args.every_s, max(0.0, args.minutes * 60 - now)))
            st = client.call("status")
        finally:
            _daemon.stop(proc, client, log)
        out = {"minutes": args.minutes, "rate_hz": args.rate, "precision": args.precision,
               "malloc_arenas": args.malloc_arenas,
               "samples": max(len(v) for v in samples.values()), "processes": {}}
        for name, rows in samples.items():
            used = [r for r in rows if r[0] >= args.warmup_s] or rows
            half = len(used) // 2

            def slope(part, column=1):
                return None if len(part) < 3 else round(slope_kb_per_min(
                    [r[0] for r in part], [r[column] for r in part]), 1)
            entry = {"rss_kb_start": round(used[0][1]), "rss_kb_end": round(used[-1][1]),
                     "slope_kb_per_min": slope(used),
                     "slope_kb_per_min_halves": [slope(used[:half]), slope(used[half:])],
                     "slope_kb_per_min_anon_file_shmem": [slope(used, c) for c in (4, 5, 6)],
                     "rss_anon_kb": [used[0][4], used[-1][4]],
                     "fds": [used[0][2], used[-1][2]], "maps": [used[0][3], used[-1][3]]}
            p = st["processes"].get(name)
            if p is not None:
                f0, m0, r0 = first[name]
                entry.update(frames=(p.get("frames") or 0) - f0,
                             missed=(p.get("missed") or 0) - m0,
                             restarts=(p.get("restarts") or 0) - r0,
                             same_pid=p["pid"] == pids[name])
            out["processes"][name] = entry
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
