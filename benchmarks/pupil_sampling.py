"""Is the bench's pupil sampling fine enough? The pyramid signal at 60, 120 and 240 px.

The simulated bench propagates the WFS beam on a 60 x 60 pupil grid (56 px
across the pupil, one sample per camera pixel) to a focal plane of 2
samples per lambda/D and back to the 120 x 120 camera. A sampled field
``exp(i phi)`` represents deflections only up to the grid's Nyquist angle
(30 lambda/D here): where the wavefront's local slope is steeper, the light
the real pyramid would send far into one facet folds back into another
(aliasing). This compares, on the same random power-law screens of the
training set's statistics (the tweeter's 1000 Fourier modes, applied through
the DM model at each resolution), the pyramid signal (normalised image minus
the flat-wavefront one) of the default 60-px bench with the same bench on
120- and 240-px pupil grids (``BenchConfig.pupil_pixels``; ``--grids``
also takes 480), whose camera images are binned to the same 120 x 120
pixels, as a detector integrates them (the binned model equals HCIPy's
pyramid: ``tests/bench``). The finest grid is the reference; ``rel_diff`` is
``|s - s_ref| / |s_ref|`` averaged over the screens of each input-RMS bin.

Prints one JSON object: ``{"bins_nm": [...], "reference": "240", "rel_diff":
{"60": [...], "120": [...]}, "flat_rel_diff": {...}, "per_bin", "seconds"}``.

    python benchmarks/pupil_sampling.py [--grids 120 240 480]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

BINS_NM = ((5, 10), (20, 30), (90, 110), (180, 220), (330, 400), (480, 600))


def _bench_pyramid(pixels: int):
    """Normalised noiseless WFS image of a tweeter command on a ``pixels``-wide bench."""
    from drivers.bench.bench import Bench, BenchConfig
    bench = Bench(BenchConfig(photon_noise=False, pupil_pixels=pixels))
    woofer = np.zeros((11, 11), np.float32)

    def image(tweeter_um):
        im = bench.wfs_intensity(bench.mirrors.opd_m(woofer, tweeter_um))
        return im / im.sum()
    return image


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--per-bin", type=int, default=8, help="screens per input-RMS bin")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--grids", type=int, nargs="+", default=[60, 120, 240],
                   help="pupil grids to compare; the finest is the reference "
                        "(60, 120, 240 or 480; 480 takes half a minute to build)")
    args = p.parse_args(argv)
    if args.per_bin < 1:
        p.error("--per-bin >= 1")
    grids = sorted(set(args.grids))
    if len(grids) < 2 or not set(grids) <= {60, 120, 240, 480}:
        p.error(f"--grids: at least two of 60, 120, 240, 480, got {args.grids}")
    refname = str(grids[-1])
    others = [str(n) for n in grids[:-1]]
    from drivers.bench.dms import DeformableMirrors
    from drivers.bench.modes import make_fourier_modes
    from drivers.bench.optics import make_magaox_aperture, make_magaox_pupil_grid
    from rtc.dataset import draw_screens

    t0 = time.perf_counter()
    grid = make_magaox_pupil_grid()
    modes = make_fourier_modes(1000, mirrors=DeformableMirrors(grid),
                               aperture=make_magaox_aperture(grid))
    images = {str(n): _bench_pyramid(n) for n in grids}
    flat = np.zeros((50, 50), np.float32)
    ref = {k: f(flat) for k, f in images.items()}
    out = {"bins_nm": [list(b) for b in BINS_NM], "per_bin": args.per_bin,
           "reference": refname,
           "flat_rel_diff": {k: round(float(np.linalg.norm(ref[k] - ref[refname])
                                            / np.linalg.norm(ref[refname])), 4)
                             for k in others},
           "rel_diff": {k: [] for k in others}}
    k = np.hypot(*modes.frequencies.T)
    rng = np.random.default_rng(args.seed)
    for lo, hi in BINS_NM:
        coeffs = draw_screens(rng, k, args.per_bin, rms_range_nm=(lo, hi))[0]
        diffs = {k: [] for k in others}
        for c in coeffs:
            cmd = modes.command_um(c).astype(np.float32)
            s = {name: f(cmd) - ref[name] for name, f in images.items()}
            for name in diffs:
                diffs[name].append(np.linalg.norm(s[name] - s[refname])
                                   / np.linalg.norm(s[refname]))
        for name in diffs:
            out["rel_diff"][name].append(round(float(np.mean(diffs[name])), 4))
        print(json.dumps({"bin_nm": [lo, hi], **{n: out["rel_diff"][n][-1] for n in diffs}}),
              file=sys.stderr, flush=True)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
