"""Closed-loop experiments on the simulated bench, run through the real daemon.

``rtcd experiment`` reproduces the closed-loop tests of Landman et al. (2024,
section 4) with the controller a MagAO-X operator runs: for every condition
(seeing, wind, ND filter, reconstructor) and every turbulence seed it starts
``rtcd start --simulate`` with the lab turbulence (projected on the tweeter's
modes and injected through its turbulence channel ``dm01disp10``, as in the
paper), records a few open-loop frames, closes the loop with ``rtcctl loop
close`` and records the 875 nm Strehl ratio of every iteration from the
``strehl`` stream and the PSF from ``camsci``, then stops the daemon. The
bench runs in lockstep, so an iteration is one 2 kHz frame of simulated time
whatever the wall clock does, and the loop closes on a fixed bench frame
(``--close-at-frame``, ``rtcctl loop close --at-frame``), so every
reconstructor and every repeat of a seed starts from the same turbulence at
the same instant.

Outputs in ``--out``:

- ``<name>.json``: a list of records, one per condition and reconstructor,
  ``{"seeing_arcsec", "wind_mps", "reconstructor", "nd", "repeats",
  "iterations", "strehl_mean", "strehl_min", "strehl_max", "strehl_std",
  "fitting_error_strehl", ...}``. "After convergence" is the second half of
  the closed-loop iterations: ``strehl_mean`` is the mean over the repeats of
  each repeat's mean Strehl there, ``strehl_min``/``strehl_max`` the lowest
  and highest repeat means, ``strehl_std`` their standard deviation;
  ``strehl_final_min`` is the lowest single-iteration Strehl there (a
  diverging or creeping run shows in it). Strehl is the measured one (energy
  within 1 lambda/D, relative to the perfect PSF, as the paper measured it);
  the exact (phase) Strehl is given too.
- ``<name>_curves.npz``: the Strehl curves (repeats x iterations) per record
  and the integrated PSFs.
- ``<name>_strehl.png`` (the paper's Fig. 7 and 9: mean and min-max band over
  the repeats, a panel per seeing and wind) and, with ``--psf``,
  ``<name>_psf.png`` (Fig. 8: PSFs integrated after convergence).
- ``runs/``: one small JSON per run, so an interrupted grid resumes where
  it stopped (``--resume``).

The fitting-error-limited Strehl of a condition is computed from the same
turbulence: the lab turbulence of each seed, sampled over the run, with its
best fit in the controlled modes (least squares on the pupil OPD) removed,
gives exact Strehl ratios at 875 nm, averaged (the best a perfect loop controlling those
modes could do; no temporal error, no noise).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from models.metadata import file_sha256
from models.model_files import model_sha256

from .cli import Parser
from .launch import start as start_daemon
from .launch import stop as stop_daemon
from .protocol import CommandError

FORMAT_NAME = "rtcd.closed-loop-experiment"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Condition:
    """One cell of the grid: turbulence and flux, and the reconstructor."""

    seeing_arcsec: float
    wind_mps: float
    nd: float
    reconstructor: str      # a name: "linear", "cnn", ...
    model: str              # its file

    def key(self) -> str:
        return (f"s{self.seeing_arcsec:g}_w{self.wind_mps:g}_nd{self.nd:g}_"
                f"{self.reconstructor}")


# ---------------------------------------------------------------- recording
class _Recorder:
    """Every frame of the ``strehl`` stream and the matching ``camsci`` PSF.

    Both streams have circular buffers (written by the simulated camera), so
    frames written while this process was not scheduled are fetched from the
    buffer instead of being lost; ``lost`` counts the ones already overwritten.
    With ``first``, recording starts at that bench frame (still in the buffer),
    else at the next frame written.
    """

    def __init__(self, directory: str, timeout_s: float = 60.0, first: int | None = None):
        from streams import Reader, Stream
        self.reader = Reader.wait_for("strehl", timeout_s, directory=directory)
        self.strehl = self.reader.stream
        self.science = Stream.wait_open("camsci", timeout_s, directory=directory)
        if self.strehl.cb_records is None or self.science.cb_records is None:
            raise RuntimeError("the strehl and camsci streams have no circular buffer: "
                               "is the camera the simulated bench?")
        # from bench frame ``first`` on, back into the buffer if the bench is already past it
        self.last = self.strehl.cnt0 if first is None else first - 1
        self.lost = 0
        self._value = np.empty(2, np.float32)
        self._psf = np.empty(self.science.shape, np.float32)

    def frames(self, timeout_s: float):
        """Block for new frames; yield (bench frame, exact Strehl, measured Strehl, psf or
        None) of each."""
        c = self.reader.wait(timeout_s)
        for k in range(self.last + 1, c + 1):
            got = self.strehl.read_cb(k, self._value)
            if got is None:
                self.lost += 1
                continue
            v, frame = got[0], got[1]
            yield frame, float(v[0]), float(v[1]), self.science.copy_cb_frame(k, self._psf)
        self.last = max(self.last, c)

    def close(self) -> None:
        self.reader.close()
        self.science.close()


CLOSE_AT_FRAME = 500
"""Bench frame on which ``rtcd experiment`` closes the loop by default."""


def run_once(config: str, condition: Condition, seed: int, iterations: int,
             open_iterations: int = 10, settings: dict | None = None,
             keep_log: str | None = None, frame_timeout_s: float = 30.0,
             work_root: str | None = None, close_at_frame: int = CLOSE_AT_FRAME) -> dict:
    """One closed-loop run through a fresh ``rtcd start --simulate``.

    Parameters
    ----------
    config : path
        Instrument configuration (run with ``--simulate``).
    condition : Condition
    seed : int
        Bench seed (turbulence and noise).
    iterations : int
        Closed-loop frames recorded after ``loop close``.
    open_iterations : int
        Open-loop frames recorded before closing.
    close_at_frame : int
        The loop closes on this bench frame (``loop close --at-frame``): the
        command computed from it is the first, so frame ``close_at_frame + 1``
        is the first corrected one and the run is the same for every
        reconstructor and every repeat of a seed, whatever the machine's
        speed. The recording is frames ``close_at_frame - open_iterations + 1``
        to ``close_at_frame + iterations``. 0: close as soon as
        ``open_iterations`` frames are recorded, wherever the bench has got to
        (the closing frame then varies by a few frames between runs).
    settings : dict
        Extra ``--set`` overrides (``{"controller.gain": 0.4}``).
    keep_log : path, optional
        Copy the daemon's log there.
    work_root : path, optional
        Where the run's private stream and runtime folders go (removed after);
        default /dev/shm (tmpfs) where it exists.

    Returns
    -------
    dict
        ``strehl_measured``/``strehl_exact`` (float32 arrays, open-loop
        frames first), ``psf_sum`` (PSFs summed over the second half of the
        closed-loop frames) and ``psf_frames``, ``lost`` frames, the
        daemon's lockstep timeouts and its status at the end.
    """
    sets = bench_run_sets(condition.seeing_arcsec, condition.wind_mps, condition.nd, seed,
                          condition.model)
    sets.update(settings or {})
    n_total = open_iterations + iterations
    measured = np.full(n_total, np.nan, np.float32)
    exact = np.full(n_total, np.nan, np.float32)
    psf_sum = None
    psf_frames = 0
    recorder = None
    with simulated_daemon(config, sets, work_root, keep_log=keep_log) as (client, shm):
        try:
            first = int(close_at_frame) - open_iterations + 1 if close_at_frame else None
            recorder = _Recorder(shm, first=first)
            if close_at_frame:
                close_loop_at(client, close_at_frame)
            n = 0
            close_at = None
            while n < n_total:
                for frame, e, m, psf in recorder.frames(frame_timeout_s):
                    if n >= n_total:
                        break
                    if first is not None and frame != first + n:
                        raise RuntimeError(f"bench frame {frame} came where {first + n} was "
                                           f"expected (lost from the circular buffer?)")
                    exact[n], measured[n] = e, m
                    if n >= open_iterations + iterations // 2 and psf is not None:
                        psf_sum = psf.astype(np.float64) if psf_sum is None else psf_sum + psf
                        psf_frames += 1
                    n += 1
                if not close_at_frame and n >= open_iterations and close_at is None:
                    client.call("loop", state="close")
                    close_at = n
                    # frames already written before the close took effect are open-loop
                    recorder.last = recorder.strehl.cnt0
            status = client.call("status")
        finally:
            lost = recorder.lost if recorder is not None else 0
            if recorder is not None:
                recorder.close()
    cam = status["processes"]["camera"]["driver"]
    return {"strehl_measured": measured, "strehl_exact": exact,
            "psf_sum": psf_sum, "psf_frames": psf_frames, "lost": lost,
            "saturated_frames": status["processes"]["reconstructor"].get("saturated_frames"),
            "lockstep_timeouts": cam.get("lockstep_timeouts"),
            "loop": status.get("loop"),
            "reconstructor_status": status["processes"]["reconstructor"].get("model")}


def bench_run_sets(seeing_arcsec: float, wind_mps: float, nd: float, seed: int,
                   model: str) -> dict:
    """The ``--set`` overrides of one reproducible closed-loop run on the simulated bench:
    lab turbulence at that seeing and wind, ND filter and turbulence seed, in lockstep,
    with ``model`` (made absolute) as the reconstructor."""
    return {"camera.sim.turbulence_mode": "lab",
            "camera.sim.seeing_arcsec": seeing_arcsec,
            "camera.sim.wind_mps": wind_mps,
            "camera.sim.nd": nd,
            "camera.sim.seed": int(seed),
            "camera.sim.lockstep": True,
            "reconstructor.model": os.path.abspath(model)}


@contextlib.contextmanager
def simulated_daemon(config: str, sets: dict, work_root: str | None = None,
                     keep_log: str | None = None, instance: str = "experiment"):
    """``rtcd start --config CONFIG --simulate`` with ``--set`` of each of ``sets`` in a
    private stream and runtime folder (under ``work_root``, default /dev/shm where it
    exists), removed after; yields (client, stream folder). The daemon is stopped on the
    way out; any failure inside comes out as a RuntimeError that quotes the daemon's log
    (copied to ``keep_log`` if given)."""
    if work_root is None and os.path.isdir("/dev/shm"):
        work_root = "/dev/shm"
    work = tempfile.mkdtemp(prefix=f"rtcd-{instance}-", dir=work_root)
    shm, run = os.path.join(work, "shm"), os.path.join(work, "run")
    os.makedirs(shm)
    env = dict(os.environ, MILK_SHM_DIR=shm, RTCD_RUNTIME_DIR=run)
    args = ["--config", os.path.abspath(config), "--simulate", "--log-level", "WARNING"]
    for k, v in {**sets, "instance": instance}.items():
        args += ["--set", f"{k}={json.dumps(v)}"]
    log_path = os.path.join(work, "rtcd.log")
    try:
        try:
            proc, client, log = start_daemon(args, env, instance, run, log_path)
        except RuntimeError as exc:
            raise RuntimeError(str(exc).split(" (see ")[0] + ": " + _log_tail(log_path)) from None
        failure = None
        try:
            yield client, shm
        except Exception as exc:  # noqa: BLE001 - any failure of the run: say what and where
            failure = exc
        finally:
            stop_daemon(proc, client, log)
            if keep_log:
                shutil.copyfile(log_path, keep_log)
        if failure is not None:
            raise RuntimeError(f"{type(failure).__name__}: {failure} (daemon log: "
                               f"{_log_tail(log_path)})") from failure
    finally:
        shutil.rmtree(work, ignore_errors=True)


def close_loop_at(client, frame: int) -> None:
    """``loop close --at-frame FRAME``, with a clear error when the bench is already past it."""
    try:
        client.call("loop", state="close", at_frame=int(frame))
    except CommandError as exc:
        if exc.code != "too_late":
            raise
        raise RuntimeError(f"{exc}: the bench ran past frame {frame} before the run could "
                           f"schedule the closing; use a larger --close-at-frame") from None


def _log_tail(path: str, lines: int = 4) -> str:
    try:
        with open(path) as f:
            return " | ".join(line.strip() for line in f.readlines()[-lines:]) or "empty"
    except OSError:
        return "none"


# ------------------------------------------------------------ fitting error
class FittingError:
    """Fitting-error-limited Strehl at 875 nm of the lab turbulence, per condition.

    The turbulence command of a seed (the bench's own, so the very screens the
    run sees) is turned into pupil OPD by the bench's DM model; its least-squares
    fit by the controlled modes (the columns of the mode-to-command matrix,
    also through the DM model) is removed, and the exact Strehl of the rest is
    averaged over ``samples`` times spread over the run. ``pupil_pixels`` is
    the bench's pupil sampling (``camera.sim.pupil_pixels``), so the estimate
    uses the same DM and science-camera optics as the run. The bench's static
    aberration lies in the controlled modes, so it adds no fitting error.
    """

    def __init__(self, m2c: np.ndarray, pupil_pixels: int = 60):
        from drivers.bench.dms import DeformableMirrors
        from drivers.bench.optics import make_magaox_aperture, make_magaox_pupil_grid
        from drivers.bench.science import ScienceCamera
        grid = make_magaox_pupil_grid(int(pupil_pixels))
        aperture = make_magaox_aperture(grid)
        self.shape = aperture.shape
        self.inside = aperture.ravel() > 0
        self.mirrors = DeformableMirrors(grid)
        self.science = ScienceCamera(grid, aperture)
        self._woofer = np.zeros((11, 11), np.float32)
        m2c = np.asarray(m2c, dtype=np.float32)   # (modes, actuators), as the controller's
        basis = np.stack([self._opd(row.reshape(50, 50))[self.inside] for row in m2c], axis=1)
        self._basis = basis
        self._pinv = np.linalg.pinv(basis, rcond=1e-6)

    def _opd(self, tweeter_um: np.ndarray) -> np.ndarray:
        return np.asarray(self.mirrors.opd_m(self._woofer, tweeter_um.astype(np.float32)),
                          dtype=np.float64).ravel()

    def pupil_opd(self, tweeter_um: np.ndarray) -> np.ndarray:
        """Flat pupil OPD (m) of a tweeter command, its piston over the pupil removed."""
        opd = self._opd(tweeter_um)
        opd[self.inside] -= opd[self.inside].mean()   # piston: no effect, not fitted
        return opd

    def coefficients(self, opd: np.ndarray) -> np.ndarray:
        """Least-squares coefficients (nm) of a flat OPD on the controlled modes."""
        return self._pinv @ opd[self.inside]

    def field(self, opd: np.ndarray) -> np.ndarray:
        """The science camera's pupil field of a flat OPD."""
        return self.science.pupil_field(opd.reshape(self.shape).astype(np.float32))

    def strehl(self, seeing_arcsec: float, wind_mps: float, seeds, duration_s: float,
               frame_rate_hz: float = 2000.0, lab_modes: int = 2000, samples: int = 10,
               start_s: float = 0.0) -> float:
        """Mean fitting-error-limited Strehl over ``seeds`` and ``samples`` times in
        ``[start_s, start_s + duration_s]``."""
        from drivers.bench.atmosphere import LabTurbulence
        values = []
        for seed in seeds:
            turbulence_seed = np.random.SeedSequence(int(seed)).spawn(4)[1]  # as the bench
            turb = LabTurbulence(seeing_arcsec, wind_mps, frame_rate_hz, turbulence_seed,
                                 n_modes=lab_modes)
            for t in np.linspace(start_s, start_s + duration_s, samples):
                opd = self.pupil_opd(turb.command_at(float(t)))
                opd[self.inside] -= self._basis @ self.coefficients(opd)
                values.append(float(self.science.strehl_exact(self.field(opd))))
        return float(np.mean(values))


