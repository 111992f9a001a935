"""rtcctl: steer a running rtcd, and inspect streams.

Exit codes: 0 success, 1 transport error (no daemon, no reply), 2 usage
error, 3 the daemon refused the command or it failed. ``--json`` prints the
daemon's result as JSON.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

from . import Parser, streams_cmd

HARDWARE_SETTLE = 3
"""rtc.calibrate.HARDWARE_SETTLE (not imported: it pulls in the models for every command)."""

NICE = 10
"""rtcctl runs this much nicer than the loop's processes (see :func:`main`)."""


def _instance_default(runtime_dir: str | None) -> str:
    if os.environ.get("RTCD_INSTANCE"):
        return os.environ["RTCD_INSTANCE"]
    from ..paths import runtime_dir as resolve
    socks = glob.glob(os.path.join(str(resolve(runtime_dir)), "*.ctl"))
    if len(socks) == 1:
        return os.path.basename(socks[0])[:-4]
    return "rtcd"


MAX_FRAME = 2 ** 63 - 1
"""The largest camera frame number (cnt0 is a uint64 that rtcd keeps below 2^63)."""


def load_gains(path: str):
    """Per-mode gains from a .npy file: a 1-D array of real numbers.

    Raises ValueError naming what is wrong with the file (the values' range
    and count are the controller's to check)."""
    if os.path.isdir(path):
        raise ValueError("is a directory, not a .npy file")
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except OSError as exc:
        raise ValueError(exc.strerror or str(exc)) from None
    if magic != b"\x93NUMPY":
        what = "empty" if not magic else "not a .npy file (no numpy header)"
        raise ValueError(f"{what}: expected a .npy file of one gain per mode "
                         "(numpy.save), or use --blocks")
    import numpy as np
    try:
        g = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        why = "it holds Python objects, not numbers" if "pickled" in str(exc) else str(exc)
        raise ValueError(f"cannot be read as a .npy array: {why}") from None
    if not (np.issubdtype(g.dtype, np.integer) or np.issubdtype(g.dtype, np.floating)):
        raise ValueError(f"holds {g.dtype} values; gains must be real numbers")
    if g.ndim != 1:
        raise ValueError(f"holds an array of shape {g.shape}; gains must be 1-D, one per mode")
    return g.astype(np.float64)


def parse_blocks(spec: str, n_modes: int):
    """Per-block modal gains: ``"0:100=1.0,100:500=0.8,500:=0.5"`` -> (n_modes,) gains.

    Modes not covered keep gain 1. Raises ValueError naming the bad block.
    """
    import numpy as np
    g = np.ones(n_modes)
    for part in spec.split(","):
        part = part.strip()
        try:
            rng, val = part.split("=")
            lo, hi = rng.split(":")
            lo = int(lo) if lo else 0
            hi = int(hi) if hi else n_modes
            val = float(val)
        except ValueError:
            raise ValueError(f"block {part!r}: expected START:END=GAIN") from None
        if lo >= hi:
            raise ValueError(f"block {part!r}: START must be below END")
        if not 0 <= lo < hi <= n_modes:
            raise ValueError(f"block {part!r}: modes {lo}..{hi} outside 0..{n_modes}")
        g[lo:hi] = val
    return g


def _setup_line(setup: dict) -> str:
    """One line of the daemon's ``setup``: the dark the loop subtracts, the camera's
    settings as its driver reports them and each DM's flat (unknown ones left out)."""
    dark = setup.get("dark") or {}
    cam = setup.get("camera") or {}
    parts = [f"dark {dark.get('path') or 'none'}"]
    for key, words in (("frame_rate_hz", "{} frames/s"), ("em_gain", "EM gain {}"),
                       ("binning", "binning {}"), ("photons_per_count", "{} photons/count")):
        if cam.get(key) is not None:
            parts.append(words.format(cam[key]))
    if cam.get("photons_per_count") is None and cam.get("driver") not in (None, "sim"):
        parts.append("photons/count not set (camera.photons_per_count)")
    flats = setup.get("flats") or {}
    parts.append("flats " + ", ".join(f"{which} {(f or {}).get('path') or 'none'}"
                                      for which, f in flats.items()))
    return "setup: " + "  ".join(parts)


