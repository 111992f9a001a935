"""Time one reconstructor at batch 1, as the running loop calls it.

Usage::

    python -m models.latency MODEL.onnx|MODEL.npz [--threads 1] [--n 2000] [--json]

Prints the median, 99th percentile and maximum of ``apply(image4, out)``
in microseconds (numpy and onnxruntime only).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from .onnx_backend import load_reconstructor

__all__ = ["time_apply", "main"]


def time_apply(reconstructor, n: int = 2000, warmup: int = 200, seed: int = 0) -> dict:
    """Latency statistics of ``reconstructor.apply`` in microseconds.

    Parameters
    ----------
    reconstructor
        Anything returned by :func:`models.onnx_backend.load_reconstructor`.
    n : int
        Timed calls.
    warmup : int
        Untimed calls first.
    seed : int
        Seed of the random input image (values 0..1).
    """
    size = reconstructor.preprocess_params.crop_size
    image = np.random.default_rng(seed).uniform(0, 1, (4, size, size)).astype(np.float32)
    out = np.empty(reconstructor.n_modes, dtype=np.float32)
    for _ in range(warmup):
        reconstructor.apply(image, out)
    times = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        reconstructor.apply(image, out)
        times[i] = time.perf_counter() - t0
    us = times * 1e6
    return {"n": n, "median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()), "mean_us": float(us.mean())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.latency", description=__doc__.split("\n")[0])
    p.add_argument("model", help=".onnx or .npz reconstructor")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    p.add_argument("--provider", default="cpu", choices=("cpu", "cuda", "tensorrt"))
    p.add_argument("--n", type=int, default=2000, help="timed calls")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    rec = load_reconstructor(args.model, providers=(args.provider,),
                             intra_op_threads=args.threads)
    stats = dict(time_apply(rec, n=args.n), kind=rec.kind, n_modes=rec.n_modes,
                 threads=args.threads, provider=args.provider)
    if args.json:
        print(json.dumps(stats))
    else:
        print(f"{args.model}: {rec.kind}, {rec.n_modes} modes, {args.threads} thread(s): "
              f"median {stats['median_us']:.0f} us, p99 {stats['p99_us']:.0f} us, "
              f"max {stats['max_us']:.0f} us over {stats['n']} calls")
    return 0


if __name__ == "__main__":
    sys.exit(main())
