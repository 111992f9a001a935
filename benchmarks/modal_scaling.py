"""Per-mode scale and correlation of reconstructors' estimates on held-out frames.

For each model and input-RMS bin, over the held-out frames of a dataset (a
random subset of ``--n`` of the test split), and for each tenth of the modes
(in the basis order: lowest spatial frequencies first):

- ``gain``: sum(pred x true) / sum(true^2), the fraction of each mode the
  estimate reproduces (the modal gain, i.e. the loop gain that mode gets);
- ``corr``: sum(pred x true) / sqrt(sum(pred^2) sum(true^2)), how well the
  estimate follows the truth whatever its scale.

A gain well below the correlation means an under-scaled estimate, which a
refit of the last layer (``models.refit``) can fix; a low correlation, a
noisy or blind one. Prints one JSON object: ``{"bins_nm", "count", "models":
{"<file>": {"gain": [[per tenth] per bin], "corr": [...]}}, "n", "seconds"}``.

    python benchmarks/modal_scaling.py --data data/bench runs/cnn/model.onnx \\
        models/shipped/cnn.onnx models/shipped/linear.npz
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

BINS_NM = (2, 20, 60, 150, 400)


def modal_scaling(pred: np.ndarray, true: np.ndarray, parts: int = 10):
    """(gain, corr) of each of ``parts`` consecutive groups of modes."""
    pred, true = np.asarray(pred, np.float64), np.asarray(true, np.float64)
    pt = np.sum(pred * true, axis=0)
    tt, pp = np.sum(true ** 2, axis=0), np.sum(pred ** 2, axis=0)
    gain = pt / np.maximum(tt, 1e-300)
    corr = pt / np.maximum(np.sqrt(tt * pp), 1e-300)
    groups = np.array_split(np.arange(true.shape[1]), parts)
    return ([round(float(gain[g].mean()), 3) for g in groups],
            [round(float(corr[g].mean()), 3) for g in groups])


def main(argv=None) -> int:
    from _heldout import add_held_out_arguments, open_models_and_data, predict_frames
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("files", nargs="+", help="reconstructors (.onnx or linear .npz)")
    add_held_out_arguments(p, n=8000, seed=5)
    args = p.parse_args(argv)
    from models.evaluate import held_out_sample

    t0 = time.perf_counter()
    opened = open_models_and_data(args.files, args.data, "modal_scaling")
    if opened is None:
        return 1
    models, data = dict(zip(args.files, opened[0])), opened[1]
    idx = held_out_sample(data, args.n, args.seed)
    true = data.coeffs[idx]
    inp = np.linalg.norm(true, axis=1)
    bins = list(zip(BINS_NM[:-1], BINS_NM[1:]))
    sel = [(inp >= a) & (inp < b) for a, b in bins]
    out = {"bins_nm": [list(b) for b in bins], "count": [int(s.sum()) for s in sel],
           "models": {}, "n": int(len(idx))}
    for f, m in models.items():
        pred = predict_frames(m, f, data, idx, "modal_scaling")
        if pred is None:
            return 1
        per_bin = [modal_scaling(pred[s], true[s]) if s.sum() >= 5 else (None, None)
                   for s in sel]
        out["models"][f] = {"gain": [g for g, _ in per_bin], "corr": [c for _, c in per_bin]}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