def _print_status(st: dict) -> None:
    print(f"rtcd {st['instance']}  config {st['config']}"
          + ("  (simulated)" if st.get("simulated") else ""))
    rate = st.get("frame_rate_hz")
    ctl = st.get("processes", {}).get("controller")
    loop = (f"loop {st['loop']}  gain {st['gain']}  leak {st['leak']}  tt-gain {st['tt_gain']}"
            f"  tt-leak {ctl.get('tt_leak')}" if ctl is not None else "no controller (no loop)")
    print(f"{loop}  frame rate {rate:.1f} Hz" if rate else loop)
    lo, hi = (ctl or {}).get("modal_gains_min"), (ctl or {}).get("modal_gains_max")
    if lo is not None and hi is not None and not lo == hi == 1.0:
        print(f"modal gains mean {ctl['modal_gains_mean']:.4g}  min {lo:.4g}  max {hi:.4g}"
              f"  ({ctl.get('n_modes')} modes)")
    if st.get("reconstructor") is None:      # not reported: starting, crashed, restarting
        state = (st.get("processes", {}).get("reconstructor") or {}).get("state")
        print(f"reconstructor: no model reported (process {state or 'absent'})")
    else:
        print(f"reconstructor {st['reconstructor']}")
    setup = st.get("setup")
    if isinstance(setup, dict):     # what a dataset recorded through this rtcd records
        print(_setup_line(setup))
    age = st.get("seconds_since_frame")
    external = str(st.get("reconstructor", "")).startswith("external")
    if external and age is None:
        print("NO FRAME FROM THE EXTERNAL RECONSTRUCTOR yet")
    elif age is not None and age > 1.0:
        print(f"NO FRAME FROM THE EXTERNAL RECONSTRUCTOR for {age:.1f} s" if external else
              f"NO CAMERA FRAME for {age:.1f} s")
    sched = (st["processes"].get("controller") or {}).get("loop_scheduled")
    if sched:
        print(f"loop {sched['state']} scheduled at frame {sched['at_frame']}")
    total = st.get("dropped_total")
    if isinstance(total, dict) and total != st["dropped"]:
        print(f"dropped {st['dropped']}  since rtcd started {total}")
    else:
        print(f"dropped {st['dropped']}")
    print(f"{'process':<14} {'state':<9} {'pid':>7} {'frames':>9} {'restarts':>8}  notes")
    for name, p in st["processes"].items():
        notes = []
        for key in ("compute_us", "latency_us"):
            if isinstance(p.get(key), dict) and p[key].get("n"):
                notes.append(f"{key} p50 {p[key]['p50']:.0f} p99 {p[key]['p99']:.0f}")
        driver = p.get("driver")
        strehl = driver.get("strehl") if isinstance(driver, dict) else None
        if isinstance(strehl, dict) and strehl.get("measured") is not None:
            notes.append(f"Strehl {strehl['measured']:.3f} at 875 nm (exact "
                         f"{strehl['exact']:.3f}; mean of {strehl['frames']} frames)")
        if p.get("tripped"):
            notes.append("SATURATION TRIP")
        for key in ("bad_inputs", "bad_frames", "duplicate_frames"):
            if p.get(key):
                notes.append(f"{key} {p[key]}")
        if p.get("input_problem"):
            notes.append(f"input: {p['input_problem']}")
        if p.get("error"):
            notes.append(f"error: {p['error']}")
        if p.get("exit_code") not in (None, 0):
            notes.append(f"exit code {p['exit_code']}")
        print(f"{name:<14} {p['state']:<9} {p.get('pid') or '-':>7} {p.get('frames', 0):>9} "
              f"{p['restarts']:>8}  {'; '.join(notes)}")


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0 < v < 1e6:
        raise argparse.ArgumentTypeError(f"{text!r}: expected seconds, a number > 0")
    return v


