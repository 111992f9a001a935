"""Refit a trained CNN's last (fully connected) layer in closed form.

Usage::

    python -m models.refit --data DIR --init model.pt|model.onnx --out DIR \\
        [--n-train N] [--n-val 5000] [--ridge R [R ...]] [--eps-nm 2] [--threads 2] \\
        [--pixels K] [--save-gram]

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

``--pixels K`` also makes the layer smaller, which makes the model faster
(the layer is most of its cost): the K valid pixels whose weights matter most
for that objective are kept by backward elimination on the same normal
equations (:func:`select_features`, no second pass over the data) and the
layer is refitted on them alone.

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

from .dataset import (ChunkedDataset, ConcatDataset, check_photon_flux, em_gain_of,
                      magnitude_to_flux_scale, open_dataset, photon_noise, split_dataset,
                      training_optics, with_dataset_dark)
from .preprocess import Preprocessor

__all__ = ["refit_last_layer", "normal_equations", "solve_refit", "select_features", "main"]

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
                frame = photon_noise(frame, data.flux[int(i)], scale, rng, dark=pre.params.dark,
                                     em_gain=em_gain_of(data, int(i)))
            pre(frame, out=out[k])
        yield idx, out


def _features(model, images, torch):
    with torch.no_grad():
        x = model.features(torch.from_numpy(images)).double()
    return torch.cat([x, torch.ones((len(x), 1), dtype=x.dtype)], dim=1)


def refit_last_layer(model, data: ChunkedDataset, params, train_idx, val_idx,
                     ridge=DEFAULT_RIDGE, eps_nm: float = 2.0, batch: int = 500,
                     progress=None, magnitude_range=None, seed: int = 0,
                     n_pixels: int | None = None, prune_progress=None, weights=None,
                     parts=None) -> dict:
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

    With ``n_pixels`` the layer is also made smaller: after the ridge path on
    all its pixels, :func:`select_features` keeps the ``n_pixels`` whose
    weights matter most at the best ridge, the model's valid-pixel mask
    shrinks to them (:meth:`models.cnn.UNetReconstructor.keep_features`) and
    the ridge path is solved again on them alone (the trained layer, which
    reads every pixel, no longer competes). ``result["pixels"]`` records the
    sizes and the validation losses on all pixels; ``gram`` is the kept
    pixels'. ``prune_progress(kept)`` is called after each elimination round.

    ``weights`` (one per frame of ``data``, default all 1) scales each frame's
    term of the objective, in the fit and in the validation loss (then a
    weighted mean); ``parts`` (one integer per frame of ``data``: which
    ``--data`` it came from) adds ``val_loss_by_part``, each ridge value's
    validation loss on each part's frames alone.
    """
    if not ridge or min(ridge) <= 0:
        raise ValueError(f"ridge values must be > 0, got {list(ridge)!r}")
    equations = normal_equations(model, data, params, train_idx, val_idx, eps_nm, batch,
                                 progress, magnitude_range, seed, weights, parts)
    return solve_refit(model, equations, ridge, n_pixels, prune_progress)


def normal_equations(model, data: ChunkedDataset, params, train_idx, val_idx,
                     eps_nm: float = 2.0, batch: int = 500, progress=None,
                     magnitude_range=None, seed: int = 0, weights=None, parts=None) -> dict:
    """One pass over the data: the refit's normal equations and validation features.

    Returns a dict of float64 tensors (the bias as a last, constant feature):
    ``gram`` (n + 1, n + 1) and ``cross`` (n + 1, m), summed over the training
    frames with the relative loss's weights; ``B0`` (m, n + 1), the trained
    layer in nm; ``scale``, the output scale; ``xv`` (float32) and ``tv``, the
    validation features and targets; ``qv``, the validation frames' weights,
    and ``pv``, their parts (None when not given); and ``n_train``, ``eps_nm``.
    The arguments are :func:`refit_last_layer`'s; :func:`solve_refit` finishes.
    """
    torch = _torch()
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
        if weights is not None:
            w = w * torch.from_numpy(np.sqrt(np.asarray(weights, np.float64)[idx]))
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
    qv = None if weights is None else torch.from_numpy(
        np.asarray(weights, np.float64)[val_idx])
    pv = None if parts is None else np.asarray(parts)[val_idx]
    return dict(gram=gram, cross=cross, B0=B0, scale=scale, xv=xv, tv=tv, qv=qv, pv=pv,
                n_train=int(len(train_idx)), eps_nm=float(eps_nm))


