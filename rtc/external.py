"""Your own reconstructor, in your own process, in rtcd's loop.

With ``reconstructor.external: true`` rtcd runs no reconstructor process: its
controller creates the modal stream (``reconstructor.output``, default
``<loop>_modevalWFS``), the tip-tilt stream ``<loop>_ttWFS`` and the timing
stream ``<loop>_recontime``, and integrates what another program writes
there, exactly as it integrates its own reconstructor's output (gains, leak,
modal gains, clip, the tip-tilt loop, ``rtcctl loop close``, telemetry). That
program can be anything that writes ImageStreamIO streams (CACAO, pyMilk, C);
:class:`ExternalReconstructor` is the Python side of it::

    from rtc.external import ExternalReconstructor

    like = "models/shipped/cnn.onnx"          # its preprocessing is used
    with ExternalReconstructor("configs/mine.yaml", preprocess_like=like) as ext:
        while True:
            frame = ext.next_frame()              # the next camera frame
            image = ext.preprocess(frame.data)    # rtcd's crops and normalisation
            modes = my_reconstructor(image)       # (n_modes,) nm of wavefront
            ext.write(modes, tip_tilt=ext.tip_tilt(image))

:meth:`ExternalReconstructor.write` stamps the modal frame with the camera
frame's number (``cnt1``) and acquisition time (``atime``), which the
controller uses for ``loop close --at-frame``, its acknowledgements and its
latency figures; another program should do the same. The loop closes only
while frames arrive (``rtcctl loop close`` is refused after 2 s without one),
and while none arrive the commands hold.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from streams import Reader, Stream

__all__ = ["ExternalReconstructor", "Frame"]


@dataclass
class Frame:
    """One camera frame: a copy of its pixels, its cnt0 and acquisition time (ns)."""

    data: np.ndarray
    cnt0: int
    atime_ns: int


class ExternalReconstructor:
    """Reads the loop's camera frames and writes its modal (and tip-tilt) input.

    Parameters
    ----------
    config : str or dict
        The rtcd configuration file the daemon runs (or its loaded dict), with
        ``reconstructor.external: true``.
    simulate : bool
        Load it as ``rtcd start --simulate`` does.
    preprocess_like : str, optional
        A reconstructor file (``.onnx`` or linear ``.npz``) whose preprocessing
        :meth:`preprocess` applies (crop centres and size, normalisation, dark).
    timeout_s : float
        How long to wait for the camera and for the streams rtcd's controller
        creates.

    Raises
    ------
    ValueError
        The configuration is not one with an external reconstructor.
    streams.StreamTimeout
        A stream did not appear in time (is rtcd running this configuration?).
    """

    def __init__(self, config, *, simulate: bool = False, preprocess_like: str | None = None,
                 timeout_s: float = 30.0):
        from .config import load_config, loop_streams
        cfg = load_config(config, simulate_hardware=simulate) if isinstance(config, str) \
            else config
        if not cfg["reconstructor"]["external"]:
            raise ValueError("this configuration runs rtcd's own reconstructor; set "
                             "reconstructor.external: true for another program to be it")
        self.cfg = cfg
        self.names = loop_streams(cfg)
        self.n_modes = int(np.load(cfg["controller"]["m2c"], mmap_mode="r").shape[0])
        self.tip_tilt_enabled = bool(cfg["controller"]["tip_tilt"]["enabled"])
        self._streams = []
        try:
            self.camera = Reader.wait_for(self.names["input"], timeout_s)
            self.modes = self._open("modes", (self.n_modes,), timeout_s)
            self.tt = self._open("tip_tilt", (2,), timeout_s)
            self.timing = self._open("recon_time", (1,), timeout_s)
        except BaseException:
            self.close()
            raise
        self._frame = np.empty(self.camera.stream.shape, self.camera.stream.dtype)
        self._last = None
        self._pre = None
        if preprocess_like is not None:
            from models.onnx_backend import load_reconstructor
            from models.preprocess import Preprocessor
            params = load_reconstructor(preprocess_like).preprocess_params
            self._pre = Preprocessor(params, self._frame.shape)
            self._image = np.empty(self._pre.output_shape, np.float32)
        self._time_us = np.zeros(1, np.float32)
        self._next_check = time.monotonic() + 1.0

    def _open(self, key: str, shape: tuple, timeout_s: float) -> Stream:
        s = Stream.wait_open(self.names[key], timeout_s)
        self._streams.append(s)
        if s.shape != shape or s.dtype != np.float32:
            raise ValueError(f"stream {self.names[key]} is {s.shape} {s.dtype}; this loop "
                             f"needs {shape} float32")
        return s

    def _follow_outputs(self) -> None:
        """Once a second: an output stream that rtcd re-created (a restarted controller or
        daemon) is re-opened, so the frames go where the controller reads; one that is
        gone (rtcd stopped) raises streams.StreamNotFound naming it, one re-created with
        other frames streams.StreamShapeError."""
        for attr in ("modes", "tt", "timing"):
            old = getattr(self, attr)
            if not old.replaced():
                continue
            new = old.reopen()     # StreamNotFound when gone, StreamShapeError if other
            self._streams = [new if s is old else s for s in self._streams]
            old.close()
            setattr(self, attr, new)

    def next_frame(self, timeout_s: float = 1.0) -> Frame:
        """Wait for the next camera frame (streams.StreamTimeout after ``timeout_s``)."""
        self.camera.wait(timeout_s)
        _, c, _, atime = self.camera.stream.copy_frame_labelled(self._frame)
        self.camera.copied(c)      # a frame that came during the copy is not done twice
        self._last = Frame(self._frame.copy(), c, atime)
        self._t0 = time.perf_counter()
        return self._last

    def preprocess(self, data: np.ndarray) -> np.ndarray:
        """rtcd's preprocessing (dark, four crops, flux normalisation) of ``preprocess_like``:
        a (4, S, S) float32 image (overwritten by the next call)."""
        if self._pre is None:
            raise ValueError("give preprocess_like (a reconstructor file) to preprocess")
        return self._pre(data, out=self._image)

    @staticmethod
    def tip_tilt(image4: np.ndarray) -> np.ndarray:
        """The tip-tilt signal rtcd's reconstructor writes: from the four pupils'
        normalised fluxes of a preprocessed image, (top - bottom, left - right)."""
        from models.preprocess import pupil_fluxes, tip_tilt_signals
        return np.asarray(tip_tilt_signals(pupil_fluxes(image4)), np.float32)

    def write(self, modes, tip_tilt=None, frame: Frame | None = None) -> None:
        """Publish the modal coefficients (nm) of ``frame`` (default: the last one read),
        and its tip-tilt signal, which the tip-tilt loop needs when it is enabled."""
        frame = frame or self._last
        if frame is None:
            raise ValueError("write follows next_frame: no camera frame read yet")
        if time.monotonic() >= self._next_check:
            self._follow_outputs()
            self._next_check = time.monotonic() + 1.0
        modes = np.asarray(modes, np.float32)
        if modes.shape != (self.n_modes,):
            raise ValueError(f"modes must have shape ({self.n_modes},), got {modes.shape}")
        if tip_tilt is None and self.tip_tilt_enabled:
            raise ValueError("the tip-tilt loop is enabled (controller.tip_tilt.enabled): "
                             "write its signal too (tip_tilt=ext.tip_tilt(image))")
        if tip_tilt is not None:
            self.tt.write(np.asarray(tip_tilt, np.float32).reshape(2), atime_ns=frame.atime_ns,
                          cnt1=frame.cnt0)
        self._time_us[0] = (time.perf_counter() - self._t0) * 1e6
        self.timing.write(self._time_us, atime_ns=frame.atime_ns, cnt1=frame.cnt0)
        self.modes.write(modes, atime_ns=frame.atime_ns, cnt1=frame.cnt0)

    def close(self) -> None:
        cam = getattr(self, "camera", None)
        if cam is not None:
            cam.close()
        for s in self._streams:
            s.close()
        self._streams = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
