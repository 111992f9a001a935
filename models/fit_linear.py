"""Fit the linear reconstructor on a chunked dataset (paper section 2.4).

Usage::

    python -m models.fit_linear --data DIR --out linear.npz \\
        [--max-rms-nm 20] [--n-train 14000] [--n-val 3000] [--like MODEL.onnx]

Takes, from the same 60/15/25 split as the CNN training, the training and
validation samples whose wavefront RMS (norm of the coefficients, nm) is
below ``--max-rms-nm``, preprocesses them with the one preprocessing function,
and solves the regularised least squares for every ``--rhos`` value, keeping
the one with the lowest validation RMS. The flat-wavefront reference is a
given frame (``--reference``) or the intercept of an affine fit on the
smallest aberrations (:func:`models.linear.estimate_reference`).
``--magnitude M`` adds photon noise at magnitude M first (the paper refits at
8th magnitude with ``--max-rms-nm 100``; refused on a set whose flux is in camera
counts). The dark an instrument's set was recorded against (its dataset.json's
``dark``) is subtracted, and the model carries it. Numpy only.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .errors import check_out_file
from .dataset import (ChunkedDataset, check_photon_flux, em_gain_of, magnitude_to_flux_scale,
                      photon_noise, split_indices, training_optics, with_dataset_dark)
from .linear import estimate_reference, fit
from .metadata import mode_description
from .onnx_backend import load_reconstructor
from .preprocess import (PreprocessParams, Preprocessor, pupil_mask_from_images,
                         suggest_norm_constant)

__all__ = ["main"]


def _images(data, indices, pre, magnitude, seed):
    out = np.empty((len(indices),) + pre.output_shape, dtype=np.float32)
    for k, i in enumerate(indices):
        frame = data.frame(int(i))
        if magnitude is not None:
            rng = np.random.default_rng([seed, int(i)])
            frame = photon_noise(frame, data.flux[i], magnitude_to_flux_scale(magnitude), rng,
                                 dark=pre.params.dark, em_gain=em_gain_of(data, int(i)))
        pre(frame, out=out[k])
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m models.fit_linear",
                                description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="directory of *.npz chunks")
    p.add_argument("--out", required=True, help="output .npz file")
    p.add_argument("--max-rms-nm", type=float, default=20.0,
                   help="use samples with wavefront RMS below this (nm, default 20)")
    p.add_argument("--n-train", type=int, default=14000, help="at most this many fit samples")
    p.add_argument("--n-val", type=int, default=3000, help="at most this many rho samples")
    p.add_argument("--rhos", type=float, nargs="+",
                   help="regularisation values to try (default: 25 values from 1e-12 to 1 "
                        "times the largest squared singular value)")
    p.add_argument("--reference", help=".npy raw frame taken with a flat wavefront")
    p.add_argument("--like", help="reconstructor file whose preprocessing to reuse")
    p.add_argument("--norm-constant", type=float, help="normalisation constant")
    p.add_argument("--crop-size", type=int, default=64, help="crop side in pixels")
    p.add_argument("--valid-threshold", type=float, default=0.1,
                   help="valid pixels: reference above this fraction of its bright level")
    p.add_argument("--magnitude", type=float, help="add photon noise at this magnitude")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the 60/15/25 split")
    p.add_argument("--seed", type=int, default=0, help="seed of the photon noise")
    p.add_argument("--basis", help="mode basis name (default: from the data's geometry)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    check_out_file(args.out, args.like)
    data = ChunkedDataset(args.data)
    if args.magnitude is not None:
        check_photon_flux(data, "--magnitude")
    train_idx, val_idx, _ = split_indices(len(data), seed=args.split_seed)
    rms = np.linalg.norm(data.coeffs, axis=1)
    fit_idx = train_idx[rms[train_idx] < args.max_rms_nm][:args.n_train]
    val_sel = val_idx[rms[val_idx] < args.max_rms_nm][:args.n_val]
    if len(fit_idx) == 0 or len(val_sel) == 0:
        raise SystemExit(f"no sample under {args.max_rms_nm} nm RMS in {args.data}")
    if len(fit_idx) <= data.n_modes:
        # fewer equations than unknowns per pixel: rho alone fills the rest, and such a
        # model (364 samples for 1000 modes) took the loop's Strehl to 0.001; without
        # --reference the reference's affine fit refused the same set, with --reference
        # nothing did
        raise SystemExit(
            f"{len(fit_idx)} fit samples under {args.max_rms_nm:g} nm RMS in {args.data}'s "
            f"training split, for {data.n_modes} modes: at least {data.n_modes + 1} are "
            "needed (a larger set, or a larger --max-rms-nm)")
    if args.like:     # its crops and normalisation; the dark of these frames
        params = with_dataset_dark(load_reconstructor(args.like).preprocess_params, data)
    else:
        centres = data.crop_centres()
        norm = args.norm_constant or suggest_norm_constant(data.frames(fit_idx[:256]), centres,
                                                           args.crop_size, dark=data.dark)
        params = PreprocessParams(crop_centres=centres, crop_size=args.crop_size,
                                  norm_constant=norm, dark=data.dark)
    pre = Preprocessor(params, data.frame_shape)
    X = _images(data, fit_idx, pre, args.magnitude, args.seed)
    Xv = _images(data, val_sel, pre, args.magnitude, args.seed + 1)
    if args.reference:
        reference = pre(np.load(args.reference)).copy()
        reference_source = args.reference
    else:
        smallest = fit_idx[np.argsort(rms[fit_idx])][:max(4 * (data.n_modes + 1), 256)]
        order = np.searchsorted(fit_idx, smallest)
        reference = estimate_reference(X[order], data.coeffs[smallest])
        reference_source = f"intercept of an affine fit on {len(smallest)} samples"
    mask = pupil_mask_from_images(reference, rel_threshold=args.valid_threshold)
    modes = mode_description(args.basis or data.geometry.get("basis", "unknown"), data.n_modes,
                             m2c_sha256=data.geometry.get("m2c_sha256"),
                             m2c_fingerprint=data.geometry.get("m2c_fingerprint"))
    model, rho, val_rms = fit(
        X, data.coeffs[fit_idx], args.rhos, Xv, data.coeffs[val_sel], reference=reference,
        valid_mask=mask, preprocess_params=params, modes=modes,
        metadata={"data": args.data, "max_rms_nm": args.max_rms_nm,
                  "magnitude": args.magnitude, "reference": reference_source,
                  "training_flux_photons": float(np.mean(data.flux)),
                  "training_optics": training_optics(data)})
    model.save(args.out)
    print(f"{args.out}: {len(fit_idx)} fit and {len(val_sel)} validation samples under "
          f"{args.max_rms_nm} nm, {model.n_valid_pixels} valid pixels, rho {rho:.3g}, "
          f"validation RMS {val_rms:.2f} nm (inputs {np.sqrt(np.mean(rms[val_sel] ** 2)):.2f} nm)")
    if model.metadata["rho_at_scan_edge"]:
        print("warning: the best rho is at the end of the scan; widen --rhos", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from .errors import run_cli
    sys.exit(run_cli(main, "models.fit_linear"))