# ------------------------------------------------------------------ summary
def summarise(condition: Condition, runs: list, iterations: int, open_iterations: int,
              fitting_strehl: float | None) -> dict:
    """The JSON record of one condition from its runs (see the module docstring)."""
    half = open_iterations + iterations // 2
    means = [float(np.nanmean(r["strehl_measured"][half:])) for r in runs]
    means_exact = [float(np.nanmean(r["strehl_exact"][half:])) for r in runs]
    finals = [float(np.nanmin(r["strehl_measured"][half:])) for r in runs]
    opens = [float(np.nanmean(r["strehl_measured"][:open_iterations])) for r in runs
             if open_iterations]
    return {
        "seeing_arcsec": condition.seeing_arcsec, "wind_mps": condition.wind_mps,
        "reconstructor": condition.reconstructor, "nd": condition.nd,
        "model": os.path.basename(condition.model),
        "repeats": len(runs), "iterations": iterations,
        "strehl_mean": float(np.mean(means)), "strehl_min": float(np.min(means)),
        "strehl_max": float(np.max(means)), "strehl_std": float(np.std(means)),
        "strehl_exact_mean": float(np.mean(means_exact)),
        "strehl_final_min": float(np.min(finals)),
        "strehl_open_loop": float(np.mean(opens)) if opens else None,
        "fitting_error_strehl": fitting_strehl,
        "converged_from_iteration": iterations // 2,
        "strehl_definition": "measured (energy within 1 lambda/D at 875 nm, relative to the "
                             "perfect PSF), mean over the second half of the closed-loop "
                             "iterations; min/max/std over the repeats' means",
        "lost_frames": int(sum(r["lost"] for r in runs)),
        "saturated_frames": int(sum(r.get("saturated_frames") or 0 for r in runs)),
        "lockstep_timeouts": int(sum(r["lockstep_timeouts"] or 0 for r in runs)),
        "seeds": [r["seed"] for r in runs],
    }


