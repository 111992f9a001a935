"""Does a gain schedule help? Each reconstructor's output rescaled by a gain that
depends on the size of that output, fitted on the training split.

At large inputs both reconstructors underestimate the wavefront (the
report's modal gain: the linear model sees 0.055 of it at 508 nm, the CNN
0.35), which is what an optical-gain compensation corrects. The loop knows
only what the reconstructor outputs, so the gain here is a function of the
output's RMS: for each of ``--gain-bins`` geometric bins of the output's
RMS on the training split, the least-squares scalar ``sum(p . t) /
sum(p . p)`` (a bin with fewer than ``--min-count`` frames keeps gain 1);
``per_mode`` fits one gain per mode in each of the coarser ``--mode-bins``
bins instead. Both are scored on held-out frames, against the raw output,
in the report's input bins.

Prints one JSON object: ``{"edges_nm", "count", "n_fit", "models":
{"<file>": {"raw_nm", "scalar_nm", "per_mode_nm": [mean residual per input
bin], "schedule": {"output_rms_nm", "gain"}}}, "seconds"}``.

    python benchmarks/gain_schedule.py --data data/bench models/shipped/cnn.onnx \\
        models/shipped/linear.npz
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.join(_HERE, ".."), _HERE]       # the repository; benchmarks/_heldout

INPUT_EDGES_NM = [0.2, 2, 6, 20, 60, 150, 300, 430, 600]


def fit_schedule(pred: np.ndarray, true: np.ndarray, edges: np.ndarray, min_count: int,
                 per_mode: bool = False) -> np.ndarray:
    """Gains (n_bins,) or, ``per_mode``, (n_bins, n_modes): the least-squares scale of
    the outputs ``pred`` whose RMS is in each [edges[k], edges[k+1]) bin; 1 where a
    bin holds fewer than ``min_count`` frames."""
    k = output_bin(pred, edges)
    shape = (len(edges) - 1, pred.shape[1]) if per_mode else (len(edges) - 1,)
    gains = np.ones(shape)
    for b in range(len(edges) - 1):
        sel = k == b
        if sel.sum() < min_count:
            continue
        p, t = pred[sel], true[sel]
        if per_mode:
            pp = np.sum(p * p, axis=0)
            gains[b] = np.where(pp > 0, np.sum(p * t, axis=0) / np.where(pp > 0, pp, 1), 1.0)
        else:
            pp = float(np.sum(p * p))
            gains[b] = float(np.sum(p * t)) / pp if pp > 0 else 1.0
    return gains


def output_bin(pred: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The schedule bin of each output (N,), outputs beyond the edges in the end bins."""
    return np.clip(np.searchsorted(edges, np.linalg.norm(pred, axis=1), side="right") - 1,
                   0, len(edges) - 2)


def apply_schedule(pred: np.ndarray, gains: np.ndarray, edges: np.ndarray) -> np.ndarray:
    g = gains[output_bin(pred, edges)]
    return pred * (g[:, None] if g.ndim == 1 else g)


def main(argv=None) -> int:
    from _heldout import (add_held_out_arguments, bin_means, open_models_and_data,
                          predict_frames)
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], allow_abbrev=False)
    p.add_argument("files", nargs="+", help="reconstructors (.onnx or linear .npz)")
    add_held_out_arguments(p, n=25000, seed=0)
    p.add_argument("--n-fit", type=int, default=20000,
                   help="training-split frames the schedule is fitted on")
    p.add_argument("--gain-bins", type=int, default=24,
                   help="geometric bins of the output RMS for the scalar schedule")
    p.add_argument("--mode-bins", type=int, default=6,
                   help="geometric bins of the output RMS for the per-mode schedule")
    p.add_argument("--min-count", type=int, default=20, help="frames a fitted bin needs")
    args = p.parse_args(argv)
    if args.n < 1 or args.n_fit < 1 or args.gain_bins < 1 or args.mode_bins < 1 \
            or args.min_count < 1:
        p.error("--n, --n-fit, --gain-bins, --mode-bins and --min-count must be >= 1")
    from models.dataset import split_indices
    from models.evaluate import held_out_sample

    t0 = time.perf_counter()
    opened = open_models_and_data(args.files, args.data, "gain_schedule")
    if opened is None:
        return 1
    models, data = dict(zip(args.files, opened[0])), opened[1]
    test_idx = held_out_sample(data, args.n, args.seed)
    train = split_indices(len(data), seed=0)[0]
    fit_idx = np.sort(np.random.default_rng(args.seed + 1).choice(
        train, min(args.n_fit, len(train)), replace=False))
    true_fit = data.coeffs[fit_idx].astype(np.float64)
    true_test = data.coeffs[test_idx].astype(np.float64)
    size = np.linalg.norm(true_test, axis=1)
    out = {"edges_nm": INPUT_EDGES_NM,
           "count": [int(((size >= a) & (size < b)).sum())
                     for a, b in zip(INPUT_EDGES_NM[:-1], INPUT_EDGES_NM[1:])],
           "n_fit": int(len(fit_idx)), "models": {}}
    for f, m in models.items():
        pred_fit = predict_frames(m, f, data, fit_idx, "gain_schedule")
        pred_test = predict_frames(m, f, data, test_idx, "gain_schedule")
        if pred_fit is None or pred_test is None:
            return 1
        pred_fit, pred_test = pred_fit.astype(np.float64), pred_test.astype(np.float64)
        rms = np.linalg.norm(pred_fit, axis=1)
        lo, hi = max(float(rms.min()), 1e-3), float(rms.max()) * (1 + 1e-9)
        fine = np.geomspace(lo, max(hi, lo * 1.001), args.gain_bins + 1)
        coarse = np.geomspace(lo, max(hi, lo * 1.001), args.mode_bins + 1)
        scalar = fit_schedule(pred_fit, true_fit, fine, args.min_count)
        modal = fit_schedule(pred_fit, true_fit, coarse, args.min_count, per_mode=True)

        def residual(est):
            return np.linalg.norm(true_test - est, axis=1)
        out["models"][f] = {
            "raw_nm": bin_means(residual(pred_test), size, INPUT_EDGES_NM),
            "scalar_nm": bin_means(residual(apply_schedule(pred_test, scalar, fine)), size,
                                   INPUT_EDGES_NM),
            "per_mode_nm": bin_means(residual(apply_schedule(pred_test, modal, coarse)), size,
                                     INPUT_EDGES_NM),
            "schedule": {"output_rms_nm": [round(float(np.sqrt(a * b)), 2)
                                           for a, b in zip(fine[:-1], fine[1:])],
                         "gain": [round(float(g), 3) for g in scalar]}}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
