"""Calibration through the streams: reference, modes, interaction matrix, linear model.

Works the same on the simulated bench and on the instrument: it pokes the
tweeter through its test channel (``dm01disp02``), waits until the combined
shape holds the poke (``dm01disp_src``) and the camera has produced
``settle`` more frames, then averages ``average`` frames of ``camwfs``.

Steps (each with a progress bar):

1. reference: the mean frame with the test channel at zero;
2. modes: the Fourier basis on the tweeter (mode-to-command matrix, um of
   surface per nm RMS of wavefront) from the instrument's geometry model;
3. interaction matrix: push-pull of each mode at ``amplitude_nm``, reduced
   intensities (preprocessed frame minus reference, pupil pixels);
4. linear reconstructor: regularised least squares (the paper's eq. 2) on
   the push-pull measurements, rho chosen on held-out random combinations of
   modes measured the same way (``validation`` of them, RMS ``validation_nm``);
5. tip-tilt: pushes of the woofer's tip and tilt shapes on its test channel
   give the 2x2 matrix from pupil-flux signals to woofer coefficients.

Writes ``m2c.npy``, ``linear.npz``, ``reference.npy``, ``interaction.npy``,
``tt_matrix.json`` and ``calibration.json`` (what was done, with the figures, and
``pokes_clipped``: the tweeter pokes its driver clipped, which should be 0) to the
output folder.

    rtcctl calibrate --out DIR [--modes 1000] [--amplitude-nm 20] [--settle 2] [--average 5]

Averaging matters: at the ND2 flux (about 2e5 photons a frame) a push-pull
matrix from single frames carries enough photon noise to double the
reconstruction error of a 10 nm wavefront; 5 frames a poke bring it close to
the single-frame noise floor.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from models.linear import fit
from models.metadata import mode_description
from models.preprocess import (PreprocessParams, Preprocessor, make_crop_centres,
                               pupil_fluxes, pupil_mask_from_images, suggest_norm_constant,
                               tip_tilt_signals)
from streams import Reader, Stream, StreamTimeout, pid_alive

from .control import woofer_ramps
from .procs.dm import CLIPPED_KEYWORD

HARDWARE_SETTLE = 3
"""Frames published after a poke that may still have been exposed (partly) before it on
the instrument: 1 + the camera's delay from the end of an exposure to its frame in the
stream, in frames, rounded up. The OCAM2K behind the EDT frame grabber delivers a frame
1-2 frame times after its exposure ends (a frame-transfer CCD is read out while the
next one is exposed), so the frame published next after a poke was exposed wholly before
it and the one after that partly. The simulated bench in lockstep has no such delay
(``rtcd calibrate --simulate`` and ``rtcd dataset`` wait 2 and 1). With a 1.5-frame delay,
settle 1 left every frame a mix of two screens, settle 2 half of them."""


class Progress:
    """A one-line progress bar on stderr."""

    def __init__(self, label: str, total: int, stream=sys.stderr):
        self.label, self.total, self.stream = label, max(int(total), 1), stream
        self.t0 = time.monotonic()
        self.done = 0
        self._last = 0.0
        self._tty = hasattr(stream, "isatty") and stream.isatty()
        self._next_pct = 0

    def update(self, n: int = 1) -> None:
        self.done += n
        now = time.monotonic()
        if not self._tty:   # a log file: one line every 25%
            pct = 100 * self.done // self.total
            if pct >= self._next_pct:
                self._next_pct = pct - pct % 25 + 25
                self.stream.write(f"{self.label}: {self.done}/{self.total} "
                                  f"({now - self.t0:.1f} s)\n")
                self.stream.flush()
            return
        if now - self._last > 0.2 or self.done >= self.total:
            self._last = now
            frac = self.done / self.total
            bar = "#" * int(30 * frac)
            el = now - self.t0
            eta = el / frac - el if frac > 0 else 0
            self.stream.write(f"\r{self.label:<22} [{bar:<30}] {self.done}/{self.total} "
                              f"{el:5.1f}s eta {eta:5.1f}s")
            if self.done >= self.total:
                self.stream.write("\n")
            self.stream.flush()


def lock_test_channel(stream: Stream) -> bool:
    """Take the exclusive advisory lock (flock) of a test channel's file for as long as
    this mapping is open (the kernel drops it when the job ends, however it ends);
    False when another job holds it. The daemon refuses to close the loop meanwhile."""
    import fcntl
    try:
        fcntl.flock(stream._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


def test_channel_busy(path) -> bool:
    """Whether a calibration or dataset job holds the lock of the test channel file."""
    import fcntl
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


FAILING_CLEAR_WAIT_S = 1.0
"""How long a job stopping on an error waits for live combiners to take the zeros on the
test channels, s (they take a poke within milliseconds): the job's own timeout (10 s) came
on top of the camera's, so a job whose daemon had died took 20 s to fail."""


