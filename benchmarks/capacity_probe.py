"""Does a wider U-net read large wavefronts better? A capacity probe.

Each variant is a U-net of the given channels whose last layer is copied
from ``--init`` (a model.pt, e.g. the refitted shipped CNN) and frozen, and
whose last transposed convolution starts at zero, so every variant starts as
the same read-out of the raw image. Only the convolutions train, the same
number of epochs with the same batches (relative loss, Adam, lr decayed 0.96
per epoch, dropout 0.1 / 0.1 / 0), on the training-split screens of at least
``--threshold`` nm RMS; the score is the mean residual RMS of held-out
test-split screens in the bins above the threshold. The variant ``init``
fine-tunes ``--init`` itself the same way (at ``--init-lr``).

If a network with many times the weights ends where the small one does, the
large-amplitude end is not limited by the U-net's size. Prints one JSON
object: ``{"threshold_nm", "n_train", "n_test", "bins_nm", "count", "epochs",
"variants": {"<name>": {"channels", "conv_parameters", "start", "per_epoch":
[[per bin] per epoch], "seconds"}}}``.

    python benchmarks/capacity_probe.py --init runs/cnn120refit/model.pt \\
        --variant narrow=8,16,32,64,64 --variant wide=32,64,128,128,128 --epochs 15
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


def parse_variant(text: str):
    """``name=c1,c2,...`` -> (name, [c1, c2, ...]); ``init`` alone -> ("init", None)."""
    if text == "init":
        return "init", None
    name, sep, chans = text.partition("=")
    try:
        channels = [int(c) for c in chans.split(",")]
    except ValueError:
        channels = []
    if not sep or not name or not channels or min(channels) < 1:
        raise argparse.ArgumentTypeError(f"variant {text!r}: expected NAME=C1,C2,... "
                                         "(positive channel counts) or init")
    return name, channels


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="data/bench", help="dataset directory (rtcd dataset)")
    p.add_argument("--init", required=True, help="model.pt whose last layer every variant reads")
    p.add_argument("--variant", action="append", type=parse_variant, required=True,
                   help="NAME=C1,C2,... (U-net channels per level) or init; repeatable")
    p.add_argument("--threshold", type=float, default=150.0,
                   help="train and score on screens of at least this modal RMS (nm)")
    p.add_argument("--edges", type=float, nargs="+", default=[150, 300, 430, 600],
                   help="score bins (nm)")
    p.add_argument("--epochs", type=int, default=15)
    p.add_argument("--lr", type=float, default=3e-3, help="learning rate of new variants")
    p.add_argument("--init-lr", type=float, default=3e-4, help="learning rate of 'init'")
    p.add_argument("--n-test", type=int, default=3000, help="held-out frames scored")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.epochs < 1 or args.threshold <= 0 or sorted(args.edges) != args.edges:
        p.error("--epochs must be >= 1, --threshold > 0 and --edges increasing")

    import torch
    from models.cnn import UNetReconstructor, load_model, relative_loss
    from _heldout import bin_means, large_screen_split
    from models.dataset import ChunkedDataset
    from models.errors import ModelError
    from models.evaluate import images_of
    from models.preprocess import Preprocessor
    torch.set_num_threads(args.threads)
    try:
        base, info = load_model(args.init)
        data = ChunkedDataset(args.data)
    except (ModelError, OSError, ValueError) as exc:
        print(f"capacity_probe: {exc}", file=sys.stderr)
        return 1
    if base.n_modes != data.n_modes:
        print(f"capacity_probe: {args.init} has {base.n_modes} modes, the data {data.n_modes}",
              file=sys.stderr)
        return 1
    try:
        train_idx, test_idx, size = large_screen_split(data, args.threshold, args.n_test,
                                                       args.seed, min_train=args.batch_size)
    except ValueError as exc:
        print(f"capacity_probe: {exc}", file=sys.stderr)
        return 1
    pre = Preprocessor(info["preprocess_params"], data.frame_shape)
    t0 = time.perf_counter()
    x_train, y_train = images_of(data, train_idx, pre), data.coeffs[train_idx]
    x_test, y_test = images_of(data, test_idx, pre), data.coeffs[test_idx]
    test_size = size[test_idx]
    out = {"init": args.init, "threshold_nm": args.threshold, "n_train": int(len(train_idx)),
           "n_test": int(len(test_idx)), "bins_nm": args.edges,
           "count": [int(((test_size >= a) & (test_size < b)).sum())
                     for a, b in zip(args.edges[:-1], args.edges[1:])],
           "epochs": args.epochs, "preprocess_seconds": round(time.perf_counter() - t0, 1),
           "variants": {}}

    def score(model):
        model.eval()
        with torch.no_grad():
            pred = np.concatenate([model(torch.from_numpy(x_test[s:s + 256])).numpy()
                                   for s in range(0, len(x_test), 256)])
        return bin_means(np.linalg.norm(y_test - pred, axis=1), test_size, args.edges)

    for name, channels in args.variant:
        torch.manual_seed(args.seed)
        if channels is None:
            model, lr = load_model(args.init)[0], args.init_lr
        else:
            model = UNetReconstructor(base.n_modes, base.config["crop_size"], channels,
                                      valid_mask=base.valid_mask(),
                                      output_scale=base.output_scale.numpy())
            with torch.no_grad():
                model.fc.load_state_dict(base.fc.state_dict())
                model.dec1.weight.zero_()
                model.dec1.bias.zero_()
            lr = args.lr
        model.set_dropout((0.1, 0.1, 0.0))
        for param in model.fc.parameters():
            param.requires_grad_(False)
        trained = [q for q in model.parameters() if q.requires_grad]
        optimizer = torch.optim.Adam(trained, lr=lr)
        result = {"channels": model.config["channels"],
                  "conv_parameters": int(sum(q.numel() for q in trained)),
                  "start": score(model), "per_epoch": []}
        order_rng = np.random.default_rng(args.seed)
        t1 = time.perf_counter()
        for _ in range(args.epochs):
            model.train()
            perm = order_rng.permutation(len(x_train))
            for s in range(0, len(perm) - args.batch_size + 1, args.batch_size):
                b = np.sort(perm[s:s + args.batch_size])
                loss = relative_loss(torch.from_numpy(y_train[b]),
                                     model(torch.from_numpy(x_train[b])))
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
            for group in optimizer.param_groups:
                group["lr"] *= 0.96
            result["per_epoch"].append(score(model))
            print(f"capacity_probe: {name} epoch {len(result['per_epoch'])}: "
                  f"{result['per_epoch'][-1]}", file=sys.stderr, flush=True)
        result["seconds"] = round(time.perf_counter() - t1, 1)
        out["variants"][name] = result
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
