"""CPU time and memory of loading a reconstructor, as a swap loads it.

Loads the model with ``models.onnx_backend.load_reconstructor`` ``--n`` times
after one warm load (the first imports onnx and onnxruntime) and prints
``{"cpu_ms": {"p50", "min", "max"}, "rss_mb_with_one_model", ...}``: the CPU
the loading thread spends (``time.process_time``; what a swap takes from the
loop's cores) and the resident memory of a process holding one such model.
Without ``--model``, a 1000-mode linear model over the MagAO-X pupils
(random matrix, ``rtc.demo.make_assets``) is made in a scratch folder.

With ``--lock-holds`` it also measures how long the load keeps the interpreter
lock from another thread of the process (the hot loop's, in a reconstructor
swapping models): a thread running a small numpy product in a loop, as a frame
does, records its longest pause and its pauses over 1 ms during each load, and
during a quiet stretch of the same length before it (the machine's own
preemptions), with the loop's 0.5 ms switch interval:
``"lock_holds": {"quiet_max_ms", "load_max_ms", "load_pauses_over_1ms",
"load_ms_in_pauses_over_1ms", "free_ms", "free_max_ms"}`` (medians over the
loads, with their maxima). ``free_ms`` is how long dropping the last
reference to a loaded model takes (what the reconstructor's control thread
does with a model swapped out) and ``free_max_ms`` the ticker's longest pause
from then until 5 ms after.

    python benchmarks/model_load.py [--model FILE] [--precision int8] [--n 6] [--lock-holds]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


class Ticker:
    """A thread doing a frame-sized numpy product in a loop, noting when each ends."""

    def __init__(self, capacity: int = 4_000_000):
        import threading
        # written before the thread starts: a first touch of its pages during the
        # measurement (huge pages, compacted on demand) would pause it
        self.ends = np.ones(capacity)
        self.n = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        a, b = np.ones(2000, np.float32), np.ones(2000, np.float32)
        while not self._stop and self.n < self.ends.size:
            float(a @ b)
            self.ends[self.n] = time.perf_counter()
            self.n += 1

    def stop(self) -> None:
        self._stop = True
        self._thread.join()

    def pauses(self, t0: float, t1: float) -> np.ndarray:
        """The gaps between successive products that ended within [t0, t1]."""
        e = self.ends[:self.n]
        e = e[(e >= t0) & (e <= t1)]
        return np.diff(e)


def lock_holds(load, n: int) -> dict:
    """Pauses of a :class:`Ticker` during ``n`` calls of ``load()`` and during a quiet
    stretch as long as each, just before it."""
    import gc
    sys.setswitchinterval(0.0005)          # the loop processes' (rtc.worker)
    gc.collect()
    gc.freeze()
    ticker = Ticker()
    quiet, during, over, over_ms, free_ms, free_max = [], [], [], [], [], []
    try:
        time.sleep(0.05)
        for _ in range(n):
            t = time.perf_counter()
            m = load()
            t1 = time.perf_counter()
            time.sleep(0.02)
            f0 = time.perf_counter()
            del m                              # as the control thread drops a retired model
            f1 = time.perf_counter()
            time.sleep(0.005)
            f = ticker.pauses(f0, time.perf_counter())
            free_ms.append((f1 - f0) * 1e3)
            free_max.append(float(f.max()) * 1e3 if f.size else (f1 - f0) * 1e3)
            time.sleep(0.02)
            q0 = time.perf_counter()
            time.sleep(t1 - t)
            q = ticker.pauses(q0, time.perf_counter())
            p = ticker.pauses(t, t1)
            quiet.append(float(q.max()) * 1e3 if q.size else float("nan"))
            during.append(float(p.max()) * 1e3 if p.size else float(t1 - t) * 1e3)
            over.append(int((p > 1e-3).sum()))
            over_ms.append(float(p[p > 1e-3].sum()) * 1e3)
    finally:
        ticker.stop()

    def stat(v):
        return {"p50": round(float(np.median(v)), 2), "max": round(float(np.max(v)), 2)}
    return {"quiet_max_ms": stat(quiet), "load_max_ms": stat(during),
            "load_pauses_over_1ms": stat(over), "load_ms_in_pauses_over_1ms": stat(over_ms),
            "free_ms": stat(free_ms), "free_max_ms": stat(free_max)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="a .npz or .onnx reconstructor (default: a made one)")
    ap.add_argument("--precision", default="int8", choices=("float32", "int8"))
    ap.add_argument("--n", type=int, default=6)
    ap.add_argument("--lock-holds", action="store_true",
                    help="also measure the interpreter-lock holds of each load")
    args = ap.parse_args(argv)
    from models.onnx_backend import load_reconstructor
    work = None
    try:
        path = args.model
        if path is None:
            from rtc.demo import make_assets
            work = tempfile.mkdtemp(prefix="rtcd-load-",
                                    dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
            path = make_assets(work, n_modes=1000, n_frames=4, seed=0, fit_model=False)["model"]
        precision = args.precision if path.endswith(".npz") else "float32"
        load_reconstructor(path, precision=precision)          # imports, first load
        times = []
        for _ in range(args.n):
            t = time.process_time()
            m = load_reconstructor(path, precision=precision)
            times.append((time.process_time() - t) * 1e3)
            del m
        m = load_reconstructor(path, precision=precision)
        out = {"model": os.path.basename(path), "precision": precision, "n": args.n,
               "cpu_ms": {"p50": round(float(np.median(times)), 1),
                          "min": round(min(times), 1), "max": round(max(times), 1)},
               "rss_mb_with_one_model": round(rss_mb(), 1)}
        del m
        if args.lock_holds:
            out["lock_holds"] = lock_holds(lambda: load_reconstructor(path, precision=precision),
                                           args.n)
    finally:
        if work:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
