"""Training data recorded in closed loop on the simulated bench: ``rtcd loop-dataset``.

``rtcd dataset`` records the frames of random screens put on a flat mirror.
A running loop never shows the reconstructor such wavefronts: the loop brings
the controlled modes down and leaves the turbulence beyond them (and whatever
the reconstructor does not see) at full strength. This command records the
wavefronts a loop does show. For every condition (seeing, wind, loop gain) and
every turbulence seed it starts ``rtcd start --simulate`` in lockstep with the
lab turbulence, the given reconstructor and the simulated camera's ground
truth (``camera.sim.truth``), closes the loop on a fixed bench frame, and
records each camera frame of ``camwfs`` with the true residual of that same
frame in the loop's modes (``<loop>_modevalTrue``, paired by the bench frame
number). The capture is included unless ``--skip`` leaves it out.

The truth exists only on the simulated bench, so this is a bench tool: a
model refitted on its frames is the bench's; on the instrument, fine-tune it
on an ``rtcctl dataset`` recording.

Two truths are recorded of every frame. ``wavefront`` is the mirrors'
wavefront as it is. A loop can hold a patch of the pupil a whole wave (at
the WFS wavelength) away from where the turbulence needs it, which the
monochromatic simulated pyramid cannot see; that truth counts the patch in
full (``benchmarks/phase_wraps.py`` measures it), so such labels hold what no
frame can show. ``wrapped`` is the same wavefront brought to within half a
wave of the WFS wavelength before the fit (``camera.sim.truth_wrapped``):
what the frames can show. ``rim`` (``camera.sim.truth_wrapped: rim``, in
place of ``wrapped``) removes only the whole waves of islands confined to
the pupil's rim, the actuators its edges half hide, and keeps any region of
whole waves that reaches into the pupil, which the sensor sees the edge of
and a loop must not be taught to leave. ``--labels`` picks the one the
chunks carry as ``coeffs``; the other recorded truth is kept beside it
(``coeffs_wrapped``, ``coeffs_rim`` or ``coeffs_wavefront``), with
``parked_rms_nm``, the RMS of the two truths' difference per frame: how much
of the wavefront truth is whole waves. With a WFS band
(``camera.sim.wfs_bandwidth``) a whole wave of one wavelength is not one of
the others, so there is no wrapped truth: the wavefront's alone is recorded
(``--labels wavefront``, no other truth, no ``parked_rms_nm``).

The chunks have the format of :mod:`models.dataset` (``frames``, ``coeffs``:
the true residual in nm on the modes of ``controller.m2c``, ``flux``,
``seed``, ``geometry``) plus ``bench_frame``, ``rms_loop_modes_nm``, the
other truth and ``parked_rms_nm`` (above), and ``condition`` (a JSON string:
seeing, wind, gain, ND, seed, reconstructor and its sha256, the closing
frame, ``--skip`` and ``--labels``), so they mix with an ``rtcd
dataset`` set of the same bench: ``python -m models.refit --data data/bench
--data data/closed_loop`` (each folder split 60/15/25 on its own, so the
held-out quarter of each stays held out).

Run ``r`` of the grid (wind, then seeing, gain and seed, the last varying
fastest) writes ``chunk_RRRR_JJ.npz``, each atomically; a run whose chunks
are all there and were recorded with the same arguments is skipped, so the
same command resumes an interrupted recording. Chunks of other arguments in
``--out`` are refused, naming the file.

    rtcd loop-dataset --config configs/magaox.yaml --out data/closed_loop \\
        --reconstructor models/shipped/cnn.onnx --seeing 0.55 0.7 1.1 --wind 18 36 \\
        --seed 200 --repeats 3 --frames 2000
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

import numpy as np

from .cli import Parser

FORMAT_NAME = "rtcd.loop-dataset"
SEED_DEFAULT = 200
"""First turbulence seed: away from ``rtcd experiment``'s (100 on), so the grid that
scores a model trained on these frames never runs on the turbulence it was fitted to."""
RUN_KEYS = ("camera.sim.seeing_arcsec", "camera.sim.wind_mps", "camera.sim.nd",
            "camera.sim.seed", "camera.sim.lockstep", "camera.sim.turbulence_mode",
            "camera.sim.truth", "camera.sim.truth_wrapped", "camera.cbsize",
            "reconstructor.model", "controller.gain",
            "instance")
"""Keys each run sets itself: a --set of one is refused (the chunks would name other values)."""
LABELS = ("wavefront", "wrapped", "rim")
"""The truths a frame can be labelled with (module docstring)."""
CAMERA_CB_FRAMES = 1024
"""Circular buffer of ``camwfs`` during a recording: frames this process may lag behind."""


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="rtcd loop-dataset", description=__doc__.split("\n")[0])
    p.add_argument("--config", required=True, help="instrument YAML (run with --simulate)")
    p.add_argument("--out", required=True, help="output folder of the chunks")
    p.add_argument("--reconstructor", required=True, metavar="FILE",
                   help="the model that runs the loop (.onnx or linear .npz)")
    p.add_argument("--seeing", type=float, nargs="+", default=[0.55, 0.7, 1.1],
                   help="arcsec at 500 nm")
    p.add_argument("--wind", type=float, nargs="+", default=[18.0, 36.0], help="m/s")
    p.add_argument("--gain", type=float, nargs="+", default=None,
                   help="loop gains (default: the configuration's controller.gain)")
    p.add_argument("--nd", type=float, default=2.0, help="ND filter (2: the training flux)")
    p.add_argument("--seed", type=int, default=SEED_DEFAULT,
                   help=f"first turbulence seed (default {SEED_DEFAULT}, away from rtcd "
                        f"experiment's)")
    p.add_argument("--repeats", type=int, default=2, help="turbulence seeds per condition")
    p.add_argument("--frames", type=int, default=2000, help="frames recorded per run")
    p.add_argument("--skip", type=int, default=0,
                   help="closed-loop frames left out after the closing (0: keep the capture)")
    p.add_argument("--close-at-frame", type=int, default=500, metavar="K",
                   help="bench frame on which the loop closes")
    p.add_argument("--chunk", type=int, default=1000, help="frames per chunk file")
    p.add_argument("--labels", choices=LABELS, default="wavefront",
                   help="the truth the chunks carry as coeffs: the mirrors' wavefront as it "
                        "is, wrapped at the WFS wavelength (what a frame can show), or with "
                        "the whole waves of the pupil rim's islands removed; the other "
                        "recorded truth is kept beside it (default wavefront)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one configuration value for every run (VALUE is YAML)")
    p.add_argument("--work-dir", default=None,
                   help="where each run's stream folder goes (default /dev/shm)")
    return p


def check_arguments(args, settings: dict) -> str | None:
    """What is wrong with the numbers and paths, before any configuration is read."""
    for name, value, lo in (("--repeats", args.repeats, 1), ("--frames", args.frames, 1),
                            ("--chunk", args.chunk, 1), ("--skip", args.skip, 0),
                            ("--close-at-frame", args.close_at_frame, 1),
                            ("--seed", args.seed, 0)):
        if value < lo:
            return f"{name} {value}: expected >= {lo}"
    for name, values, lo in (("--seeing", args.seeing, 0.0), ("--wind", args.wind, None),
                             ("--gain", args.gain or [], 0.0)):
        for v in values:
            if not np.isfinite(v) or (lo is not None and v <= lo) or v < 0:
                return f"{name} {v:g}: expected a finite number " + (
                    "> 0" if lo is not None else ">= 0")
    if args.gain and max(args.gain) > 1.0:
        return f"--gain {max(args.gain):g}: a loop gain above 1 diverges"
    if not os.path.isfile(args.reconstructor):
        hint = ("; loop-dataset takes the model file alone (no NAME=, which is rtcd "
                "experiment's)" if "=" in args.reconstructor and os.path.isfile(
                    args.reconstructor.split("=", 1)[1]) else "")
        return f"--reconstructor {args.reconstructor}: not a file{hint}"
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        return f"--out {args.out}: exists and is not a folder"
    if args.work_dir is not None and not os.path.isdir(args.work_dir):
        return f"--work-dir {args.work_dir}: no such folder"
    owned = sorted(k for k in settings if k in RUN_KEYS)
    if owned:
        return (f"--set {owned[0]}: each run sets it (--seeing, --wind, --gain, --nd, --seed, "
                f"--reconstructor); it cannot be set for all of them")
    return None


def grid(args, default_gain: float) -> list:
    """The runs, in order: dicts of seeing, wind, gain, nd and seed."""
    gains = args.gain or [default_gain]
    return [{"seeing_arcsec": float(s), "wind_mps": float(w), "gain": float(g),
             "nd": float(args.nd), "seed": int(args.seed + i)}
            for w in args.wind for s in args.seeing for g in gains
            for i in range(args.repeats)]


def run_condition(run: dict, args, model_sha: str, bench: dict | None = None) -> dict:
    """What a run's chunks carry and a resumed run must find again (``bench``: the
    simulated bench's optics, :func:`rtc.dataset.bench_optics` less the run's ND)."""
    cond = {**run, "reconstructor": os.path.abspath(args.reconstructor),
            "reconstructor_sha256": model_sha, "close_at_frame": int(args.close_at_frame),
            "skip": int(args.skip), "frames": int(args.frames), "chunk": int(args.chunk),
            "labels": args.labels}
    if bench is not None:
        cond["bench"] = {k: v for k, v in bench.items() if k != "nd"}
    return cond


def chunk_paths(out_dir: str, r: int, frames: int, chunk: int) -> list:
    return [os.path.join(out_dir, f"chunk_{r:04d}_{j:02d}.npz")
            for j in range(-(-frames // chunk))]


def stored_condition(path: str):
    """(condition, geometry) a chunk was recorded with, or None when it cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["condition"])), json.loads(str(z["geometry"]))
    except (OSError, KeyError, ValueError, EOFError):
        return None


