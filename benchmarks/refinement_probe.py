"""Does one learned refinement step do what the iterative fit does? A probe.

`phase_retrieval_bound.py` shows that many exact-gradient iterations from the
CNN's estimate recover much of what the CNN leaves at 430-600 nm. This tries
the learned shortcut: a second U-net fed the frame and the image that the
first estimate predicts (rendered noiselessly by the bench's own optics, the
exact forward model a simulation has), trained to output the correction.
Its two images enter through a 1x1 convolution that starts as their
difference, and it reads out through ``--init``'s last layer (frozen) after
the U-net (whose last transposed convolution starts at zero), so at the
start it is a linear read-out of the difference. It is trained on the
training-split screens of at least ``--threshold`` nm (relative loss on the
refined estimate, Adam, lr decayed 0.96 per epoch) and scored, like
``capacity_probe.py``, as the mean residual RMS of held-out test screens in
the ``--edges`` bins.

Prints one JSON object: ``{"threshold_nm", "n_train", "n_test", "bins_nm",
"count", "first_stage": [per bin], "start": [...], "per_epoch": [[per bin]
per epoch], "prepare_seconds", "seconds"}``. Needs torch and the dataset's
bench (a Fourier basis whose m2c matches the data's).

    python benchmarks/refinement_probe.py --data data/bench \\
        --init runs/cnn120refit/model.pt --cnn models/shipped/cnn.onnx --epochs 12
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


def make_refiner(base):
    """The two-image U-net described above, built around ``base`` (a UNetReconstructor)."""
    import torch
    from torch import nn
    from models.cnn import UNetReconstructor

    class Refiner(nn.Module):
        def __init__(self):
            super().__init__()
            self.mix = nn.Conv2d(8, 4, 1)
            self.unet = UNetReconstructor(base.n_modes, base.config["crop_size"],
                                          base.config["channels"], valid_mask=base.valid_mask(),
                                          output_scale=base.output_scale.numpy(),
                                          dropout=(0.1, 0.1, 0.0))
            with torch.no_grad():
                self.mix.weight.zero_()
                self.mix.bias.zero_()
                for i in range(4):                  # frame minus predicted image
                    self.mix.weight[i, i] = 1.0
                    self.mix.weight[i, 4 + i] = -1.0
                self.unet.fc.load_state_dict(base.fc.state_dict())
                self.unet.dec1.weight.zero_()
                self.unet.dec1.bias.zero_()
            for param in self.unet.fc.parameters():
                param.requires_grad_(False)

        def forward(self, x8):
            return self.unet(self.mix(x8))

    return Refiner()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="data/bench", help="dataset directory (rtcd dataset)")
    p.add_argument("--init", default="runs/cnn120refit/model.pt",
                   help="model.pt whose preprocessing, channels and last layer the refiner takes")
    p.add_argument("--cnn", default="models/shipped/cnn.onnx", help="the first stage")
    p.add_argument("--threshold", type=float, default=150.0,
                   help="train and score on screens of at least this RMS (nm)")
    p.add_argument("--edges", type=float, nargs="+", default=[150, 300, 430, 600])
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--n-test", type=int, default=3000)
    p.add_argument("--pupil-pixels", type=int, default=120, help="the bench that renders")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    import torch
    from _heldout import bin_means, large_screen_split
    from drivers.bench.bench import Bench, BenchConfig
    from drivers.bench.modes import make_fourier_modes
    from models.cnn import load_model, relative_loss
    from models.dataset import ChunkedDataset
    from models.errors import ModelError
    from models.evaluate import images_of, predict
    from models.metadata import matrix_sha256
    from models.onnx_backend import load_reconstructor
    from models.preprocess import Preprocessor
    torch.set_num_threads(args.threads)
    try:
        base, info = load_model(args.init)
        first = load_reconstructor(args.cnn)
        data = ChunkedDataset(args.data)
    except (ModelError, OSError, ValueError) as exc:
        print(f"refinement_probe: {exc}", file=sys.stderr)
        return 1
    geometry = data.geometry
    n_controlled = int(geometry.get("n_controlled_modes") or 0)
    m2c = make_fourier_modes(n_controlled).m2c[:data.n_modes].astype(np.float32) \
        if n_controlled >= data.n_modes else None
    if m2c is None or matrix_sha256(m2c) != geometry.get("m2c_sha256"):
        print(f"refinement_probe: {args.data} was not recorded in the bench's Fourier basis "
              "(its m2c_sha256 does not match)", file=sys.stderr)
        return 1
    if base.n_modes != data.n_modes or first.n_modes != data.n_modes:
        print(f"refinement_probe: the models' modes ({base.n_modes}, {first.n_modes}) are not "
              f"the data's {data.n_modes}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    try:
        train_idx, test_idx, size = large_screen_split(data, args.threshold, args.n_test,
                                                       args.seed, min_train=args.batch_size)
    except ValueError as exc:
        print(f"refinement_probe: {exc}", file=sys.stderr)
        return 1
    pre = Preprocessor(info["preprocess_params"], data.frame_shape)
    pre_first = Preprocessor(first.preprocess_params, data.frame_shape)
    bench = Bench(BenchConfig(photon_noise=False, pupil_pixels=args.pupil_pixels))
    woofer = np.zeros((11, 11), np.float32)

    def inputs(idx):
        """(frame, predicted image) pairs (N, 8, S, S) and the first estimates."""
        est = predict(first, images_of(data, idx, pre_first))
        frames = images_of(data, idx, pre)
        x = np.concatenate([frames, np.empty_like(frames)], axis=1)
        for k, c in enumerate(est):
            image = bench.wfs_intensity(bench.mirrors.opd_m(woofer, (c @ m2c).reshape(50, 50)))
            pre(image, out=x[k, 4:])
        return x, est

    x_train, e_train = inputs(train_idx)
    x_test, e_test = inputs(test_idx)
    y_train, y_test = data.coeffs[train_idx], data.coeffs[test_idx]
    test_size = size[test_idx]
    out = {"threshold_nm": args.threshold, "n_train": int(len(train_idx)),
           "n_test": int(len(test_idx)), "bins_nm": args.edges,
           "count": [int(((test_size >= a) & (test_size < b)).sum())
                     for a, b in zip(args.edges[:-1], args.edges[1:])],
           "first_stage": bin_means(np.linalg.norm(y_test - e_test, axis=1), test_size,
                                    args.edges),
           "prepare_seconds": round(time.perf_counter() - t0, 1)}
    torch.manual_seed(args.seed)
    model = make_refiner(base)
    optimizer = torch.optim.Adam([q for q in model.parameters() if q.requires_grad], lr=args.lr)

    def score():
        model.eval()
        with torch.no_grad():
            d = np.concatenate([model(torch.from_numpy(x_test[s:s + 256])).numpy()
                                for s in range(0, len(x_test), 256)])
        return bin_means(np.linalg.norm(y_test - (e_test + d), axis=1), test_size, args.edges)

    out["start"], out["per_epoch"] = score(), []
    order = np.random.default_rng(args.seed)
    for _ in range(args.epochs):
        model.train()
        perm = order.permutation(len(x_train))
        for s in range(0, len(perm) - args.batch_size + 1, args.batch_size):
            b = np.sort(perm[s:s + args.batch_size])
            refined = torch.from_numpy(e_train[b]) + model(torch.from_numpy(x_train[b]))
            loss = relative_loss(torch.from_numpy(y_train[b]), refined)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        for group in optimizer.param_groups:
            group["lr"] *= 0.96
        out["per_epoch"].append(score())
        print(f"refinement_probe: epoch {len(out['per_epoch'])}: {out['per_epoch'][-1]}",
              file=sys.stderr, flush=True)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
