"""Refit a trained CNN's last (fully connected) layer in closed form.

Usage::

    python -m models.refit --data DIR --init model.pt|model.onnx --out DIR \\
        [--n-train N] [--n-val 5000] [--ridge R [R ...]] [--eps-nm 2] [--threads 2]

The fully connected layer is linear in its input (the corrected image's
valid pixels, :meth:`models.cnn.UNetReconstructor.features`), so with the
rest of the network frozen its best weights solve a least-squares problem.
Stochastic training leaves them short of it: on the 120-px bench the trained
layer reproduced the upper half of the spatial frequencies at 16-38% of their
size in the closed-loop range (2-150 nm) while the truth and the prediction
were 64-98% correlated (``benchmarks/modal_scaling.py``): an under-scaled
prediction, mode by mode.

The refit minimises, over the training split (the same 60/15/25 split as
:mod:`models.train`)::

    sum_j ||t_j - B x_j||^2 / (||t_j|| + eps)^2  +  rho ||B - B0||^2

with ``x_j`` the features (and a constant, for the bias), ``t_j`` the true
coefficients (nm), ``B0`` the trained layer (the ridge pulls towards it, so
``rho -> inf`` gives back the trained model) and the weights the squared
form of the paper's relative loss. ``rho`` is ``R * trace(G) / n`` for each
``--ridge`` value R (G the weighted Gram matrix); the one with the lowest
relative loss on ``--n-val`` validation frames is kept, and the trained layer
itself competes, so the result is never worse on validation than the input
model. One pass over the data: the Gram matrix (n x n, n ~ 10,000 pixels) is
accumulated in float64 from float32 products, then one Cholesky solve per R.

Writes ``OUT/model.pt`` (for ``--init`` of further training), ``OUT/model.onnx``
(float32; compact it with :mod:`models.compact`) and ``OUT/refit.json``
(validation loss for every R, the choice, the seconds taken).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from .dataset import ChunkedDataset, magnitude_to_flux_scale, photon_noise, split_indices
from .errors import ModelError
from .metadata import model_data_mismatch
from .preprocess import Preprocessor

__all__ = ["refit_last_layer", "main"]

DEFAULT_RIDGE = (1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0)


def _torch():
    try:
        import torch
    except ImportError:
        raise SystemExit("models.refit needs torch (pip install torch==2.13.0)") from None
    return torch


def _batches(data, indices, pre, batch, magnitude_range=None, seed=0):
    """(indices, preprocessed images) in batches; with ``magnitude_range``, photon
    noise first at a magnitude drawn per frame (generator seeded by (seed, index))."""
    for s in range(0, len(indices), batch):
        idx = indices[s:s + batch]
        out = np.empty((len(idx),) + pre.output_shape, np.float32)
        for k, i in enumerate(idx):
            frame = data.frame(int(i))
            if magnitude_range is not None:
                rng = np.random.default_rng([seed, int(i)])
                scale = magnitude_to_flux_scale(rng.uniform(*magnitude_range))
                frame = photon_noise(frame, data.flux[int(i)], scale, rng, dark=pre.params.dark)
            pre(frame, out=out[k])
        yield idx, out


def _features(model, images, torch):
    with torch.no_grad():
        x = model.features(torch.from_numpy(images)).double()
    return torch.cat([x, torch.ones((len(x), 1), dtype=x.dtype)], dim=1)


def refit_last_layer(model, data: ChunkedDataset, params, train_idx, val_idx,
                     ridge=DEFAULT_RIDGE, eps_nm: float = 2.0, batch: int = 500,
                     progress=None, magnitude_range=None, seed: int = 0) -> dict:
    """Refit ``model.fc`` in place (the model left in eval mode); return what was done.

    ``model`` is a :class:`models.cnn.UNetReconstructor`, ``params`` its
    :class:`models.preprocess.PreprocessParams`; ``train_idx`` / ``val_idx``
    index ``data``. ``progress(done, total)`` is called after every batch. With
    ``magnitude_range`` (min, max) every frame gets photon noise at a magnitude drawn
    uniformly in it (relative to the data's flux, as ``models.train``), for a "faint"
    model. See the module docstring for the objective.

    Returns what was done: ``ridge``, ``val_loss`` (per ridge value and for the
    trained layer, key ``"trained"``), ``chosen``, ``n_train``, ``n_val``,
    ``eps_nm`` and ``gram``, the (n, n) float32 weighted Gram matrix of the
    layer's input over the training frames (per frame), the ``--hessian`` of
    ``models.compact int4``.
    """
    torch = _torch()
    from .cnn import relative_loss
    if not ridge or min(ridge) <= 0:
        raise ValueError(f"ridge values must be > 0, got {list(ridge)!r}")
    if len(train_idx) == 0 or len(val_idx) == 0:
        raise ValueError("refit needs training and validation frames")
    model.eval()
    pre = Preprocessor(params, data.frame_shape)
    scale = model.output_scale.detach().double()
    w0 = model.fc.weight.detach().double() * scale[:, None]       # (m, n) in nm
    b0 = model.fc.bias.detach().double() * scale
    B0 = torch.cat([w0, b0[:, None]], dim=1)                       # (m, n + 1)
    n = B0.shape[1]
    gram = torch.zeros((n, n), dtype=torch.float64)
    cross = torch.zeros((n, B0.shape[0]), dtype=torch.float64)
    coeffs = data.coeffs
    done = 0
    for idx, images in _batches(data, train_idx, pre, batch, magnitude_range, seed):
        x = _features(model, images, torch)
        t = torch.from_numpy(coeffs[idx].astype(np.float64))
        w = 1.0 / (torch.linalg.vector_norm(t, dim=1) + eps_nm)
        xw = (x * w[:, None]).float()
        gram += (xw.T @ xw).double()
        cross += xw.double().T @ (t * w[:, None])
        done += len(idx)
        if progress:
            progress(done, len(train_idx))
    xv = torch.cat([_features(model, images, torch).float()
                    for _, images in _batches(data, val_idx, pre, batch, magnitude_range,
                                              seed)])
    tv = torch.from_numpy(coeffs[val_idx].astype(np.float64))

    def val_loss(B):
        return float(relative_loss(tv, (xv @ B.float().T).double(), eps_nm))

    result = dict(n_train=int(len(train_idx)), n_val=int(len(val_idx)),
                  eps_nm=float(eps_nm), ridge=[float(r) for r in ridge], val_loss={})
    best_key, best_B = "trained", B0
    result["val_loss"]["trained"] = best = val_loss(B0)
    if not (bool(torch.isfinite(gram).all()) and bool(torch.isfinite(cross).all())):
        raise ValueError("the normal equations hold NaN or Inf (the U-net's features of some "
                         "training frame are not finite): no fit is possible")
    level = float(torch.trace(gram)) / n
    for r in ridge:
        rho = r * level
        system = gram + rho * torch.eye(n, dtype=torch.float64)
        factor, info = torch.linalg.cholesky_ex(system)
        if int(info) != 0:
            result["val_loss"][f"{r:g}"] = None      # not positive definite at this ridge
            continue
        B = torch.cholesky_solve(cross + rho * B0.T, factor).T
        loss = val_loss(B)
        result["val_loss"][f"{r:g}"] = loss
        if loss < best:
            best_key, best_B, best = f"{r:g}", B, loss
    result["chosen"] = best_key
    result["gram"] = (gram[:-1, :-1] / len(train_idx)).float().numpy()   # main writes it (--save-gram)
    with torch.no_grad():
        model.fc.weight.copy_((best_B[:, :-1] / scale[:, None]).float())
        model.fc.bias.copy_((best_B[:, -1] / scale).float())
    return result


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m models.refit",
                                description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="directory of *.npz chunks")
    p.add_argument("--init", required=True, help="trained model.pt or exported .onnx")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--n-train", type=int, help="at most this many training frames (default all)")
    p.add_argument("--n-val", type=int, default=5000, help="validation frames (default 5000)")
    p.add_argument("--ridge", type=float, nargs="+", default=list(DEFAULT_RIDGE),
                   help="ridge values R (rho = R x mean Gram diagonal) to try")
    p.add_argument("--eps-nm", type=float, default=2.0, help="epsilon of the relative loss, nm")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the 60/15/25 split")
    p.add_argument("--magnitude-range", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="photon noise at a magnitude drawn uniformly in [MIN, MAX] per frame "
                        "(the faint model's training; default: the data as recorded)")
    p.add_argument("--seed", type=int, default=0, help="seed of the photon noise")
    p.add_argument("--batch", type=int, default=500, help="frames per Gram update")
    p.add_argument("--threads", type=int, help="torch intra-op threads")
    p.add_argument("--save-gram", action="store_true",
                   help="also write OUT/gram.npy, the weighted Gram matrix of the layer's "
                        "input (float32, n x n), for models.compact int4 --hessian")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    torch = _torch()
    from .cnn import load_model, load_onnx_model, save_model
    from .export import export_onnx
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.monotonic()
    try:
        data = ChunkedDataset(args.data)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"--data {args.data}: {exc}") from None
    loader = load_onnx_model if str(args.init).endswith(".onnx") else load_model
    try:
        model, info = loader(args.init)
    except ModelError as exc:
        raise SystemExit(f"--init: {exc}") from None
    if model.n_modes != data.n_modes:
        raise SystemExit(f"--init {args.init}: model has {model.n_modes} modes, the data "
                         f"{data.n_modes}")
    problem = model_data_mismatch(info.get("modes"), info.get("frame_shape"),
                                  data.frame_shape, data.geometry)
    if problem:
        raise ValueError(f"--init {args.init}: not a model of {args.data}: {problem}")
    train_idx, val_idx, _ = split_indices(len(data), seed=args.split_seed)
    if args.n_train:
        train_idx = train_idx[:args.n_train]
    val_idx = val_idx[:args.n_val]
    if len(train_idx) == 0 or len(val_idx) == 0:
        raise ValueError(f"--data {args.data}: {len(train_idx)} training and {len(val_idx)} "
                         f"validation frames; each needs at least one")
    for name in ("model.pt", "model.onnx"):     # --out the --init's folder replaced it
        target = os.path.join(args.out, name)
        if os.path.exists(target) and os.path.samefile(target, args.init):
            raise ValueError(f"--out {args.out}: its {name} is the --init model, which the "
                             f"refit would replace; choose another --out")
    os.makedirs(args.out, exist_ok=True)

    def progress(done, total):
        print(f"\rrefit: {done}/{total} frames ({time.monotonic() - t0:.0f} s)", end="",
              file=sys.stderr, flush=True)

    params = info["preprocess_params"]
    magnitudes = list(args.magnitude_range) if args.magnitude_range else None
    if magnitudes and not (np.all(np.isfinite(magnitudes)) and magnitudes[0] <= magnitudes[1]):
        raise SystemExit(f"--magnitude-range must be two finite numbers MIN <= MAX, got "
                         f"{magnitudes}")
    try:
        result = refit_last_layer(model, data, params, train_idx, val_idx, args.ridge,
                                  args.eps_nm, args.batch, progress, magnitudes, args.seed)
    except ValueError as exc:
        raise SystemExit(f"refit: {exc}") from None
    print(file=sys.stderr)
    gram = result.pop("gram")
    if args.save_gram:
        np.save(os.path.join(args.out, "gram.npy"), gram)
    del gram
    result["init"] = str(args.init)
    result["data"] = str(args.data)
    result["seconds"] = round(time.monotonic() - t0, 1)
    modes = info["modes"]
    flux = float(np.mean(data.flux))
    training = dict(info.get("training") or {})
    training.update({"refit": dict(result), "data": str(args.data),
                     "training_flux_photons": flux, "magnitude_range": magnitudes})
    save_model(os.path.join(args.out, "model.pt"), model, params, modes, training)
    export_onnx(model.cpu(), os.path.join(args.out, "model.onnx"), params, {
        "basis": modes["basis"], "m2c_sha256": modes.get("m2c_sha256"),
        "m2c_fingerprint": modes.get("m2c_fingerprint"),
        "training_flux_photons": flux, "training_magnitude_range": magnitudes,
        "frame_shape": data.frame_shape,
        "extra": {"refit": {k: result[k] for k in ("chosen", "val_loss", "n_train", "n_val",
                                                   "eps_nm")}, "init": str(args.init)}})
    with open(os.path.join(args.out, "refit.json"), "w") as f:
        json.dump(result, f, indent=1)
    print(f"refit: validation loss {result['val_loss']['trained']:.4f} (trained layer) -> "
          f"{result['val_loss'][result['chosen']]:.4f} (ridge {result['chosen']}), "
          f"{result['seconds']} s")
    return 0


if __name__ == "__main__":
    from .errors import run_cli
    sys.exit(run_cli(main, "models.refit"))