CAMERA_CHECK_S = 0.25
"""While a job waits for a camera frame, it looks this often whether the process that
makes the camera stream still runs, s: the daemon dead, it used to wait the whole
timeout (10 s) for a frame nothing would write."""


class CameraGone(StreamTimeout):
    """The process that writes the camera stream is not running: raised within
    :data:`CAMERA_CHECK_S`, not after the timeout; a StreamTimeout for the callers that
    handle the camera's timeout."""


class CombinerGone(TimeoutError):
    """The DM process that would send a test channel's shape to the mirror is not running
    (the daemon died or stopped): raised at once, not after the timeout; a TimeoutError
    for the callers that handle the combiner's timeout."""


class Poker:
    """Applies shapes on DM test channels and collects the camera's answer."""

    def __init__(self, camera: str, tweeter: str, woofer: str, channel: int = 2,
                 settle: int = 2, average: int = 1, timeout_s: float = 10.0):
        self.cam = Reader.wait_for(camera, 60.0)     # a simulated bench takes seconds to build
        self.t_ch = Stream.wait_open(f"{tweeter}disp{channel:02d}", 60.0)
        self.w_ch = Stream.wait_open(f"{woofer}disp{channel:02d}", 60.0)
        self.t_src = Stream.wait_open(f"{tweeter}disp_src", 60.0)
        self.w_src = Stream.wait_open(f"{woofer}disp_src", 60.0)
        for ch in (self.t_ch, self.w_ch):   # one job at a time on a test channel
            if not lock_test_channel(ch):
                self.cam.close()
                for s in (self.t_ch, self.w_ch, self.t_src, self.w_src):
                    s.close()
                raise BlockingIOError(f"another calibration or dataset job is poking "
                                      f"{ch.name}: one at a time (each resets the other's "
                                      "pokes)")
        self.channel = channel
        self.settle = int(settle)
        self.average = int(average)
        self.timeout_s = timeout_s
        self.clipped = 0          # tweeter actuators clipped in the last shape applied
        self.pokes_clipped = 0    # tweeter shapes applied with an actuator clipped
        self.frame = np.empty(self.cam.stream.shape, np.float64)
        self.buf = np.empty(self.cam.stream.shape, self.cam.stream.dtype)
        self.frames_used = 0

    def _apply(self, ch: Stream, src: Stream, shape_um: np.ndarray) -> int:
        """Write the shape and wait for the combiner to send it; the actuators the DM's
        driver clipped in that sum (its stroke, with the flat and the other channels)."""
        cnt = ch.write(np.ascontiguousarray(shape_um, dtype=np.float32).reshape(ch.shape))
        self._wait_taken([(ch, src, cnt)], "the poke on {}")
        return int(src.keywords.get(CLIPPED_KEYWORD, 0))

    def _wait_taken(self, pokes: list, what: str, timeout_s: float | None = None) -> None:
        """Wait until each ``(channel, its disp_src, cnt0 written)`` is in its combiner's
        sum; TimeoutError naming ``what`` (formatted with the channel's name) after
        ``timeout_s`` (default the Poker's) for them all. A channel whose combiner is not
        running (the process that made its disp_src is gone) is not waited for: after the
        live ones, CombinerGone naming it."""
        end = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        gone = []
        for ch, src, cnt in pokes:
            check_owner = 0.0           # whether its process runs: at once, then every 10 ms
            while int(src.data[self.channel]) < cnt:
                now = time.monotonic()
                if now >= check_owner:
                    pid = _gone_owner(src)
                    if pid is not None:
                        gone.append(f"{what.format(ch.name)}: its DM process (pid {pid}, "
                                    f"which writes {src.name}) is not running")
                        break
                    check_owner = now + 0.01
                if now > end:
                    raise TimeoutError(f"the DM combiner did not take {what.format(ch.name)}")
                time.sleep(50e-6)
        if gone:
            raise CombinerGone("the DM combiner did not take " + "; nor ".join(gone))

    def measure(self, tweeter_um=None, woofer_um=None) -> np.ndarray:
        """Mean camera frame (float64) with these test-channel shapes applied."""
        if tweeter_um is not None:
            self.clipped = self._apply(self.t_ch, self.t_src, tweeter_um)
            self.pokes_clipped += self.clipped > 0
        if woofer_um is not None:
            self._apply(self.w_ch, self.w_src, woofer_um)
        start = self.cam.stream.cnt0
        # the poke is in the mirror's shape now; the frames up to start + settle may have
        # been exposed before (settle 1 on a camera without delay: the frame it was
        # exposing; on the instrument see HARDWARE_SETTLE), so the first frame used is
        # start + settle + 1 (a frame the camera skipped only makes it later)
        while self.cam.last_cnt0 < start + self.settle:
            self._camera_frame(copy=False)
        self.frame[:] = 0
        for _ in range(self.average):
            self.frame += self._camera_frame(copy=True)
        self.frames_used += self.settle + self.average
        return self.frame / self.average

    def _camera_frame(self, copy: bool):
        """The camera's next frame (a copy in ``self.buf`` with ``copy``, else its cnt0)
        within the Poker's timeout, StreamTimeout after it; CameraGone as soon as the
        process that writes the camera stream (:func:`_gone_owner`) is seen not to run."""
        end = time.monotonic() + self.timeout_s
        while True:
            wait = max(1e-3, min(CAMERA_CHECK_S, end - time.monotonic()))
            try:
                return self.cam.read(wait, out=self.buf) if copy else self.cam.wait(wait)
            except StreamTimeout:
                if time.monotonic() >= end:
                    raise StreamTimeout(self.cam.name, f"no new frame within "
                                        f"{self.timeout_s:g} s (cnt0 = "
                                        f"{self.cam.stream.cnt0})") from None
                pid = _gone_owner(self.cam.stream)
                if pid is not None:
                    raise CameraGone(self.cam.name, f"no new frame: the process that "
                                     f"writes it (pid {pid}) is not running (rtcd stopped "
                                     "or died?)") from None

    def clear(self, timeout_s: float | None = None) -> None:
        """Zero both test channels, then wait (up to ``timeout_s``, default the Poker's)
        for the combiners that run to send them (both are written first: with the daemon
        dead, the tweeter's wait used to time out with the woofer's poke still on its
        channel)."""
        pokes = [(ch, src, ch.write(np.zeros(ch.shape, np.float32)))
                 for ch, src in ((self.t_ch, self.t_src), (self.w_ch, self.w_src))]
        self._wait_taken(pokes, "the zeros on {} (no rtcd running?); the channel holds them",
                         timeout_s)
        self.clipped = 0

    def __enter__(self) -> "Poker":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        """:meth:`close`, ``failing`` when an exception is on its way out."""
        self.close(failing=exc_type is not None)

    def close(self, failing: bool = False) -> None:
        """Zero the test channels and let go of the streams. With ``failing`` (the job is
        stopping on an error), a combiner that does not take the zeros is a warning, not
        an error: the error that stopped the job (the camera's frames stopped: the daemon
        died) is the one to tell, and it was replaced by this one after 10 s more. The
        zeros are then waited for :data:`FAILING_CLEAR_WAIT_S` at most, and not at all on
        a combiner whose process is gone, so the job fails within about the camera's
        timeout (it took both timeouts, 20 s)."""
        try:
            self.clear(min(self.timeout_s, FAILING_CLEAR_WAIT_S) if failing else None)
        except TimeoutError as exc:
            if not failing:
                raise
            print(f"warning: {exc}", file=sys.stderr)
        finally:
            self.cam.close()
            for s in (self.t_ch, self.w_ch, self.t_src, self.w_src):
                s.close()


