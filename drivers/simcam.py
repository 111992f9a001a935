"""The simulated MagAO-X bench as a camera driver.

Like the real optics, it reads the combined DM shapes ``dm00disp`` and
``dm01disp`` and produces the WFS frame; it also writes the science camera
(``camsci``: the 875 nm PSF) and the Strehl ratio (``strehl``: exact and as
measured). In lab mode the turbulence goes in through the tweeter's
turbulence channel ``dm01disp10``, as on the bench in the paper.

With ``camera.sim.truth: true`` it also writes, for every frame, the true
residual of that frame in the loop's modes (``<loop>_modevalTrue``, nm, the
same length and order as ``<loop>_modevalWFS``): the least-squares
coefficients on the modes of ``controller.m2c`` of the wavefront both
mirrors make (:func:`drivers.bench.modes.command_to_modes`). The lab
turbulence is a tweeter command, so that is the whole residual the loop has
to correct; the bench's static aberration is not in it (the calibration's
reference image holds it), and the ``atmosphere`` turbulence, which is not
a DM command, is refused. It is the ground truth against which a
reconstructor's estimate can be scored in closed loop, and with which
frames recorded in closed loop become training data.

With ``camera.sim.truth_wrapped: true`` as well it writes
``<loop>_modevalTrueWrapped``: the same fit of the same wavefront once it is
brought to within half a wave of the WFS wavelength about its mean phase
(:func:`drivers.bench.modes.wrap_to_wave`). The simulated pyramid is
monochromatic, so a patch of the pupil a whole wave off gives the same frame
as none: the wrapped truth is the part of the residual the frames can show,
and where the two truths differ the loop holds whole waves no frame shows
(``benchmarks/phase_wraps.py``). With ``camera.sim.truth_wrapped: rim`` that
stream instead removes only the whole waves of islands confined to the
pupil's rim (within 3 pixels of the aperture's boundary, the actuators its
edges half hide; :func:`drivers.bench.modes.remove_rim_islands`) and leaves
any region of whole waves that reaches into the pupil in the truth.

Time:

- lockstep (default): each frame advances simulated time by one frame
  period. Before frame k the camera waits until the loop has answered frame
  ``k - loop_delay`` (the controller's ``<loop>_loopack``) and until the
  mirror shapes contain those commands and this frame's turbulence (the
  combiners' ``<name>disp_src`` counters). Results then do not depend on how
  fast the machine is. A stage that does not answer within
  ``lockstep_timeout_s`` (no controller yet, loop stalled) is waited for no
  longer: the frame goes ahead and ``lockstep_timeouts`` counts it.
- free-run: frames are paced by the wall clock at the frame rate; the DMs
  are read as they are.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import numpy as np

from streams import Reader, Stream, StreamError

from .base import CameraDriver, CameraFrame, CameraTimeout, DriverError, worth_logging

log = logging.getLogger("rtcd.simcam")

SCIENCE_CB_FRAMES = 64     # 1 MiB of 64x64 float32 PSFs
STREHL_CB_FRAMES = 1024
STATUS_RING = 4096         # frames of step, wait and Strehl figures kept for status
STREHL_STATUS_S = 0.1      # status gives the Strehl ratio's mean over this much bench time
SIM_KEYS = ("lockstep", "loop_delay", "lockstep_timeout_s", "turbulence_channel",
            "turbulence_ramp_s", "truth", "truth_wrapped")
SIM_KEY_DOCS = {
    "lockstep": ("bool", True, "each frame waits for the loop's answer to the frame "
                 "loop_delay before (false: free-run at camera.rate_hz)"),
    "loop_delay": ("int", 1, "frames between a camera frame and the one whose DM state "
                   "holds the loop's answer to it (1..1000)"),
    "lockstep_timeout_s": ("float", 1.0, "longest lockstep wait for a stage; then the frame "
                           "goes ahead and lockstep_timeouts counts it, s"),
    "turbulence_channel": ("int", 10, "tweeter channel the lab turbulence is written to "
                           "(dm01disp10)"),
    "turbulence_ramp_s": ("float", 0.0, "lab turbulence ramped from 0 to full over this "
                          "much bench time, s (0: full from the first frame)"),
    "truth": ("bool", False, "also write every frame's true residual in the loop's modes "
              "(<loop>_modevalTrue, nm; needs controller.m2c)"),
    "truth_wrapped": ("bool or 'rim'", False, "with truth, also write it wrapped at the WFS "
                      "wavelength (<loop>_modevalTrueWrapped), or with the rim's whole-wave "
                      "islands removed ('rim'); false with a WFS band"),
}
"""What ``rtcd schema`` says of the camera's own ``camera.sim`` keys: (kind, default, doc)."""


def sim_schema_lines() -> list:
    """``rtcd schema``'s lines for ``camera.sim``: the camera's keys, then every
    :class:`~drivers.bench.config.BenchConfig` field with its default and the first
    sentence of its description (``frame_rate_hz`` and ``wfs_dtype`` default to the
    camera's rate and dtype)."""
    import re

    from .bench.config import BenchConfig
    lines = [f"camera.sim.{k} ({kind}, default {default!r}): {doc}"
             for k, (kind, default, doc) in SIM_KEY_DOCS.items()]
    docs, name = {}, None
    for line in (BenchConfig.__doc__ or "").splitlines():
        head = re.match(r"^    (\w+) : ", line)
        if head:
            name = head.group(1)
            docs[name] = []
        elif name and line.startswith("        "):
            docs[name].append(line.strip())
        elif line.strip() and not line.startswith("        "):
            name = None
    camera_default = {"frame_rate_hz": "camera.rate_hz", "wfs_dtype": "camera.dtype"}
    for f in dataclasses.fields(BenchConfig):
        text = " ".join(docs.get(f.name, []))
        text = re.sub(r":\w+:`~?(?:[\w.]+\.)?([\w]+)`", r"\1", text).replace("``", "")
        first = re.split(r"\.\s+(?=[A-Z(])", text, maxsplit=1)[0].rstrip(".")
        default = camera_default.get(f.name, repr(f.default))
        lines.append(f"camera.sim.{f.name} ({f.type}, default {default}): {first}")
    return lines


class SimConfigError(DriverError):
    """A ``camera.sim`` value is wrong; ``key`` (the full config key), ``value`` and
    ``expected`` name it, for the configuration check to report as its own."""

    def __init__(self, key: str, value, expected: str):
        self.key, self.value, self.expected = key, value, expected
        super().__init__(f"{key} = {value!r}: expected {expected}")


TEST_CHANNEL = 2
"""The tweeter channel calibration and dataset pokes go through (dm01disp02)."""


def bench_config_from(sim: dict, rate_hz: float, camera_dtype: str = "uint16"):
    """BenchConfig from the ``camera.sim`` section (unknown keys are an error); the WFS
    frames' dtype defaults to the camera stream's."""
    from rtc.schema import yaml_number_hint

    from .bench.config import BenchConfig, BenchConfigError
    fields = {f.name: f for f in dataclasses.fields(BenchConfig)}
    opts = {k: v for k, v in (sim or {}).items() if k not in SIM_KEYS}
    unknown = sorted(set(opts) - set(fields))
    if unknown:
        raise SimConfigError("camera.sim", sorted(sim), f"only known keys: "
                             f"{sorted(set(fields) | set(SIM_KEYS))} (unknown: {unknown})")
    for k, v in opts.items():       # numbers must be numbers, and finite
        if fields[k].type in ("float", "int") and not _finite_number(v, fields[k].type == "int"):
            raise SimConfigError(f"camera.sim.{k}", v, "a finite " + (
                "integer" if fields[k].type == "int" else "number") + yaml_number_hint(v))
        if fields[k].type == "bool" and not isinstance(v, bool):
            raise SimConfigError(f"camera.sim.{k}", v, "true or false")
    opts.setdefault("frame_rate_hz", rate_hz)
    opts.setdefault("wfs_dtype", camera_dtype if camera_dtype in ("uint16", "float32")
                    else "uint16")
    try:
        return BenchConfig(**opts)
    except BenchConfigError as exc:
        raise SimConfigError(f"camera.sim.{exc.key}", exc.value, exc.expected) from None
    except (TypeError, ValueError) as exc:
        raise DriverError(f"camera.sim: {exc}") from None


