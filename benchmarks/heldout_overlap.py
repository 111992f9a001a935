"""Does a model do better on held-out frames an earlier training stage saw?

A model fine-tuned in stages on nested datasets (first the first ``--seen``
frames of a set with their own 60/15/25 split, then the whole set with its
split) may have met some of the final test split during the first stage.
This compares, per input-RMS bin, the mean relative residual (residual RMS
over input RMS) on the test frames of the whole set that the first stage
trained or validated on ("seen") with the rest ("unseen"): memorisation
would show as lower residuals on the seen ones.

Prints one JSON object: ``{"bins_nm", "seen": {"count", "relative_residual"},
"unseen": {...}, "n", "seconds"}``.

    python benchmarks/heldout_overlap.py --data data/bench --seen 30000 models/shipped/cnn.onnx
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

BINS_NM = (0.2, 2, 20, 150, 430, 600)


def main(argv=None) -> int:
    from _heldout import add_held_out_arguments, open_models_and_data
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("model", help="ONNX or linear .npz file")
    p.add_argument("--seen", type=int, required=True,
                   help="the first stage trained on the first SEEN frames (their own split)")
    add_held_out_arguments(p, n=8000, seed=7)
    args = p.parse_args(argv)
    from models.dataset import split_indices
    from models.evaluate import held_out_sample, images_of, predict
    from models.preprocess import Preprocessor

    t0 = time.perf_counter()
    opened = open_models_and_data([args.model], args.data, "heldout_overlap")
    if opened is None:
        return 1
    (model,), data = opened
    if not 0 < args.seen < len(data):
        p.error(f"--seen must be between 1 and {len(data) - 1} (the dataset's frames)")
    first_train, first_val, _ = split_indices(args.seen)
    seen_set = np.zeros(len(data), bool)
    seen_set[first_train] = seen_set[first_val] = True
    idx = held_out_sample(data, args.n, args.seed)
    images = images_of(data, idx, Preprocessor(model.preprocess_params, data.frame_shape))
    true = data.coeffs[idx]
    inp = np.linalg.norm(true, axis=1)
    rel = np.linalg.norm(predict(model, images) - true, axis=1) / inp
    seen = seen_set[idx]
    bins = list(zip(BINS_NM[:-1], BINS_NM[1:]))
    out = {"bins_nm": [list(b) for b in bins], "n": int(len(idx))}
    for name, mask in (("seen", seen), ("unseen", ~seen)):
        sel = [mask & (inp >= a) & (inp < b) for a, b in bins]
        out[name] = {"count": [int(s.sum()) for s in sel],
                     "relative_residual": [round(float(rel[s].mean()), 4) if s.any() else None
                                           for s in sel]}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