VALUE_COMMANDS = ("gain", "leak", "tt-gain", "tt-leak")


def _negative_values_as_positionals(argv: list[str]) -> list[str]:
    """Let ``rtcctl gain -inf`` / ``-1e-3`` reach the command's value check.

    argparse takes a word starting with '-' for an option unless it looks like
    ``-1`` or ``-.5``, so ``-inf`` and ``-1e-3`` ended in "the following
    arguments are required: value". The value after a VALUE_COMMANDS command
    that reads as a number is moved behind ``--``; the options given after it
    stay options.
    """
    for i, word in enumerate(argv):
        if word in VALUE_COMMANDS:
            break
    else:
        return argv
    head, tail = argv[:i + 1], argv[i + 1:]
    numbers = [w for w in tail if w.startswith("-") and _reads_as_number(w)]
    if not numbers or "--" in tail:
        return argv
    return head + [w for w in tail if w not in numbers] + ["--"] + numbers


def _reads_as_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="rtcctl", description="steer a running rtcd")
    ap.add_argument("--instance", help="rtcd instance (default $RTCD_INSTANCE, or the only "
                                       "one running)")
    ap.add_argument("--endpoint", help="request endpoint (default the instance's ipc socket)")
    ap.add_argument("--runtime-dir", help="runtime directory of the sockets")
    ap.add_argument("--timeout", type=_seconds, default=10.0, help="reply timeout, s")
    ap.add_argument("--json", action="store_true", help="print results as JSON")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)
    sub.add_parser("status", help="state of every process, loop, gains, model")
    p = sub.add_parser("loop", help="close or open the loop")
    p.add_argument("state", choices=("close", "open"))
    p.add_argument("--at-frame", type=int, metavar="K",
                   help="do it on camera frame K (its command is the first closed-loop one): "
                        "a change at an exact frame, for reproducible experiments")
    sub.add_parser("zero", help="set the loop commands to zero")
    for name, text in zip(VALUE_COMMANDS, ("loop gain", "loop leak", "tip-tilt loop gain",
                                           "tip-tilt leak")):
        p = sub.add_parser(name, help=f"set the {text}")
        p.add_argument("value", type=float)
    p = sub.add_parser("modal-gains", help="per-mode gains from a .npy file or blocks")
    p.add_argument("file", nargs="?", help=".npy file of n_modes gains")
    p.add_argument("--blocks", help="START:END=GAIN,... (others 1)")
    p.add_argument("--n-modes", type=int, help="number of modes for --blocks (default: from "
                                               "status)")
    p = sub.add_parser("swap-reconstructor", help="load a new reconstructor (.npz or .onnx)")
    p.add_argument("file")
    p.add_argument("--load-timeout", type=_seconds, default=60.0,
                   help="how long loading, checking and warming the model may take, s "
                        "(default 60); past it the swap is refused and the loop keeps its "
                        "model")
    p = sub.add_parser("record", help="record telemetry of streams to FITS")
    p.add_argument("frames", type=int)
    p.add_argument("--out", required=True, help="FITS file (new, unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--streams", help="comma-separated stream names (default camera, modes "
                                     "and, while the loop is closed, the tweeter loop channel)")
    p = sub.add_parser("restart", help="restart one process")
    p.add_argument("name")
    sub.add_parser("reset-stats", help="clear the timing statistics")
    sub.add_parser("stop", help="stop rtcd")
    p = sub.add_parser("calibrate", help="reference, modes, interaction matrix, linear model "
                                         "(pokes the DM test channel 02)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--modes", type=int, default=1000)
    p.add_argument("--amplitude-nm", type=float, default=20.0, help="push-pull amplitude, nm RMS")
    p.add_argument("--settle", type=int, default=HARDWARE_SETTLE,
                   help="frames skipped after each poke: 1 + the camera's delay in frames, "
                        f"rounded up (default {HARDWARE_SETTLE}, the OCAM2K's 1-2)")
    p.add_argument("--average", type=int, default=5, help="frames averaged per poke")
    p.add_argument("--validation", type=int, default=200,
                   help="held-out random screens for choosing rho")
    p.add_argument("--camera", default="camwfs")
    p.add_argument("--tweeter", default="dm01")
    p.add_argument("--woofer", default="dm00")
    p.set_defaults(func=cmd_calibrate, local=True)
    p = sub.add_parser("dataset", help="record random power-law screens and their frames for "
                                       "training (pokes the DM test channel 02)")
    p.add_argument("--out", required=True, help="output folder (chunks; resumes)")
    p.add_argument("--frames", type=int, required=True)
    p.add_argument("--chunk", type=int, default=1000, help="frames per chunk file")
    p.add_argument("--modes", type=int, default=1000, help="modes stored (the loop's)")
    p.add_argument("--controlled-modes", type=int, default=1600,
                   help="Fourier modes the screens are drawn in")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--settle", type=int, default=HARDWARE_SETTLE,
                   help="frames skipped after each screen: 1 + the camera's delay in frames, "
                        f"rounded up (default {HARDWARE_SETTLE}, the OCAM2K's 1-2)")
    p.add_argument("--dark", metavar="FILE",
                   help="dark frame (.npy, camera counts) the set is recorded against "
                        "(default the running rtcd's reconstructor.dark): copied into the "
                        "set, the frames stay raw")
    p.add_argument("--camera", default="camwfs")
    p.add_argument("--tweeter", default="dm01")
    p.add_argument("--woofer", default="dm00")
    p.set_defaults(func=cmd_dataset, local=True)
    streams_cmd.add_parsers(sub)
    for p in sub.choices.values():   # --json also after the command
        p.add_argument("--json", action="store_true", default=argparse.SUPPRESS,
                       help="print results as JSON")
    return ap


