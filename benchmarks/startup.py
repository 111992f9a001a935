"""How long the simulated bench takes to come up: imports, optics, modes, check, start.

Each figure is a fresh process, so it includes what a user waits for:

- ``import_s``: importing the bench (``drivers.bench.bench``, which imports HCIPy);
- ``bench_s.<pixels>``: building ``Bench(BenchConfig(pupil_pixels=P))`` after that
  import (pyramid optics, both DMs' influence functions, science camera);
- ``fourier_modes_s``: ``make_fourier_modes(1000)``, the loop's basis (calibration,
  datasets, the basis checks);
- ``check_s``: ``rtcd check`` of the configuration below, wall time;
- ``start_s``: ``rtcd start`` of a configuration of a simulated camera and both DMs
  (no reconstructor, no controller) until every process runs, wall time, then
  stopped.

``--baseline DIR`` times another checkout of rtcd (e.g. a ``git worktree`` of an
earlier commit) in the same run, alternating the two trees repeat by repeat so
both see the same load. Prints one JSON object: per tree and figure the median,
min and max over ``--repeats``.

    python benchmarks/startup.py [--repeats 5] [--baseline /tmp/base]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import _daemon  # noqa: E402

_PROBE = r"""
import json, sys, time
t = time.perf_counter()
import drivers.bench.bench as b
out = {"import_s": time.perf_counter() - t}
for p in PIXELS:
    t = time.perf_counter()
    b.Bench(b.BenchConfig(pupil_pixels=p))
    out["bench_s." + str(p)] = time.perf_counter() - t
from drivers.bench.modes import make_fourier_modes
t = time.perf_counter()
make_fourier_modes(1000)
out["fourier_modes_s"] = time.perf_counter() - t
out["file"] = b.__file__
print(json.dumps(out))
"""

_START_CONFIG = """instance: startup
camera: {driver: sim, rate_hz: 500.0, sim: {seed: 1}}
reconstructor: {model: null}
controller: {m2c: null}
supervision: {heartbeat_s: 0.2, restart: never}
"""


def _env(tree: str, extra: dict | None = None) -> dict:
    env = dict(os.environ, PYTHONPATH=tree, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    env.update(extra or {})
    return env


def probe(tree: str, pixels: list) -> dict:
    """Imports, bench and basis in one fresh process of ``tree``."""
    code = _PROBE.replace("PIXELS", repr(list(pixels)))
    r = subprocess.run([sys.executable, "-c", code], cwd=tree, env=_env(tree),
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        raise RuntimeError(f"{tree}: the probe failed: {r.stderr[-2000:]}")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    if not os.path.realpath(out.pop("file")).startswith(os.path.realpath(tree)):
        raise RuntimeError(f"{tree}: the probe imported another checkout's bench")
    return out


def check_seconds(tree: str, cfg: str) -> float:
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", "check", "--config", cfg],
                       cwd=tree, env=_env(tree), capture_output=True, text=True, timeout=300)
    seconds = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(f"{tree}: rtcd check failed: {r.stderr[-2000:]}")
    return seconds


def start_seconds(tree: str, cfg: str) -> float:
    """Wall time from ``rtcd start`` to every process running (a sim camera, two DMs)."""
    work = _daemon.scratch_dir("rtcd-startup-")
    try:
        shm, run = os.path.join(work, "shm"), os.path.join(work, "run")
        os.makedirs(shm)
        os.makedirs(run)
        env = _env(tree, {"MILK_SHM_DIR": shm, "RTCD_RUNTIME_DIR": run})
        t = time.perf_counter()
        proc, client, log = _daemon.start(["--config", cfg], env, "startup", run,
                                          os.path.join(work, "rtcd.log"), timeout_s=180,
                                          cwd=tree, poll_s=0.05)
        seconds = time.perf_counter() - t
        _daemon.stop(proc, client, log)
        return seconds
    finally:
        shutil.rmtree(work, ignore_errors=True)


def summarise(samples: list) -> dict:
    keys = sorted({k for s in samples for k in s})
    return {k: {"median": round(statistics.median(v), 3), "min": round(min(v), 3),
                "max": round(max(v), 3)}
            for k in keys for v in [[s[k] for s in samples if k in s]]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--pupil-pixels", type=int, nargs="+", default=[60, 120])
    ap.add_argument("--baseline", metavar="DIR",
                    help="another rtcd checkout, timed in the same run, alternately")
    ap.add_argument("--no-start", action="store_true", help="skip the rtcd start figure")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    trees = {"this": ROOT}
    if args.baseline:
        if not os.path.isfile(os.path.join(args.baseline, "rtc", "cli", "rtcd.py")):
            ap.error(f"--baseline {args.baseline}: not an rtcd checkout")
        trees["baseline"] = os.path.abspath(args.baseline)
    samples = {name: [] for name in trees}
    work = _daemon.scratch_dir("rtcd-startup-config-")
    try:
        cfg = os.path.join(work, "startup.yaml")
        with open(cfg, "w") as f:
            f.write(_START_CONFIG)
        for k in range(args.repeats):
            for name, tree in (list(trees.items()) if k % 2 == 0 else
                               list(reversed(trees.items()))):
                s = probe(tree, args.pupil_pixels)
                s["check_s"] = check_seconds(tree, cfg)
                if not args.no_start:
                    s["start_s"] = start_seconds(tree, cfg)
                samples[name].append(s)
                print(f"[{k + 1}/{args.repeats}] {name}: " + ", ".join(
                    f"{key} {v:.2f}" for key, v in sorted(s.items())), file=sys.stderr)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps({"repeats": args.repeats, "cpus": os.cpu_count(),
                      **{name: summarise(v) for name, v in samples.items()}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
