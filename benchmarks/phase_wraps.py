"""Whole waves parked on the tweeter: the mirrors' shape against what the WFS can see.

The simulated pyramid is monochromatic (``camera.sim.wavelength_wfs``, 842 nm by
default), so a patch of the pupil where the mirrors hold one wave more or less
than the turbulence needs gives the same WFS frame as none. The science camera,
at 875 nm, sees only 4% of such a step. A closed loop can thus park patches of
the pupil a wave away and never see them, while ``<loop>_modevalTrue`` (the
projection of the mirrors' wavefront on the loop's modes) counts them in full.

This starts ``rtcd start --config CONFIG --simulate`` (lockstep, lab
turbulence, ``camera.sim.truth`` on) for each ``--reconstructor`` in turn,
closes the loop on bench frame ``--close-at-frame`` and, on each bench frame
of ``--at``, reads both mirrors' combined shapes (``dm00disp``, ``dm01disp``,
turbulence channel included), makes their wavefront on the pupil (twice the
surfaces, piston removed, inside the aperture) and reports:

- ``opd_rms_nm``: its RMS;
- ``wrapped_rms_nm``: the RMS of the same wavefront wrapped to within half a
  wave of the WFS wavelength (about the mean phase): what the WFS can see;
- ``fraction_off_by_a_wave``: the fraction of the pupil where the two differ
  by more than half a wave;
- ``largest_step_waves``: the largest difference, in waves;
- ``off_near_edge``: the share of those points within ``--edge-px`` pupil
  pixels of the aperture's boundary (its rim, the central obscuration and
  the spiders); ``settings.pupil_near_edge`` is the share of the whole
  pupil there, for comparison;
- ``truth_rms_nm``: the RMS of ``<loop>_modevalTrue`` on that frame;
- ``strehl_exact``: the bench's exact Strehl at 875 nm, mean of the last 200
  frames (the daemon's status).

With ``--wfs-bandwidth`` the bench's WFS sees a band, in which a whole wave
at the centre wavelength is no longer invisible; the wraps are still counted
at the centre, so the figures say how much of that a loop parks when it can
see it.

Prints one JSON object ``{"settings": {...}, "runs": {NAME: [{"frame", ...},
...]}, "seconds"}``.

    python benchmarks/phase_wraps.py --reconstructor shipped=models/shipped/cnn.onnx \\
        --seeing 1.1 --wind 18 --seed 500
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def wrap_stats(opd_nm: np.ndarray, wavelength_nm: float, near_edge=None) -> dict:
    """RMS of a pupil wavefront (nm, the aperture's points only), of the same wavefront
    wrapped to within half a wave of ``wavelength_nm`` about its mean phase, the
    fraction of points where the two differ by more than half a wave and the largest
    difference (waves); with ``near_edge`` (a boolean per point) also the share of the
    points a wave off that it marks."""
    from drivers.bench.modes import wrap_to_wave
    opd = np.asarray(opd_nm, dtype=np.float64).ravel()
    opd = opd - opd.mean()
    wrapped = wrap_to_wave(opd, wavelength_nm)
    wrapped -= wrapped.mean()
    step = np.abs((opd - wrapped) - np.median(opd - wrapped))
    off = step > wavelength_nm / 2
    out = {"opd_rms_nm": round(float(opd.std()), 2),
           "wrapped_rms_nm": round(float(wrapped.std()), 2),
           "fraction_off_by_a_wave": round(float(off.mean()), 4),
           "largest_step_waves": round(float(step.max() / wavelength_nm), 2)}
    if near_edge is not None:
        near = np.asarray(near_edge, dtype=bool).ravel()
        out["off_near_edge"] = round(float(near[off].mean()), 3) if off.any() else None
    return out


def _parse_reconstructor(text: str) -> tuple[str, str]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=FILE, got {text!r}")
    return name, os.path.abspath(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=os.path.join(ROOT, "configs", "magaox.yaml"))
    ap.add_argument("--reconstructor", action="append", type=_parse_reconstructor,
                    required=True, metavar="NAME=FILE")
    ap.add_argument("--seeing", type=float, default=1.1)
    ap.add_argument("--wind", type=float, default=18.0)
    ap.add_argument("--nd", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=500)
    ap.add_argument("--close-at-frame", type=int, default=500)
    ap.add_argument("--edge-px", type=float, default=3.0,
                    help="pupil pixels from the aperture's boundary counted as near it")
    ap.add_argument("--wfs-bandwidth", type=float, default=0.0,
                    help="the bench's WFS band (camera.sim.wfs_bandwidth; 0: monochromatic); "
                         "whole waves are counted at the band's centre")
    ap.add_argument("--at", type=int, nargs="+", default=[700, 1200, 1700, 2200, 2500],
                    help="bench frames to look at (after --close-at-frame)")
    args = ap.parse_args(argv)
    if min(args.at) <= args.close_at_frame:
        ap.error("--at: every frame must come after --close-at-frame")
    for name, path in args.reconstructor:
        if not os.path.isfile(path):
            ap.error(f"--reconstructor {name}={path}: no such file")

    from drivers.bench.bench import Bench
    from drivers.simcam import bench_config_from
    from rtc.cli.rtcd import parse_overrides
    from rtc.config import load_config, loop_streams
    from rtc.experiment import bench_run_sets, close_loop_at, simulated_daemon
    from streams import Stream

    def run_sets(model: str) -> dict:
        return {**bench_run_sets(args.seeing, args.wind, args.nd, args.seed, model),
                "camera.sim.truth": True, "camera.sim.wfs_bandwidth": args.wfs_bandwidth}

    t0 = time.monotonic()
    first = run_sets(args.reconstructor[0][1])   # the optics are the same in every run
    cfg = load_config(args.config, simulate_hardware=True, check_files=False,
                      overrides=parse_overrides([f"{k}={json.dumps(v)}"
                                                 for k, v in first.items()]))
    names = loop_streams(cfg)
    bench_cfg = bench_config_from(cfg["camera"]["sim"], cfg["camera"]["rate_hz"])
    bench = Bench(bench_cfg)              # the run's optics: its mirrors and aperture
    inside = np.ravel(bench.aperture) > 0.5
    from drivers.bench.modes import rim_mask
    near_edge = rim_mask(inside.reshape(np.shape(bench.aperture)), args.edge_px).ravel()[inside]
    wavelength_nm = bench_cfg.wavelength_wfs * 1e9
    runs = {}
    for name, path in args.reconstructor:
        rows = []
        with simulated_daemon(args.config, run_sets(path), instance="wraps") as (client, shm):
            close_loop_at(client, args.close_at_frame)
            opened = {key: Stream.wait_open(names[key], 30, directory=shm)
                      for key in ("camera", "woofer", "tweeter", "truth")}
            try:
                for frame in sorted(args.at):
                    while opened["camera"].cnt1 < frame:
                        time.sleep(0.02)
                    truth, _ = opened["truth"].copy_frame()
                    woofer, _ = opened["woofer"].copy_frame()
                    tweeter, _ = opened["tweeter"].copy_frame()
                    opd = bench.mirrors.opd_m(woofer.astype(np.float32),
                                              tweeter.astype(np.float32)).ravel() * 1e9
                    strehl = client.call("status")["processes"]["camera"]["driver"]["strehl"]
                    rows.append({"frame": int(opened["camera"].cnt1),
                                 **wrap_stats(opd[inside], wavelength_nm, near_edge),
                                 "truth_rms_nm": round(float(np.linalg.norm(truth)), 2),
                                 "strehl_exact": strehl["exact"]})
            finally:
                for s in opened.values():
                    s.close()
        runs[name] = rows
    print(json.dumps({"settings": {"seeing_arcsec": args.seeing, "wind_mps": args.wind,
                                   "nd": args.nd, "seed": args.seed,
                                   "wfs_bandwidth": args.wfs_bandwidth,
                                   "close_at_frame": args.close_at_frame,
                                   "wavelength_wfs_nm": round(wavelength_nm, 3),
                                   "edge_px": args.edge_px,
                                   "pupil_near_edge": round(float(near_edge.mean()), 3),
                                   "reconstructors": dict(args.reconstructor)},
                      "runs": runs, "seconds": round(time.monotonic() - t0, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