def _daemon_status(args) -> dict | None:
    """The running rtcd's status, or None when none answers (the streams may be a
    foreign program's)."""
    from ..client import Client
    try:
        return Client(args.endpoint, instance=args.instance or _instance_default(args.runtime_dir),
                      runtime_dir=args.runtime_dir, timeout_s=2).call("status")
    except Exception:  # noqa: BLE001 - no daemon (TransportError) or no answer
        return None


def _job_refusal(args, job: str, st: dict | None = None) -> str | None:
    """Why the running rtcd must not be poked by a ``job`` ('calibrate' or 'dataset') now,
    or None: its loop is closed or scheduled to close (the loop would fight the pokes;
    a close scheduled before the job took the test channel went ahead), or it runs the simulated
    bench with turbulence on (every poke would be measured through it; ``rtcd calibrate``
    and ``rtcd dataset`` turn it off). None as well when no rtcd answers: the streams may
    be a foreign program's, and nothing here can tell. ``st``: its status, asked for
    when not given."""
    st = _daemon_status(args) if st is None else st
    if st is None:
        return None
    if st.get("loop") == "closed":
        return "open the loop first (rtcctl loop open)"
    scheduled = ((st.get("processes") or {}).get("controller") or {}).get("loop_scheduled")
    if isinstance(scheduled, dict) and scheduled.get("state") == "close":
        # made before this job held the test channel: it would close the loop on its pokes
        return (f"the loop is scheduled to close at frame {scheduled.get('at_frame')}, which "
                "would fight the pokes: cancel it first (rtcctl loop open)")
    driver = ((st.get("processes") or {}).get("camera") or {}).get("driver")
    if not isinstance(driver, dict) or driver.get("driver") != "sim":
        return None
    turbulence = driver.get("turbulence")
    if turbulence not in (None, "none"):
        wrong = "the interaction matrix" if job == "calibrate" else "the frames"
        return (f"the simulated bench's turbulence is on ({turbulence}): every poke would be "
                f"measured through it and {wrong} would be wrong; start rtcd with --set "
                f"camera.sim.turbulence_mode=none, or run rtcd {job} --simulate (which turns "
                f"it off) instead")
    return None