def check_out(out_dir: str, conditions: list, geometry: dict) -> list:
    """Which runs are already complete in ``out_dir`` (list of booleans).

    Raises ValueError naming a chunk that belongs to another recording (other
    arguments, reconstructor file or bench) or a chunk file the grid does not
    write; a run with some of its chunks only is recorded again.
    """
    from models.metadata import without_basis_identity

    from .dataset import optics_differences
    runs = [chunk_paths(out_dir, r, c["frames"], c["chunk"]) for r, c in enumerate(conditions)]
    expected = {os.path.abspath(path): cond for cond, paths in zip(conditions, runs)
                for path in paths}
    want_geometry = without_basis_identity(json.loads(json.dumps(geometry)))
    for path in sorted(glob.glob(os.path.join(out_dir, "*.npz"))):
        if path.endswith(".tmp.npz"):
            continue
        cond = expected.get(os.path.abspath(path))
        if cond is None:
            raise ValueError(f"{path}: not a chunk of this recording (another --frames, "
                             f"--chunk or grid?): record into another --out, or remove it")
        stored = stored_condition(path)
        if stored is None:
            raise ValueError(f"{path}: unreadable chunk (no condition): remove it to record "
                             f"its run again")
        got, got_geometry = stored
        want = json.loads(json.dumps(cond))
        if "bench" not in got:          # recorded before the bench's optics were kept
            want.pop("bench", None)
        if isinstance(got.get("bench"), dict) and isinstance(want.get("bench"), dict) and \
                got["bench"] != want["bench"]:
            differ = optics_differences(got["bench"], want["bench"])
            raise ValueError(f"{path}: recorded by another bench ({'; '.join(differ)}): "
                             f"record into another --out, or run with the settings it was "
                             f"recorded with")
        if got != want:
            diff = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
            raise ValueError(f"{path}: recorded with other {', '.join(diff)} than this "
                             f"command's: record into another --out, or remove it")
        if without_basis_identity(got_geometry) != want_geometry or \
                got_geometry.get("m2c_sha256") != geometry.get("m2c_sha256"):
            raise ValueError(f"{path}: recorded on another bench geometry or modes "
                             f"(controller.m2c, camera): record into another --out")
    return [all(os.path.exists(p) for p in paths) for paths in runs]


class PairedRecorder:
    """Each ``camwfs`` frame with the bench's truths of the same bench frame.

    All the streams have circular buffers, so frames written while this
    process was not scheduled are fetched from them; a frame missing from any
    buffer is an error (the recording must be every frame of the run).
    """

    def __init__(self, directory: str, camera: str, truths: list, timeout_s: float = 60.0):
        from streams import Reader, Stream
        self.reader = Reader.wait_for(camera, timeout_s, directory=directory)
        self.camera = self.reader.stream
        self.truths = []
        try:
            for name in truths:
                self.truths.append(Stream.wait_open(name, timeout_s, directory=directory))
                if self.truths[-1].cb_records is None:
                    raise RuntimeError(f"{name} needs a circular buffer")
            if self.camera.cb_records is None:
                raise RuntimeError(f"{camera} needs a circular buffer")
        except BaseException:
            self.close()
            raise
        self.names = list(truths)
        self.last = self.camera.cnt0
        self._image = np.empty(self.camera.shape, self.camera.dtype)
        self._values = [np.empty(t.shape, np.float32) for t in self.truths]

    @staticmethod
    def _truth_of(stream, frame: int, out: np.ndarray):
        """The value written with cnt1 = ``frame``: its cnt0 is found from the newest
        record (one truth per bench frame), then checked."""
        rec = stream.cb_records[stream.cb_index]
        cnt0 = int(rec["cnt0"]) - (int(rec["cnt1"]) - frame)
        got = stream.read_cb(cnt0, out)
        if got is None or int(got[1]) != frame:
            return None
        return got[0]

    def pairs(self, timeout_s: float):
        """Block for new camera frames; yield (bench frame, image, [truths]) of each."""
        c = self.reader.wait(timeout_s)
        for k in range(self.last + 1, c + 1):
            got = self.camera.read_cb(k, self._image)
            if got is None:
                raise RuntimeError(f"camera frame {k} was overwritten in the circular buffer "
                                   f"before it could be recorded")
            frame = int(got[1])
            values = []
            for name, stream, out in zip(self.names, self.truths, self._values):
                value = self._truth_of(stream, frame, out)
                if value is None:
                    raise RuntimeError(f"no {name} for bench frame {frame} in the circular "
                                       f"buffer")
                values.append(value)
            yield frame, got[0], values
        self.last = max(self.last, c)

    def close(self) -> None:
        self.reader.close()
        for stream in self.truths:
            stream.close()


def record_run(config: str, cond: dict, settings: dict, loop: str, camera: str,
               work_root: str | None = None, frame_timeout_s: float = 30.0,
               report: dict | None = None):
    """One run through a fresh ``rtcd start --simulate``: (frames, truths, bench frames),
    truths a dict of two truths, each (frames, n_modes): ``wavefront`` and, by
    ``cond["labels"]``, ``rim`` or ``wrapped``. ``report`` (a dict) receives the
    reconstructor's ``saturated_frames`` at the end."""
    from .config import truth_streams
    from .experiment import bench_run_sets, close_loop_at, simulated_daemon
    second = _second(cond)
    sets = {**bench_run_sets(cond["seeing_arcsec"], cond["wind_mps"], cond["nd"],
                             cond["seed"], cond["reconstructor"]),
            "camera.sim.truth": True,
            "camera.sim.truth_wrapped": _bench_wrap(cond["labels"], _in_band(cond)),
            "camera.cbsize": CAMERA_CB_FRAMES, "controller.gain": cond["gain"], **settings}
    first = cond["close_at_frame"] + 1 + cond["skip"]
    n = cond["frames"]
    frames = numbers = truths = None
    recorder = None
    with simulated_daemon(config, sets, work_root, instance="loopdata") as (client, shm):
        try:
            truth, wrapped = truth_streams(loop)
            recorder = PairedRecorder(shm, camera, [truth] + ([wrapped] if second else []))
            close_loop_at(client, cond["close_at_frame"])
            got = 0
            while got < n:
                for frame, image, values in recorder.pairs(frame_timeout_s):
                    if frame < first or got >= n:
                        continue
                    if frame != first + got:
                        raise RuntimeError(f"bench frame {frame} came where {first + got} "
                                           f"was expected")
                    if frames is None:
                        frames = np.empty((n,) + image.shape, image.dtype)
                        kinds = ("wavefront",) + ((second,) if second else ())
                        truths = {k: np.empty((n,) + v.shape, np.float32)
                                  for k, v in zip(kinds, values)}
                        numbers = np.empty(n, np.int64)
                    frames[got], numbers[got] = image, frame
                    for key, value in zip(kinds, values):
                        truths[key][got] = value
                    got += 1
            if report is not None:
                rec = client.call("status")["processes"].get("reconstructor", {})
                report["saturated_frames"] = rec.get("saturated_frames")
        finally:
            if recorder is not None:
                recorder.close()
    return frames, truths, numbers


