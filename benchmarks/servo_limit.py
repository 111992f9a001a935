"""Closed-loop Strehl of an ideal reconstructor on the lab turbulence: the servo-lag bound.

`rtcd experiment` compares each reconstructor with the fitting-error-limited
Strehl, which assumes the controlled modes are corrected perfectly and
instantly. A real loop also lags: the leaky integrator (gain ``g``, leak
0.01) sees the residual of frame k and its correction reaches the mirror at
frame k + 1 (the bench's ``loop_delay: 1`` in lockstep; the loop closes on
bench frame 500 as `rtcd experiment` closes it), so the turbulence
that moved in between is left. This script measures that bound on the
bench's own physics, in one process and without noise: the same lab
turbulence (``LabTurbulence``, the same seeds as `rtcd experiment`), the same
DM model and modes (the calibration's ``m2c``), and as "reconstructor" the
exact least-squares projection of the residual pupil OPD on the controlled
modes (what a perfect, noiseless, linear-in-the-truth WFS would report). The
integrator is ``rtc.control.integrate`` with the daemon's clip, the command
``-(c @ m2c)`` as the controller writes it, and the Strehl the experiment
reports (energy within 1 lambda/D at 875 nm relative to the perfect PSF,
mean over the second half of the closed-loop iterations).

A gain below 1 of the reconstructor itself (a CNN that under-estimates a
large residual by a factor ``m`` acts as a loop gain ``g * m``) is shown by
passing that product in ``--gains``.

Prints one JSON object: ``{"records": [{"seeing_arcsec", "wind_mps", "gain",
"repeats", "iterations", "strehl_mean", "strehl_min", "strehl_max",
"strehl_exact_mean", "fitting_error_strehl"}], "seconds", "command"}``.

    python benchmarks/servo_limit.py --m2c build/sim/m2c.npy --gains 0.3 0.4 0.6
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

FRAME_RATE_HZ = 2000.0
LAB_MODES = 2000
MODE_LIMIT_NM = 2000.0     # controller.mode_limit_nm of configs/magaox.yaml
LEAK = 0.01


def run_loop(fit, m2c: np.ndarray, seeing: float, wind: float, seed: int, gain: float,
             iterations: int, open_iterations: int = 10, leak: float = LEAK,
             close_at_frame: int = 500) -> dict:
    """One ideal-reconstructor loop; returns per-frame measured and exact Strehl of bench
    frames ``close_at_frame - open_iterations + 1`` to ``close_at_frame + iterations``
    (1-based, as `rtcd experiment` records them; the loop closes on ``close_at_frame``)."""
    from drivers.bench.atmosphere import LabTurbulence
    from rtc.control import integrate
    turbulence_seed = np.random.SeedSequence(int(seed)).spawn(4)[1]   # as the bench
    turb = LabTurbulence(seeing, wind, FRAME_RATE_HZ, turbulence_seed, n_modes=LAB_MODES)
    n_modes = m2c.shape[0]
    c = np.zeros(n_modes, np.float32)
    scratch = np.zeros(n_modes, np.float32)
    gy = np.full(n_modes, gain, np.float32)
    command = np.zeros(m2c.shape[1], np.float32)
    measured, exact = [], []
    first = close_at_frame - open_iterations           # 0-based index of the first frame
    for k in range(first, close_at_frame + iterations):   # bench frame k + 1, time k / rate
        np.dot(c, m2c, out=command)
        opd = fit.pupil_opd(turb.command_at(k / FRAME_RATE_HZ) - command.reshape(50, 50))
        field = fit.field(opd)
        exact.append(fit.science.strehl_exact(field))
        measured.append(fit.science.strehl_measured(fit.science.psf(field)))
        if k + 1 >= close_at_frame:     # the answer to this frame reaches the next one
            y = fit.coefficients(opd).astype(np.float32)
            integrate(c, y, gy, 1.0 - leak, MODE_LIMIT_NM, scratch)
    return {"measured": np.array(measured), "exact": np.array(exact)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--m2c", default="build/sim/m2c.npy",
                   help="mode-to-command matrix of the calibration (make calibrate-sim)")
    p.add_argument("--seeing", type=float, nargs="+", default=[0.55, 0.7, 1.1])
    p.add_argument("--wind", type=float, nargs="+", default=[18.0, 36.0])
    p.add_argument("--gains", type=float, nargs="+", default=[0.4])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--iterations", type=int, default=2000)
    p.add_argument("--first-seed", type=int, default=100, help="rtcd experiment's seeds: 100..")
    p.add_argument("--close-at-frame", type=int, default=500,
                   help="bench frame the loop closes on (rtcd experiment's default: 500)")
    p.add_argument("--pupil-pixels", type=int, default=120, choices=(60, 120, 240),
                   help="the bench's pupil sampling (camera.sim.pupil_pixels of the config; "
                        "default 120, configs/magaox.yaml's)")
    p.add_argument("--threads", type=int, default=1, help="BLAS threads")
    p.add_argument("--out", help="also write the JSON there")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.iterations < 2 or any(g <= 0 for g in args.gains) \
            or args.close_at_frame <= 10:
        p.error("--repeats >= 1, --iterations >= 2, gains > 0, --close-at-frame > 10")
    if not os.path.exists(args.m2c):
        p.error(f"--m2c {args.m2c}: no such file (make calibrate-sim writes build/sim/m2c.npy)")
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(args.threads)
    except ImportError:
        pass
    from rtc.experiment import FittingError

    t0 = time.perf_counter()
    m2c = np.load(args.m2c).astype(np.float32)
    fit = FittingError(m2c, pupil_pixels=args.pupil_pixels)
    seeds = list(range(args.first_seed, args.first_seed + args.repeats))
    half = 10 + args.iterations // 2
    records = []
    for wind in args.wind:
        for seeing in args.seeing:
            fitting = fit.strehl(seeing, wind, seeds, (10 + args.iterations) / FRAME_RATE_HZ,
                                 lab_modes=LAB_MODES,
                                 start_s=(args.close_at_frame - 10) / FRAME_RATE_HZ)
            for gain in args.gains:
                runs = [run_loop(fit, m2c, seeing, wind, s, gain, args.iterations,
                                 close_at_frame=args.close_at_frame) for s in seeds]
                means = [float(r["measured"][half:].mean()) for r in runs]
                records.append({
                    "seeing_arcsec": seeing, "wind_mps": wind, "gain": gain,
                    "repeats": len(runs), "iterations": args.iterations,
                    "strehl_mean": float(np.mean(means)), "strehl_min": float(np.min(means)),
                    "strehl_max": float(np.max(means)),
                    "strehl_exact_mean": float(np.mean([r["exact"][half:].mean() for r in runs])),
                    "fitting_error_strehl": fitting})
                print(json.dumps(records[-1]), file=sys.stderr, flush=True)
    out = {"records": records, "seconds": round(time.perf_counter() - t0, 1),
           "command": "python benchmarks/servo_limit.py " + " ".join(argv or sys.argv[1:])}
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