def ramp_factor(time_s: float, ramp_s: float) -> float:
    """Turbulence amplitude factor at bench time ``time_s``: linear 0 -> 1 over ``ramp_s``."""
    return 1.0 if time_s >= ramp_s else max(0.0, time_s / ramp_s)


FOLLOW_EVERY_S = 0.1
"""How often the bench checks that its mirror streams were not re-created, s."""


BELL_SLICE_S = 1e-3
"""Longest sleep on a stream's semaphore before the lockstep condition is looked at again
(what another stream says, e.g. a skip mark, is seen within this)."""


class _Bell:
    """One semaphore of a stream, to sleep on until its writer's next post.

    The lockstep wait sleeps on it instead of polling: polling (20 us sleeps)
    cost the camera process half a core at 53 frames/s, time the loop's own
    processes need on a 2-core machine. Without a free semaphore (every one
    claimed) it falls back to the short sleeps.
    """

    def __init__(self, stream: Stream):
        self.stream = stream
        try:
            self.reader = Reader(stream)
        except (StreamError, ValueError):
            self.reader = None

    @staticmethod
    def of(bell: "_Bell | None", stream: Stream) -> "_Bell":
        """``bell`` when it rings for ``stream``, else a new bell for it (the old one, of a
        stream since re-opened, is closed)."""
        if bell is not None:
            if bell.stream is stream:
                return bell
            bell.close()
        return _Bell(stream)

    def drain(self) -> None:
        if self.reader is not None and self.reader.index >= 0:
            self.stream.sems.drain(self.reader.index)

    def sleep(self, timeout_s: float) -> None:
        if self.reader is not None and self.reader.index >= 0:
            self.stream.sems.timedwait(self.reader.index, timeout_s)
        else:
            time.sleep(20e-6)

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()       # releases the semaphore; the stream stays open
            self.reader = None


class _Wait:
    """Wait for a condition on shared memory until true or a deadline."""

    @staticmethod
    def until(cond, timeout_s: float, bell: "_Bell | None" = None) -> bool:
        """Poll ``cond`` briefly, then sleep on ``bell`` (a post of the stream whose
        write makes it true) between looks; without one, sleep 20 us between looks."""
        end = time.perf_counter() + timeout_s
        if bell is not None:
            bell.drain()     # posts from before: a write after this post again
        spins = 0
        while not cond():
            now = time.perf_counter()
            if now > end:
                return False
            spins += 1
            if spins > 200:
                if bell is not None:
                    bell.sleep(min(BELL_SLICE_S, max(end - now, 0.0)))
                else:
                    time.sleep(20e-6)
        return True


