"""Open-loop evaluation on the held-out 25%: the paper's Fig. 3, 5 and 6.

Usage::

    python -m models.evaluate --data DIR --cnn cnn.onnx --linear linear.npz \\
        [--cnn-faint faint.onnx] [--linear-faint linear_i8.npz] --out REPORT_DIR

Writes ``report.json`` and ``fig3_accuracy.png``, ``fig5_magnitude8.png``,
``fig6_sensitivity.png`` (when matplotlib is installed) to REPORT_DIR:

- accuracy (Fig. 3): the residual RMS of the reconstruction (the norm of the
  coefficient error, nm) against the input RMS (the norm of the applied
  coefficients on the reconstructed modes), in log-spaced bins, mean and the
  68% and 95% bands, and the improvement factor residual / input;
- the same at an I = 8 star (Fig. 5): Poisson noise added at 10^(-0.4 x 8)
  times the training flux, with the faint models when given;
- the sensitivity limit (Fig. 6): for each magnitude, the smallest input RMS
  at which the mean residual is 95% of the input, with the analytic curve
  sigma = sqrt(N_modes / N_ph) / 1.4 rad (converted to nm at the WFS
  wavelength).

``report.json``: ``{"cnn": {"residual_nm_at_600nm", "dynamic_range_nm",
"sensitivity_limit_nm": {"<magnitude>": ..}, ...}, "linear": {...},
"cnn_faint": {...}}``. ``residual_nm_at_600nm`` is the mean residual of the
test inputs between 500 and 600 nm RMS; ``dynamic_range_nm`` the largest
input RMS at which the mean improvement factor is still below 1, and
``dynamic_range_beyond_data`` true when that is the top bin of the test set
(the model still improves there, so the true range is larger and two such
models are not told apart).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from .dataset import (ChunkedDataset, check_photon_flux, em_gain_of, magnitude_to_flux_scale,
                      model_optics_differences, photon_noise, split_indices)
from .metadata import model_data_mismatch
from .onnx_backend import load_reconstructor
from .preprocess import Preprocessor

WFS_WAVELENGTH_NM = 842.0
BINS_NM = np.geomspace(0.2, 600.0, 25)


def predict(model, images: np.ndarray, batch: int = 256) -> np.ndarray:
    """Reconstructions (N, n_modes) of preprocessed images (N, 4, S, S)."""
    out = np.empty((len(images), model.n_modes), np.float32)
    for s in range(0, len(images), batch):
        out[s:s + batch] = model.predict(images[s:s + batch])
    return out


def preprocessor_for(model, data) -> Preprocessor:
    """The Preprocessor a model runs with on ``data``'s frames: its own, but with the
    dark the set was recorded against where the set has one (an instrument's set,
    ``rtcctl dataset``), as the loop subtracts the camera's dark of its night
    (``reconstructor.dark``) in place of the one the model carries; a set without a
    dark (the simulated bench's) keeps the model's preprocessing as it is."""
    params = model.preprocess_params
    dark = getattr(data, "dark", None)
    if dark is not None:
        params = params.replace(dark=dark)
    return Preprocessor(params, data.frame_shape)


def dark_difference(model, data) -> str | None:
    """Words for a model whose dark is not the one ``data`` was recorded against (None
    when both agree or neither has one): its figures there are those of frames less
    the set's dark (:func:`preprocessor_for`), or, for a set without a dark, of raw
    frames less the model's."""
    mine, theirs = model.preprocess_params.dark, getattr(data, "dark", None)
    if mine is None and theirs is None:
        return None
    if mine is not None and theirs is not None and np.shape(mine) == np.shape(theirs) \
            and np.array_equal(np.asarray(mine, np.float32), np.asarray(theirs, np.float32)):
        return None
    if theirs is None:
        return ("it carries a dark and the set was recorded without one: its raw frames "
                "less the model's dark")
    if mine is None:
        return "it carries no dark: the set's frames less the set's dark"
    return "it carries another dark than the set's: the set's frames less the set's dark"


def held_out_sample(data: ChunkedDataset, n: int, seed: int, split_seed: int = 0) -> np.ndarray:
    """Sorted indices of ``n`` frames drawn at random (``seed``) from the test split
    (all of it when it holds fewer): the held-out frames of the benchmarks."""
    test = split_indices(len(data), seed=split_seed)[2]
    return np.sort(np.random.default_rng(seed).choice(test, min(n, len(test)), replace=False))


def images_of(data: ChunkedDataset, indices, pre: Preprocessor, magnitude=None,
              seed: int = 0) -> np.ndarray:
    """Preprocessed images of samples, with photon noise at ``magnitude`` when given."""
    out = np.empty((len(indices),) + pre.output_shape, np.float32)
    for k, i in enumerate(indices):
        frame = data.frame(int(i))
        if magnitude is not None:
            rng = np.random.default_rng([seed, int(i), int(round(10 * magnitude))])
            # the dark the set was recorded against, the one its flux is measured above
            dark = getattr(data, "dark", None)
            frame = photon_noise(frame, data.flux[i], magnitude_to_flux_scale(magnitude), rng,
                                 dark=pre.params.dark if dark is None else dark,
                                 em_gain=em_gain_of(data, int(i)))
        pre(frame, out=out[k])
    return out


MIN_BIN_COUNT = 5
"""Samples an input-RMS bin needs to be a point of a curve."""


def _bins(inp: np.ndarray, bins):
    """(geometric centre, selection) of each input-RMS bin holding at least MIN_BIN_COUNT
    samples."""
    for a, b in zip(bins[:-1], bins[1:]):
        sel = (inp >= a) & (inp < b)
        if sel.sum() >= MIN_BIN_COUNT:
            yield math.sqrt(a * b), sel


def curve(inp: np.ndarray, res: np.ndarray, bins=BINS_NM) -> dict:
    """Binned residual statistics against input RMS (nm)."""
    centres, mean, lo68, hi68, lo95, hi95, ratio, count = [], [], [], [], [], [], [], []
    for centre, sel in _bins(inp, bins):
        r = res[sel]
        centres.append(centre)
        mean.append(float(r.mean()))
        lo68.append(float(np.percentile(r, 16)))
        hi68.append(float(np.percentile(r, 84)))
        lo95.append(float(np.percentile(r, 2.5)))
        hi95.append(float(np.percentile(r, 97.5)))
        ratio.append(float(np.mean(r / inp[sel])))
        count.append(int(sel.sum()))
    return {"input_nm": centres, "residual_mean_nm": mean, "residual_68_nm": [lo68, hi68],
            "residual_95_nm": [lo95, hi95], "improvement_factor": ratio, "count": count}


def gain_curve(inp: np.ndarray, pred: np.ndarray, true: np.ndarray, bins=BINS_NM,
               low_order: int = 10) -> dict:
    """Apparent modal gain of a reconstructor against input RMS (nm).

    In each bin, ``sum(pred * true) / sum(true * true)``: the fraction of the
    true wavefront the reconstruction sees, projected on the truth (1 for a
    perfect reconstructor; for a linear one on the unmodulated pyramid this is
    the optical gain, which collapses as the aberration grows). Computed over
    all modes and over the first ``low_order`` (the lowest spatial
    frequencies of a Fourier basis, where most turbulence power lies).
    """
    pred = np.asarray(pred, np.float64)
    true = np.asarray(true, np.float64)
    k = min(low_order, true.shape[1])
    centres, gain, gain_low, count = [], [], [], []
    for centre, sel in _bins(inp, bins):
        p, t = pred[sel], true[sel]
        centres.append(centre)
        gain.append(float(np.sum(p * t) / max(np.sum(t * t), 1e-300)))
        gain_low.append(float(np.sum(p[:, :k] * t[:, :k]) / max(np.sum(t[:, :k] ** 2), 1e-300)))
        count.append(int(sel.sum()))
    return {"input_nm": centres, "gain": gain, f"gain_first_{k}_modes": gain_low,
            "count": count}


def _crossing(x, y, level: float, from_top: bool):
    """Input RMS where y crosses ``level``, interpolated in log x; None when it does not."""
    x, y = np.asarray(x), np.asarray(y)
    if len(x) == 0:
        return None
    order = range(len(x) - 1, 0, -1) if from_top else range(len(x) - 1)
    for i in order:
        j = i - 1 if from_top else i + 1
        if (y[i] - level) * (y[j] - level) <= 0 and y[i] != y[j]:
            t = (level - y[i]) / (y[j] - y[i])
            return float(math.exp(math.log(x[i]) + t * (math.log(x[j]) - math.log(x[i]))))
    return None


def summarise(c: dict) -> dict:
    """residual at 500-600 nm, dynamic range and the 95% sensitivity point of a curve."""
    x, ratio = c["input_nm"], c["improvement_factor"]
    top = [m for xc, m in zip(x, c["residual_mean_nm"]) if 500 <= xc <= 600]
    below = [xc for xc, r in zip(x, ratio) if r < 1.0]
    dyn = None
    beyond = bool(ratio) and ratio[-1] < 1.0
    if below:
        dyn = _crossing(x, ratio, 1.0, from_top=True) or max(below)
        if beyond:
            dyn = x[-1]       # still improving at the largest inputs of the set
    sens = _crossing(x, ratio, 0.95, from_top=False)
    if sens is None and ratio and ratio[0] < 0.95:
        sens = x[0]           # better than 95% down to the smallest inputs
    return {"residual_nm_at_600nm": float(np.mean(top)) if top else None,
            "dynamic_range_nm": dyn, "dynamic_range_beyond_data": beyond,
            "sensitivity_limit_95_nm": sens}


def analytic_limit_nm(n_modes: int, photons: float) -> float:
    """sigma = sqrt(N_modes / N_ph) / 1.4 rad, in nm at the WFS wavelength."""
    return math.sqrt(n_modes / photons) / 1.4 * WFS_WAVELENGTH_NM / (2 * math.pi)


def evaluate(data_dir: str, models: dict, out_dir: str, n_test: int | None = None,
             n_sweep: int = 3000, magnitudes=(0, 2, 4, 6, 8, 10), faint_magnitude: float = 8.0,
             faint_models: dict | None = None, split_seed: int = 0) -> dict:
    """Run the evaluation; return the report (also written to ``out_dir``)."""
    os.makedirs(out_dir, exist_ok=True)
    t0 = time.monotonic()
    data = ChunkedDataset(data_dir)
    check_photon_flux(data, "models.evaluate's figures at magnitudes")
    _, _, test = split_indices(len(data), seed=split_seed)
    if n_test:
        test = test[np.linspace(0, len(test) - 1, min(n_test, len(test))).astype(int)]
    sweep = test[np.linspace(0, len(test) - 1, min(n_sweep, len(test))).astype(int)]
    y = data.coeffs
    inp = np.linalg.norm(y[test], axis=1)
    inp_s = np.linalg.norm(y[sweep], axis=1)
    loaded = {k: load_reconstructor(p) for k, p in models.items()}
    optics_warnings, dark_warnings = {}, {}
    faint = {k: load_reconstructor(p) for k, p in (faint_models or {}).items()}
    # each file checked (a dict of both lost the bright model of a name both have)
    checked = [(k, m, models[k]) for k, m in loaded.items()] + \
        [(f"{k}_faint", m, faint_models[k]) for k, m in faint.items()]
    for k, m, path in checked:
        if m.n_modes != data.n_modes:
            raise ValueError(f"{path}: {m.n_modes} modes, but {data_dir} is labelled with "
                             f"{data.n_modes}")
        problem = model_data_mismatch(m.modes, m.metadata.get("frame_shape"),
                                      data.frame_shape, data.geometry)
        if problem:
            raise ValueError(f"{path}: not a model of {data_dir}: {problem}")
        dark = dark_difference(m, data)
        if dark:        # figures of a model on frames of another camera dark: say so
            dark_warnings[k] = dark
            print(f"models.evaluate: warning: {path} on {data_dir}: {dark}", file=sys.stderr)
        differ = model_optics_differences(m.metadata.get("training_optics"), data.optics)
        if differ:      # figures of a model on optics it was not made for: say so
            optics_warnings[k] = differ
            print(f"models.evaluate: warning: {path} was trained on other bench optics than "
                  f"{data_dir}'s ({'; '.join(differ)})", file=sys.stderr)
    if next(_bins(inp, BINS_NM), None) is None:
        raise ValueError(f"{len(test)} test frames: no input-RMS bin holds the "
                         f"{MIN_BIN_COUNT} a point of the curves needs; give more --n-test "
                         f"or a larger dataset")
    report = {"data": data_dir, "n_test": int(len(test)), "n_sweep": int(len(sweep)),
              "n_modes": int(data.n_modes), "training_flux_photons": float(np.mean(data.flux)),
              "models": {**models, **{f"{k} (faint)": v for k, v in (faint_models or {}).items()}},
              "curves": {}, "curves_magnitude_8": {}}
    flux = float(np.mean(data.flux))
    for name, model in loaded.items():
        pre = preprocessor_for(model, data)
        pred = predict(model, images_of(data, test, pre))
        res = np.linalg.norm(pred - y[test], axis=1)
        c = curve(inp, res)
        report["curves"][name] = c
        report.setdefault("modal_gain", {})[name] = gain_curve(inp, pred, y[test])
        report[name] = summarise(c)
    for name, model in faint.items():      # the faint models at the training flux too
        pre = preprocessor_for(model, data)
        pred = predict(model, images_of(data, test, pre))
        c = curve(inp, np.linalg.norm(pred - y[test], axis=1))
        report["curves"][f"{name}_faint"] = c
        report[f"{name}_faint"] = summarise(c)
    # at I = 8: the faint model of each kind where given, the bright one otherwise
    for name in loaded:
        model = faint.get(name, loaded[name])
        pre = preprocessor_for(model, data)
        pred = predict(model, images_of(data, sweep, pre, faint_magnitude, seed=8))
        c = curve(inp_s, np.linalg.norm(pred - y[sweep], axis=1))
        report["curves_magnitude_8"][name] = {**c, "model": "faint" if name in faint else
                                              "bright"}
    # sensitivity limit against magnitude
    every = dict(loaded)
    for k, m in faint.items():
        every[f"{k}_faint"] = m
    for name, model in every.items():
        pre = preprocessor_for(model, data)
        limits = {}
        for mag in magnitudes:
            pred = predict(model, images_of(data, sweep, pre, float(mag), seed=1))
            c = curve(inp_s, np.linalg.norm(pred - y[sweep], axis=1))
            limits[str(mag)] = summarise(c)["sensitivity_limit_95_nm"]
        report.setdefault(name, {})["sensitivity_limit_nm"] = limits
    report["analytic_limit_nm"] = {str(m): analytic_limit_nm(data.n_modes, flux *
                                                             magnitude_to_flux_scale(m))
                                   for m in magnitudes}
    if optics_warnings:
        report["trained_on_other_optics"] = optics_warnings
    if dark_warnings:
        report["other_dark"] = dark_warnings
    report["seconds"] = round(time.monotonic() - t0, 1)
    with open(os.path.join(out_dir, "report.json"), "w") as f:
        json.dump(report, f, indent=1)
    plot(report, out_dir)
    return report


def plot(report: dict, out_dir: str) -> list:
    """The three figures as PNG files (skipped without matplotlib)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    colours = {"cnn": "C0", "linear": "C1", "cnn_faint": "C2"}
    written = []

    def panel(ax, curves, log):
        for name, c in curves.items():
            x = np.array(c["input_nm"])
            col = colours.get(name, None)
            ax.plot(x, c["residual_mean_nm"], color=col, label=name)
            ax.fill_between(x, *c["residual_68_nm"], color=col, alpha=0.3, lw=0)
            ax.fill_between(x, *c["residual_95_nm"], color=col, alpha=0.12, lw=0)
        lim = [0.2, 600]
        ax.plot(lim, lim, "k:", lw=1, label="no improvement")
        ax.set_xlabel("input RMS (nm)")
        ax.set_ylabel("residual RMS (nm)")
        if log:
            ax.set_xscale("log")
            ax.set_yscale("log")
        ax.legend()

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    panel(axes[0], report["curves"], log=False)
    for name, c in report["curves"].items():
        axes[1].plot(c["input_nm"], c["improvement_factor"], color=colours.get(name),
                     label=name)
    axes[1].axhline(1.0, color="k", ls=":", lw=1)
    axes[1].set_xscale("log")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("input RMS (nm)")
    axes[1].set_ylabel("residual / input")
    axes[1].legend()
    fig.suptitle("Reconstruction accuracy on the held-out test set (training flux)")
    written.append(_save(plt, fig, out_dir, "fig3_accuracy.png"))

    fig, ax = plt.subplots(figsize=(6, 4.5))
    panel(ax, report["curves_magnitude_8"], log=True)
    ax.set_title("I = 8 star")
    written.append(_save(plt, fig, out_dir, "fig5_magnitude8.png"))

    fig, ax = plt.subplots(figsize=(6, 4.5))
    for name in [k for k in report if isinstance(report[k], dict)
                 and "sensitivity_limit_nm" in report[k]]:
        lim = report[name]["sensitivity_limit_nm"]
        mags = [float(m) for m in lim if lim[m] is not None]
        ax.plot(mags, [lim[m] for m in lim if lim[m] is not None], "o-",
                color=colours.get(name), label=name)
    a = report["analytic_limit_nm"]
    ax.plot([float(m) for m in a], list(a.values()), "k--", label="sqrt(N_modes/N_ph)/1.4")
    ax.set_yscale("log")
    ax.set_xlabel("I magnitude")
    ax.set_ylabel("sensitivity limit (nm RMS)")
    ax.legend()
    written.append(_save(plt, fig, out_dir, "fig6_sensitivity.png"))

    if report.get("modal_gain"):
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for name, g in report["modal_gain"].items():
            low = next(k for k in g if k.startswith("gain_first_"))
            ax.plot(g["input_nm"], g["gain"], color=colours.get(name), label=f"{name}: all modes")
            ax.plot(g["input_nm"], g[low], color=colours.get(name), ls="--",
                    label=f"{name}: {low[len('gain_'):].replace('_', ' ')}")
        ax.axhline(1.0, color="k", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_xlabel("input RMS (nm)")
        ax.set_ylabel("apparent modal gain")
        ax.set_title("Fraction of the wavefront the reconstruction sees")
        ax.legend()
        written.append(_save(plt, fig, out_dir, "modal_gain.png"))
    return written


def _save(plt, fig, out_dir: str, name: str) -> str:
    fig.tight_layout()
    path = os.path.join(out_dir, name)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.evaluate",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--cnn")
    ap.add_argument("--linear")
    ap.add_argument("--cnn-faint", help="CNN trained on magnitudes 0..10 (transfer learning)")
    ap.add_argument("--linear-faint", help="linear model refitted at I = 8")
    ap.add_argument("--out", required=True)
    ap.add_argument("--n-test", type=int, help="at most this many test samples (default all)")
    ap.add_argument("--n-sweep", type=int, default=3000,
                    help="test samples of the magnitude sweep")
    ap.add_argument("--magnitudes", type=float, nargs="+", default=[0, 2, 4, 6, 8, 10])
    args = ap.parse_args(argv)
    models = {k: v for k, v in (("cnn", args.cnn), ("linear", args.linear)) if v}
    if not models:
        ap.error("give --cnn and/or --linear")
    faint = {k: v for k, v in (("cnn", args.cnn_faint), ("linear", args.linear_faint)) if v}
    rep = evaluate(args.data, models, args.out, args.n_test, args.n_sweep,
                   [m if m % 1 else int(m) for m in args.magnitudes], faint_models=faint)
    brief = {k: v for k, v in rep.items() if k in ("cnn", "linear", "cnn_faint")}
    print(json.dumps(brief, indent=1))
    return 0


if __name__ == "__main__":
    from .errors import run_cli
    sys.exit(run_cli(main, "models.evaluate"))