def solve_refit(model, equations: dict, ridge=DEFAULT_RIDGE, n_pixels: int | None = None,
                prune_progress=None) -> dict:
    """Solve :func:`normal_equations`' system into ``model.fc``; see :func:`refit_last_layer`.

    ``equations`` is not modified, so one pass over the data can serve several
    solves (each on its own copy of the model).
    """
    torch = _torch()
    from .cnn import relative_loss
    if not ridge or min(ridge) <= 0:
        raise ValueError(f"ridge values must be > 0, got {list(ridge)!r}")
    gram, cross, B0, scale = (equations[k] for k in ("gram", "cross", "B0", "scale"))
    tv, eps_nm, n_train = equations["tv"], equations["eps_nm"], equations["n_train"]
    n = gram.shape[0]

    qv, pv = equations.get("qv"), equations.get("pv")

    def loss_on(xv, rows=None):
        """The validation loss of weights B on the features ``xv`` (its ``rows`` only)."""
        t, q = (tv, qv) if rows is None else (tv[rows], None if qv is None else qv[rows])
        if rows is not None:
            xv = xv[rows]
        if q is None:
            return lambda B: float(relative_loss(t, (xv @ B.float().T).double(), eps_nm))

        def weighted(B):
            pred = (xv @ B.float().T).double()
            each = torch.linalg.vector_norm(t - pred, dim=1) / (
                torch.linalg.vector_norm(t, dim=1) + eps_nm)
            return float(torch.sum(q * each) / torch.sum(q))
        return weighted

    val_loss = loss_on(equations["xv"])
    result = dict(n_train=n_train, n_val=int(len(tv)),
                  eps_nm=float(eps_nm), ridge=[float(r) for r in ridge], val_loss={})
    if not (bool(torch.isfinite(gram).all()) and bool(torch.isfinite(cross).all())):
        raise ValueError("the normal equations hold NaN or Inf (the U-net's features of some "
                         "training frame are not finite): no fit is possible")
    result["val_loss"]["trained"] = val_loss(B0)

    def by_part(xv):
        """Each part's validation loss function (empty without parts)."""
        if pv is None or len(np.unique(pv)) < 2:
            return None
        return {str(int(k)): loss_on(xv, torch.from_numpy(np.flatnonzero(pv == k)))
                for k in np.unique(pv)}
    parts = by_part(equations["xv"])
    trained_by_part = {k: fn(B0) for k, fn in (parts or {}).items()}
    losses, best_r, best_B = _ridge_path(gram, cross, B0, ridge, val_loss, parts)
    if n_pixels is None:
        result["val_loss"].update(losses)
        best_key = None if best_r is None else f"{best_r:g}"
        if best_key is None or losses[best_key] >= result["val_loss"]["trained"]:
            best_key, best_B = "trained", B0
        kept = None
    else:
        if not 1 <= n_pixels < n - 1:
            raise ValueError(f"--pixels must be from 1 to {n - 2} (the layer reads {n - 1} "
                             f"pixels), got {n_pixels}")
        if best_r is None:
            raise ValueError("no ridge value gives a positive definite system on all the "
                             "pixels, so none can choose which to keep; try larger --ridge")
        rho = best_r * float(torch.trace(gram)) / n
        kept = select_features(gram, cross + rho * B0.T, rho, n_pixels, progress=prune_progress)
        result["pixels"] = {"before": n - 1, "kept": int(n_pixels),
                            "selection_ridge": f"{best_r:g}", "val_loss_all_pixels": losses}
        gram = gram[kept][:, kept]
        parts = by_part(equations["xv"][:, kept])
        losses, best_r, best_B = _ridge_path(gram, cross[kept], B0[:, kept], ridge,
                                             loss_on(equations["xv"][:, kept]), parts)
        if best_r is None:
            raise ValueError(f"no ridge value gives a positive definite system on the "
                             f"{n_pixels} kept pixels; try larger --ridge")
        result["val_loss"].update(losses)
        best_key = f"{best_r:g}"
    result["chosen"] = best_key
    if parts:
        result["val_loss_by_part"] = {k: {"trained": trained_by_part.get(k), **v}
                                      for k, v in parts.items()}
    result["gram"] = (gram[:-1, :-1] / n_train).float().numpy()   # main writes it (--save-gram)
    if kept is not None:
        model.keep_features(kept[:-1].numpy())
    with torch.no_grad():
        model.fc.weight.copy_((best_B[:, :-1] / scale[:, None]).float())
        model.fc.bias.copy_((best_B[:, -1] / scale).float())
    return result


