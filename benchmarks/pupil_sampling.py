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
the flat-wavefront one) of the bench's fast 60-px model with HCIPy's pyramid
on 120- and 240-px pupil grids whose camera images are binned to the same
120 x 120 pixels, as a detector integrates them. The 240-px model is the
reference; ``rel_diff`` is ``|s - s_240| / |s_240|`` averaged over the screens
of each input-RMS bin.

Prints one JSON object: ``{"bins_nm": [...], "rel_diff": {"60": [...],
"120": [...]}, "flat_rel_diff": {...}, "per_bin", "seconds"}``.

    python benchmarks/pupil_sampling.py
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
WAVELENGTH_M = 842e-9


def _hcipy_pyramid(pixels: int):
    """Image function of HCIPy's pyramid on a ``pixels``-wide pupil grid, binned to 120 px."""
    import hcipy
    from drivers.bench.dms import DeformableMirrors
    from drivers.bench.optics import (PUPIL_GRID_DIAMETER_M, PUPIL_GRID_PIXELS,
                                      PUPIL_SEPARATION_PIXELS, WFS_FRAME_PIXELS,
                                      make_magaox_aperture)
    grid = hcipy.make_pupil_grid(pixels, PUPIL_GRID_DIAMETER_M)
    aperture = make_magaox_aperture(grid).ravel()
    mirrors = DeformableMirrors(grid)
    factor = 2 * pixels // WFS_FRAME_PIXELS
    out = hcipy.make_pupil_grid(2 * pixels, 2 * PUPIL_GRID_DIAMETER_M)
    separation = PUPIL_GRID_DIAMETER_M * PUPIL_SEPARATION_PIXELS / PUPIL_GRID_PIXELS
    pyramid = hcipy.PyramidWavefrontSensorOptics(grid, out, separation=separation,
                                                 pupil_diameter=PUPIL_GRID_DIAMETER_M,
                                                 wavelength_0=WAVELENGTH_M, q=2)
    pyramid.spatial_filter = hcipy.Apodizer(1)      # the bench's square focal field
    woofer = np.zeros((11, 11), np.float32)

    def image(tweeter_um):
        phase = 2 * np.pi / WAVELENGTH_M * mirrors.opd_m(woofer, tweeter_um).ravel()
        wf = hcipy.Wavefront(hcipy.Field(aperture * np.exp(1j * phase), grid), WAVELENGTH_M)
        im = np.asarray(pyramid.forward(wf).power).reshape(2 * pixels, 2 * pixels)
        n = WFS_FRAME_PIXELS
        im = im.reshape(n, factor, n, factor).sum(axis=(1, 3))
        return im / im.sum()
    return image


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--per-bin", type=int, default=8, help="screens per input-RMS bin")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args(argv)
    if args.per_bin < 1:
        p.error("--per-bin >= 1")
    from drivers.bench.dms import DeformableMirrors
    from drivers.bench.modes import make_fourier_modes
    from drivers.bench.optics import PyramidOptics, make_magaox_aperture, make_magaox_pupil_grid
    from rtc.dataset import draw_screens

    t0 = time.perf_counter()
    grid = make_magaox_pupil_grid()
    aperture = make_magaox_aperture(grid)
    mirrors = DeformableMirrors(grid)
    modes = make_fourier_modes(1000, mirrors=mirrors, aperture=aperture)
    fast = PyramidOptics(grid, WAVELENGTH_M)
    woofer = np.zeros((11, 11), np.float32)

    def bench_image(tweeter_um):
        phase = 2 * np.pi / WAVELENGTH_M * mirrors.opd_m(woofer, tweeter_um)
        im = fast.intensity((aperture * np.exp(1j * phase)).astype(np.complex64))
        return im / im.sum()

    images = {"60": bench_image, "120": _hcipy_pyramid(120), "240": _hcipy_pyramid(240)}
    flat = np.zeros((50, 50), np.float32)
    ref = {k: f(flat) for k, f in images.items()}
    out = {"bins_nm": [list(b) for b in BINS_NM], "per_bin": args.per_bin,
           "flat_rel_diff": {k: round(float(np.linalg.norm(ref[k] - ref["240"])
                                            / np.linalg.norm(ref["240"])), 4)
                             for k in ("60", "120")},
           "rel_diff": {"60": [], "120": []}}
    k = np.hypot(*modes.frequencies.T)
    rng = np.random.default_rng(args.seed)
    for lo, hi in BINS_NM:
        coeffs = draw_screens(rng, k, args.per_bin, rms_range_nm=(lo, hi))[0]
        diffs = {"60": [], "120": []}
        for c in coeffs:
            cmd = modes.command_um(c).astype(np.float32)
            s = {name: f(cmd) - ref[name] for name, f in images.items()}
            for name in diffs:
                diffs[name].append(np.linalg.norm(s[name] - s["240"]) / np.linalg.norm(s["240"]))
        for name in diffs:
            out["rel_diff"][name].append(round(float(np.mean(diffs[name])), 4))
        print(json.dumps({"bin_nm": [lo, hi], **{n: out["rel_diff"][n][-1] for n in diffs}}),
              file=sys.stderr, flush=True)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
