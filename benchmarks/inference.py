"""Batch-1 inference latency of the shipped CNN (onnxruntime, CPU) against the linear MVM.

Both models are timed in the same run, interleaved in blocks so that the
machine's load affects them alike: ``model.apply`` on a preprocessed
(4, 64, 64) image, one thread each. The linear model is timed in float32 and
int8 (``reconstructor.precision``).

Prints ``{"cnn_us": {"p50", "p99"}, "linear_us": {"p50", "p99"},
"linear_int8_us": {...}, ...}``; with ``--cnn-baseline FILE`` also
``"cnn_baseline_us"``, another CNN file timed in the same blocks (an earlier
compaction of the same network, say).

    python benchmarks/inference.py [--cnn models/shipped/cnn.onnx]
        [--linear models/shipped/linear.npz] [--n 3000] [--cnn-baseline FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.dirname(os.path.abspath(__file__))]   # benchmarks/_machine

from models.onnx_backend import load_reconstructor  # noqa: E402
import _machine  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cnn", default=os.path.join(ROOT, "models", "shipped", "cnn.onnx"))
    ap.add_argument("--linear", default=os.path.join(ROOT, "models", "shipped", "linear.npz"))
    ap.add_argument("--n", type=int, default=3000,
                    help="calls timed per model, a multiple of 100 (in blocks of 100)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cnn-baseline", help="another CNN file timed in the same run")
    args = ap.parse_args(argv)
    if args.n < 100 or args.n % 100:
        ap.error(f"--n {args.n}: a multiple of 100, at least 100 (the calls are timed in "
                 "blocks of 100, the models taking turns)")
    from models.errors import ModelError
    try:
        models = {"cnn": load_reconstructor(args.cnn, intra_op_threads=args.threads),
                  "linear": load_reconstructor(args.linear, intra_op_threads=args.threads)}
        if args.cnn_baseline:
            models["cnn_baseline"] = load_reconstructor(args.cnn_baseline,
                                                        intra_op_threads=args.threads)
        for key, want in (("cnn", "onnx"), ("linear", "linear"), ("cnn_baseline", "onnx")):
            if key in models and models[key].kind != want:
                path = getattr(args, key)
                kind = {"onnx": "an ONNX", "linear": "a linear"}.get(models[key].kind,
                                                                     models[key].kind)
                ap.error(f"--{key.replace('_', '-')} {path}: {kind} model; "
                         f"this option takes {'an ONNX CNN' if want == 'onnx' else 'a linear .npz'}")
        models["linear_int8"] = load_reconstructor(args.linear, precision="int8",
                                                   intra_op_threads=args.threads)
    except (ModelError, OSError, ValueError) as exc:
        print(f"inference.py: {exc}", file=sys.stderr)
        return 1
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 1, (4, 64, 64)).astype(np.float32)
    outs = {k: np.empty(m.n_modes, np.float32) for k, m in models.items()}
    times = {k: [] for k in models}
    for m in models.values():
        m.warmup(200)
    block = 100
    for _ in range(args.n // block):
        for k, m in models.items():
            out = outs[k]
            for _ in range(block):
                t0 = time.perf_counter()
                m.apply(image, out)
                times[k].append(time.perf_counter() - t0)
    res = {}
    for k, t in times.items():
        us = np.array(t) * 1e6
        res[f"{k}_us"] = {"p50": round(float(np.median(us)), 1),
                          "p99": round(float(np.percentile(us, 99)), 1)}
    res["n"] = len(times["cnn"])
    res["threads"] = args.threads
    res["n_modes"] = models["cnn"].n_modes
    res["cnn_file"] = os.path.relpath(args.cnn, ROOT)
    res["cnn_file_mb"] = round(os.path.getsize(args.cnn) / 2**20, 1)
    if args.cnn_baseline:
        res["cnn_baseline_file"] = os.path.abspath(args.cnn_baseline)
    res["machine"] = _machine.describe()
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
