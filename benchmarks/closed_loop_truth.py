"""A reconstructor's error in closed loop, against the simulated bench's ground truth.

The held-out curves of ``models.evaluate`` score a reconstructor on the
training set's kind of screen (power laws of index -1 to -3). In closed loop
it sees something else: the residual the loop leaves. This starts ``rtcd
start --config CONFIG --simulate`` with ``camera.sim.truth`` on (every
frame's true residual in the loop's modes, ``<loop>_modevalTrue``) at the
given seeing and wind, and for each ``--reconstructor`` in turn swaps it in,
closes the loop, lets it settle for ``--settle`` bench frames, records
``--frames`` frames of its estimate (``<loop>_modevalWFS``) and of the truth
with ``rtcctl record``, matched frame for frame, then opens the loop and
zeroes it for the next.

Prints one JSON object: per reconstructor the true residual's RMS (nm, median
over the frames), the estimate's error RMS (median) and their ratio
(median of the per-frame ratios), the apparent modal gain (``sum(estimate x
truth) / sum(truth^2)``) and correlation, the same by mode group, and the
Strehl the bench reported; plus the settings and ``seconds``. With
``--wrapped`` the bench also writes its wrapped truth
(``camera.sim.truth_wrapped``: the same wavefront brought to within half a
wave of the WFS wavelength, what a frame can show; a second fit of the
pupil every bench frame, which slows a free-running bench) and each
reconstructor gets the same figures against it too, under ``"wrapped"``.

    python benchmarks/closed_loop_truth.py --reconstructor models/shipped/cnn.onnx \\
        --seeing 1.1 --wind 18
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(_HERE)
sys.path[:0] = [ROOT, _HERE]       # the repository; benchmarks/_daemon

import _daemon  # noqa: E402

GROUPS = ((0, 10), (10, 50), (50, 200), (200, 1000))


def score(estimate: np.ndarray, truth: np.ndarray, groups=GROUPS) -> dict:
    """Error figures of ``estimate`` against ``truth``, both (frames, modes) in nm."""
    def figures(e, t):
        size = np.linalg.norm(t, axis=1)
        error = np.linalg.norm(e - t, axis=1)
        power = float(np.sum(t * t))
        return {"truth_rms_nm": round(float(np.median(size)), 3),
                "error_rms_nm": round(float(np.median(error)), 3),
                "error_ratio": round(float(np.median(error / np.maximum(size, 1e-12))), 4),
                "modal_gain": round(float(np.sum(e * t)) / power, 4) if power else None,
                "correlation": round(float(np.corrcoef(e.ravel(), t.ravel())[0, 1]), 4)
                if power else None}
    out = figures(estimate, truth)
    n = truth.shape[1]
    out["groups"] = {f"{lo}-{min(hi, n)}": figures(estimate[:, lo:hi], truth[:, lo:hi])
                     for lo, hi in groups if lo < n}
    return out


def matched(fits_path: str, modes: str, truth: str):
    """(estimate, truth) rows of the frames both streams recorded (by cnt1, the camera
    frame each belongs to)."""
    from rtc.fits import read_fits
    hdus = {name: data for name, data, _ in read_fits(fits_path)}
    est, est_t = hdus[modes.upper()], hdus[modes.upper() + "_T"][:, 1]
    tru, tru_t = hdus[truth.upper()], hdus[truth.upper() + "_T"][:, 1]
    common, i, j = np.intersect1d(est_t, tru_t, return_indices=True)
    return est[i].astype(np.float64), tru[j].astype(np.float64), len(common)


def _frames(client) -> int:
    return int(client.call("status")["processes"]["camera"]["driver"]["frames"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default=os.path.join(ROOT, "configs", "magaox.yaml"))
    p.add_argument("--reconstructor", action="append", required=True, metavar="FILE",
                   help="model file (.onnx or .npz); repeat for several, scored in turn")
    p.add_argument("--seeing", type=float, default=0.7, help="arcsec (camera.sim)")
    p.add_argument("--wind", type=float, default=18.0, help="m/s (camera.sim)")
    p.add_argument("--settle", type=int, default=1500, help="bench frames after closing")
    p.add_argument("--frames", type=int, default=1000, help="frames recorded and scored")
    p.add_argument("--wrapped", action="store_true",
                   help="also score against the truth wrapped at the WFS wavelength")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="further configuration overrides (rtcd start --set)")
    args = p.parse_args(argv)
    for f in args.reconstructor:
        if not os.path.isfile(f):
            print(f"closed_loop_truth: --reconstructor {f}: no such file", file=sys.stderr)
            return 1
    t0 = time.monotonic()
    work = _daemon.scratch_dir("rtcd-truth-")
    env = dict(os.environ, MILK_SHM_DIR=os.path.join(work, "shm"),
               RTCD_RUNTIME_DIR=os.path.join(work, "run"),
               PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    os.makedirs(env["MILK_SHM_DIR"])
    os.makedirs(env["RTCD_RUNTIME_DIR"])
    sets = ["camera.sim.truth=true", f"camera.sim.seeing_arcsec={args.seeing}",
            f"camera.sim.wind_mps={args.wind}",
            *(["camera.sim.truth_wrapped=true"] if args.wrapped else []), *args.set]
    start_args = ["--config", args.config, "--simulate"]
    for s in sets:
        start_args += ["--set", s]
    from rtc.config import load_config, loop_streams
    from rtc.cli.rtcd import parse_overrides
    cfg = load_config(args.config, simulate_hardware=True, overrides=parse_overrides(sets),
                      check_files=False)
    names = loop_streams(cfg)
    results = {}
    proc, client, log = _daemon.start(start_args, env, cfg["instance"],
                                      env["RTCD_RUNTIME_DIR"], os.path.join(work, "rtcd.log"))
    try:
        for path in args.reconstructor:
            client.call("swap", path=os.path.abspath(path), timeout_s=90)
            client.call("loop", state="close")
            start = _frames(client)
            while _frames(client) < start + args.settle:
                time.sleep(0.2)
            out = os.path.join(work, "telemetry.fits")
            truths = [names["truth"]] + ([names["truth_wrapped"]] if args.wrapped else [])
            client.call("record", frames=args.frames, out=out, timeout_s=600,
                        streams=[names["modes"], *truths])
            strehl = client.call("status")["processes"]["camera"]["driver"]["strehl"]
            estimate, truth, n = matched(out, names["modes"], names["truth"])
            results[path] = dict(score(estimate, truth), frames=n, strehl=strehl)
            if args.wrapped:
                estimate, wrapped, n = matched(out, names["modes"], names["truth_wrapped"])
                results[path]["wrapped"] = dict(score(estimate, wrapped), frames=n)
            os.unlink(out)
            client.call("loop", state="open")
            client.call("zero")
    finally:
        _daemon.stop(proc, client, log)
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps({"config": args.config, "seeing_arcsec": args.seeing,
                      "wind_mps": args.wind, "settle_frames": args.settle,
                      "set": args.set, "reconstructors": results,
                      "seconds": round(time.monotonic() - t0, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
