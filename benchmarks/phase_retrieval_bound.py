"""Is the 500-600 nm information in the frames? Phase retrieval from the CNN's estimate.

The U-net reads a frame once. This asks what an exact model of the bench can
get out of the same frame: starting from a reconstructor's estimate (the
first ``n_modes`` coefficients, the higher controllable modes at zero), it
fits all 1600 controllable Fourier modes of the tweeter to the frame by
L-BFGS on the normalised WFS image, through the bench's own optics (DM
influence functions, the separable pyramid, the camera binning) written in
torch. Screens are drawn with the training set's statistics inside
``--bin`` and imaged by a bench of ``--pupil-pixels`` (with photon noise at
its ND2 flux unless ``--noiseless``; monochromatic unless ``--wfs-bandwidth``,
whose wavelengths the fit's model sums the same way).

It is a bound, not a reconstructor: it needs the exact optics, which a real
instrument does not give, and seconds a frame. If it gets far below the
CNN, the frames hold what a feed-forward network misses. Needs torch (the
``train`` extra). Prints one JSON object: ``{"bin_nm", "n", "pupil_pixels",
"wfs_bandwidth", "photon_noise", "iterations", "mean_input_nm", "models": {"<file>":
{"residual_nm"}}, "refined_from": "<file>", "refined_nm", "refined_median_nm",
"refined_per_screen_nm", "start_per_screen_nm", "input_per_screen_nm",
"index_per_screen", "fit_misfit_per_screen", "truth_misfit_per_screen",
"by_index": [{"index", "count", "input_nm", "refined_nm", "fit_misfit",
"truth_misfit", "<file>_nm"}], "stages", "toward_truth", "seconds"}``.
``by_index`` splits the screens by their power-law index (steep to flat
spectra). The misfit is the fit's objective: at the true screen it is the
photon noise alone, so a fit that ends far above it stopped in a wrong basin.

    python benchmarks/phase_retrieval_bound.py --cnn models/shipped/cnn.onnx \\
        --linear models/shipped/linear.npz --n 30
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

N_CONTROLLED = 1600


class TorchBench:
    """The bench's WFS path from modal coefficients (nm) to expected photons, in torch."""

    def __init__(self, bench, m2c: np.ndarray):
        import torch
        self.torch = torch
        opd_per_nm = np.asarray(bench.mirrors.tweeter_opd_matrix() @ m2c.T.astype(np.float64))
        self.opd_per_nm = torch.tensor(opd_per_nm, dtype=torch.float32)   # (pix, modes), m
        shape = bench.aperture.shape
        lams = bench.wfs_wavelengths       # a WFS band: each wavelength its share of the flux
        amplitude = np.abs(bench.wfs_pupil_field(np.zeros(shape, np.float32))) / np.sqrt(len(lams))
        self.amplitude = torch.tensor(amplitude, dtype=torch.float32)
        self.k = [2 * np.pi / lam for lam in lams]
        self.m = [torch.tensor(p.separable_matrix()) for p in bench._pyramids]
        self.shape = shape
        self.f = bench.pyramid.oversampling

    def intensity(self, coeffs):
        torch = self.torch
        opd = (self.opd_per_nm @ coeffs).reshape(self.shape)
        total = 0
        for k, m in zip(self.k, self.m):
            cam = m @ torch.polar(self.amplitude, k * opd) @ m.T
            total = total + cam.real ** 2 + cam.imag ** 2
        n = total.shape[0] // self.f
        return total.reshape(n, self.f, n, self.f).sum(dim=(1, 3))


INDEX_BINS = (-3.0, -2.5, -2.0, -1.5, -1.0)
"""Power-law index bins of the by-spectrum split (steep to flat)."""


def screens_in_bin(rng, frequencies, n, bin_nm, n_modes):
    """``n`` training-like screens (all controllable modes) whose RMS over the first
    ``n_modes`` (the evaluation's input RMS) lies in ``bin_nm``: drawn log-uniform
    between the bin's low edge and the training set's top and kept when in the bin,
    which is the held-out set's population of that bin. Returns the coefficients
    (n, n_all) and each screen's power-law index (n,)."""
    from rtc.dataset import RMS_RANGE_NM, draw_screens
    lo, hi = bin_nm
    kept, indices = [], []
    while sum(len(k) for k in kept) < n:
        c, index, _ = draw_screens(rng, frequencies, 4 * n,
                                   rms_range_nm=(lo, max(hi, RMS_RANGE_NM[1])))
        size = np.linalg.norm(c[:, :n_modes], axis=1)
        inside = (size >= lo) & (size < hi)
        kept.append(c[inside])
        indices.append(index[inside])
    return np.concatenate(kept)[:n], np.concatenate(indices)[:n]