def cmd_dataset(args) -> int:
    """Record training data through the streams; refused while a running loop is closed
    or its simulated bench has turbulence on."""
    from ..dataset import RESUMES, dataset_args_problem, record_through_streams
    from ..interrupt import Terminated, terminate_raises
    problem = dataset_args_problem(args.frames, args.chunk, args.modes, args.controlled_modes,
                                   args.settle)
    if problem:      # before the basis is built (seconds) and before any stream is touched
        print(f"rtcctl: dataset: {problem}", file=sys.stderr)
        return 2
    st = _daemon_status(args)
    refusal = _job_refusal(args, "dataset", st or {})
    if refusal:
        print(f"rtcctl: dataset: {refusal}", file=sys.stderr)
        return 3
    # what the set is recorded against: the loop's dark (or --dark), the camera's
    # settings and the DMs' flats, as the running rtcd reports them (unknown without one)
    setup = (st or {}).get("setup") or {}
    loop_dark = setup.get("dark") or {}
    if args.dark:
        dark, source, sha = os.path.abspath(args.dark), f"--dark {args.dark}", None
    elif loop_dark.get("path"):
        dark, source, sha = loop_dark["path"], f"reconstructor.dark {loop_dark['path']}", \
            loop_dark.get("sha256")
    else:
        dark = source = sha = None
    try:
        with terminate_raises():
            res = record_through_streams(args.out, args.frames, args.modes,
                                         args.controlled_modes, args.seed, args.chunk,
                                         args.settle, args.camera, args.tweeter, args.woofer,
                                         dark=dark, dark_source=source, dark_sha256=sha,
                                         setup=setup)
    except (Terminated, KeyboardInterrupt) as exc:
        how = "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C"
        print(f"rtcctl: dataset: stopped by {how} in {args.out}; {RESUMES}", file=sys.stderr)
        return int(exc.code) if isinstance(exc, Terminated) else 130
    except (TimeoutError, OSError, ValueError) as exc:
        print(f"rtcctl: dataset failed: {exc}"
              + (f"; {RESUMES}" if os.path.isdir(args.out) else ""), file=sys.stderr)
        return 3
    print(json.dumps(res) if args.json else
          f"recorded {res['chunks_written']} chunks ({res['chunks_skipped']} already there) in "
          f"{res['seconds']} s into {args.out}")
    for line in res.get("warnings") or ():
        print(f"rtcctl: dataset: warning: {line}", file=sys.stderr)
    if res.get("frames_clipped"):
        print(f"rtcctl: dataset: warning: {res['frames_clipped']} of the set's frames' screens "
              "were clipped by the tweeter's stroke (each chunk's 'clipped' counts the "
              "actuators): their coefficients are not the shape the mirror took",
              file=sys.stderr)
    return 0


def _calibrate_args_problem(args) -> str | None:
    """Impossible calibrate arguments, refused before any poke (some ran the whole
    calibration first, or poked NaN)."""
    import math
    if args.modes < 1 or args.average < 1 or args.validation < 1:
        return (f"need --modes >= 1, --average >= 1 and --validation >= 1 (got {args.modes}, "
                f"{args.average}, {args.validation})")
    if not (math.isfinite(args.amplitude_nm) and args.amplitude_nm > 0):
        return f"--amplitude-nm must be a finite number > 0, got {args.amplitude_nm}"
    if args.settle < 0:
        return f"--settle must be >= 0, got {args.settle}"
    if args.woofer == args.tweeter:
        return f"--woofer and --tweeter are both {args.tweeter!r}"
    return None