def _ridge_path(gram, cross, B0, ridge, val_loss, also=None):
    """Solve the refit for every ridge value R (rho = R x mean Gram diagonal).

    Returns ``(losses, best_r, best_B)``: the validation loss per R, keyed
    ``f"{R:g}"`` (None where the system is not positive definite), the best R
    (None if none solved) and its (m, n) weights. ``also`` (name -> loss
    function) is filled in place with name -> {R: that loss} (not used to choose).
    """
    also_losses = {name: {} for name in (also or {})}
    torch = _torch()
    n = gram.shape[0]
    level = float(torch.trace(gram)) / n
    losses, best_r, best_B, best = {}, None, None, np.inf
    for r in ridge:
        rho = r * level
        system = gram + rho * torch.eye(n, dtype=torch.float64)
        factor, info = torch.linalg.cholesky_ex(system)
        del system
        if int(info) != 0:
            losses[f"{r:g}"] = None      # not positive definite at this ridge
            continue
        B = torch.cholesky_solve(cross + rho * B0.T, factor).T
        del factor
        loss = val_loss(B)
        losses[f"{r:g}"] = loss
        for name, fn in (also or {}).items():
            also_losses[name][f"{r:g}"] = fn(B)
        if loss < best:
            best_r, best_B, best = r, B, loss
    if also is not None:
        also.clear()
        also.update(also_losses)
    return losses, best_r, best_B


def select_features(gram, rhs, rho: float, n_keep: int, step: float = 0.05, progress=None):
    """Choose ``n_keep`` of a least-squares problem's features by backward elimination.

    The problem is ``min_B  tr(B A B^T) - 2 tr(B rhs)`` with ``A = gram + rho I``
    (``gram`` (n, n) float64, ``rhs`` (n, m)); its last feature (the constant of
    the bias) is always kept. Each round drops the ``step`` fraction of the
    remaining features whose removal raises the minimum least: removing feature
    i alone costs ``||X_i||^2 / (A^-1)_ii`` (X = A^-1 rhs, the solution), and
    both X and A^-1 are updated exactly for the removed block (a Schur
    complement, O(n^2 r) a round), so the features are never re-solved from
    scratch. Returns the kept positions (increasing, the last one n - 1).
    ``progress(kept)`` is called after each round.
    """
    torch = _torch()
    n = gram.shape[0]
    if not 1 <= n_keep < n - 1:
        raise ValueError(f"n_keep must be from 1 to {n - 2}, got {n_keep}")
    system = gram + rho * torch.eye(n, dtype=torch.float64)
    factor, info = torch.linalg.cholesky_ex(system)
    del system
    if int(info) != 0:
        raise ValueError("the regularised Gram matrix is not positive definite")
    inv = torch.cholesky_inverse(factor)
    del factor
    X = inv @ rhs
    active = torch.arange(n)
    while len(active) - 1 > n_keep:
        cost = (X * X).sum(dim=1) / torch.diagonal(inv)
        cost[-1] = float("inf")                         # the constant stays
        r = min(max(1, int(step * (len(active) - 1))), len(active) - 1 - n_keep)
        drop = torch.topk(cost, r, largest=False).indices
        keep = torch.ones(len(active), dtype=torch.bool)
        keep[drop] = False
        stay = keep.nonzero().squeeze(1)
        rows = inv[stay]
        inv_sr = rows[:, drop]
        sol = torch.linalg.solve(inv[drop][:, drop], torch.cat([inv_sr.T, X[drop]], dim=1))
        X = X[stay] - inv_sr @ sol[:, len(stay):]
        inv = rows[:, stay]
        del rows
        inv -= inv_sr @ sol[:, :len(stay)]
        del inv_sr, sol
        active = active[stay]
        if progress:
            progress(len(active) - 1)
    return active


def first_of_each_part(data, indices, n: int):
    """The first ``n`` of ``indices`` in each part of a :class:`ConcatDataset` (of the
    whole of a single dataset): ``--n-train`` and ``--n-val`` count per ``--data``."""
    if not isinstance(data, ConcatDataset):
        return indices[:n]
    part = data.part_of[indices]
    return np.concatenate([indices[part == k][:n] for k in range(len(data.parts))])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m models.refit",
                                description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, action="append",
                   help="directory of *.npz chunks; repeat it to mix datasets of the same "
                        "bench (e.g. rtcd dataset's and rtcd loop-dataset's), each split "
                        "60/15/25 on its own")
    p.add_argument("--mixed-optics", action="store_true",
                   help="mix --data sets recorded with other bench optics (WFS band, "
                        "pupil sampling...; refused without it)")
    p.add_argument("--init", required=True, help="trained model.pt or exported .onnx")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--n-train", type=int,
                   help="at most this many training frames of each --data (default all)")
    p.add_argument("--n-val", type=int, default=5000,
                   help="validation frames of each --data (default 5000)")
    p.add_argument("--ridge", type=float, nargs="+", default=list(DEFAULT_RIDGE),
                   help="ridge values R (rho = R x mean Gram diagonal) to try")
    p.add_argument("--weight", type=float, nargs="+", metavar="W",
                   help="one weight per --data, in order: each frame's term of the objective "
                        "(fit and validation) is multiplied by its folder's (default all 1)")
    p.add_argument("--eps-nm", type=float, default=2.0, help="epsilon of the relative loss, nm")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the 60/15/25 split")
    p.add_argument("--magnitude-range", type=float, nargs=2, metavar=("MIN", "MAX"),
                   help="photon noise at a magnitude drawn uniformly in [MIN, MAX] per frame "
                        "(the faint model's training; default: the data as recorded)")
    p.add_argument("--seed", type=int, default=0, help="seed of the photon noise")
    p.add_argument("--batch", type=int, default=500, help="frames per Gram update")
    p.add_argument("--threads", type=int, help="torch intra-op threads")
    p.add_argument("--pixels", type=int, metavar="K",
                   help="keep only the K valid pixels that matter most (backward elimination "
                        "on the normal equations) and refit on them: a smaller, faster "
                        "last layer (default: keep them all)")
    p.add_argument("--save-gram", action="store_true",
                   help="also write OUT/gram.npy, the weighted Gram matrix of the layer's "
                        "input (float32, n x n), for models.compact int4 --hessian")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    torch = _torch()
    from .cnn import load_initial_model, save_model
    from .export import export_onnx
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.monotonic()
    data_name = " --data ".join(args.data)
    try:
        data = open_dataset(args.data, mixed_optics=args.mixed_optics)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"--data {data_name}: {exc}") from None
    model, info = load_initial_model(args.init, data, data_name)
    train_idx, val_idx, _ = split_dataset(data, seed=args.split_seed)
    if args.n_train:
        train_idx = first_of_each_part(data, train_idx, args.n_train)
    val_idx = first_of_each_part(data, val_idx, args.n_val)
    if len(train_idx) == 0 or len(val_idx) == 0:
        raise ValueError(f"--data {data_name}: {len(train_idx)} training and {len(val_idx)} "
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

    def prune_progress(kept):
        print(f"\rrefit: {kept} pixels kept ({time.monotonic() - t0:.0f} s)", end="",
              file=sys.stderr, flush=True)

    if args.pixels is not None and args.pixels < 1:
        raise SystemExit(f"--pixels must be at least 1, got {args.pixels}")
    if args.pixels is not None and args.pixels >= model.fc.in_features:
        raise SystemExit(f"--pixels must be from 1 to {model.fc.in_features - 1} (the layer "
                         f"of --init reads {model.fc.in_features} pixels), got {args.pixels}")
    parts = data.part_of if isinstance(data, ConcatDataset) else None
    weights = None
    if args.weight is not None:
        if len(args.weight) != len(args.data):
            raise SystemExit(f"--weight: {len(args.weight)} value(s) for {len(args.data)} "
                             f"--data folder(s); give one per folder")
        if not all(np.isfinite(w) and w > 0 for w in args.weight):
            raise SystemExit(f"--weight must be finite numbers > 0, got {args.weight}")
        weights = np.asarray(args.weight, np.float64)[0 if parts is None else parts]
        weights = np.broadcast_to(weights, (len(data),))
    # --init's crops and normalisation, the dark of the frames refitted on
    params = with_dataset_dark(info["preprocess_params"], data)
    magnitudes = list(args.magnitude_range) if args.magnitude_range else None
    if magnitudes and not (np.all(np.isfinite(magnitudes)) and magnitudes[0] <= magnitudes[1]):
        raise SystemExit(f"--magnitude-range must be two finite numbers MIN <= MAX, got "
                         f"{magnitudes}")
    if magnitudes:
        try:
            check_photon_flux(data, "--magnitude-range")
        except ValueError as exc:
            raise SystemExit(f"--data {data_name}: {exc}") from None
    try:
        result = refit_last_layer(model, data, params, train_idx, val_idx, args.ridge,
                                  args.eps_nm, args.batch, progress, magnitudes, args.seed,
                                  n_pixels=args.pixels, prune_progress=prune_progress,
                                  weights=weights, parts=parts)
    except ValueError as exc:
        raise SystemExit(f"refit: {exc}") from None
    print(file=sys.stderr)
    gram = result.pop("gram")
    if args.save_gram:
        np.save(os.path.join(args.out, "gram.npy"), gram)
    del gram
    result["init"] = str(args.init)
    if args.weight is not None:
        result["weight"] = list(args.weight)
    result["data"] = args.data if len(args.data) > 1 else args.data[0]
    result["seconds"] = round(time.monotonic() - t0, 1)
    modes = info["modes"]
    flux = float(np.mean(data.flux))
    training = dict(info.get("training") or {})
    training.update({"refit": dict(result), "data": result["data"],
                     "training_flux_photons": flux, "magnitude_range": magnitudes})
    save_model(os.path.join(args.out, "model.pt"), model, params, modes, training)
    export_onnx(model.cpu(), os.path.join(args.out, "model.onnx"), params, {
        "basis": modes["basis"], "m2c_sha256": modes.get("m2c_sha256"),
        "m2c_fingerprint": modes.get("m2c_fingerprint"),
        "training_flux_photons": flux, "training_magnitude_range": magnitudes,
        "training_optics": training_optics(data), "frame_shape": data.frame_shape,
        "extra": {"refit": {k: result[k] for k in ("chosen", "val_loss", "n_train", "n_val",
                                                   "eps_nm", "pixels") if k in result},
                  "init": str(args.init)}})
    with open(os.path.join(args.out, "refit.json"), "w") as f:
        json.dump(result, f, indent=1)
    kept = ""
    if "pixels" in result:
        pix = result["pixels"]
        kept = (f" on {pix['kept']} of its {pix['before']} pixels (all of them: "
                f"{pix['val_loss_all_pixels'][pix['selection_ridge']]:.4f})")
    each = ""
    if "val_loss_by_part" in result:
        each = "; by --data: " + ", ".join(
            f"{args.data[int(k)]} {v['trained']:.4f} -> {v[result['chosen']]:.4f}"
            for k, v in result["val_loss_by_part"].items()
            if v.get(result["chosen"]) is not None and v.get("trained") is not None)
    print(f"refit: validation loss {result['val_loss']['trained']:.4f} (trained layer) -> "
          f"{result['val_loss'][result['chosen']]:.4f} (ridge {result['chosen']}){kept}, "
          f"{result['seconds']} s{each}")
    return 0


if __name__ == "__main__":
    from .errors import run_cli
    sys.exit(run_cli(main, "models.refit"))
