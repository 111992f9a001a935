"""CPU time and memory of loading a reconstructor, as a swap loads it.

Loads the model with ``models.onnx_backend.load_reconstructor`` ``--n`` times
after one warm load (the first imports onnx and onnxruntime) and prints
``{"cpu_ms": {"p50", "min", "max"}, "rss_mb_with_one_model", ...}``: the CPU
the loading thread spends (``time.process_time``; what a swap takes from the
loop's cores) and the resident memory of a process holding one such model.
Without ``--model``, a 1000-mode linear model over the MagAO-X pupils
(random matrix, ``rtc.demo.make_assets``) is made in a scratch folder.

    python benchmarks/model_load.py [--model FILE] [--precision int8] [--n 6]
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", help="a .npz or .onnx reconstructor (default: a made one)")
    ap.add_argument("--precision", default="int8", choices=("float32", "int8"))
    ap.add_argument("--n", type=int, default=6)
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
    finally:
        if work:
            shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