def _gone_owner(stream: Stream) -> int | None:
    """The pid of the process that writes ``stream`` when that process no longer runs;
    None when it runs or is not known. The writer is the one its frames record
    (semWritePID: another program may write a stream it did not make, and a milk
    stream outlives its creator), else, for a stream never written, the header's
    ownerPID."""
    writers = {int(p) for p in stream.sem_write_pid if p > 0}
    if writers:
        return None if any(pid_alive(p) for p in writers) else min(writers)
    pid = int(stream.header["ownerPID"])
    return pid if pid > 0 and not pid_alive(pid) else None


def calibrate(out_dir: str, n_modes: int = 1000, amplitude_nm: float = 20.0, settle: int = 2,
              average: int = 5, reference_frames: int = 50, validation: int = 200,
              validation_nm: float = 10.0, camera: str = "camwfs", tweeter: str = "dm01",
              woofer: str = "dm00", pupil_separation_px: float = 60.0, seed: int = 0,
              tt_amplitude_um: float = 0.05, rhos=None) -> dict:
    """Run the whole calibration; return the summary written to calibration.json."""
    from drivers.bench.modes import make_fourier_modes
    os.makedirs(out_dir, exist_ok=True)
    t_start = time.monotonic()
    poker = Poker(camera, tweeter, woofer, settle=settle, average=average)
    summary = {"n_modes": n_modes, "amplitude_nm": amplitude_nm, "settle": settle,
               "average": average, "camera": camera, "tweeter": tweeter, "woofer": woofer}
    with poker:      # the test channels zeroed at the end, also on an error
        poker.clear()
        # 1. reference
        bar = Progress("reference", reference_frames)
        frames = []
        for _ in range(reference_frames):
            frames.append(poker.measure().copy())
            bar.update()
        frames = np.array(frames)
        ref_frame = frames.mean(axis=0)
        shape = ref_frame.shape
        centres = make_crop_centres(shape, pupil_separation_px)
        norm = suggest_norm_constant(frames.astype(np.float32), centres)
        params = PreprocessParams(crop_centres=centres, crop_size=64, norm_constant=norm)
        pre = Preprocessor(params, shape)
        reference = pre(ref_frame.astype(np.float32)).copy()
        mask = pupil_mask_from_images(reference)
        np.save(os.path.join(out_dir, "reference.npy"), ref_frame.astype(np.float32))
        # 2. modes
        t0 = time.monotonic()
        basis = make_fourier_modes(n_modes)
        m2c = basis.m2c.astype(np.float32)
        np.save(os.path.join(out_dir, "m2c.npy"), m2c)
        summary["modes_s"] = round(time.monotonic() - t0, 2)
        t_shape = poker.t_ch.shape
        # 3. push-pull interaction matrix (as preprocessed images)
        bar = Progress("interaction matrix", n_modes)
        push_pull = np.empty((n_modes,) + reference.shape, np.float32)
        for k in range(n_modes):
            cmd = (amplitude_nm * m2c[k]).reshape(t_shape)
            plus = pre(poker.measure(cmd).astype(np.float32)).copy()
            minus = pre(poker.measure(-cmd).astype(np.float32)).copy()
            push_pull[k] = (plus - minus) / (2.0 * amplitude_nm)
            bar.update()
        poker.clear()
        np.save(os.path.join(out_dir, "interaction.npy"), push_pull[:, mask])
        # 4. linear reconstructor: training set = +-amplitude pokes as images, rho on held-out
        x_train = np.concatenate([reference + amplitude_nm * push_pull,
                                  reference - amplitude_nm * push_pull])
        y_train = np.concatenate([amplitude_nm * np.eye(n_modes, dtype=np.float32),
                                  -amplitude_nm * np.eye(n_modes, dtype=np.float32)])
        rng = np.random.default_rng(seed)
        bar = Progress("validation screens", validation)
        x_val = np.empty((validation,) + reference.shape, np.float32)
        y_val = rng.standard_normal((validation, n_modes)).astype(np.float32)
        y_val *= validation_nm / np.sqrt(np.mean(y_val ** 2, axis=1, keepdims=True) * n_modes)
        for i in range(validation):
            x_val[i] = pre(poker.measure((y_val[i] @ m2c).reshape(t_shape)).astype(np.float32))
            bar.update()
        poker.clear()
        modes = mode_description("fourier", n_modes, m2c=m2c)
        model, rho, val_rms = fit(x_train, y_train, rhos, x_val, y_val, reference=reference,
                                  valid_mask=mask, preprocess_params=params, modes=modes,
                                  metadata={"calibration": "push-pull",
                                            "amplitude_nm": amplitude_nm})
        model.save(os.path.join(out_dir, "linear.npz"))
        summary.update({"rho": float(rho), "validation_rms_nm": float(val_rms),
                        "validation_input_rms_nm": validation_nm,
                        "n_valid_pixels": int(mask.sum()), "norm_constant": norm})
        # 5. tip-tilt: woofer ramps -> pupil-flux signals
        w_modes = woofer_ramps(poker.w_ch.shape)
        sig = np.empty((2, 2))
        for j in range(2):
            s = []
            for sign in (1.0, -1.0):
                img = pre(poker.measure(woofer_um=(sign * tt_amplitude_um * w_modes[j])
                                        .reshape(poker.w_ch.shape)).astype(np.float32))
                s.append(np.array(tip_tilt_signals(pupil_fluxes(img))))
            sig[:, j] = (s[0] - s[1]) / (2 * tt_amplitude_um)   # signal per um of shape j
        poker.clear()
        tt_matrix = np.linalg.pinv(sig)   # signals -> woofer coefficients (um)
        with open(os.path.join(out_dir, "tt_matrix.json"), "w") as f:
            json.dump({"matrix": tt_matrix.tolist(), "signals_per_um": sig.tolist()}, f,
                      indent=1)
        summary["tt_matrix"] = tt_matrix.tolist()
        summary["frames_used"] = poker.frames_used
        summary["pokes_clipped"] = poker.pokes_clipped   # beyond the stroke about the flat
    summary["seconds"] = round(time.monotonic() - t_start, 1)
    with open(os.path.join(out_dir, "calibration.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary
