"""The controller process: leaky integrator per mode and the tip-tilt loop.

Waits on ``<loop>_modevalWFS``; with the loop closed it integrates the
residual (:func:`rtc.control.integrate`), projects it through the
mode-to-command matrix to the tweeter loop channel, and runs the tip-tilt
loop from ``<loop>_ttWFS`` onto the woofer loop channel. With the loop open
the commands are frozen; ``zero`` sets them to 0.

Every parameter change is staged and applied between two frames; the reply
says after which camera frame it took effect (``applied_after_frame``).
``loop`` with ``at_frame`` K schedules the change instead: the command
computed from camera frame K is the first of the new state (refused when the
loop is already past K; any later immediate ``loop`` cancels it, so the
daemon's opening of the loop after a crash is never undone by it).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from drivers.base import worth_logging
from streams import (Reader, Stream, StreamError, StreamShapeError, StreamTimeout,
                     counter_as_int64)

from .. import protocol
from ..config import loop_streams
from ..control import integrate, project, woofer_ramps
from ..worker import TimingRing, Worker
from . import attach_or_create

log = logging.getLogger("rtcd.controller")

CNT1_UNUSED_AFTER = 20
"""Modal frames in a row with the same cnt1 after which their writer is taken to set no
camera frame number (the format does not require one) rather than to repeat a frame."""


class ControllerWorker(Worker):
    role = "controller"
    _inputs_replaced = False   # set by the control thread's stream watch, acted on between frames

    def setup(self) -> None:
        cfg = self.cfg
        ctl = cfg["controller"]
        self.names = loop_streams(cfg)
        t_start = cfg["supervision"]["start_timeout_s"]
        self.m2c = np.ascontiguousarray(np.load(ctl["m2c"]), dtype=np.float32)
        n_modes = self.m2c.shape[0]
        self.external = cfg["reconstructor"]["external"]
        if self.external:   # another program reconstructs: the streams it writes are ours
            mode, cb = cfg["stream_mode"], cfg["stream_cb_frames"]
            self.reader = Reader(attach_or_create(self.names["modes"], (n_modes,), np.float32,
                                                  mode, cb, who="the external reconstructor"))
            self.reader._owns_stream = True
            self.tt_stream = attach_or_create(self.names["tip_tilt"], (2,), np.float32, mode,
                                              cb, who="the external reconstructor")
            self.time_stream = attach_or_create(self.names["recon_time"], (1,), np.float32,
                                                mode, cb, who="the external reconstructor")
        else:
            self.reader = Reader.wait_for(self.names["modes"], t_start)
            self.tt_stream = Stream.wait_open(self.names["tip_tilt"], t_start)
            self.time_stream = Stream.wait_open(self.names["recon_time"], t_start)
        self.reader.spin_s = self.spec["process"]["spin_us"] * 1e-6
        if self.reader.stream.shape != (n_modes,):
            raise RuntimeError(f"stream {self.names['modes']} has shape "
                               f"{self.reader.stream.shape}, controller.m2c has {n_modes} modes")
        # after each frame: [camera frame, tweeter loop channel cnt0, woofer loop channel cnt0]
        self.ack = Stream.create(self.names["ack"], (3,), np.int64, mode=cfg["stream_mode"],
                                 cbsize=cfg["stream_cb_frames"])
        self.ack_v = np.zeros(3, np.int64)
        self.recon_us = np.zeros(1, np.float32)
        self.tweeter = Stream.wait_open(self.names["tweeter_loop"], t_start)
        if self.tweeter.layout.nelement != self.m2c.shape[1]:
            raise RuntimeError(f"stream {self.names['tweeter_loop']} has "
                               f"{self.tweeter.layout.nelement} actuators, controller.m2c "
                               f"has {self.m2c.shape[1]}")
        tt = ctl["tip_tilt"]
        self.tt_enabled = tt["enabled"]
        if self.tt_enabled:
            self.woofer = Stream.wait_open(self.names["woofer_loop"], t_start)
            w = np.load(tt["woofer_modes"]) if tt["woofer_modes"] else \
                woofer_ramps(self.woofer.shape)
            self.tt_modes = np.ascontiguousarray(w, dtype=np.float32)
            self.tt_matrix = np.asarray(tt["matrix"], np.float32)
        # rtcd's own reconstructor's outputs are followed instead (the reader re-opens a
        # re-created modal stream, _reopen_inputs the tip-tilt and timing streams); an
        # external program's are this process's streams, which it must see deleted
        self.watched_streams = [self.tweeter, self.ack] + \
            ([self.woofer] if self.tt_enabled else []) + \
            ([self.reader.stream, self.tt_stream, self.time_stream] if self.external else [])
        # state, all preallocated
        self.y = np.empty(n_modes, np.float32)
        self.c = np.zeros(n_modes, np.float32)
        self.scratch = np.empty(n_modes, np.float32)
        self.cmd = np.zeros(self.m2c.shape[1], np.float32)
        self.cmd_view = self.cmd.reshape(self.tweeter.shape)
        self.tt_sig = np.zeros(2, np.float32)
        self.tt_c = np.zeros(2, np.float32)
        self.tt_s = np.zeros(2, np.float32)
        self.tt_scratch = np.zeros(2, np.float32)
        if self.tt_enabled:
            self.w_cmd = np.zeros(self.tt_modes.shape[1], np.float32)
            self.w_view = self.w_cmd.reshape(self.woofer.shape)
        self.int8 = None
        if ctl["precision"] == "int8":
            from models.quantized import Int8MatVec
            self.int8 = Int8MatVec(self.m2c, self.spec["process"]["threads"])
        self.modal_gains = (np.load(ctl["modal_gains"]).astype(np.float32)
                            if ctl["modal_gains"] else np.ones(n_modes, np.float32))
        self.gain = ctl["gain"]
        self.leak = ctl["leak"]
        self.tt_gain = tt["gain"]
        self.tt_leak = tt["leak"]
        self.limit = ctl["mode_limit_nm"]
        self.tt_limit = tt["limit_um"]
        self.closed = ctl["closed_at_start"]
        self._recompute()
        self.latency_us = TimingRing()
        self.compute_us = TimingRing()
        self.overhead_us = TimingRing()
        self.project_us = TimingRing()
        self.last_frame = 0
        self.last_input_at = None   # perf_counter of the last modal frame
        self.bad_inputs = 0
        self.duplicate_frames = 0
        self.duplicate_run = 0      # duplicates in a row
        self.cnt1_unused = False    # the modal frames carry no camera frame number
        self.input_problem = None
        self._reopened = self.reader.reopened
        self._format_problem = None
        self.tt_seen = self.tt_stream.cnt0   # a tip-tilt signal is integrated once
        self.loop_at = None        # (closed, camera frame) of a scheduled loop change

    def _recompute(self) -> None:
        self.gy = (np.float32(self.gain) * self.modal_gains).astype(np.float32)
        self.keep = 1.0 - self.leak
        self.tt_gy = np.full(2, self.tt_gain, np.float32)
        self.tt_keep = 1.0 - self.tt_leak

    # ---------------------------------------------------------------- commands
    def _number(self, args, key, lo, hi) -> float:
        v = args.get("value")
        # the range first: a huge int would overflow the finiteness test; NaN fails it
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
            raise protocol.CommandError("bad_value", f"{key} must be a number in [{lo}, {hi}], "
                                                     f"got {v!r}")
        return float(v)

    def command(self, cmd: str, args: dict):
        if cmd in ("gain", "leak", "tt_gain", "tt_leak"):
            hi = 2.0 if cmd.endswith("gain") else 1.0
            v = self._number(args, cmd, 0.0, hi)
            return self.stage(lambda: self._set(cmd, v))
        if cmd == "modal_gains":
            n = self.m2c.shape[0]
            try:
                g = np.asarray(args.get("gains"), dtype=np.float64)
            except (TypeError, ValueError):
                raise protocol.CommandError("bad_value", f"modal gains must be {n} numbers, "
                                                         "got non-numeric values") from None
            if g.shape != (n,):
                raise protocol.CommandError("bad_value", f"modal gains must be {n} finite "
                                                         f"values in [0, 10], got shape {g.shape}")
            bad = np.flatnonzero(~(np.isfinite(g) & (g >= 0) & (g <= 10)))
            if bad.size:
                raise protocol.CommandError(
                    "bad_value", f"modal gains must be finite values in [0, 10]: mode "
                                 f"{bad[0]} is {float(g[bad[0]])}"
                                 + (f" ({bad.size} modes out of range)" if bad.size > 1 else ""))
            g = g.astype(np.float32)
            return self.stage(lambda: self._set("modal_gains", g))
        if cmd == "loop":
            state = args.get("state")
            if state not in ("close", "open"):
                raise protocol.CommandError("bad_value", f"loop state must be 'close' or "
                                                         f"'open', got {state!r}")
            at = args.get("at_frame")
            if at is None:
                return self.stage(lambda: self._loop_now(state == "close"))
            if isinstance(at, bool) or not isinstance(at, int) or not 1 <= at < 2 ** 63:
                raise protocol.CommandError("bad_value", f"at_frame must be a camera frame "
                                                         f"number in [1, 2^63), got {at!r}")
            return self.stage(lambda: self._schedule_loop(state == "close", at))
        if cmd == "zero":
            return self.stage(self._zero)
        if cmd == "reset_stats":
            return self.stage(self._reset_stats)
        return super().command(cmd, args)

    def _set(self, what: str, value):
        setattr(self, what, value)
        self._recompute()
        log.info("%s = %s after frame %d", what,
                 value if np.ndim(value) == 0 else f"<{len(value)} values>", self.last_frame)
        if np.ndim(value) == 0:
            return {what: value, "applied_after_frame": self.last_frame}
        v = np.asarray(value, dtype=np.float64)     # per-mode values: their summary
        return {f"{what}_mean": round(float(v.mean()), 6), f"{what}_min": float(v.min()),
                f"{what}_max": float(v.max()), "n_modes": int(v.size),
                "applied_after_frame": self.last_frame}

    def _loop_now(self, closed: bool):
        """Close or open now; a scheduled change still pending is cancelled."""
        if self.loop_at is not None:
            log.info("scheduled loop change at frame %d cancelled", self.loop_at[1])
            self.loop_at = None
        return self._set("closed", closed)

    def _schedule_loop(self, closed: bool, at_frame: int):
        """Close or open the loop on camera frame ``at_frame`` (its command is the first)."""
        if self.frames > 0 and (self.last_frame == 0 or self.cnt1_unused):
            raise protocol.CommandError(
                "not_ready", f"the modal frames on {self.names['modes']} carry no camera frame "
                             "numbers (cnt1 stays the same): a change scheduled for a frame "
                             "would never come; close or open now")
        if at_frame <= self.last_frame:
            raise protocol.CommandError(
                "too_late", f"loop {'close' if closed else 'open'} at frame {at_frame}: the "
                            f"loop is already at frame {self.last_frame}")
        self.loop_at = (closed, at_frame)
        log.info("loop %s scheduled at frame %d (now %d)", "close" if closed else "open",
                 at_frame, self.last_frame)
        return {"scheduled": "close" if closed else "open", "at_frame": at_frame,
                "last_frame": self.last_frame}

    def _zero(self):
        self.c[:] = 0
        self.tt_c[:] = 0
        self.cmd[:] = 0
        self.tweeter.write(self.cmd_view)
        if self.tt_enabled:
            self.w_cmd[:] = 0
            self.woofer.write(self.w_view)
        return {"zeroed": True, "applied_after_frame": self.last_frame}

    def _reset_stats(self):
        self.latency_us.reset()
        self.compute_us.reset()
        self.overhead_us.reset()
        self.project_us.reset()
        self.reader.missed_total = 0
        self.frames = 0
        return {"reset_after_frame": self.last_frame}

    # ---------------------------------------------------------------- hot loop
    def step(self) -> None:
        try:
            self.reader.wait(0.1)   # short, so staged changes apply even with no frames
        except StreamTimeout:
            self.stalls += 1
            return
        t0 = time.perf_counter()
        if self._inputs_replaced:
            self._reopen_inputs()
        s = self.reader.stream
        if self.reader.reopened != self._reopened and not self._same_format(s):
            return     # a modal stream re-created with other frames: skipped, commands hold
        try:
            _, c, frame, atime = s.copy_frame_labelled(self.y)
        except StreamError as exc:   # another program's write flag stays set: skip, hold
            self._unreadable(s, exc)
            return
        self.input_problem = None
        self.reader.copied(c)      # a modal frame that came during the copy: not read twice
        if frame != 0 and frame == self.last_frame and not self.cnt1_unused:
            self._duplicate(frame, s)   # one camera frame integrated once
            if self.duplicate_run < CNT1_UNUSED_AFTER:
                return
            self.cnt1_unused = True     # a writer that never sets cnt1: every frame is new
            log.warning("the frames on %s keep cnt1 = %d (%d in a row): taken as frames "
                        "without a camera frame number; each new one is integrated, and a "
                        "loop change cannot be scheduled for a frame", s.name, frame,
                        self.duplicate_run)
        elif frame != self.last_frame:
            self.duplicate_run = 0
            if self.cnt1_unused:
                self.cnt1_unused = False
                log.info("the frames on %s carry camera frame numbers again", s.name)
        self.last_input_at = t0
        if frame < self.last_frame and self.loop_at is not None:
            log.warning("camera frame numbers restarted (%d after %d: the camera stream was "
                        "re-created?): the loop change scheduled for frame %d is cancelled",
                        frame, self.last_frame, self.loop_at[1])
            self.loop_at = None
        self.last_frame = frame
        self.frames += 1
        if self.loop_at is not None and frame >= self.loop_at[1]:
            self.closed = self.loop_at[0]
            log.info("loop %s on frame %d (scheduled for %d)", "closed" if self.closed else
                     "opened", frame, self.loop_at[1])
            self.loop_at = None
        if not self.closed:
            self._acknowledge(frame, atime)
            return
        if not math.isfinite(float(self.y.sum())):   # one NaN would stay in the integrator
            self._bad_input(frame, "modal")
            self._acknowledge(frame, atime)
            return
        integrate(self.c, self.y, self.gy, self.keep, self.limit, self.scratch)
        t1 = time.perf_counter()
        if self.int8 is None:
            project(self.c, self.m2c, self.cmd)
        else:
            np.copyto(self.int8.input, self.c)
            self.int8.run(self.cmd)
            np.negative(self.cmd, out=self.cmd)
        self.project_us.add((time.perf_counter() - t1) * 1e6)
        self.tweeter.write(self.cmd_view, atime_ns=atime, cnt1=frame)
        tt_cnt = self.tt_stream.cnt0 if self.tt_enabled else self.tt_seen
        if tt_cnt != self.tt_seen:                     # a new tip-tilt signal only
            self.tt_seen = tt_cnt
            try:
                self.tt_stream.copy_frame(self.tt_sig)
            except StreamError:             # its writer's flag stays set: not integrated
                self.tt_sig[:] = np.nan
            if math.isfinite(float(self.tt_sig.sum())):
                np.dot(self.tt_matrix, self.tt_sig, out=self.tt_s)
                integrate(self.tt_c, self.tt_s, self.tt_gy, self.tt_keep, self.tt_limit,
                          self.tt_scratch)
                project(self.tt_c, self.tt_modes, self.w_cmd)
                self.woofer.write(self.w_view, atime_ns=atime, cnt1=frame)
            else:
                self._bad_input(frame, "tip-tilt")
        self._acknowledge(frame, atime)
        now = time.clock_gettime_ns(time.CLOCK_REALTIME)
        try:
            _, _, timed, _ = self.time_stream.copy_frame_labelled(self.recon_us, limit_s=0.001)
        except StreamError:
            timed = None                    # not this frame's time: no overhead figure
        latency = (now - atime) / 1e3
        self.compute_us.add((time.perf_counter() - t0) * 1e6)
        self.latency_us.add(latency)
        recon_us = float(self.recon_us[0])
        if timed == frame and math.isfinite(recon_us):   # not a later frame's, nor a skip mark
            self.overhead_us.add(latency - recon_us - self.project_us.last)

    def _check_streams(self) -> None:
        """Besides the watched outputs: the reconstructor's tip-tilt and timing streams,
        which a restarted reconstructor re-creates, are re-opened (between frames)."""
        super()._check_streams()
        inputs = [getattr(self, a, None) for a in ("tt_stream", "time_stream")]
        if None in inputs:                       # setup not done yet
            return
        try:
            if any(s.replaced() for s in inputs):
                self._inputs_replaced = True
        except (OSError, ValueError):
            pass

    def _reopen_inputs(self) -> None:
        # once per flag: a stream not there yet is flagged again by the next watch (1 s),
        # not retried on every frame
        self._inputs_replaced = False
        for attr, key in (("tt_stream", "tip_tilt"), ("time_stream", "recon_time")):
            old = getattr(self, attr)
            if not old.replaced():
                continue
            try:
                new = old.reopen()
            except StreamShapeError as exc:
                log.error("%s: not re-opened", exc)
                continue
            except StreamError:          # not there yet: the next watch flags it again
                continue
            setattr(self, attr, new)
            old.close()
            if attr == "tt_stream":
                self.tt_seen = -1
            log.info("re-opened %s (re-created by its writer)", self.names[key])

    def _same_format(self, s) -> bool:
        """Whether the re-created modal stream holds this loop's modes (float32,
        n_modes); if not its frames are skipped (``bad_inputs``, ``input_problem``,
        logged) until it does: they used to be broadcast into every mode, or crash."""
        want = self.y.shape
        if tuple(s.shape) == want and np.dtype(s.dtype) == np.float32:
            self._reopened = self.reader.reopened
            self._format_problem = None
            log.info("the modal stream %s was re-created; reading it again", s.name)
            return True
        self.bad_inputs += 1
        self._format_problem = (f"the modal stream {s.name} was re-created as {tuple(s.shape)} "
                                f"{np.dtype(s.dtype)}; this loop needs {want} float32: frames "
                                "skipped, the commands hold")
        if s.name not in self.replaced_streams:   # the daemon opens the loop on it
            self.replaced_streams = self.replaced_streams + [s.name]
            self._last_error = self._format_problem + f" (rtcctl restart {self.name})"
        if worth_logging(self.bad_inputs):
            log.warning("%s (%d so far)", self._format_problem, self.bad_inputs)
        return False

    def _unreadable(self, s, exc) -> None:
        """A modal frame that cannot be copied untorn (its writer's flag stays set): the
        update is skipped, the commands hold; counted in bad_inputs and logged now and
        then, instead of the process stopping on another program's flag."""
        self.bad_inputs += 1
        self.input_problem = exc.problem
        if worth_logging(self.bad_inputs):
            log.warning("%s: %s; update skipped, the commands hold (%d so far)", s.name,
                        exc.problem, self.bad_inputs)

    def _duplicate(self, frame: int, s) -> None:
        """A second modal frame for the same camera frame (two programs writing the
        modal stream?): not integrated twice, which would double the gain."""
        self.duplicate_frames += 1
        self.duplicate_run += 1
        if worth_logging(self.duplicate_frames):
            writers = sorted({int(p) for p in s.sem_write_pid if int(p) > 0})
            log.warning("camera frame %d came twice on %s (last writer PID %s): skipped, "
                        "%d so far; does more than one program write it?", frame, s.name,
                        writers, self.duplicate_frames)

    def _bad_input(self, frame: int, what: str) -> None:
        """A non-finite input vector: this frame's update is skipped (the commands
        hold), counted and logged now and then."""
        self.bad_inputs += 1
        if worth_logging(self.bad_inputs):
            log.warning("frame %d: the %s input holds NaN or Inf; update skipped, the "
                        "commands hold (%d so far)", frame, what, self.bad_inputs)

    def _acknowledge(self, frame: int, atime: int) -> None:
        a = self.ack_v
        # a counter past int64 (a header another program filled with 0xff) goes in as
        # its negative bits, which the camera waits for nothing on: it raised
        # OverflowError and the controller crashed before it noticed the overwrite
        a[0] = counter_as_int64(frame)
        a[1] = counter_as_int64(self.tweeter.cnt0)
        a[2] = counter_as_int64(self.woofer.cnt0) if self.tt_enabled else 0
        self.ack.write(a, atime_ns=atime, cnt1=frame)

    def teardown(self) -> None:
        r = getattr(self, "reader", None)
        if r is not None:
            r.close()
        for attr in ("tt_stream", "time_stream", "tweeter", "woofer", "ack"):
            s = getattr(self, attr, None)
            if s is not None:
                s.close()

    def status(self) -> dict:
        if not hasattr(self, "latency_us"):
            return {}
        return {"loop": "closed" if self.closed else "open", "gain": self.gain,
                "loop_scheduled": (None if self.loop_at is None else
                                   {"state": "close" if self.loop_at[0] else "open",
                                    "at_frame": self.loop_at[1]}),
                "leak": self.leak, "tt_gain": self.tt_gain, "tt_leak": self.tt_leak,
                "modal_gains_mean": float(self.modal_gains.mean()),
                "modal_gains_min": float(self.modal_gains.min()),
                "modal_gains_max": float(self.modal_gains.max()),
                "missed": self.reader.missed_total,
                "input_problem": (self._format_problem or self.input_problem
                                  or self.reader.problem),
                "duplicate_frames": self.duplicate_frames, "n_modes": int(self.y.shape[0]),
                "last_frame": self.last_frame, "external_reconstructor": self.external,
                "seconds_since_input": None if self.last_input_at is None else
                round(time.perf_counter() - self.last_input_at, 3),
                "bad_inputs": self.bad_inputs,
                "command_rms_nm": float(np.sqrt(np.mean(self.c ** 2))),
                "latency_us": self.latency_us.summary(),
                "overhead_us": self.overhead_us.summary(),
                "projection_us": self.project_us.summary(),
                "controller_us": self.compute_us.summary()}