def cmd_calibrate(args) -> int:
    """Calibrate through the streams; refused while a running loop is closed or its
    simulated bench has turbulence on."""
    from ..calibrate import calibrate
    refusal = _job_refusal(args, "calibrate")
    if refusal:
        print(f"rtcctl: calibrate: {refusal}", file=sys.stderr)
        return 3
    from ..interrupt import Terminated, terminate_raises
    problem = _calibrate_args_problem(args)
    if problem:
        print(f"rtcctl: calibrate: {problem}", file=sys.stderr)
        return 2
    try:
        with terminate_raises():   # the test channel is left flat however it ends
            res = calibrate(args.out, n_modes=args.modes, amplitude_nm=args.amplitude_nm,
                            settle=args.settle, average=args.average,
                            validation=args.validation, camera=args.camera,
                            tweeter=args.tweeter, woofer=args.woofer)
    except (Terminated, KeyboardInterrupt) as exc:
        how = "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C"
        print(f"rtcctl: calibrate: stopped by {how}; the test channels are flat, "
              f"{args.out} is incomplete", file=sys.stderr)
        return int(exc.code) if isinstance(exc, Terminated) else 130
    except (TimeoutError, OSError, ValueError) as exc:
        print(f"rtcctl: calibrate failed: {exc}", file=sys.stderr)
        return 3
    print(json.dumps(res) if args.json else
          f"calibrated {res['n_modes']} modes in {res['seconds']} s: rho {res['rho']:.3g}, "
          f"validation residual {res['validation_rms_nm']:.2f} nm RMS for "
          f"{res['validation_input_rms_nm']} nm in; files in {args.out}")
    return 0


def _record(client, args):
    """Run ``record``; if this command is interrupted (Ctrl-C, SIGTERM) or gives up
    waiting, cancel the recording in the daemon, which would otherwise go on
    holding its frames in memory."""
    import uuid

    from ..client import TransportError
    from ..interrupt import Terminated, terminate_raises
    names = args.streams.split(",") if args.streams else None
    token = uuid.uuid4().hex
    wait = max(args.timeout, 30.0 + args.frames / 100)
    try:
        with terminate_raises():
            return client.call("record", timeout_s=wait, frames=args.frames,
                               out=os.path.abspath(args.out), streams=names, token=token,
                               wait_s=wait, overwrite=args.overwrite)
    except (KeyboardInterrupt, Terminated, TransportError) as exc:
        try:
            client.call("record_cancel", timeout_s=2.0, token=token)
        except Exception:  # noqa: BLE001 - the daemon cancels it at its timeout anyway
            pass
        if isinstance(exc, TransportError):
            raise
        print("rtcctl: record interrupted: the recording was cancelled, nothing written",
              file=sys.stderr)
        raise SystemExit(143 if isinstance(exc, Terminated) else 130) from None


