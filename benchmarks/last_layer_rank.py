"""Would a low-rank last layer make the CNN faster at the same accuracy?

The CNN's fully connected layer (K valid pixels -> 1000 modes) is about half
of its inference time. Factored as ``U (V x)``, U (1000 x r) and V (r x K),
it costs ``(K + 1000) r`` multiply-adds a frame instead of ``1000 K``. For a
refitted layer W the best rank-r factorisation under the refit's own
objective (the relative-loss-weighted squared error, whose Gram matrix
``models.refit --save-gram`` writes) is reduced-rank regression:
``W_r = P_r W``, P_r the projector on the r leading eigenvectors of
``W G W^T``. This prints, for each ``--ranks`` value, the held-out relative
loss and RMS residual of ``W_r`` (on the U-net's features of ``--n``
test-split frames) against the full layer's, and the fraction of the full
layer's multiply-adds it needs.

Prints one JSON object: ``{"model", "pixels", "n", "full": {"loss",
"residual_nm"}, "ranks": {"<r>": {"loss", "residual_nm", "loss_change",
"macs_fraction", "signal_lost"}}, "seconds"}``; ``signal_lost`` is the
fraction of ``tr(W G W^T)`` the truncation drops.

    python benchmarks/last_layer_rank.py --model runs/cnn_px9500/model.pt \\
        --gram runs/cnn_px9500/gram.npy --data data/bench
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


def main(argv=None) -> int:
    from _heldout import add_held_out_arguments
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="model.pt of a refitted CNN (models.refit)")
    p.add_argument("--gram", required=True, help="its gram.npy (models.refit --save-gram)")
    p.add_argument("--ranks", type=int, nargs="+", default=[200, 400, 600, 800, 900])
    p.add_argument("--threads", type=int, default=2)
    add_held_out_arguments(p, n=2000, seed=5)
    args = p.parse_args(argv)
    import torch
    from models.cnn import load_model, relative_loss
    from models.dataset import ChunkedDataset, split_indices
    from models.errors import ModelError
    from models.evaluate import images_of
    from models.preprocess import Preprocessor
    torch.set_num_threads(args.threads)
    t0 = time.monotonic()
    try:
        model, info = load_model(args.model)
        data = ChunkedDataset(args.data)
        gram = np.load(args.gram, mmap_mode="r")
    except (ModelError, OSError, ValueError) as exc:
        print(f"last_layer_rank: {exc}", file=sys.stderr)
        return 1
    k, m = model.fc.in_features, model.fc.out_features
    if gram.shape != (k, k):
        print(f"last_layer_rank: --gram is {gram.shape}, the model's layer reads {k} pixels",
              file=sys.stderr)
        return 1
    bad = [r for r in args.ranks if not 1 <= r <= m]
    if bad:
        print(f"last_layer_rank: --ranks must be from 1 to {m}, got {bad}", file=sys.stderr)
        return 1
    model.eval()
    scale = model.output_scale.detach().double()
    w = model.fc.weight.detach().double() * scale[:, None]          # (m, k), nm
    b = model.fc.bias.detach().double() * scale
    g = torch.from_numpy(np.asarray(gram, dtype=np.float64))
    signal = w @ g @ w.T
    del g
    ev, vec = torch.linalg.eigh(signal)
    ev, vec = ev.flip(0), vec.flip(1)
    total = float(ev.sum())

    _, _, test_idx = split_indices(len(data), seed=0)
    rng = np.random.default_rng(args.seed)
    idx = np.sort(rng.choice(test_idx, min(args.n, len(test_idx)), replace=False))
    images = images_of(data, idx, Preprocessor(info["preprocess_params"], data.frame_shape))
    with torch.no_grad():
        feats = torch.cat([model.features(torch.from_numpy(images[s:s + 250])).double()
                           for s in range(0, len(images), 250)])
    truth = torch.from_numpy(data.coeffs[idx].astype(np.float64))

    def score(weights):
        pred = feats @ weights.T + b
        loss = float(relative_loss(truth, pred, 2.0))
        res = float(torch.linalg.vector_norm(truth - pred, dim=1).mean())
        return loss, res

    full_loss, full_res = score(w)
    out = {"model": args.model, "pixels": k, "n": len(idx),
           "full": {"loss": round(full_loss, 5), "residual_nm": round(full_res, 3)}, "ranks": {}}
    for r in sorted(set(args.ranks)):
        u = vec[:, :r]
        loss, res = score(u @ (u.T @ w))
        out["ranks"][str(r)] = {"loss": round(loss, 5), "residual_nm": round(res, 3),
                                "loss_change": round(loss / full_loss - 1, 4),
                                "macs_fraction": round((k + m) * r / (k * m), 3),
                                "signal_lost": round(float(ev[r:].sum()) / total, 4)}
    out["seconds"] = round(time.monotonic() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