def _in_band(cond: dict) -> bool:
    """Whether the run's bench has a WFS band (its recorded optics): then there is no
    wrapped truth (whole waves of one wavelength are not whole waves of the others)."""
    return float((cond.get("bench") or {}).get("wfs_bandwidth", 0.0)) > 0


def _second(cond: dict) -> str | None:
    """The truth recorded beside the wavefront's: the labels', or the wrapped one; None
    in a WFS band (the wavefront's alone)."""
    if _in_band(cond):
        return None
    return "rim" if cond["labels"] == "rim" else "wrapped"


def _bench_wrap(labels: str, band: bool = False):
    """``camera.sim.truth_wrapped`` for the labels: the bench's second truth (none in a
    WFS band)."""
    if band:
        return False
    return "rim" if labels == "rim" else True


def write_chunks(paths: list, frames, truths: dict, numbers, flux: float, seed: int,
                 geometry: dict, condition: dict, chunk: int) -> None:
    """The run's chunks, each written to a temporary name and renamed; ``truths`` the two
    of :func:`record_run`, ``condition["labels"]`` the one that becomes ``coeffs``."""
    geometry_json = np.array(json.dumps(geometry, sort_keys=True))
    condition_json = np.array(json.dumps(condition, sort_keys=True))
    label = condition["labels"]
    labels = truths[label]
    extra = {}                     # the other truth and their difference, if there are two
    others = [k for k in truths if k != label]
    if others:
        parked = np.linalg.norm(truths["wavefront"] - truths[_second(condition)], axis=1)
        extra = {"parked_rms_nm": parked.astype(np.float32),
                 f"coeffs_{others[0]}": truths[others[0]]}
    for j, path in enumerate(paths):
        s = slice(j * chunk, (j + 1) * chunk)
        tmp = path + ".tmp.npz"
        try:
            np.savez(tmp, frames=frames[s], coeffs=labels[s], flux=np.float64(flux),
                     seed=np.int64(seed), geometry=geometry_json, condition=condition_json,
                     bench_frame=numbers[s],
                     rms_loop_modes_nm=np.linalg.norm(labels[s], axis=1).astype(np.float32),
                     **{k: v[s] for k, v in extra.items()})
            os.replace(tmp, path)
        except BaseException:       # interrupted or failed: no partial chunk stays
            if os.path.exists(tmp):
                os.remove(tmp)
            raise


