"""Training data through the streams: random power-law screens on the tweeter.

Each sample is a phase screen with a power-law spatial PSD (index uniform in
[-3, -1]) and an RMS log-uniform in [0.2, 600] nm, drawn directly in the
tweeter's controllable Fourier modes (a mode of spatial frequency k gets a
coefficient of standard deviation ~ k^(index/2)), applied through the DM test
channel ``dm01disp02``; the camera frame that sees it is recorded with the
coefficients on the loop's modes (the first ``n_modes``; the screen also has
the higher controllable modes the loop does not reconstruct, as turbulence
does). The same code records from the instrument through a running rtcd.

Chunks of ``chunk`` samples are written as uncompressed ``.npz`` files
(``frames``, ``coeffs``, ``flux``, ``seed``, ``geometry``: the format of
:mod:`models.dataset`; and ``clipped``, the tweeter actuators its driver clipped for
each frame's screen: the coefficients are the screen asked for, not the shape the
mirror took when it is not 0), each atomically and with a seed derived from (seed,
worker, chunk index), so an interrupted run resumes where it stopped and
gives the same data.

    rtcd dataset --config configs/magaox.yaml --simulate --out data/bench \\
        --frames 100000 --workers 2
    rtcctl dataset --out DIR --frames N          # through a running rtcd

``dataset.json`` records what the frames were recorded against: ``dark`` (the dark
file in the folder and its sha256; null without), ``flux_units`` (the chunks' flux:
``photons``, or ``counts`` without ``camera.photons_per_count``), ``camera`` (driver,
frame rate, EM gain, binning, photons per count; null where unknown) and ``flats``
(each DM's ``dms.<dm>.flat`` and its sha256, or null). The simulated bench's frames are
photo-electrons without bias: photons, no dark.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time

import numpy as np

from .calibrate import HARDWARE_SETTLE, Poker, Progress
from .interrupt import Terminated, raise_terminated, terminate_raises

RESUMES = "the complete chunks are kept and the same command resumes"
"""What an interrupted or failed recording tells its user."""

INDEX_RANGE = (-3.0, -1.0)
RMS_RANGE_NM = (0.2, 600.0)


def dataset_args_problem(frames: int, chunk: int, modes: int, controlled_modes: int,
                         settle: int, workers: int | None = None) -> str | None:
    """What is impossible in a dataset job's numbers (``rtcd dataset``, ``rtcctl
    dataset``), said before any bench starts or basis is built; None if nothing."""
    for name, value, lo in (("--frames", frames, 1), ("--chunk", chunk, 1),
                            ("--workers", workers, 1), ("--modes", modes, 1),
                            ("--settle", settle, 0)):
        if value is not None and value < lo:
            return f"{name} {value}: expected >= {lo}"
    if controlled_modes < modes:
        return (f"--controlled-modes {controlled_modes} is below --modes {modes}: the labels "
                "are the first --modes of the modes the screens are drawn in")
    return None


def draw_screens(rng: np.random.Generator, frequencies: np.ndarray, n: int,
                 index_range=INDEX_RANGE, rms_range_nm=RMS_RANGE_NM):
    """Modal coefficients (n, n_all) in nm of random power-law screens.

    Parameters
    ----------
    frequencies : ndarray (n_all,)
        Spatial frequency of each mode, cycles per pupil (> 0).
    """
    k = np.maximum(np.asarray(frequencies, dtype=np.float64), 1.0)
    index = rng.uniform(*index_range, size=n)
    rms = np.exp(rng.uniform(np.log(rms_range_nm[0]), np.log(rms_range_nm[1]), size=n))
    c = rng.standard_normal((n, k.size)) * k[None, :] ** (index[:, None] / 2.0)
    c *= (rms / np.sqrt(np.sum(c ** 2, axis=1)))[:, None]   # orthonormal modes: RMS = norm
    return c.astype(np.float32), index, rms


def record(out_dir: str, n_frames: int, m2c_all: np.ndarray, frequencies: np.ndarray,
           n_modes: int, flux_photons: float, geometry: dict, seed: int = 0, worker: int = 0,
           workers: int = 1, chunk: int = 1000, settle: int = 2, camera: str = "camwfs",
           tweeter: str = "dm01", woofer: str = "dm00", progress: bool = True) -> dict:
    """Record this worker's share of ``n_frames`` samples; skip chunks already on disk.

    Worker ``w`` of ``W`` writes chunks w, w + W, w + 2W, ... of the whole
    set; a chunk's screens depend only on (seed, chunk index), so any number of
    workers apply the same screens (the photon noise is each bench's own).
    """
    os.makedirs(out_dir, exist_ok=True)
    n_chunks = -(-n_frames // chunk)
    mine = [i for i in range(n_chunks) if i % workers == worker]
    todo = [i for i in mine if not os.path.exists(_chunk_path(out_dir, i))]
    geometry_json = json.dumps(geometry, sort_keys=True)
    check_existing_chunks(out_dir, n_frames, n_modes, seed, chunk, geometry,
                          sorted(set(mine) - set(todo)))
    done = {"written": 0, "skipped": len(mine) - len(todo), "frames_clipped": 0}
    if not todo:
        return done
    poker = Poker(camera, tweeter, woofer, settle=settle, average=1)
    shape = poker.t_ch.shape
    bar = Progress(f"dataset w{worker}", sum(min(chunk, n_frames - i * chunk) for i in todo)) \
        if progress else None
    with poker:
        poker.clear()
        for i in todo:
            n = min(chunk, n_frames - i * chunk)
            chunk_seed = _chunk_seed(seed, i)
            rng = np.random.default_rng(chunk_seed)
            coeffs, index, rms = draw_screens(rng, frequencies, n)
            frames = np.empty((n,) + poker.cam.stream.shape, poker.cam.stream.dtype)
            clipped = np.zeros(n, np.int32)
            for j in range(n):
                frames[j] = poker.measure((coeffs[j] @ m2c_all).reshape(shape))
                clipped[j] = poker.clipped
                if bar:
                    bar.update()
            path = _chunk_path(out_dir, i)
            tmp = path + ".tmp.npz"
            try:
                np.savez(tmp, frames=frames, coeffs=coeffs[:, :n_modes],
                         flux=np.float64(flux_photons), seed=np.int64(chunk_seed),
                         geometry=np.array(geometry_json), psd_index=index.astype(np.float32),
                         rms_nm=rms.astype(np.float32),
                         rms_loop_modes_nm=np.sqrt(np.sum(coeffs[:, :n_modes] ** 2, axis=1)),
                         clipped=clipped)
                os.replace(tmp, path)
            except BaseException:       # interrupted or failed: no partial chunk stays
                if os.path.exists(tmp):
                    os.remove(tmp)
                raise
            done["written"] += 1
            done["frames_clipped"] += int(np.count_nonzero(clipped))
    return done


def _chunk_path(out_dir: str, i: int) -> str:
    return os.path.join(out_dir, f"chunk_{i:05d}.npz")


def _chunk_seed(seed: int, i: int) -> int:
    return int(np.random.SeedSequence([seed, i]).generate_state(1)[0])


def check_existing_chunks(out_dir: str, n_frames: int, n_modes: int, seed: int, chunk: int,
                          geometry: dict | None, indices=None) -> None:
    """ValueError naming the first chunk file in ``out_dir`` (of ``indices``, or all of
    the set's) that is not this set's: resuming must not count another set's as done.

    ``generate`` calls it with ``geometry=None`` before any bench starts (the seed,
    sizes and readability need no basis), and each worker again with its geometry.
    """
    n_chunks = -(-n_frames // chunk)
    if indices is None:
        indices = [i for i in range(n_chunks) if os.path.exists(_chunk_path(out_dir, i))]
    for i in indices:
        problem = chunk_mismatch(_chunk_path(out_dir, i), _chunk_seed(seed, i),
                                 min(chunk, n_frames - i * chunk), n_modes, geometry,
                                 index=i, seed=seed)
        if problem and problem.startswith("unreadable"):
            raise ValueError(f"{_chunk_path(out_dir, i)}: {problem}; a damaged chunk (a "
                             "copy or a disk that failed?): remove it and run the same "
                             "command again to record it again")
        if problem:
            raise ValueError(f"{_chunk_path(out_dir, i)}: {problem}; it is not a chunk of "
                             "this dataset (other --seed, --chunk, --modes or bench?): "
                             "record into another --out, or remove it to record it again")


def _seed_of_chunk(chunk_seed: int, index: int, tries: int = 10000) -> int | None:
    """The ``--seed`` whose chunk ``index`` has the screens' seed ``chunk_seed`` (the
    seeds 0 to ``tries`` - 1 are tried), or None."""
    for seed in range(tries):
        if _chunk_seed(seed, index) == chunk_seed:
            return seed
    return None


def chunk_mismatch(path: str, chunk_seed: int, n: int, n_modes: int,
                   geometry: dict | None, index: int | None = None,
                   seed: int | None = None) -> str | None:
    """Why the chunk file at ``path`` is not chunk (seed ``chunk_seed``, ``n`` frames,
    ``n_modes`` modes, ``geometry``; None: any) of a dataset being resumed, or None.
    Reads the small arrays and only the headers of the frames and coefficients."""
    import zipfile
    try:
        with zipfile.ZipFile(path) as z:
            def header(name):
                with z.open(name + ".npy") as f:
                    fmt = np.lib.format
                    read = (fmt.read_array_header_1_0 if fmt.read_magic(f) == (1, 0) else
                            fmt.read_array_header_2_0)
                    return read(f)[0]
            frames, coeffs = header("frames"), header("coeffs")
            with np.load(path, allow_pickle=False) as d:
                got_seed = int(d["seed"])
                got_geometry = json.loads(str(d["geometry"]))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        return f"unreadable ({type(exc).__name__}: {exc})"
    if got_seed != chunk_seed:
        was = None if index is None else _seed_of_chunk(got_seed, index)
        if was is not None and seed is not None:
            return f"its screens were drawn with --seed {was}, this command's is {seed}"
        return f"its screens' seed is {got_seed}, this set's is {chunk_seed}"
    if frames[0] != n or coeffs != (n, n_modes):
        return (f"it holds {frames[0]} frames of {coeffs[1] if len(coeffs) > 1 else '?'} "
                f"modes, this set's has {n} of {n_modes}")
    if geometry is not None:
        from models.metadata import basis_identity_mismatch, without_basis_identity
        want = json.loads(json.dumps(geometry))
        if without_basis_identity(got_geometry) != without_basis_identity(want):
            return "it was recorded with another geometry (camera, crops, flux or modes)"
        why = basis_identity_mismatch(got_geometry, want)
        if why:
            return f"it was recorded in other modes ({why})"
    return None


def run_worker(cfg: dict, out_dir: str, n_frames: int, n_modes: int, n_controlled: int,
               seed: int, worker: int, workers: int, chunk: int, stream_root: str,
               settle: int = 1) -> dict:
    """One worker: its own rtcd (camera and DMs only) in its own stream directory."""
    os.environ["MILK_SHM_DIR"] = os.path.join(stream_root, f"w{worker}")
    os.makedirs(os.environ["MILK_SHM_DIR"], exist_ok=True)

    from drivers.bench.modes import make_fourier_modes
    from .daemon import Daemon
    cfg = json.loads(json.dumps(cfg))
    cfg["instance"] = f"{cfg['instance']}-dataset{worker}"
    cfg["stream_dir"] = os.environ["MILK_SHM_DIR"]
    sim = dict(cfg["camera"].get("sim") or {})
    sim["seed"] = int(sim.get("seed", 0)) * 1000 + worker     # independent photon noise
    cfg["camera"]["sim"] = sim
    basis = make_fourier_modes(n_controlled)
    frequencies = np.hypot(*basis.frequencies.T)
    # SIGTERM (from generate() on its way out) unwinds through the finally below, which stops
    # this bench's processes; the default action would leave them running
    signal.signal(signal.SIGTERM, raise_terminated)
    # Ctrl-C reaches the whole process group: the parent alone takes it and stops the
    # workers with SIGTERM (each printed a KeyboardInterrupt traceback of its own)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()
    _watch_parent(parent)
    d = Daemon(cfg)
    d.install_signals = False
    t = threading.Thread(target=d.run, daemon=True)
    t.start()
    try:
        from drivers.bench.optics import photons_per_frame
        flux = photons_per_frame(sim.get("magnitude", 0.0), sim.get("nd", 2.0),
                                 cfg["camera"]["rate_hz"])
        geometry = dataset_geometry(cfg["camera"]["shape"], n_modes, n_controlled, basis.m2c)
        return record(out_dir, n_frames, basis.m2c.astype(np.float32), frequencies, n_modes,
                      flux, geometry, seed=seed, worker=worker, workers=workers, chunk=chunk,
                      settle=settle, camera=cfg["camera"]["stream"], tweeter=cfg["dms"]["tweeter"]["name"],
                      woofer=cfg["dms"]["woofer"]["name"])
    finally:
        d.stop()
        t.join(30)
        shutil.rmtree(os.environ["MILK_SHM_DIR"], ignore_errors=True)
        if os.getppid() != parent:          # nobody left to remove the common folder
            try:
                os.rmdir(stream_root)
            except OSError:
                pass                        # the other workers' folders are still there


def _watch_parent(parent: int, period_s: float = 0.2) -> None:
    """SIGTERM this process once ``parent`` is gone (``rtcd dataset`` killed outright)."""
    def watch():
        while os.getppid() == parent:
            time.sleep(period_s)
        os.kill(os.getpid(), signal.SIGTERM)
    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _worker_main(replies, worker: int, args: tuple) -> None:
    """A worker process: :func:`run_worker`, its result or its error sent back."""
    try:
        replies.put((worker, "ok", run_worker(*args)))
    except Terminated:
        raise
    except Exception as exc:  # noqa: BLE001 - reported by the parent, naming the worker
        replies.put((worker, "error", f"{type(exc).__name__}: {exc}"))
        raise SystemExit(1) from None


def _collect(procs: list, replies, poll_s: float = 0.5) -> dict:
    """Every worker's result; RuntimeError naming the first that failed or died."""
    import queue
    results = {}

    def take(timeout):
        w, kind, value = replies.get(timeout=timeout)
        if kind == "error":
            raise RuntimeError(f"dataset worker {w} failed: {value}; {RESUMES}")
        results[w] = value

    while len(results) < len(procs):
        try:
            take(poll_s)
            continue
        except queue.Empty:
            pass
        gone = [w for w, p in enumerate(procs) if w not in results and p.exitcode is not None]
        if gone:
            try:                          # its reply may still be in the pipe
                take(2.0)
            except queue.Empty:
                code = procs[gone[0]].exitcode
                how = f"was killed by signal {-code}" if code < 0 else f"exited with {code}"
                raise RuntimeError(f"dataset worker {gone[0]} {how} before finishing; "
                                   f"{RESUMES}") from None
    return results


def _remove_runtime_files(cfg: dict, worker: int) -> None:
    """The sockets and specs of a worker's bench daemon that died without cleaning up."""
    import glob
    from .paths import runtime_dir
    d = runtime_dir(cfg.get("runtime_dir"))
    for path in glob.glob(os.path.join(str(d), f"{cfg['instance']}-dataset{worker}.*")):
        try:
            os.remove(path)
        except OSError:
            pass


def dataset_geometry(frame_shape, n_modes: int, n_controlled: int, m2c: np.ndarray) -> dict:
    """The ``geometry`` every chunk carries: frame shape, the MagAO-X pupil layout and
    the Fourier basis (the fingerprint of its first ``n_modes`` rows of ``m2c``)."""
    return {"frame_shape": list(frame_shape), "pupil_separation_px": 60.0,
            "pupil_diameter_px": 56.0, "basis": "fourier", "n_modes": int(n_modes),
            "n_controlled_modes": int(n_controlled),
            "m2c_sha256": _sha(np.asarray(m2c)[:n_modes].astype(np.float32)),
            "m2c_fingerprint": _fingerprint(np.asarray(m2c)[:n_modes])}


def record_through_streams(out_dir: str, n_frames: int, n_modes: int = 1000,
                           n_controlled: int = 1600, seed: int = 0, chunk: int = 1000,
                           settle: int = HARDWARE_SETTLE, camera: str = "camwfs", tweeter: str = "dm01",
                           woofer: str = "dm00", progress: bool = True, dark: str | None = None,
                           dark_source: str | None = None, dark_sha256: str | None = None,
                           setup: dict | None = None) -> dict:
    """Record a dataset through the streams of a running rtcd (``rtcctl dataset``).

    The screens go on the tweeter's test channel 02 as in :func:`generate`; the frames
    are stored raw, as the camera gives them. The set is recorded against ``dark`` (a
    .npy file, camera counts; ``dark_source`` says where it came from, ``dark_sha256``
    the sha256 of the file the loop loaded, checked against the file now), which is
    copied into the set as ``dark.npy`` with its sha256 in ``dataset.json`` (``dark``:
    null without one). The flux stored with each chunk is the sum of a flat-command
    frame less the dark, in photons with ``setup["camera"]["photons_per_count"]``, in
    counts without (``flux_units``). ``setup`` is what the running rtcd reports as its
    ``setup`` (:meth:`rtc.daemon.Daemon._setup`: the camera's settings and the DMs'
    flats, recorded as they are; None: unknown, all null).

    A resume keeps the first run's record (its dark, settings, flats, flux and
    settle), refuses other camera settings, flats or flux units
    (:func:`check_resumed_setup`) or flux (:func:`check_resumed_flux`), and counts
    ``chunks`` and ``frames_clipped`` over all the set's chunks; ``runs`` lists what
    each run did. The result is the record plus this run's ``chunks_written``,
    ``chunks_skipped``, ``seconds`` and ``warnings`` (lines for the user). The test
    channels are cleared at the end, also on an error or SIGTERM.
    """
    problem = dataset_args_problem(n_frames, chunk, n_modes, n_controlled, settle)
    if problem:
        raise ValueError(problem)
    t0 = time.monotonic()
    n_chunks = -(-n_frames // chunk)
    there = []
    if os.path.isdir(out_dir):      # another set's chunks: refused before the basis is made
        check_existing_chunks(out_dir, n_frames, n_modes, seed, chunk, None)
        there = [i for i in range(n_chunks) if os.path.exists(_chunk_path(out_dir, i))]
    settings = dict(UNKNOWN_CAMERA, **((setup or {}).get("camera") or {}))
    flats = dict({"woofer": None, "tweeter": None}, **((setup or {}).get("flats") or {}))
    units = "photons" if settings["photons_per_count"] else "counts"
    before = _instrument_record(out_dir) if there else None
    to_record = len(there) < n_chunks
    if before is not None and to_record:
        check_resumed_setup(out_dir, before, settings, flats, units)
    given = None
    if dark is not None:
        given = _read_dark(dark, dark_source or dark)
        if dark_sha256 and given[1] != dark_sha256:
            raise ValueError(f"{dark_source or dark}: changed on disk since the loop "
                             f"loaded it (sha256 {dark_sha256[:12]}..., now "
                             f"{given[1][:12]}...): the loop subtracts the other; `rtcctl "
                             "restart reconstructor` to load this one, or give the dark meant "
                             "with --dark FILE")
    from drivers.bench.modes import make_fourier_modes      # imports HCIPy: seconds
    basis = make_fourier_modes(n_controlled)
    with Poker(camera, tweeter, woofer, settle=settle, average=4) as poker:
        poker.clear()
        flat_frame = poker.measure().copy()
        shape = poker.cam.stream.shape
    warnings = []
    set_dark, dark_record = _set_dark(out_dir, before, there, given, shape, warnings)
    if not dark_record and not there:
        warnings.append("no dark (the running rtcd's reconstructor.dark is not set, and no "
                        "--dark): dataset.json says dark null, and the flux includes the "
                        "camera's bias")
    signal = float(flat_frame.sum() - (0.0 if set_dark is None else
                                       set_dark.sum(dtype=np.float64)))
    if not signal > 0:
        raise ValueError(f"the flat-command frame holds {signal:.4g} counts above the dark: "
                         "no light (a shutter closed?), or a dark taken with the light on")
    if before is not None:        # the set's own units: those of its first chunks
        units = before["flux_units"]
    ppc = settings["photons_per_count"]
    # (photons without a conversion now: a finished set, nothing to record)
    flux = signal if units == "counts" else signal * ppc if ppc else None
    if units == "counts":
        warnings.append("the flux is in camera counts, not photons (camera.photons_per_count "
                        "is not set in the running rtcd's configuration): photon noise at "
                        "other magnitudes would be wrong by the camera's gain, and "
                        "models.train --magnitude-range, models.refit, models.fit_linear "
                        "--magnitude and models.evaluate refuse it on this set")
    check_resumed_flux(out_dir, n_frames, chunk, flux, units)
    first = before or {"settle": settle, "flux": flux, "flux_units": units,
                       "dark": dark_record, "camera": settings, "flats": flats, "runs": []}
    for key, now in (("settle", settle), ("flux", flux)):   # a set without its record
        if first.get(key) is None:
            first[key] = now
    record_json = {"frames": n_frames, "n_modes": n_modes, "n_controlled_modes": n_controlled,
                   "chunk": chunk, "seed": seed,
                   **{k: first[k] for k in ("settle", "flux", "flux_units", "dark", "camera",
                                            "flats")}}
    os.makedirs(out_dir, exist_ok=True)
    # written before the first chunk (its frames: those already there), so that a run
    # stopped midway leaves the set's record with its chunks
    _write_summary(out_dir, {**record_json, "frames": sum(_chunk_frames(n_frames, chunk, i)
                                                           for i in there),
                             **_chunk_totals(out_dir, n_chunks), "runs": first["runs"]})
    done = record(out_dir, n_frames, basis.m2c.astype(np.float32),
                  np.hypot(*basis.frequencies.T), n_modes, flux,
                  dataset_geometry(shape, n_modes, n_controlled, basis.m2c), seed=seed,
                  chunk=chunk, settle=settle, camera=camera, tweeter=tweeter, woofer=woofer,
                  progress=progress)
    seconds = round(time.monotonic() - t0, 1)
    run = {"settle": settle, "flux": flux, "chunks_written": done["written"],
           "chunks_skipped": done["skipped"], "frames_clipped": done["frames_clipped"],
           "seconds": seconds}
    summary = _write_summary(out_dir, {**record_json, **_chunk_totals(out_dir, n_chunks),
                                       "runs": first["runs"] + [run]})
    return {**summary, "chunks_written": done["written"], "chunks_skipped": done["skipped"],
            "seconds": seconds, "warnings": warnings}


UNKNOWN_CAMERA = {"driver": None, "frame_rate_hz": None, "em_gain": None, "binning": None,
                  "photons_per_count": None}
"""The camera settings a dataset records (``camera`` in ``dataset.json``), all unknown."""

DARK_FILE = "dark.npy"
"""The dark a set was recorded against, in the set's folder (``dark`` in dataset.json)."""


def _chunk_frames(n_frames: int, chunk: int, i: int) -> int:
    return min(chunk, n_frames - i * chunk)


def _chunk_totals(out_dir: str, n_chunks: int) -> dict:
    """``chunks`` (how many of the set's ``n_chunks`` are on disk) and ``frames_clipped``
    (their frames whose screen the tweeter clipped, from each chunk's ``clipped``)."""
    chunks = clipped = 0
    for i in range(n_chunks):
        path = _chunk_path(out_dir, i)
        if not os.path.exists(path):
            continue
        chunks += 1
        with np.load(path, allow_pickle=False) as z:
            if "clipped" in z.files:
                clipped += int(np.count_nonzero(z["clipped"]))
    return {"chunks": chunks, "frames_clipped": clipped}


def _instrument_record(out_dir: str) -> dict:
    """The record of the set in ``out_dir`` whose chunks are there (its dataset.json):
    its dark, camera settings, flats, flux units, settle, flux and runs. A set of a
    version before the record (or without dataset.json) was recorded raw against no
    known dark, its flux in counts."""
    try:
        with open(os.path.join(out_dir, "dataset.json")) as f:
            got = json.load(f)
    except (OSError, ValueError):
        got = None
    if not isinstance(got, dict) or "flux_units" not in got:
        got = {"settle": (got or {}).get("settle"), "flux": (got or {}).get("flux"),
               "flux_units": "counts", "dark": None, "camera": dict(UNKNOWN_CAMERA),
               "flats": {"woofer": None, "tweeter": None}, "runs": [], "older": True}
    got.setdefault("runs", [])
    return got


def check_resumed_setup(out_dir: str, before: dict, camera: dict, flats: dict,
                        units: str) -> None:
    """ValueError naming each camera setting (``camera.KEY A there, B now``; one
    unknown on either side is not compared), DM flat (sha256) or flux unit in which the
    set in ``out_dir`` (its record ``before``) was recorded otherwise than now: its
    frames and these would not be one set (an EM gain that changed alters counts and
    noise, another flat the static shape under every screen)."""
    differ = []
    for k, v in (before.get("camera") or {}).items():
        if v is not None and camera.get(k) is not None and camera[k] != v:
            differ.append(f"camera.{k} {v!r} there, {camera[k]!r} now")
    for which, was in (before.get("flats") or {}).items():
        now = flats.get(which)
        a, b = (was or {}).get("sha256"), (now or {}).get("sha256")
        if a and b and a != b:
            differ.append(f"dms.{which}.flat sha256 {a[:12]}... there, {b[:12]}... now")
    if before.get("flux_units") != units:
        differ.append(f"flux in {before.get('flux_units')} there, in {units} now "
                      "(camera.photons_per_count)")
    if differ:
        raise ValueError(f"{out_dir} was recorded with other settings ({'; '.join(differ)}): "
                         "its frames and these would not be one set; record into another "
                         "--out, or set the instrument back")


def _read_dark(path: str, source: str):
    """(dark frame, sha256 of its file) of a .npy dark; ValueError naming ``source``."""
    from models.metadata import load_npy_sha256
    try:
        dark, sha = load_npy_sha256(path)
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{source}: not a readable .npy dark frame ({exc})") from None
    if dark.ndim != 2 or dark.dtype.kind not in "biuf" or not np.all(np.isfinite(dark)):
        raise ValueError(f"{source}: a dark must be a 2-D frame of finite counts, got "
                         f"{dark.dtype} {list(dark.shape)}")
    return dark, sha, path, source


def _set_dark(out_dir: str, before, there: list, given, shape, warnings: list):
    """(the dark this set's flux is measured against or None, its ``dark`` record).

    A new set takes ``given`` (:func:`_read_dark`), copied into it as ``dark.npy``; a
    resumed one keeps its own (``before``'s), and a ``given`` other dark is told in
    ``warnings``."""
    if given is not None and tuple(given[0].shape) != tuple(shape):
        raise ValueError(f"{given[3]}: a dark of {list(given[0].shape)} pixels for the "
                         f"camera's {list(shape)} frames")
    if before is None:
        if given is None:
            return None, None
        os.makedirs(out_dir, exist_ok=True)
        shutil.copyfile(given[2], os.path.join(out_dir, DARK_FILE))
        return given[0], {"file": DARK_FILE, "sha256": given[1], "source": given[3]}
    record = before.get("dark")
    if not record:
        if given is not None:
            warnings.append(f"{out_dir} was recorded without a dark"
                            + (" (by a version before the record)" if before.get("older")
                               else "")
                            + f": it goes on without one, {given[3]} is not used")
        return None, None
    dark, sha, _, _ = _read_dark(os.path.join(out_dir, record["file"]),
                                 os.path.join(out_dir, record["file"]))
    if sha != record.get("sha256"):
        raise ValueError(f"{os.path.join(out_dir, record['file'])}: sha256 {sha[:12]}..., "
                         f"its dataset.json records {str(record.get('sha256'))[:12]}...: the "
                         "set's dark was replaced; put the one it was recorded against back")
    if given is not None and given[1] != sha:
        warnings.append(f"{out_dir} was recorded against its own dark ({record['file']}, "
                        f"{record.get('source')}), not {given[3]}: it keeps its own; the "
                        "frames are raw as before and the flux is measured against it")
    return dark, record


FLUX_TOLERANCE = 1.3
"""A resumed instrument set whose flux now differs from its chunks' by more than this
factor is refused (another ND filter, EM gain or frame rate: not one set)."""


def check_resumed_flux(out_dir: str, n_frames: int, chunk: int, flux: float,
                       units: str = "counts") -> None:
    """ValueError when chunks are still to be recorded into ``out_dir`` and the flux
    measured now is not the flux its existing chunks were recorded at (the instrument
    has no bench settings to compare, as :func:`check_bench_optics` does)."""
    n_chunks = -(-n_frames // chunk)
    there = [i for i in range(n_chunks) if os.path.exists(_chunk_path(out_dir, i))]
    if not there or len(there) == n_chunks:
        return
    with np.load(_chunk_path(out_dir, there[0]), allow_pickle=False) as z:
        before = float(np.median(z["flux"]))
    if not before / FLUX_TOLERANCE <= flux <= before * FLUX_TOLERANCE:
        raise ValueError(f"{out_dir} was recorded at a flux of {before:.4g} {units} a frame, "
                         f"the camera sees {flux:.4g} now (another ND filter, EM gain or "
                         "frame rate?): its frames and these would not be one set; record "
                         "into another --out, or set the instrument back")


def _fingerprint(m: np.ndarray) -> list:
    from models.metadata import basis_fingerprint
    return basis_fingerprint(m)


def _sha(m: np.ndarray) -> str:
    from models.metadata import matrix_sha256
    return matrix_sha256(m)


def generate(cfg: dict, out_dir: str, n_frames: int, n_modes: int = 1000,
             n_controlled: int = 1600, seed: int = 0, workers: int = 1,
             chunk: int = 1000, settle: int = 1) -> dict:
    """Record a dataset on the simulated bench with ``workers`` benches in parallel."""
    import multiprocessing as mp
    import tempfile
    t0 = time.monotonic()
    bench = bench_optics(cfg)

    def summary(written: int, skipped: int) -> dict:
        return _write_summary(out_dir, {
            "frames": n_frames, "n_modes": n_modes, "n_controlled_modes": n_controlled,
            "workers": workers, "chunk": chunk, "seed": seed, "settle": settle,
            "bench": bench, "chunks_written": written, "chunks_skipped": skipped,
            "seconds": round(time.monotonic() - t0, 1), **bench_record(cfg)})
    if os.path.isdir(out_dir):      # refuse another set's chunks before a bench starts
        check_bench_optics(out_dir, bench)
        check_existing_chunks(out_dir, n_frames, n_modes, seed, chunk, None)
        n_chunks = -(-n_frames // chunk)
        if all(os.path.exists(_chunk_path(out_dir, i)) for i in range(n_chunks)):
            # a finished set: its geometry checked here, and no bench started for nothing
            from drivers.bench.modes import make_fourier_modes
            geometry = dataset_geometry(cfg["camera"]["shape"], n_modes, n_controlled,
                                        make_fourier_modes(n_controlled).m2c)
            check_existing_chunks(out_dir, n_frames, n_modes, seed, chunk, geometry)
            return summary(0, n_chunks)
    root = tempfile.mkdtemp(prefix="rtcd-dataset-",
                            dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
    ctx = mp.get_context("spawn")
    replies = ctx.Queue()
    procs = [ctx.Process(target=_worker_main, name=f"rtcd-dataset-w{w}",
                         args=(replies, w, (cfg, out_dir, n_frames, n_modes, n_controlled, seed,
                                            w, workers, chunk, root, settle)))
             for w in range(workers)]
    finished = False
    try:
        with terminate_raises():
            for p in procs:
                p.start()
            results = _collect(procs, replies)
            finished = True
    finally:
        for p in procs:                   # SIGTERM: each worker stops its own bench
            if finished:
                p.join(30)                # done: a SIGTERM in its interpreter's exit
            if p.is_alive():              # printed "Exception ignored in atexit callback"
                p.terminate()
        for w, p in enumerate(procs):
            p.join(60)
            if p.is_alive():
                p.kill()
                p.join(5)
            if p.exitcode is not None and p.exitcode < 0 and p.exitcode != -signal.SIGTERM:
                _remove_runtime_files(cfg, w)     # killed outright: its daemon could not
        shutil.rmtree(root, ignore_errors=True)
    results = [results[w] for w in range(workers)]
    return summary(sum(r["written"] for r in results), sum(r["skipped"] for r in results))


OPTICS_KEYS = ("pupil_pixels", "wavelength_wfs", "wfs_bandwidth", "wfs_wavelengths", "q",
               "field_stop", "pyramid_edge_rounding", "magnitude", "nd", "photon_noise",
               "emccd_gain", "read_noise_e", "static_aberration_nm_rms", "wfs_dtype")
"""The simulated bench's settings that shape its WFS frames (``BenchConfig`` fields),
recorded as ``bench`` in a dataset's ``dataset.json``."""


def bench_record(cfg: dict) -> dict:
    """What a simulated bench's set records besides its optics, as ``rtcctl dataset``
    does on the instrument: its frames are photo-electrons without bias (``dark``
    null, ``flux_units`` photons: the chunks' flux is the bench's photons a frame), the
    camera's settings and each DM's flat (the sha256 of ``dms.<dm>.flat``, or null)."""
    from models.metadata import file_sha256
    flats = {which: {"dm": cfg["dms"][which]["name"], "path": cfg["dms"][which]["flat"],
                     "sha256": file_sha256(cfg["dms"][which]["flat"])}
             if (cfg.get("dms") or {}).get(which, {}).get("flat") else None
             for which in ("woofer", "tweeter")}
    camera = dict(UNKNOWN_CAMERA, driver="sim", photons_per_count=1.0,
                  frame_rate_hz=cfg["camera"].get("rate_hz"))
    return {"flux_units": "photons", "dark": None, "camera": camera, "flats": flats}


def bench_optics(cfg: dict) -> dict:
    """The :data:`OPTICS_KEYS` of the simulated bench that ``cfg`` (with --simulate) runs."""
    from drivers.simcam import bench_config_from
    cam = cfg["camera"]
    bc = bench_config_from(cam.get("sim"), cam.get("rate_hz", 2000.0), cam.get("dtype", "uint16"))
    return {k: getattr(bc, k) for k in OPTICS_KEYS}


def check_bench_optics(out_dir: str, bench: dict) -> None:
    """ValueError naming each setting in which the bench that recorded ``out_dir``
    (its ``dataset.json``) differs from ``bench``: resuming there would mix the frames
    of two optics in one set. A folder without that record (none yet, or a set from
    before it was kept) is not checked."""
    try:
        with open(os.path.join(out_dir, "dataset.json")) as f:
            before = json.load(f).get("bench")
    except (OSError, ValueError, AttributeError):
        return
    if not isinstance(before, dict):
        return
    differ = optics_differences(before, bench, [k for k in OPTICS_KEYS if k in before])
    if differ:
        raise ValueError(f"{out_dir} was recorded by another bench ({'; '.join(differ)}): "
                         "its frames and these would not be one set; record into another "
                         "--out, or run with the settings it was recorded with")


def optics_differences(before: dict, now: dict, keys=None) -> list:
    """``"camera.sim.K A there, B now"`` for each of ``keys`` (default: every key of
    either, sorted) in which two recorded benches' optics differ."""
    keys = sorted(set(before) | set(now)) if keys is None else keys
    return [f"camera.sim.{k} {before.get(k)!r} there, {now.get(k)!r} now" for k in keys
            if before.get(k) != now.get(k)]


def _write_summary(out_dir: str, summary: dict) -> dict:
    with open(os.path.join(out_dir, "dataset.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary
