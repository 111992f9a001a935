"""The reconstructor process: camera frame -> preprocess -> modal coefficients (nm).

Per frame: wait on the input stream, copy the frame (untorn), preprocess
(dark, the four crops, flux normalisation), reconstruct with the current
model, write the modal coefficients to ``<loop>_modevalWFS`` and the
tip/tilt flux signals to ``<loop>_ttWFS``. Both carry the camera frame's
acquisition time (``atime``) and its cnt0 (``cnt1``), so the controller and
telemetry can tie every output to its frame.

A swap (``swap`` command) loads, validates and warms the new model in the
control thread, off the hot path, then stages it: the hot loop switches
between two frames. A bad file is refused and the old model keeps running.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np

from drivers.base import worth_logging
from models.errors import ModelError
from models.metadata import frame_shape_problem, load_npy_sha256
from models.model_files import external_data_locations, model_sha256
from models.onnx_backend import check_output, load_reconstructor
from models.preprocess import Preprocessor, pupil_fluxes
from streams import Reader, StreamError, StreamTimeout

from .. import protocol
from ..config import basis_problem, dark_mismatch_warning, loop_streams
from ..worker import TimingRing, Worker, like_the_hot_loop, settle_heap, thread_ids
from . import attach_or_create

log = logging.getLogger("rtcd.reconstructor")

SATURATED_FRACTION = 0.01
"""A frame with more than this fraction of its pixels saturated is skipped."""

NONFINITE_FRACTION = 0.01
"""A float frame with more than this fraction of its pixels NaN or infinite is skipped;
with fewer, those pixels count as 0 (dead or flagged pixels of a processed image)."""

STALL_WARN_S = 1.0
"""A camera that sends no frame for this long is logged (and shown by ``rtcctl status``)."""


def zero_nonfinite(frame: np.ndarray, scratch: np.ndarray) -> int:
    """Set the NaN and infinite pixels of a float frame to 0, in place; return how many
    there were. ``scratch`` is a bool array of the frame's shape (no allocation)."""
    np.isfinite(frame, out=scratch)
    if scratch.all():
        return 0
    np.logical_not(scratch, out=scratch)
    np.copyto(frame, 0, where=scratch)
    return int(np.count_nonzero(scratch))