# ------------------------------------------------------------------ figures
def plot_curves(records: list, curves: dict, open_iterations: int, path: str,
                title: str) -> None:
    """Fig. 7/9: Strehl against iteration, mean and min-max band, a panel per condition."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    seeings = sorted({r["seeing_arcsec"] for r in records})
    winds = sorted({r["wind_mps"] for r in records})
    fig, axes = plt.subplots(len(winds), len(seeings), squeeze=False, sharex=True, sharey=True,
                             figsize=(4 * len(seeings), 3.2 * len(winds)))
    colours = {"linear": "tab:blue", "cnn": "tab:red"}
    for r in records:
        ax = axes[winds.index(r["wind_mps"])][seeings.index(r["seeing_arcsec"])]
        c = curves[_record_key(r)]
        x = np.arange(c.shape[1]) - open_iterations
        col = colours.get(r["reconstructor"])
        ax.fill_between(x, np.nanmin(c, 0), np.nanmax(c, 0), alpha=0.25, color=col, lw=0)
        ax.plot(x, np.nanmean(c, 0), color=col, lw=1,
                label=f"{r['reconstructor']} ({r['strehl_mean']:.2f})")
        if r.get("fitting_error_strehl") is not None:
            ax.axhline(r["fitting_error_strehl"], color="0.4", ls=":", lw=1)
        ax.set_title(f'{r["seeing_arcsec"]:g}", {r["wind_mps"]:g} m/s, ND{r["nd"]:g}',
                     fontsize=9)
        ax.legend(fontsize=7, loc="lower right")
    for ax in axes[-1]:
        ax.set_xlabel("iteration after closing")
    for row in axes:
        row[0].set_ylabel("Strehl at 875 nm")
        for ax in row:
            ax.set_ylim(0, 1)
            ax.grid(alpha=0.3)
    fig.suptitle(title + "  (dotted: fitting-error limit)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_psfs(records: list, psfs: dict, path: str, title: str) -> None:
    """Fig. 8: PSFs integrated after convergence at the lowest wind speed (log scale).

    A row per reconstructor, a column per seeing; each PSF normalised to its peak.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    records = [r for r in records if _record_key(r) in psfs]
    if not records:
        return
    wind = min(r["wind_mps"] for r in records)
    records = [r for r in records if r["wind_mps"] == wind]
    recons = list(dict.fromkeys(r["reconstructor"] for r in records))
    seeings = sorted({r["seeing_arcsec"] for r in records})
    fig, axes = plt.subplots(len(recons), len(seeings), squeeze=False,
                             figsize=(3.0 * len(seeings), 3.1 * len(recons)))
    half = 8  # lambda/D
    for r in records:
        ax = axes[recons.index(r["reconstructor"])][seeings.index(r["seeing_arcsec"])]
        psf = psfs[_record_key(r)]
        img = np.log10(np.maximum(psf / psf.max(), 1e-5))
        ax.imshow(img, origin="lower", vmin=-4, vmax=0, cmap="inferno",
                  extent=(-half, half, -half, half))
        ax.set_title(f'{r["reconstructor"]}, {r["seeing_arcsec"]:g}", {r["wind_mps"]:g} m/s, '
                     f'Strehl {r["strehl_mean"]:.2f}', fontsize=8)
        ax.set_xlabel("lambda/D", fontsize=8)
    fig.suptitle(title + " (log10, 4 decades)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _record_key(r: dict) -> str:
    return Condition(r["seeing_arcsec"], r["wind_mps"], r["nd"], r["reconstructor"], "").key()


# --------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="rtcd experiment", description=__doc__.split("\n")[0])
    p.add_argument("--config", required=True, help="instrument YAML (run with --simulate)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--name", default="closed_loop", help="file name stem of the outputs")
    p.add_argument("--reconstructor", action="append", required=True, metavar="NAME=FILE",
                   help="a reconstructor to compare (linear.npz or ONNX), e.g. "
                        "linear=models/shipped/linear.npz; repeatable")
    p.add_argument("--seeing", type=float, nargs="+", default=[0.55, 0.7, 1.1],
                   help="seeing FWHM at 500 nm, arcsec")
    p.add_argument("--wind", type=float, nargs="+", default=[18.0, 36.0], help="m/s")
    p.add_argument("--nd", type=float, default=2.0, help="ND filter (2: the training flux)")
    p.add_argument("--repeats", type=int, default=5, help="turbulence seeds per condition")
    p.add_argument("--seed", type=int, default=100, help="first seed")
    p.add_argument("--iterations", type=int, default=2000, help="closed-loop iterations")
    p.add_argument("--open-iterations", type=int, default=10,
                   help="open-loop frames recorded before closing")
    p.add_argument("--close-at-frame", type=int, default=CLOSE_AT_FRAME, metavar="K",
                   help=f"close the loop on bench frame K, the same in every run (default "
                        f"{CLOSE_AT_FRAME}); 0: as soon as the open-loop frames are recorded")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="extra configuration override for every run (e.g. controller.gain=0.3)")
    p.add_argument("--psf", action="store_true", help="also plot the integrated PSFs (Fig. 8)")
    p.add_argument("--no-fitting-error", action="store_true",
                   help="skip the fitting-error-limited estimate")
    p.add_argument("--resume", action="store_true",
                   help="reuse the runs already in OUT/runs/ with the same settings")
    p.add_argument("--title", default=None)
    p.add_argument("--work-dir", default=None,
                   help="folder for each run's private streams (default /dev/shm)")
    return p