def _check_bench(cfg: dict, args, conditions: list) -> str | None:
    """What would make a run fail, found before the first one starts."""
    import copy

    from drivers.base import DriverError
    from drivers.simcam import check_sim_camera

    from .config import ConfigError, check_config, check_model_fits
    if cfg["camera"]["driver"] != "sim":
        return "the camera of this configuration is not the simulated bench"
    if not cfg["controller"].get("m2c"):
        return ("controller.m2c is not set: the truth is in its modes (rtcd calibrate "
                "--simulate makes it)")
    from .dataset import bench_optics
    bandwidth = bench_optics(cfg)["wfs_bandwidth"]
    band = bandwidth > 0
    if band and args.labels != "wavefront":
        return (f"--labels {args.labels}: a WFS band (camera.sim.wfs_bandwidth "
                f"{bandwidth:g}) has no wrapped truth (a whole wave "
                f"of one wavelength is not one of the others); --labels wavefront")
    for cond in conditions:
        trial = copy.deepcopy(cfg)
        trial["camera"]["sim"] = {**(trial["camera"]["sim"] or {}), "turbulence_mode": "lab",
                                  "truth": True,
                                  "truth_wrapped": _bench_wrap(args.labels, band),
                                  "seeing_arcsec": cond["seeing_arcsec"],
                                  "wind_mps": cond["wind_mps"], "nd": cond["nd"]}
        trial["controller"]["gain"] = cond["gain"]
        try:
            check_sim_camera(trial)
            check_config(trial)
        except (DriverError, ConfigError) as exc:
            return (f"--seeing {cond['seeing_arcsec']:g} --wind {cond['wind_mps']:g} "
                    f"--gain {cond['gain']:g}: {exc}")
    m2c = np.load(cfg["controller"]["m2c"], mmap_mode="r")
    try:
        check_model_fits(cfg, args.reconstructor, int(m2c.shape[0]), key="--reconstructor",
                         m2c=m2c)
    except ConfigError as exc:
        return str(exc)
    return None


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import signal

    from .experiment import Terminated, _raise_interrupt
    signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        return _main(args)
    except KeyboardInterrupt as exc:
        how = "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C"
        print(f"rtcd loop-dataset: stopped by {how}; the complete runs are kept in "
              f"{args.out} and the same command resumes", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130


def _main(args) -> int:
    from .dataset import bench_optics, dataset_geometry
    from models.model_files import model_sha256

    from .experiment import load_job
    job = load_job("rtcd loop-dataset", args, check_arguments)
    if isinstance(job, int):
        return job
    settings, cfg = job
    runs = grid(args, float(cfg["controller"]["gain"]))
    problem = _check_bench(cfg, args, runs)
    if problem:
        print(f"rtcd loop-dataset: {problem}", file=sys.stderr)
        return 2
    from drivers.bench.optics import photons_per_frame
    sim = cfg["camera"]["sim"] or {}
    flux = photons_per_frame(sim.get("magnitude", 0.0), args.nd, cfg["camera"]["rate_hz"])
    m2c = np.load(cfg["controller"]["m2c"])
    geometry = dataset_geometry(cfg["camera"]["shape"], int(m2c.shape[0]), 1600, m2c)
    model_sha = model_sha256(args.reconstructor)     # an ONNX model's external data too
    bench = bench_optics(cfg)
    conditions = [run_condition(r, args, model_sha, bench) for r in runs]
    try:
        done = check_out(args.out, conditions, geometry) if os.path.isdir(args.out) else \
            [False] * len(conditions)
    except ValueError as exc:
        print(f"rtcd loop-dataset: {exc}", file=sys.stderr)
        return 1
    os.makedirs(args.out, exist_ok=True)
    t0 = time.monotonic()
    written = 0
    for r, cond in enumerate(conditions):
        label = (f"[{r + 1}/{len(conditions)}] seeing {cond['seeing_arcsec']:g} wind "
                 f"{cond['wind_mps']:g} gain {cond['gain']:g} seed {cond['seed']}")
        if done[r]:
            print(f"{label}: already recorded", file=sys.stderr)
            continue
        t_run = time.monotonic()
        report = {}
        try:
            frames, truths, numbers = record_run(args.config, cond, settings, cfg["loop"],
                                                cfg["camera"]["stream"], args.work_dir,
                                                report=report)
        except RuntimeError as exc:
            print(f"rtcd loop-dataset: {label} failed: {exc}; the complete runs are kept "
                  f"(the same command resumes)", file=sys.stderr)
            return 1
        write_chunks(chunk_paths(args.out, r, cond["frames"], cond["chunk"]), frames, truths,
                     numbers, flux, cond["seed"], geometry, cond, cond["chunk"])
        written += 1
        rms = np.linalg.norm(truths[args.labels], axis=1)
        waves = ""
        if _second(cond):
            parked = np.linalg.norm(truths["wavefront"] - truths[_second(cond)], axis=1)
            waves = f", whole waves median {np.median(parked):.1f} nm"
        print(f"{label}: {len(frames)} frames, true residual ({args.labels}) median "
              f"{np.median(rms):.1f} nm (first 100: {np.median(rms[:100]):.1f}){waves}, "
              f"{time.monotonic() - t_run:.0f} s", file=sys.stderr, flush=True)
        if report.get("saturated_frames"):
            from .experiment import saturation_warning
            print(f"rtcd loop-dataset: warning: {label}: "
                  f"{saturation_warning(report['saturated_frames'])}; these frames are "
                  "not what a closed loop shows", file=sys.stderr, flush=True)
    summary = {"format": FORMAT_NAME, "runs": len(conditions), "runs_written": written,
               "runs_skipped": len(conditions) - written,
               "frames": int(sum(c["frames"] for c in conditions)),
               "reconstructor": os.path.abspath(args.reconstructor), "flux": flux,
               "seconds": round(time.monotonic() - t0, 1),
               "conditions": conditions}
    with open(os.path.join(args.out, "dataset.json"), "w") as f:
        json.dump(summary, f, indent=1)
    print(json.dumps({k: v for k, v in summary.items() if k != "conditions"}))
    return 0
