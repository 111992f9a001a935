"""Held-out accuracy of compacted CNN files against the float32 one, per input-RMS bin.

`models.compact` makes smaller, faster files of an exported CNN (float16
storage, int8 or 4-bit last layer). This runs each file on the same
held-out frames of a dataset (the test split `models.train` leaves out, a
random subset of ``--n`` of them) and prints, per input-RMS bin, the mean
residual RMS of each file and its change relative to the first file given
(the float32 reference).

Prints one JSON object: ``{"bins_nm": [[lo, hi], ...], "count": [...],
"files": {"<file>": {"residual_nm": [...], "relative_change": [...]}},
"n", "seconds"}``.

    python -m models.compact int4 runs/cnn/model.onnx /tmp/cnn_int4.onnx
    python benchmarks/compaction_accuracy.py --data data/bench \\
        runs/cnn/model.onnx /tmp/cnn_int4.onnx
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

BINS_NM = (0.2, 2, 6, 20, 60, 150, 300, 430, 600)


def main(argv=None) -> int:
    from _heldout import add_held_out_arguments, open_models_and_data
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("files", nargs="+", help="reconstructor files (.onnx or linear .npz); "
                   "the first is the reference")
    add_held_out_arguments(p, n=4000, seed=5)
    args = p.parse_args(argv)
    from models.evaluate import held_out_sample, images_of, predict
    from models.preprocess import Preprocessor

    t0 = time.perf_counter()
    opened = open_models_and_data(args.files, args.data, "compaction_accuracy")
    if opened is None:
        return 1
    models, data = opened
    params = models[0].preprocess_params
    for f, m in zip(args.files[1:], models[1:]):
        if not m.preprocess_params.same_as(params) or m.n_modes != models[0].n_modes:
            print(f"compaction_accuracy: {f} is not a compaction of {args.files[0]} "
                  f"(preprocessing or modes differ)", file=sys.stderr)
            return 1
    idx = held_out_sample(data, args.n, args.seed)
    images = images_of(data, idx, Preprocessor(params, data.frame_shape))
    true = data.coeffs[idx]
    inp = np.linalg.norm(true, axis=1)
    bins = list(zip(BINS_NM[:-1], BINS_NM[1:]))
    sel = [(inp >= a) & (inp < b) for a, b in bins]
    out = {"bins_nm": [list(b) for b in bins], "count": [int(s.sum()) for s in sel],
           "files": {}, "n": int(len(idx))}
    ref = None
    for f, m in zip(args.files, models):
        res = np.linalg.norm(predict(m, images) - true, axis=1)
        means = [float(res[s].mean()) if s.any() else None for s in sel]
        if ref is None:
            ref = means
        rel = [None if a is None or b is None else round(a / b - 1, 4)
               for a, b in zip(means, ref)]
        out["files"][f] = {"residual_nm": [None if v is None else round(v, 3) for v in means],
                           "relative_change": rel}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