GRID_KEYS = ("camera.sim.seeing_arcsec", "camera.sim.wind_mps", "camera.sim.nd",
             "camera.sim.seed", "camera.sim.lockstep", "camera.sim.turbulence_mode",
             "reconstructor.model", "instance")
"""Keys each run sets itself (its condition, seed and model): a --set of one would be
applied to every run while the records named the grid's values."""


def parse_reconstructors(items) -> list:
    out = []
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--reconstructor {item!r}: expected NAME=FILE")
        if "/" in name or name in (".", ".."):
            raise ValueError(f"--reconstructor {item!r}: NAME names output files: no '/'")
        if not os.path.isfile(path):
            raise ValueError(f"--reconstructor {item!r}: {path} is not a file")
        if name in (n for n, _ in out):
            raise ValueError(f"--reconstructor {item!r}: the name {name!r} is given twice "
                             f"(its runs, curves and records would be mixed)")
        out.append((name, os.path.abspath(path)))
    return out


def check_arguments(args, settings: dict) -> str | None:
    """What is wrong with the arguments, before any configuration is read."""
    for option, value, least in (("--repeats", args.repeats, 1),
                                 ("--iterations", args.iterations, 2),
                                 ("--open-iterations", args.open_iterations, 0)):
        if value < least:
            return f"{option} {value}: at least {least} is needed"
    if args.close_at_frame and args.close_at_frame <= args.open_iterations:
        return (f"--close-at-frame {args.close_at_frame} must be 0 or more than "
                f"--open-iterations ({args.open_iterations})")
    if not 0 <= args.seed <= 2 ** 63 - args.repeats:
        return f"--seed {args.seed}: a turbulence seed is an integer >= 0"
    if not args.name or "/" in args.name or args.name in (".", ".."):
        return f"--name {args.name!r}: a file name stem, without '/'"
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        return f"--out {args.out}: exists and is not a folder"
    owned = sorted(k for k in settings if k in GRID_KEYS)
    if owned:
        return (f"--set {owned[0]}: each run sets it (--seeing, --wind, --nd, --seed, "
                f"--reconstructor); it cannot be set for all of them")
    return None