class SimCamera(CameraDriver):
    """The bench, reading the DM streams and returning WFS frames.

    Parameters
    ----------
    bench_config : drivers.bench.bench.BenchConfig
        Physics of the bench.
    names : dict
        Stream names (``rtc.config.loop_streams``): woofer, tweeter, their
        ``_src`` counters, the loop ack.
    tweeter_name : str
        Prefix of the tweeter channels (``dm01``).
    loop_channels : (int, int)
        Tweeter and woofer channels the loop writes.
    lockstep : bool
        Lockstep (True) or free-run.
    loop_delay : int
        Frames between a camera frame and the frame whose DM state contains
        the loop's answer to it (>= 1).
    turbulence_ramp_s : float
        Lab turbulence amplitude ramped linearly from 0 to full over this
        many seconds of bench time (0: full from the first frame). With the
        loop closed before the ramp ends, a reconstructor is tested on
        tracking the turbulence rather than on capturing it from an open loop.
    truth_m2c : numpy.ndarray, optional
        The loop's (n_modes, 2500) mode-to-command matrix: also write every
        frame's true residual on those modes to ``names["truth"]`` (module
        docstring). Default: no truth stream.
    truth_wrapped : bool or "rim"
        With ``truth_m2c``, also write the residual wrapped at the WFS
        wavelength (True), or with its rim's islands of whole waves removed
        ("rim"), to ``names["truth_wrapped"]`` (module docstring).
    """

    def __init__(self, bench_config, names: dict, tweeter_name: str, loop_channels=(3, 3),
                 lockstep: bool = True, loop_delay: int = 1, lockstep_timeout_s: float = 1.0,
                 turbulence_channel: int = 10, stream_mode: int = 0o660,
                 turbulence_ramp_s: float = 0.0, truth_m2c: np.ndarray | None = None,
                 truth_wrapped: bool | str = False):
        if int(loop_delay) < 1:
            raise DriverError(f"camera.sim.loop_delay must be >= 1 frame, got {loop_delay}")
        try:
            ramp = float(turbulence_ramp_s)
        except (TypeError, ValueError):
            ramp = float("nan")
        if not ramp >= 0 or not np.isfinite(ramp):
            raise DriverError(f"camera.sim.turbulence_ramp_s must be seconds >= 0, "
                              f"got {turbulence_ramp_s!r}")
        self.turbulence_ramp_s = ramp
        if truth_m2c is not None:
            truth_m2c = np.asarray(truth_m2c)
            if truth_m2c.ndim != 2 or truth_m2c.shape[1] != 2500:
                raise DriverError(f"camera.sim.truth: controller.m2c must be (n_modes, 2500) "
                                  f"for the 50x50 tweeter, got {truth_m2c.shape}")
            if bench_config.turbulence_mode == "atmosphere":
                raise DriverError("camera.sim.truth: the 'atmosphere' turbulence is not a DM "
                                  "command, so its residual is not known in the loop's "
                                  "modes; use turbulence_mode 'lab' or 'none'")
        if truth_wrapped and truth_m2c is None:
            raise DriverError("camera.sim.truth_wrapped needs camera.sim.truth")
        if truth_wrapped and bench_config.wfs_bandwidth > 0:
            raise DriverError("camera.sim.truth_wrapped must be false with a WFS band "
                              f"(camera.sim.wfs_bandwidth {bench_config.wfs_bandwidth}): whole "
                              "waves are hidden only from a monochromatic WFS")
        self.truth_m2c = truth_m2c
        if not (isinstance(truth_wrapped, bool) or truth_wrapped == "rim"):
            raise DriverError(f"camera.sim.truth_wrapped must be true, false or 'rim', got "
                              f"{truth_wrapped!r}")
        self.truth_wrapped = truth_wrapped
        self.truth_stream = self.wrapped_stream = None
        self.bench_config = bench_config
        self.names = names
        self.tweeter_name = tweeter_name
        self.loop_channels = loop_channels
        self.lockstep = bool(lockstep)
        self.loop_delay = int(loop_delay)
        self.timeout_s = float(lockstep_timeout_s)
        self.turbulence_channel = int(turbulence_channel)
        self.stream_mode = stream_mode
        self.shape = (120, 120)
        self.dtype = np.dtype(bench_config.wfs_dtype)
        self.frame_number = 0
        self.lockstep_timeouts = 0
        self.late = 0
        self.bench = None
        self._wait_ms = np.zeros(STATUS_RING)
        self._step_ms = np.zeros(STATUS_RING)
        self._strehls = np.zeros((STATUS_RING, 2))     # (exact, measured) of recent frames

    # ------------------------------------------------------------------ lifetime
    def open(self) -> None:
        from .bench.bench import Bench
        self.bench = Bench(self.bench_config)
        # the lab turbulence goes through the tweeter's turbulence channel: take it out of
        # the bench (which would add it to the tweeter itself) and drive it from here
        self.turbulence, self.bench.lab_turbulence = self.bench.lab_turbulence, None
        self.woofer = self._open(self.names["woofer"])
        self.tweeter = self._open(self.names["tweeter"])
        self.woofer_src = self._open(self.names["woofer_sources"])
        self.tweeter_src = self._open(self.names["tweeter_sources"])
        self.turb = self._open(f"{self.tweeter_name}disp{self.turbulence_channel:02d}")
        self.ack = None
        self.skips = None
        self._ack_bell = self._src_bell = None
        self._follow_skip_marks()
        self.w_buf = np.zeros(self.woofer.shape, np.float32)
        self.t_buf = np.zeros(self.tweeter.shape, np.float32)
        self.turb_buf = np.zeros(self.tweeter.shape, np.float32)
        # circular buffers, so a recorder that wakes late still gets every frame
        self.psf_stream = Stream.create(self.names["science"], (64, 64), np.float32,
                                        mode=self.stream_mode, cbsize=SCIENCE_CB_FRAMES)
        self.strehl_stream = Stream.create(self.names["strehl"], (2,), np.float32,
                                           mode=self.stream_mode, cbsize=STREHL_CB_FRAMES)
        self.strehl = np.zeros(2, np.float32)
        if self.truth_m2c is not None:
            from .bench.modes import command_to_modes
            try:
                self._truth_maps = command_to_modes(self.truth_m2c, self.bench.mirrors,
                                                    self.bench.aperture)
            except ValueError as exc:
                raise DriverError(f"camera.sim.truth: controller.m2c: {exc}") from None
            self.truth = np.zeros(len(self.truth_m2c), np.float32)
            self._truth_woofer = np.zeros_like(self.truth)      # scratch: no per-frame array
            self.truth_stream = Stream.create(self.names["truth"], self.truth.shape, np.float32,
                                              mode=self.stream_mode, cbsize=STREHL_CB_FRAMES)
        if self.truth_wrapped:
            from .bench.modes import pupil_to_modes, remove_rim_islands, wrap_to_wave
            self._wrap, self._remove_rim_islands = wrap_to_wave, remove_rim_islands
            self._pixel_map, inside = pupil_to_modes(self.truth_m2c, self.bench.mirrors,
                                                     self.bench.aperture)
            self._inside = np.flatnonzero(inside)
            w = np.ravel(self.bench.aperture)[inside].astype(np.float64)
            self._inside_weights = w / w.sum()
            self._wavelength_nm = self.bench_config.wavelength_wfs * 1e9
            if self.truth_wrapped == "rim":
                from .bench.modes import rim_mask
                self._inside_grid = inside.reshape(np.shape(self.bench.aperture))
                self._rim = rim_mask(self._inside_grid)
            self.truth_w = np.zeros(len(self.truth_m2c), np.float32)
            self.wrapped_stream = Stream.create(self.names["truth_wrapped"], self.truth_w.shape,
                                                np.float32, mode=self.stream_mode,
                                                cbsize=STREHL_CB_FRAMES)
        self.period_s = 1.0 / self.bench_config.frame_rate_hz
        self._next = time.perf_counter()
        self._next_follow = self._next + FOLLOW_EVERY_S

    def _open(self, name: str, timeout_s: float = 30.0) -> Stream:
        try:
            return Stream.wait_open(name, timeout_s)
        except StreamError as exc:
            raise DriverError(f"simulated bench: {exc}") from None

    def close(self) -> None:
        for attr in ("_ack_bell", "_src_bell"):       # before their streams close
            b = getattr(self, attr, None)
            if b is not None:
                b.close()
        for attr in ("woofer", "tweeter", "woofer_src", "tweeter_src", "turb", "ack", "skips"):
            s = getattr(self, attr, None)
            if s is not None:
                s.close()
        for attr in ("psf_stream", "strehl_stream", "truth_stream", "wrapped_stream"):
            s = getattr(self, attr, None)
            if s is not None:
                s.close()

    # ------------------------------------------------------------------ lockstep
    def _loop_ack(self):
        if self.ack is None:
            try:
                self.ack = Stream.open(self.names["ack"])
            except StreamError:
                return None
        if self.ack.is_stale():
            self.ack.close()
            self.ack = None
            return None
        return self.ack

    MIRRORS = ("woofer", "tweeter", "woofer_src", "tweeter_src", "turb")

    def _follow_mirrors(self) -> None:
        """Re-open the mirror streams a restarted DM process re-created (``rtcctl restart
        tweeter`` makes a new ``dm01disp``): the optics read the old, deleted file for
        ever otherwise, and lockstep waited out its timeout on every frame."""
        for attr in self.MIRRORS:
            old = getattr(self, attr)
            if old.is_stale():
                new = self._open(old.name)
                if new.shape != old.shape or new.dtype != old.dtype:
                    new.close()
                    raise DriverError(f"simulated bench: {old.name} was re-created as "
                                      f"{new.shape} {new.dtype}, not {old.shape} {old.dtype}")
                old.close()
                setattr(self, attr, new)
                log.info("simulated bench: following the re-created %s", old.name)

    def _follow_skip_marks(self) -> None:
        """(Re-)open the reconstructor's timing stream, where a skipped frame's number
        comes with NaN: ``skips`` is None while there is none."""
        name = self.names.get("recon_time")
        if self.skips is not None and self.skips.is_stale():
            self.skips.close()
            self.skips = None
        if self.skips is None and name is not None:
            try:
                self.skips = Stream.open(name)
            except StreamError:
                pass

    def _wait_for_loop(self, k: int, turb_cnt0: int | None) -> None:
        """Wait until the mirrors hold the answer to frame k - delay and frame k's turbulence."""
        ch_t, ch_w = self.loop_channels
        need_t = need_w = 0
        target = k - self.loop_delay
        ack = self._loop_ack() if target >= 1 else None
        if ack is not None:
            self._ack_bell = _Bell.of(self._ack_bell, ack)
            a = ack.data
            skips = self.skips

            def answered():
                # an answer is to a frame this camera made: one at k or beyond is the
                # previous camera's (after rtcctl restart camera), not one to frame target
                if target <= int(a[0]) < k:
                    return True
                # the reconstructor skipped frame target (no flux, saturated): no answer
                # is coming, the mirrors hold
                return skips is not None and target <= int(skips._cnt1[0]) < k \
                    and np.isnan(skips.data[0])
            if not _Wait.until(answered, self.timeout_s, self._ack_bell):
                self._timed_out(f"the loop's answer to frame {target}")
                return
            if target <= int(a[0]) < k:
                need_t, need_w = int(a[1]), int(a[2])
        ts, ws = self.tweeter_src.data, self.woofer_src.data
        turb_ch = self.turbulence_channel

        def mirrors_ready():
            return (int(ts[ch_t]) >= need_t and int(ws[ch_w]) >= need_w
                    and (turb_cnt0 is None or int(ts[turb_ch]) >= turb_cnt0))
        # the tweeter's combiner writes its source counters after each command it applies
        self._src_bell = _Bell.of(self._src_bell, self.tweeter_src)
        if not _Wait.until(mirrors_ready, self.timeout_s, self._src_bell):
            self._timed_out("the DM combiners")

    def _timed_out(self, what: str) -> None:
        self.lockstep_timeouts += 1
        if worth_logging(self.lockstep_timeouts):
            log.warning("lockstep: no answer from %s within %.1f s (%d times); going on",
                        what, self.timeout_s, self.lockstep_timeouts)

    # ------------------------------------------------------------------ frames
    def read(self, timeout_s: float) -> CameraFrame:
        k = self.frame_number + 1
        now = time.perf_counter()
        if not self.lockstep and self._next - now > timeout_s:
            # a slow free-running bench: the caller gets control back (to see a stop
            # request) instead of sleeping through a whole long frame period
            time.sleep(timeout_s)
            raise CameraTimeout(f"simulated bench: next frame in {self._next - now:.3f} s")
        if now >= self._next_follow:     # a stat of each stream every 0.1 s, not every frame
            self._next_follow = now + FOLLOW_EVERY_S
            self._follow_mirrors()
            self._follow_skip_marks()
        turb = (self.turbulence.command_at(self.bench.time_s) if self.turbulence is not None
                else None)
        if turb is not None and self.bench.time_s < self.turbulence_ramp_s:   # ramping in
            turb *= np.float32(ramp_factor(self.bench.time_s, self.turbulence_ramp_s))
        turb_cnt0 = None
        if turb is not None:
            np.copyto(self.turb_buf, turb, casting="same_kind")
            turb_cnt0 = self.turb.write(self.turb_buf, cnt1=k)
        t0 = time.perf_counter()
        if self.lockstep:
            self._wait_for_loop(k, turb_cnt0)
        else:
            self._pace()
        t1 = time.perf_counter()
        self.woofer.copy_frame(self.w_buf)
        self.tweeter.copy_frame(self.t_buf)
        frame = self.bench.step(self.w_buf, self.t_buf)
        t2 = time.perf_counter()
        self._wait_ms[k % len(self._wait_ms)] = (t1 - t0) * 1e3
        self._step_ms[k % len(self._step_ms)] = (t2 - t1) * 1e3
        now = time.clock_gettime_ns(time.CLOCK_REALTIME)
        self.frame_number = k
        self.psf_stream.write(frame.psf, atime_ns=now, cnt1=k)
        self.strehl[0] = frame.strehl_exact
        self.strehl[1] = frame.strehl_measured
        self._strehls[k % STATUS_RING] = self.strehl
        self.strehl_stream.write(self.strehl, atime_ns=now, cnt1=k)
        if self.truth_stream is not None:     # the mirrors' shapes this frame was made with
            woofer_map, tweeter_map = self._truth_maps
            np.matmul(tweeter_map, self.t_buf.ravel(), out=self.truth)
            self.truth += np.matmul(woofer_map, self.w_buf.ravel(), out=self._truth_woofer)
            self.truth_stream.write(self.truth, atime_ns=now, cnt1=k)
        if self.wrapped_stream is not None:   # the same wavefront, as the WFS sees it
            opd_nm = self.bench.mirrors.opd_m(self.w_buf, self.t_buf).ravel()[self._inside] * 1e9
            if self.truth_wrapped == "rim":
                wrapped = self._remove_rim_islands(opd_nm, self._wavelength_nm, self._inside_grid,
                                             self._rim, self._inside_weights)
            else:
                wrapped = self._wrap(opd_nm, self._wavelength_nm, self._inside_weights)
            np.matmul(self._pixel_map, wrapped.astype(np.float32), out=self.truth_w)
            self.wrapped_stream.write(self.truth_w, atime_ns=now, cnt1=k)
        image = frame.wfs if frame.wfs.dtype == self.dtype else frame.wfs.astype(self.dtype)
        return CameraFrame(image, now, k, 0)

    def _pace(self) -> None:
        now = time.perf_counter()
        if self._next - now > 0.0003:
            time.sleep(self._next - now - 0.0002)
        while time.perf_counter() < self._next:
            pass
        now = time.perf_counter()
        if now - self._next > self.period_s:
            self.late += 1
            self._next = now + self.period_s
        else:
            self._next += self.period_s

    def status(self) -> dict:
        return {"driver": "sim", "mode": "lockstep" if self.lockstep else "free-run",
                "frames": self.frame_number, "loop_delay": self.loop_delay,
                "lockstep_timeouts": self.lockstep_timeouts, "late": self.late,
                "sim_time_s": self.frame_number * self.period_s if self.bench else 0.0,
                "turbulence": self.bench_config.turbulence_mode,
                "bench_step_ms_p50": self._median(self._step_ms),
                "lockstep_wait_ms_p50": self._median(self._wait_ms),
                "photons_per_frame": float(self.bench.photons_per_frame) if self.bench else None,
                "strehl": self._strehl_summary(),
                "truth_rms_nm": (round(float(np.linalg.norm(self.truth)), 3)
                                 if self.truth_stream is not None else None)}

    def _strehl_summary(self) -> dict | None:
        """The 875 nm Strehl ratio, exact and measured, averaged over the last
        STREHL_STATUS_S of bench time; None before the first frame."""
        k = self.frame_number
        if k < 1:
            return None
        n = int(min(k, STATUS_RING, max(1, round(STREHL_STATUS_S / self.period_s))))
        last = np.arange(k - n + 1, k + 1) % STATUS_RING
        exact, measured = self._strehls[last].mean(axis=0)
        return {"exact": round(float(exact), 4), "measured": round(float(measured), 4),
                "frames": n}


    def _median(self, ring: np.ndarray) -> float | None:
        n = min(self.frame_number, len(ring))
        return float(np.median(ring[1:n + 1] if n < len(ring) else ring)) if n else None