def _misfit(torch, model, x, target):
    p = model.intensity(x)
    return ((p / p.sum() - target) ** 2).sum() * 1e6


def misfit(model: TorchBench, frame: np.ndarray, coeffs: np.ndarray) -> float:
    """The fit's objective at ``coeffs`` (N_CONTROLLED,): the squared difference of
    the normalised model and measured images, times 1e6. At the true screen it is
    the photon noise alone, so a fit left far above that stopped in a wrong basin,
    and one at or below it found another wavefront that explains the frame."""
    torch = model.torch
    target = torch.tensor(frame / frame.sum(), dtype=torch.float32)
    with torch.no_grad():
        return float(_misfit(torch, model, torch.tensor(coeffs, dtype=torch.float32), target))


def refine(model: TorchBench, frame: np.ndarray, start: np.ndarray, iterations: int,
           stages=None):
    """Coefficients (N_CONTROLLED,) fitted to ``frame`` by L-BFGS from ``start``.

    ``stages`` (increasing mode counts, the last at most N_CONTROLLED) fits
    coarse to fine: first only the lowest ``stages[0]`` modes (the others held
    at ``start``), then the lowest ``stages[1]`` from there, and so on, each
    stage with at most ``iterations``. None: all modes at once."""
    torch = model.torch
    target = torch.tensor(frame / frame.sum(), dtype=torch.float32)
    x = np.array(start, dtype=np.float32)
    for active in (stages or [x.size]):
        free = torch.tensor(x[:active], requires_grad=True)
        held = torch.tensor(x[active:])
        opt = torch.optim.LBFGS([free], lr=1, max_iter=iterations, history_size=20,
                                line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            loss = _misfit(torch, model, torch.cat([free, held]), target)
            loss.backward()
            return loss
        opt.step(closure)
        x[:active] = free.detach().numpy()
    return x


def by_index(index, columns: dict, edges=INDEX_BINS) -> list:
    """Mean of each column (name -> per-screen values) per power-law index bin."""
    index = np.asarray(index)
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (index >= lo) & (index <= hi if hi == edges[-1] else index < hi)
        row = {"index": [lo, hi], "count": int(sel.sum())}
        for name, values in columns.items():
            row[name] = round(float(np.mean(np.asarray(values)[sel])), 1) if sel.any() else None
        rows.append(row)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cnn", default="models/shipped/cnn.onnx",
                   help="reconstructor whose estimate starts the fit")
    p.add_argument("--linear", help="another reconstructor scored on the same frames")
    p.add_argument("--n", type=int, default=30, help="screens")
    p.add_argument("--bin", type=float, nargs=2, default=[430.0, 600.0], metavar=("LO", "HI"))
    p.add_argument("--iterations", type=int, default=1000, help="L-BFGS iterations at most")
    p.add_argument("--pupil-pixels", type=int, default=120)
    p.add_argument("--wfs-bandwidth", type=float, default=0.0,
                   help="the bench's WFS band (camera.sim.wfs_bandwidth; 0: monochromatic), "
                        "in the frames and in the fit's model")
    p.add_argument("--noiseless", action="store_true", help="no photon noise")
    p.add_argument("--start", choices=("cnn", "zero"), default="cnn",
                   help="start the fit at the --cnn estimate or at a flat wavefront")
    p.add_argument("--toward-truth", type=float, default=0.0, metavar="F",
                   help="move the start a fraction F of the way to the true screen (all "
                        "1600 modes): how close must a start be for the fit to finish? "
                        "(a diagnostic; 0: the start as given)")
    p.add_argument("--stages", type=int, nargs="+", metavar="MODES",
                   help="fit coarse to fine: the lowest MODES first, then more "
                        "(increasing, at most 1600; each stage up to --iterations)")
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    args = p.parse_args(argv)
    if args.n < 1 or args.iterations < 1 or not 0 < args.bin[0] < args.bin[1]:
        p.error("need --n >= 1, --iterations >= 1 and 0 < LO < HI")
    if not 0 <= args.toward_truth <= 1:
        p.error("--toward-truth must be in [0, 1]")
    if args.stages and (any(b <= a for a, b in zip(args.stages, args.stages[1:]))
                        or not 1 <= args.stages[0] or args.stages[-1] > N_CONTROLLED):
        p.error(f"--stages must increase, from >= 1 to at most {N_CONTROLLED} modes")
    import torch
    from drivers.bench.bench import Bench, BenchConfig
    from drivers.bench.modes import make_fourier_modes
    from models.errors import ModelError
    from models.onnx_backend import load_reconstructor
    from models.preprocess import Preprocessor
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    files = [args.cnn] + ([args.linear] if args.linear else [])
    models = {}
    for name in files:
        try:
            models[name] = load_reconstructor(name)
        except (ModelError, OSError) as exc:
            print(f"phase_retrieval_bound: {name}: {exc}", file=sys.stderr)
            return 2
    n_modes = models[args.cnn].n_modes
    try:
        bench = Bench(BenchConfig(photon_noise=not args.noiseless,
                                  pupil_pixels=args.pupil_pixels, wfs_dtype="uint16",
                                  seed=args.seed, wfs_bandwidth=args.wfs_bandwidth))
    except ValueError as exc:
        print(f"phase_retrieval_bound: {exc}", file=sys.stderr)
        return 2
    basis = make_fourier_modes(N_CONTROLLED)
    tb = TorchBench(bench, basis.m2c)
    coeffs, index = screens_in_bin(np.random.default_rng(args.seed), np.hypot(*basis.frequencies.T),
                            args.n, args.bin, n_modes)
    woofer = np.zeros((11, 11), np.float32)
    frame_shape = bench.reference_frame().shape
    preprocess = {name: Preprocessor(m.preprocess_params, frame_shape)
                  for name, m in models.items()}
    residual = {name: [] for name in files}
    refined, start_res, sizes, fit_misfit, truth_misfit = [], [], [], [], []
    for c in coeffs:
        opd = bench.mirrors.opd_m(woofer, (c @ basis.m2c).reshape(50, 50).astype(np.float32))
        frame = bench.camera.read(bench.wfs_intensity(opd))
        truth = c[:n_modes]
        sizes.append(float(np.linalg.norm(truth)))
        est = {}
        for name, m in models.items():
            image = preprocess[name](frame)[None].copy()
            est[name] = m.predict(image)[0][:n_modes]
            residual[name].append(float(np.linalg.norm(est[name] - truth)))
        start = np.zeros(N_CONTROLLED, np.float32)
        if args.start == "cnn":
            start[:n_modes] = est[args.cnn]
        start += np.float32(args.toward_truth) * (c - start)
        fit = refine(tb, frame.astype(np.float64), start, args.iterations, args.stages)
        refined.append(float(np.linalg.norm(fit[:n_modes] - truth)))
        start_res.append(float(np.linalg.norm(start[:n_modes] - truth)))
        fit_misfit.append(misfit(tb, frame.astype(np.float64), fit))
        truth_misfit.append(misfit(tb, frame.astype(np.float64), c))
        print(json.dumps({"input_nm": round(sizes[-1], 1), "start_nm": round(start_res[-1], 1),
                          "refined_nm": round(refined[-1], 1),
                          "fit_misfit": round(fit_misfit[-1], 3),
                          "truth_misfit": round(truth_misfit[-1], 3)}),
              file=sys.stderr, flush=True)
    out = {"bin_nm": list(args.bin), "n": args.n, "pupil_pixels": args.pupil_pixels,
           "wfs_bandwidth": args.wfs_bandwidth,
           "photon_noise": not args.noiseless, "iterations": args.iterations,
           "mean_input_nm": round(float(np.mean(sizes)), 1),
           "models": {name: {"residual_nm": round(float(np.mean(r)), 1)}
                      for name, r in residual.items()},
           "stages": args.stages, "toward_truth": args.toward_truth,
           "refined_from": args.cnn if args.start == "cnn" else "flat",
           "refined_nm": round(float(np.mean(refined)), 1),
           "refined_median_nm": round(float(np.median(refined)), 1),
           "refined_per_screen_nm": [round(r, 1) for r in refined],
           "start_per_screen_nm": [round(r, 1) for r in start_res],
           "input_per_screen_nm": [round(s, 1) for s in sizes],
           "index_per_screen": [round(float(i), 3) for i in index],
           "fit_misfit_per_screen": [round(m, 4) for m in fit_misfit],
           "truth_misfit_per_screen": [round(m, 4) for m in truth_misfit],
           "by_index": by_index(index, {"input_nm": sizes, "refined_nm": refined,
                                        "fit_misfit": fit_misfit, "truth_misfit": truth_misfit,
                                        **{f"{name}_nm": r for name, r in residual.items()}}),
           "seconds": round(time.perf_counter() - t0, 1)}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