class ReconstructorWorker(Worker):
    role = "reconstructor"

    def __init__(self, spec: dict):
        super().__init__(spec)
        # here, not in setup: the control thread's housekeeping (control_idle) runs
        # from the start, while setup still loads the model and waits for the camera
        self._retired = []        # models swapped out, freed by the control thread
        self._swap_logs = []      # (path, frame, warm-up ms) of swaps applied, logged later

    def setup(self) -> None:
        rec = self.cfg["reconstructor"]
        self.names = loop_streams(self.cfg)
        self.threads = self.spec["process"]["threads"]
        model, self.model_sha256 = self._load(rec["model"])
        loaded = self.spec.get("model_sha256")     # of the file the loop ran: a restart
        if loaded and self.model_sha256 != loaded:
            try:
                data = external_data_locations(rec["model"]) \
                    if rec["model"].endswith(".onnx") else []
            except OSError:
                data = []
            files = (f" or its external data file{'s' if len(data) > 1 else ''} "
                     f"{', '.join(data)}" if data else "")
            raise ModelError(
                f"{rec['model']}{files}: changed on disk since the loop loaded it (sha256 "
                f"{loaded[:12]}..., now {(self.model_sha256 or 'unreadable')[:12]}...): not "
                f"run unchecked; put {'those files' if data else 'that file'} back and "
                "`rtcctl restart reconstructor`, or restart rtcd to run the "
                f"{'files' if data else 'file'} as {'they are' if data else 'it is'} now")
        self.reader = Reader.wait_for(self.names["input"], self.cfg["supervision"]["start_timeout_s"])
        self.reader.spin_s = self.spec["process"]["spin_us"] * 1e-6
        in_stream = self.reader.stream
        self.frame_shape = in_stream.shape
        self.frame = np.empty(in_stream.shape, in_stream.dtype)
        self.pre, self.dark_sha256, dark_warning = self._preprocessor(model, rec["model"])
        self.model = model
        if dark_warning:
            log.warning("%s", dark_warning)
        self.image = np.empty(self.pre.output_shape, np.float32)
        self.modes = np.empty(model.n_modes, np.float32)
        self.tt = np.zeros(2, np.float32)
        self.fluxes = np.empty(4, np.float32)
        mode, cb = self.cfg["stream_mode"], self.cfg["stream_cb_frames"]
        self.out = attach_or_create(self.names["modes"], (model.n_modes,), np.float32, mode, cb)
        # another program's (CACAO's) streams of these names are written in place, as the
        # modal one is, not replaced
        self.out_tt = attach_or_create(self.names["tip_tilt"], (2,), np.float32, mode, cb)
        self.out_time = attach_or_create(self.names["recon_time"], (1,), np.float32, mode, cb)
        self.time_us = np.zeros(1, np.float32)
        self.watched_streams = [self.out, self.out_tt, self.out_time]
        self.model_path = rec["model"]
        self.compute_us = TimingRing()
        self.total_us = TimingRing()
        self.swaps = 0
        self.bad_frames = 0
        self.input_problem = None
        self._reopened = self.reader.reopened
        sat = self.cfg["camera"].get("saturation_counts")
        if sat is None and np.issubdtype(self.frame.dtype, np.integer):
            sat = np.iinfo(self.frame.dtype).max
        # only on the camera's own frames (not, e.g., CACAO's preprocessed image)
        self.saturation = sat if self.names["input"] == self.names["camera"] else None
        self.saturated_frames = 0
        # float frames (another program's processed image) may flag pixels with NaN
        self._finite = (np.empty(self.frame.shape, bool)
                        if np.issubdtype(self.frame.dtype, np.floating) else None)
        self.nonfinite_frames = 0
        self.last_frame_at = time.perf_counter()
        self.stall_warned = False

    # ---------------------------------------------------------------- model handling
    def _load(self, path: str):
        """The model of ``path`` and the sha256 of its files (a restarted process runs the
        same files or none: it used to run whatever had been written there since), the
        external data files of an ONNX model among them (:func:`models.model_files.
        model_sha256`: they change the model without changing the .onnx; a missing one
        is a ModelError naming it)."""
        rec = self.cfg["reconstructor"]
        precision = rec["precision"] if path.endswith(".npz") else "float32"
        sha = model_sha256(path)
        return load_reconstructor(path, providers=tuple(rec["providers"]), precision=precision,
                                  intra_op_threads=self.spec["process"]["threads"]), sha

    def _preprocessor(self, model, path, key: str = "reconstructor.model"):
        """(the model's Preprocessor, the sha256 of the dark file it subtracts or None,
        the line that says the configured dark is not the model's own, or None).

        ``reconstructor.dark`` replaces a dark the model carries (its training set's):
        it is the camera's dark now, which a model normalised by the frame's flux wants
        (see :func:`rtc.config.dark_mismatch_warning`). A model's own dark is used
        when none is configured."""
        problem = frame_shape_problem(model.metadata.get("frame_shape"), self.frame_shape)
        if problem:
            raise ModelError(f"{path}: not a model of this camera: {problem}")
        params = model.preprocess_params
        dark_file = self.cfg["reconstructor"]["dark"]
        sha = warning = None
        if dark_file:
            dark, sha = load_npy_sha256(dark_file)     # the sha256 of the bytes subtracted
            warning = dark_mismatch_warning(params.dark, dark, dark_file, key, path)
            params = params.replace(dark=dark)
        try:
            return Preprocessor(params, self.frame_shape), sha, warning
        except ValueError as exc:
            raise ModelError(f"{path}: does not fit the {self.frame_shape} camera frame: {exc}")

    def _loop_m2c(self):
        """The loop's mode-to-command matrix (read once), None without a controller."""
        if not hasattr(self, "_m2c"):
            f = self.cfg["controller"]["m2c"] if self.cfg["controller"]["enabled"] else None
            self._m2c = np.load(f, allow_pickle=False) if f else None
        return self._m2c

    def _prepare(self, path: str):
        """Load, validate and warm a model; raise CommandError('bad_value') when unusable."""
        if not isinstance(path, str) or not path:
            raise protocol.CommandError("bad_value", f"swap needs a model file, got {path!r}")
        if os.path.isdir(path):
            raise protocol.CommandError("bad_value", f"{path} is a directory, not a model file "
                                                     "(.npz or .onnx)")
        if os.path.exists(path) and not os.path.isfile(path):
            raise protocol.CommandError("bad_value", f"{path} is not a regular file (a device "
                                                     "or a pipe?), not a model file")
        if not os.path.isfile(path):
            raise protocol.CommandError("bad_value", f"reconstructor file {path!r} not found")
        try:
            threads_before = thread_ids()
            model, sha = self._load(path)
            # an onnxruntime session of several threads: its threads serve the hot loop
            like_the_hot_loop(thread_ids() - threads_before, self.hot_tid)
            pre, dark_sha, dark_warning = self._preprocessor(model, path, "swap-reconstructor")
            if model.n_modes != self.model.n_modes:
                raise ModelError(f"{path}: {model.n_modes} modes, the loop controls "
                                 f"{self.model.n_modes} (controller.m2c)")
            problem = basis_problem(model, self._loop_m2c())
            if problem:
                raise ModelError(f"{path}: not a model of the loop's modes "
                                 f"(controller.m2c): {problem}")
            frame, _ = self.reader.stream.copy_frame()
            if self._finite is not None:    # a float camera's flagged pixels, as in the loop
                zero_nonfinite(frame, np.empty(frame.shape, bool))
            try:
                image = pre(frame)
            except ValueError as exc:      # the frame, not the model, is at fault
                raise protocol.CommandError(
                    "not_ready", f"cannot try {path} on the camera's current frame, which is "
                                 f"not usable ({exc}); the loop keeps its model: swap again "
                                 "when the frames are good") from None
            # finite output of the right shape on a real frame
            check_output(model, image, "the camera's current frame")
            t = time.perf_counter()
            model.warmup(20)
            warm_ms = (time.perf_counter() - t) / 20 * 1e3
            # the load's objects, out of a collection in the hot loop
            self.realtime["frozen_objects"] = settle_heap()
        except ModelError as exc:
            raise protocol.CommandError("bad_value", _refusal(path, str(exc))) from None
        except protocol.CommandError:
            raise
        except Exception as exc:  # noqa: BLE001 - any failure refuses the model
            raise protocol.CommandError("bad_value", _refusal(path, f"{type(exc).__name__}: "
                                                                    f"{exc}")) from None
        return model, pre, warm_ms, sha, dark_sha, dark_warning

    def command(self, cmd: str, args: dict):
        if cmd == "swap":
            path = args.get("path")
            t0 = time.monotonic()
            model, pre, warm_ms, sha, dark_sha, dark_warning = self._prepare(path)
            if dark_warning:
                log.warning("%s", dark_warning)
            took, limit = time.monotonic() - t0, args.get("timeout_s")
            if isinstance(limit, (int, float)) and took > limit - 1.0:
                # the request has been answered 'timeout' already: applying it now would
                # change the model after rtcctl said it was refused
                log.warning("swap to %s abandoned: loading and checking it took %.0f s, past "
                            "the request's %.0f s", path, took, limit)
                raise protocol.CommandError(
                    "timeout", f"{path}: loading and checking it took {took:.0f} s, longer "
                               f"than the request waits ({limit:.0f} s); the loop keeps its "
                               "model")

            def apply():
                # the old model is freed by the control thread, not between two frames
                self._retired.append((self.model, self.pre))
                self.model, self.pre = model, pre
                self.model_path, self.model_sha256 = path, sha
                self.dark_sha256 = dark_sha
                self.swaps += 1
                # the timings are the model's: the old one's p50 and p99 stayed in status
                # until `rtcctl reset-stats`, as if the new model took that long
                self.compute_us.reset()
                self.total_us.reset()
                self._swap_logs.append((path, self.reader.last_cnt0, warm_ms))
                return {"model": path, "kind": model.kind, "model_sha256": sha,
                        "warmup_ms_per_frame": warm_ms,
                        "applied_after_frame": self.reader.last_cnt0,
                        "training_optics": (model.metadata or {}).get("training_optics"),
                        **({"warning": dark_warning} if dark_warning else {})}
            return self.stage(apply)
        if cmd == "reset_stats":
            return self.stage(self._reset_stats)
        return super().command(cmd, args)

    def control_idle(self) -> None:
        self._retired.clear()     # models swapped out: their memory goes back here
        while self._swap_logs:    # written here, not between two frames
            path, after, warm_ms = self._swap_logs.pop(0)
            log.info("reconstructor swapped to %s at frame %d (%.2f ms a frame in its "
                     "warm-up)", path, after, warm_ms)

    def _reset_stats(self):
        self.compute_us.reset()
        self.total_us.reset()
        self.reader.missed_total = 0
        self.frames = 0
        return {"reset_after_frame": self.reader.last_cnt0}

    # ---------------------------------------------------------------- hot loop
    def step(self) -> None:
        try:
            c = self.reader.wait(0.1)   # short, so staged swaps apply even with no frames
        except StreamTimeout:
            self.stalls += 1
            age = time.perf_counter() - self.last_frame_at
            if age > STALL_WARN_S and not self.stall_warned:
                self.stall_warned = True
                log.warning("no camera frame on %s for %.1f s", self.names["input"], age)
            return
        t0 = time.perf_counter()
        if self.stall_warned:
            self.stall_warned = False
            log.info("camera frames on %s again after %.1f s", self.names["input"],
                     t0 - self.last_frame_at)
        self.last_frame_at = t0
        s = self.reader.stream
        if self.reader.reopened != self._reopened:   # the camera stream was re-created
            if not self._same_format(s):
                return
            self._reopened = self.reader.reopened
            if self.reader.problem:
                log.warning("camera stream %s: %s", self.names["input"], self.reader.problem)
        try:
            _, c, _, atime = s.copy_frame_labelled(self.frame)
        except StreamError as exc:   # another program's write flag stays set: skip it
            self.bad_frames += 1
            self.input_problem = exc.problem
            if worth_logging(self.bad_frames):
                log.warning("%s: %s; frame skipped (%d so far)", s.name, exc.problem,
                            self.bad_frames)
            return
        self.input_problem = None
        self.reader.copied(c)      # a frame that came during the copy is not done twice
        if self.saturation is not None and self.frame.max() >= self.saturation \
                and self._saturated(c):
            self._mark_skipped(c, atime)
            return
        if self._finite is not None and not self._finite_or_zeroed(c):
            self._mark_skipped(c, atime)
            return
        try:
            self.pre(self.frame, out=self.image)
        except ValueError as exc:        # e.g. no flux (shutter closed): write nothing
            self.bad_frames += 1
            if worth_logging(self.bad_frames):
                log.warning("frame %d skipped (%d so far): %s", c, self.bad_frames, exc)
            self._mark_skipped(c, atime)
            return
        t1 = time.perf_counter()
        self.model.apply(self.image, out=self.modes)
        t2 = time.perf_counter()
        if self.pre.params.flux_normalise:   # pupil fluxes mean nothing on CACAO's imWFS2
            try:
                pupil_fluxes(self.image, out=self.fluxes)
                f = self.fluxes
                self.tt[0] = f[0] + f[1] - f[2] - f[3]
                self.tt[1] = f[0] + f[2] - f[1] - f[3]
            except ValueError:
                self.tt[:] = 0
        self.time_us[0] = (t2 - t1) * 1e6
        self.out_time.write(self.time_us, atime_ns=atime, cnt1=c)
        self.out_tt.write(self.tt, atime_ns=atime, cnt1=c)
        self.out.write(self.modes, atime_ns=atime, cnt1=c)
        self.compute_us.add(self.time_us[0])
        self.total_us.add((time.perf_counter() - t0) * 1e6)
        self.frames += 1

    def _mark_skipped(self, c: int, atime: int) -> None:
        """A skipped frame writes no modes (the loop holds), but its number goes out on
        the timing stream with NaN for the time: who waits for an answer to every frame
        (the simulated bench's lockstep) knows none is coming."""
        self.time_us[0] = np.nan
        self.out_time.write(self.time_us, atime_ns=atime, cnt1=c)

    def _finite_or_zeroed(self, c: int) -> bool:
        """Set a float frame's few non-finite pixels to 0 and return True; False (the
        frame is skipped, counted in ``bad_frames``) when more than NONFINITE_FRACTION of
        them are. One NaN pixel used to make the whole frame's flux NaN: every frame was
        skipped and the loop held for good."""
        n = zero_nonfinite(self.frame, self._finite)
        if n == 0:
            return True
        size = self.frame.size
        self.nonfinite_frames += 1
        if n > NONFINITE_FRACTION * size:
            self.bad_frames += 1
            if worth_logging(self.bad_frames):
                log.warning("frame %d skipped: %d of its %d pixels are NaN or infinite (%d "
                            "frames skipped so far)", c, n, size, self.bad_frames)
            return False
        if worth_logging(self.nonfinite_frames):
            log.warning("frame %d: %d NaN or infinite pixel(s) taken as 0 (%d such frames so "
                        "far)", c, n, self.nonfinite_frames)
        return True

    def _saturated(self, c: int) -> bool:
        """Whether more than SATURATED_FRACTION of the frame's pixels are saturated (the
        frame is then skipped, counted in ``bad_frames`` and logged now and then)."""
        n = int(np.count_nonzero(self.frame >= self.saturation))
        if n <= SATURATED_FRACTION * self.frame.size:
            return False
        self.bad_frames += 1
        self.saturated_frames += 1
        if worth_logging(self.saturated_frames):
            log.warning("frame %d skipped: %d pixels saturated (>= %g counts; %d such frames "
                        "so far)", c, n, self.saturation, self.saturated_frames)
        return True

    def _same_format(self, s) -> bool:
        """Whether the re-created camera stream has the frames this loop was made for;
        if not, its frames are skipped (counted in ``bad_frames``, logged) until it
        has them again."""
        if tuple(s.shape) == tuple(self.frame.shape) and np.dtype(s.dtype) == self.frame.dtype:
            log.info("the camera stream %s was re-created (%s %s); reading it again",
                     self.names["input"], tuple(s.shape), np.dtype(s.dtype))
            return True
        self.bad_frames += 1
        if worth_logging(self.bad_frames):
            log.warning("the camera stream %s was re-created as %s %s; this loop reads %s %s: "
                        "frames skipped (%d so far)", self.names["input"], tuple(s.shape),
                        np.dtype(s.dtype), tuple(self.frame.shape), self.frame.dtype,
                        self.bad_frames)
        return False

    def teardown(self) -> None:
        for attr in ("reader",):
            r = getattr(self, attr, None)
            if r is not None:
                r.close()
        for attr in ("out", "out_tt", "out_time"):
            s = getattr(self, attr, None)
            if s is not None:
                s.close()

    def status(self) -> dict:
        if not hasattr(self, "reader"):
            return {}
        return {"model": self.model_path, "kind": self.model.kind, "n_modes": self.model.n_modes,
                "model_sha256": self.model_sha256,
                "dark_sha256": self.dark_sha256,
                "missed": self.reader.missed_total,
                "input_problem": getattr(self, "input_problem", None) or self.reader.problem,
                "swaps": self.swaps,
                "nonfinite_frames": self.nonfinite_frames,
                "bad_frames": self.bad_frames, "saturated_frames": self.saturated_frames,
                "seconds_since_frame": round(time.perf_counter() - self.last_frame_at, 3),
                "compute_us": self.compute_us.summary(), "process_us": self.total_us.summary(),
                "input": self.names["input"], "output": self.names["modes"]}


def _refusal(path: str, problem: str) -> str:
    """'refused PATH: PROBLEM', the path said once when the problem starts with it."""
    if problem.startswith(f"{path}: "):
        problem = problem[len(path) + 2:]
    return f"refused {path}: {problem}"