def _check_runs(cfg: dict, args, recons) -> str | None:
    """What would make a run fail, found before the first one starts (each takes tens
    of seconds): the conditions' bench values, the work folder, each model against
    the camera and the controller. None when all is well."""
    import copy

    from drivers.base import DriverError
    from drivers.simcam import check_sim_camera

    from .config import ConfigError, check_model_fits
    if args.work_dir is not None and not os.path.isdir(args.work_dir):
        return f"--work-dir {args.work_dir}: no such folder"
    for seeing in args.seeing:
        for wind in args.wind:
            trial = copy.deepcopy(cfg)
            trial["camera"]["sim"] = {**(trial["camera"]["sim"] or {}), "seeing_arcsec": seeing,
                                      "wind_mps": wind, "nd": args.nd}
            try:
                check_sim_camera(trial)
            except DriverError as exc:
                return f"--seeing {seeing:g} --wind {wind:g} --nd {args.nd:g}: {exc}"
    m2c = np.load(cfg["controller"]["m2c"], mmap_mode="r")
    for name, path in recons:
        try:
            check_model_fits(cfg, path, int(m2c.shape[0]), key=f"--reconstructor {name}",
                             m2c=m2c)
        except ConfigError as exc:
            return str(exc)
    return None


class Terminated(KeyboardInterrupt):
    """SIGTERM, unwinding like Ctrl-C."""