def main(argv=None) -> int:
    import signal
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)   # `rtcctl status | head`: quiet exit
    # A command costs this process a few hundred ms of CPU (Python's start, imports):
    # on a machine without a core per loop process, the loop's processes go first
    # (at 500 Hz on 2 cores an `rtcctl gain` otherwise cost 10-30 frames; the
    # README's "Live commands").
    try:
        os.nice(NICE)
    except OSError:
        pass
    ap = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = ap.parse_args(_negative_values_as_positionals(argv))
    if getattr(args, "local", False):
        return args.func(args)
    from ..client import Client, TransportError
    from ..paths import RuntimeDirError
    from ..protocol import CommandError
    try:
        instance = args.instance or _instance_default(args.runtime_dir)
        client = Client(args.endpoint, instance=instance, runtime_dir=args.runtime_dir,
                        timeout_s=args.timeout)
    except RuntimeDirError as exc:
        print(f"rtcctl: {exc}", file=sys.stderr)
        return 1
    cmd = args.command
    try:
        if cmd == "status":
            res = client.call("status")
        elif cmd == "loop":
            if args.at_frame is not None and not 1 <= args.at_frame <= MAX_FRAME:
                ap.error(f"--at-frame {args.at_frame}: expected a camera frame in "
                         f"1..{MAX_FRAME}")
            extra = {} if args.at_frame is None else {"at_frame": args.at_frame}
            res = client.call("loop", state=args.state, **extra)
        elif cmd in ("gain", "leak", "tt-gain", "tt-leak"):
            res = client.call(cmd.replace("-", "_"), value=args.value)
            if cmd in ("gain", "tt-gain") and args.value > 1.0:
                print(f"rtcctl: warning: {cmd} {args.value:g} is above 1: an integrator "
                      "with the usual two frames of delay is unstable there (applied; "
                      f"`rtcctl {cmd} VALUE` to set another)", file=sys.stderr)
        elif cmd == "zero":
            res = client.call("zero")
        elif cmd == "modal-gains":
            if bool(args.file) == bool(args.blocks):
                if not args.file:
                    why = "needs a FILE or --blocks (one of the two)"
                elif "=" in args.file and ":" in args.file:   # a second block, space-separated
                    why = (f"takes a FILE or --blocks, not both: {args.file!r} looks like a "
                           f"block; join blocks with commas (--blocks "
                           f"{args.blocks},{args.file})")
                else:
                    why = f"takes a FILE or --blocks, not both (got {args.file!r} and --blocks)"
                print(f"rtcctl: modal-gains {why}", file=sys.stderr)
                return 2
            if args.file:
                try:
                    gains = load_gains(args.file)
                except ValueError as exc:
                    print(f"rtcctl: modal-gains {args.file}: {exc}", file=sys.stderr)
                    return 2
            else:
                n = args.n_modes
                if n is None:
                    st = client.call("status")
                    procs = st["processes"]   # the controller's: also with an external one
                    n = (procs.get("controller", {}).get("n_modes")
                         or procs.get("reconstructor", {}).get("n_modes"))
                if n is None:
                    print("rtcctl: --blocks: the running rtcd reports no number of modes "
                          "(no controller running?); give --n-modes", file=sys.stderr)
                    return 2
                try:
                    gains = parse_blocks(args.blocks, int(n))
                except (TypeError, ValueError) as exc:
                    print(f"rtcctl: --blocks: {exc}", file=sys.stderr)
                    return 2
            res = client.call("modal_gains", gains=[float(v) for v in gains.ravel()])
        elif cmd == "swap-reconstructor":
            if not args.file.strip():
                ap.error("swap-reconstructor needs a model file (.npz or .onnx)")
            res = client.call("swap", timeout_s=max(args.timeout, args.load_timeout + 30.0),
                              path=os.path.abspath(args.file), load_timeout_s=args.load_timeout)
        elif cmd == "record":
            if not args.out.strip():
                ap.error("record --out needs a FITS file name")
            if not 1 <= args.frames <= 10 ** 9:
                ap.error(f"record: frames must be 1..1000000000, got {args.frames}")
            res = _record(client, args)
        elif cmd == "restart":
            # answered once the new process is ready: up to 5 s to stop the old one, then
            # supervision.restart_ready_wait_s (20 s by default) for the new one
            res = client.call("restart", timeout_s=max(args.timeout, 40.0), name=args.name)
        elif cmd == "reset-stats":
            res = client.call("reset_stats")
        elif cmd == "stop":
            res = client.call("stop")
        else:  # pragma: no cover - argparse prevents it
            ap.error(f"unknown command {cmd}")
    except TransportError as exc:
        print(f"rtcctl: {exc}", file=sys.stderr)
        return 1
    except CommandError as exc:
        print(f"rtcctl: {cmd} refused ({exc.code}): {exc}", file=sys.stderr)
        return 3
    if isinstance(res, dict) and res.get("warning") and not args.json:
        res = dict(res)
        print(f"rtcctl: warning: {res.pop('warning')}", file=sys.stderr)
    if args.json:
        print(json.dumps(res))
    elif cmd == "status":
        _print_status(res)
    elif cmd == "restart" and res.get("ready") is False:
        print(f"restarted={res['restarted']} pid={res['pid']}: not ready after "
              f"{res['ready_s']:g} s; it goes on starting (rtcctl status)")
    else:
        print(" ".join(f"{k}={v}" for k, v in (res or {}).items()) or "ok")
    if cmd == "record":
        lost = {n: s.get("missed") for n, s in ((res or {}).get("streams") or {}).items()
                if isinstance(s, dict) and s.get("missed")}
        if lost:      # the file is complete as far as it goes; say what it lacks
            print("rtcctl: record: warning: frames lost (MISSED in the FITS header): "
                  + ", ".join(f"{n} {k}" for n, k in lost.items()), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