def _finite_number(v, integer: bool) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v)) and (not integer or int(v) == v)
    except OverflowError:
        return False


def check_sim_camera(cfg: dict):
    """Check the simulated camera's part of an rtcd configuration without building
    the bench; return its BenchConfig. Raises DriverError naming the key."""
    cam = cfg["camera"]
    sim = dict(cam.get("sim") or {})
    if list(cam["shape"]) != [120, 120]:
        raise DriverError(f"camera.shape {cam['shape']}: the simulated bench makes 120x120 "
                          "frames (OCAM2K 2x2 binning)")
    if list(cfg["dms"]["tweeter"]["shape"]) != [50, 50] or \
            list(cfg["dms"]["woofer"]["shape"]) != [11, 11]:
        raise DriverError("the simulated bench has an 11x11 woofer and a 50x50 tweeter "
                          "(dms.woofer.shape, dms.tweeter.shape)")
    bc = bench_config_from(sim, cam["rate_hz"], cam["dtype"])
    for key in ("lockstep", "truth"):
        if key in sim and not isinstance(sim[key], bool):
            raise SimConfigError(f"camera.sim.{key}", sim[key], "true or false")
    wrapped = sim.get("truth_wrapped", False)
    if not (isinstance(wrapped, bool) or wrapped == "rim"):
        raise SimConfigError("camera.sim.truth_wrapped", wrapped, "true, false or rim")
    if wrapped and not sim.get("truth"):
        raise SimConfigError("camera.sim.truth_wrapped", wrapped, "camera.sim.truth: true as "
                             "well (the wrapped truth is a second fit of the same wavefront)")
    if wrapped and bc.wfs_bandwidth > 0:
        raise SimConfigError("camera.sim.truth_wrapped", wrapped, "false with a WFS band "
                             f"(camera.sim.wfs_bandwidth {bc.wfs_bandwidth}): whole waves are "
                             "hidden only from a monochromatic WFS")
    if sim.get("truth"):
        if cfg["controller"].get("m2c") is None:
            raise SimConfigError("camera.sim.truth", True, "controller.m2c set: the truth is "
                                 "given in the loop's modes")
        if bc.turbulence_mode == "atmosphere":
            raise SimConfigError("camera.sim.truth", True, "turbulence_mode 'lab' or 'none' "
                                 "(the 'atmosphere' turbulence is not a DM command, so its "
                                 "residual in the loop's modes is not known)")
    for key, integer, lo, hi in (("loop_delay", True, 1, 1000),
                                 ("lockstep_timeout_s", False, 1e-9, 10.0),
                                 ("turbulence_ramp_s", False, 0.0, math.inf)):
        if key in sim and not (_finite_number(sim[key], integer) and lo <= sim[key] <= hi):
            raise SimConfigError(f"camera.sim.{key}", sim[key], "a finite " + (
                "integer" if integer else "number") + f" >= {lo:g}" +
                (f" and <= {hi:g}" if hi < math.inf else ""))
    n = cfg["dms"]["channels"]
    ch = sim.get("turbulence_channel", 10)
    loop_ch = cfg["controller"]["tweeter_channel"]
    if not (_finite_number(ch, True) and 0 <= ch < n and ch not in (loop_ch, TEST_CHANNEL)):
        raise SimConfigError("camera.sim.turbulence_channel", ch,
                             f"a DM channel in 0..{n - 1} (dms.channels) other than the "
                             f"loop's (controller.tweeter_channel {loop_ch}) and the test "
                             f"channel {TEST_CHANNEL} (rtcctl calibrate and dataset poke it)")
    if bc.wfs_dtype != cam["dtype"]:
        raise SimConfigError("camera.sim.wfs_dtype", bc.wfs_dtype,
                             f"camera.dtype ({cam['dtype']}): the bench's frames go to that "
                             f"stream (uint16 or float32)")
    return bc


def make_sim_camera(cfg: dict) -> SimCamera:
    """The simulated bench camera for an rtcd configuration."""
    from rtc.config import loop_streams
    cam = cfg["camera"]
    sim = dict(cam.get("sim") or {})
    bc = check_sim_camera(cfg)
    ctl = cfg["controller"]
    truth_m2c = None
    if sim.get("truth"):
        try:
            truth_m2c = np.load(ctl["m2c"], allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise DriverError(f"camera.sim.truth: controller.m2c {ctl['m2c']}: {exc}") from None
    return SimCamera(bc, loop_streams(cfg), cfg["dms"]["tweeter"]["name"],
                     loop_channels=(ctl["tweeter_channel"], ctl["tip_tilt"]["woofer_channel"]),
                     lockstep=sim.get("lockstep", True), loop_delay=sim.get("loop_delay", 1),
                     lockstep_timeout_s=sim.get("lockstep_timeout_s", 1.0),
                     turbulence_channel=sim.get("turbulence_channel", 10),
                     stream_mode=cfg["stream_mode"],
                     turbulence_ramp_s=sim.get("turbulence_ramp_s", 0.0), truth_m2c=truth_m2c,
                     truth_wrapped=sim.get("truth_wrapped", False))