def _raise_interrupt(signum, frame):
    raise Terminated(f"signal {signum}")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import signal
    # SIGTERM unwinds like Ctrl-C: the running daemon is stopped and its folders removed
    signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        return _main(args, argv)
    except KeyboardInterrupt as exc:
        how = "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C"
        print(f"rtcd experiment: stopped by {how}; the runs done so far are kept in "
              f"{os.path.join(args.out, 'runs')} (--resume continues)", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130


def load_job(prog: str, args, check):
    """The start of ``rtcd experiment`` and ``rtcd loop-dataset``: ``--set`` parsed,
    ``check(args, settings)`` (a problem or None) asked, the configuration loaded with
    ``--simulate``. Returns (settings, cfg), or an exit status once it has said why."""
    from .cli.rtcd import parse_overrides, parse_set_items
    from .config import ConfigError, load_config
    try:
        settings = dict(parse_set_items(args.set))
        overrides = parse_overrides(args.set) or {}
    except ValueError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    problem = check(args, settings)
    if problem:
        print(f"{prog}: {problem}", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config, simulate_hardware=True, overrides=overrides)
    except ConfigError as exc:
        print(f"{prog}: bad configuration: {exc}", file=sys.stderr)
        return 2
    return settings, cfg


def _main(args, argv) -> int:
    try:
        recons = parse_reconstructors(args.reconstructor)
    except ValueError as exc:
        print(f"rtcd experiment: {exc}", file=sys.stderr)
        return 2
    job = load_job("rtcd experiment", args, check_arguments)
    if isinstance(job, int):
        return job
    settings, cfg = job
    if cfg["camera"]["driver"] != "sim":
        print("rtcd experiment: the camera of this configuration is not the simulated bench",
              file=sys.stderr)
        return 2
    problem = _check_runs(cfg, args, recons)
    if problem:
        print(f"rtcd experiment: {problem}", file=sys.stderr)
        return 2
    os.makedirs(os.path.join(args.out, "runs"), exist_ok=True)
    seeds = [args.seed + i for i in range(args.repeats)]
    sim = cfg["camera"]["sim"] or {}
    frame_rate_hz = float(sim.get("frame_rate_hz", cfg["camera"]["rate_hz"]))
    fitting = None
    if not args.no_fitting_error:
        from drivers.simcam import bench_config_from
        fitting = FittingError(np.load(cfg["controller"]["m2c"]),
                               pupil_pixels=bench_config_from(sim, frame_rate_hz).pupil_pixels)
    records, curves, psfs = [], {}, {}
    t_start = time.monotonic()
    conditions = [Condition(s, w, args.nd, name, path)
                  for w in args.wind for s in args.seeing for name, path in recons]
    n_runs = len(conditions) * len(seeds)
    done = reused = untimed = 0
    run_seconds = 0.0
    fit_cache = {}
    for cond in conditions:
        runs = []
        signature = run_signature(cond.model, args.iterations, args.open_iterations,
                                  settings, args.config,
                                  args.close_at_frame)   # the same for every seed
        for seed in seeds:
            done += 1
            # a cached run of other settings (another --iterations, say) is kept, not
            # overwritten: this one goes beside it, under its signature's tag
            run_file = _cache_slot(run_file_path(args.out, cond, seed, settings), signature)
            r = _load_run(run_file, signature) if args.resume else None
            reused += r is not None
            if r is not None:
                print(f"[{done}/{n_runs}] {cond.key()} seed {seed}: Strehl "
                      f"{np.nanmean(r['strehl_measured'][-args.iterations // 2:]):.3f} "
                      f"(reused {run_file})", file=sys.stderr, flush=True)
            if r is None:
                t0 = time.monotonic()
                try:
                    r = run_once(args.config, cond, seed, args.iterations, args.open_iterations,
                                 settings, work_root=args.work_dir,
                                 close_at_frame=args.close_at_frame)
                except RuntimeError as exc:
                    print(f"rtcd experiment: {cond.key()} seed {seed} failed: {exc}; the runs "
                          f"done so far are kept (--resume continues)", file=sys.stderr)
                    return 1
                r["seed"] = seed
                r["seconds"] = round(time.monotonic() - t0, 1)
                _save_run(run_file, r, signature)
                print(f"[{done}/{n_runs}] {cond.key()} seed {seed}: Strehl "
                      f"{np.nanmean(r['strehl_measured'][-args.iterations // 2:]):.3f} "
                      f"({time.monotonic() - t0:.0f} s, lost {r['lost']})", file=sys.stderr,
                      flush=True)
                if r.get("saturated_frames"):
                    print(f"rtcd experiment: warning: {cond.key()} seed {seed}: "
                          f"{saturation_warning(r['saturated_frames'])}", file=sys.stderr,
                          flush=True)
            runs.append(r)
            if "seconds" in r:
                run_seconds += r["seconds"]
            else:
                untimed += 1
        fkey = (cond.seeing_arcsec, cond.wind_mps)
        if fitting is not None and fkey not in fit_cache:
            fit_cache[fkey] = fitting.strehl(
                cond.seeing_arcsec, cond.wind_mps, seeds,
                duration_s=(args.open_iterations + args.iterations) / frame_rate_hz,
                start_s=max(0, args.close_at_frame - args.open_iterations) / frame_rate_hz,
                frame_rate_hz=frame_rate_hz,
                lab_modes=int(sim.get("lab_modes", 2000)))
        rec = summarise(cond, runs, args.iterations, args.open_iterations, fit_cache.get(fkey))
        records.append(rec)
        curves[cond.key()] = np.stack([r["strehl_measured"] for r in runs])
        sums = [r["psf_sum"] for r in runs if r["psf_sum"] is not None]
        if sums:
            psfs[cond.key()] = np.sum(sums, axis=0) / max(1, sum(r["psf_frames"] for r in runs))
    command = "rtcd experiment " + " ".join(argv if argv is not None else sys.argv[1:])
    meta = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "command": command,
            "config": os.path.relpath(os.path.abspath(args.config)),
            "seconds": round(time.monotonic() - t_start, 1),       # this invocation
            "reused_runs": reused, "run_seconds": round(run_seconds, 1),  # every run's own
            "runs_without_seconds": untimed,                        # cached before timing
            "gain": cfg["controller"]["gain"], "leak": cfg["controller"]["leak"],
            "tt_gain": cfg["controller"]["tip_tilt"]["gain"],
            "close_at_frame": args.close_at_frame or None}
    with open(os.path.join(args.out, f"{args.name}.json"), "w") as f:
        json.dump({"meta": meta, "records": records}, f, indent=1)
    np.savez_compressed(os.path.join(args.out, f"{args.name}_curves.npz"),
                        **{f"strehl_{k}": v.astype(np.float32) for k, v in curves.items()},
                        **{f"psf_{k}": v.astype(np.float32) for k, v in psfs.items()})
    title = args.title or f"{args.name}: {args.repeats} repeats, {args.iterations} iterations"
    plot_curves(records, curves, args.open_iterations,
                os.path.join(args.out, f"{args.name}_strehl.png"), title)
    if args.psf:
        plot_psfs(records, psfs, os.path.join(args.out, f"{args.name}_psf.png"), title)
    print(json.dumps(records))
    return 0


def saturation_warning(frames: int) -> str:
    """What a run whose camera saturated did: the reconstructor skips such frames, so
    the loop held its commands on them (above the training flux, --nd 1 or 0: all)."""
    return (f"the camera saturated on {frames} frames, which the reconstructor skips (the "
            "commands hold): the loop did not run on them; use --nd 2 or more (the models' "
            "training flux), or raise camera.saturation_counts")


def _cache_slot(path: str, signature: str) -> str:
    """``path``, unless a run of another signature is cached there: then the same name
    tagged with this signature's hash, so that both are kept."""
    if not os.path.exists(path):
        return path
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["signature"]) == signature:
                return path
    except Exception:  # noqa: BLE001 - unreadable: _load_run says so and it is run again
        return path
    digest = hashlib.sha256(signature.encode()).hexdigest()[:10]
    return path[:-len(".npz")] + f"_sig-{digest}.npz"


def run_file_path(out: str, condition: Condition, seed: int, settings=None) -> str:
    """Where a run is cached: ``OUT/runs/<condition>[_set-<hash>]_seed<N>.npz``.

    Runs with ``--set`` overrides get a tag from the overrides' contents, so
    experiments that share an output folder (the same reconstructor name at
    another magnitude or gain) keep their own runs instead of overwriting each
    other's; runs without overrides keep the plain name of earlier versions.
    """
    tag = ""
    if settings:
        digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()
        tag = f"_set-{digest[:10]}"
    return os.path.join(out, "runs", f"{condition.key()}{tag}_seed{seed}.npz")


def run_signature(model: str, iterations: int, open_iterations: int, settings, config: str,
                  close_at_frame: int = 0) -> str:
    """What a cached run must match to be reused by ``--resume``.

    The model and configuration are identified by their contents as well as
    their paths, so replacing a model file in place (a newly shipped CNN)
    does not silently reuse the runs of the old one. (``close_at_frame`` 0,
    the closing of earlier versions, leaves the signature as it was.)
    """
    sig = {"model": model, "model_sha256": model_sha256(model),   # with external data
           "iterations": iterations, "open": open_iterations, "settings": settings,
           "config": os.path.abspath(config), "config_sha256": file_sha256(config)}
    if close_at_frame:
        sig["close_at_frame"] = int(close_at_frame)
    return json.dumps(sig, sort_keys=True)


def _save_run(path: str, r: dict, signature: str) -> None:
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, signature=np.array(signature),
                        strehl_measured=r["strehl_measured"], strehl_exact=r["strehl_exact"],
                        psf_sum=(r["psf_sum"] if r["psf_sum"] is not None
                                 else np.zeros((0, 0))),
                        info=np.array(json.dumps({k: r[k] for k in (
                            "psf_frames", "lost", "saturated_frames", "lockstep_timeouts",
                            "loop", "seed", "seconds") if k in r})))
    os.replace(tmp, path)


def _load_run(path: str, signature: str) -> dict | None:
    """A run saved by an earlier invocation, or None (none there, another signature, or
    a file that cannot be read: then it is run again, with a warning)."""
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["signature"]) != signature:
                return None
            r = json.loads(str(z["info"]))
            r["strehl_measured"] = z["strehl_measured"]
            r["strehl_exact"] = z["strehl_exact"]
            r["psf_sum"] = z["psf_sum"] if z["psf_sum"].size else None
    except Exception as exc:  # noqa: BLE001 - any unreadable cache file is run again
        print(f"rtcd experiment: {path}: not a readable run ({type(exc).__name__}: {exc}); "
              f"running it again", file=sys.stderr)
        return None
    return r


if __name__ == "__main__":
    sys.exit(main())
