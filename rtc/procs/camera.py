"""The camera process: reads frames from its driver and writes the camera stream."""

from __future__ import annotations

import logging
import time

import numpy as np

from drivers.base import CameraTimeout, DriverError, worth_logging
from streams import Stream

from ..worker import TimingRing, Worker

log = logging.getLogger("rtcd.camera")


def make_camera_driver(cfg: dict):
    """The camera driver named by ``camera.driver``."""
    cam = cfg["camera"]
    kind = cam["driver"]
    dtype = np.dtype(cam["dtype"])
    if kind == "replay":
        from drivers.replay import ReplayCamera, load_cube
        cube = load_cube(cam["replay"]["file"])
        if list(cube.shape[1:]) != cam["shape"]:
            raise DriverError(f"camera.replay.file {cam['replay']['file']}: frames of shape "
                              f"{cube.shape[1:]}, camera.shape is {cam['shape']}")
        return ReplayCamera(cube, cam["rate_hz"], dtype,
                            name=f"camera.replay.file {cam['replay']['file']}")
    if kind == "ocam2k":
        from drivers.ocam2k import OCAM2KCamera
        opts = dict(cam.get("ocam2k") or {})
        if "descrambling_file" not in opts:
            raise DriverError("camera.ocam2k.descrambling_file: required for the OCAM2K driver")
        return OCAM2KCamera(config_key="camera.driver", **opts)
    if kind == "sim":
        from drivers.simcam import make_sim_camera
        return make_sim_camera(cfg)
    raise DriverError(f"camera.driver {kind!r} has no camera process")


class CameraWorker(Worker):
    role = "camera"

    def setup(self) -> None:
        cam = self.cfg["camera"]
        self.driver = make_camera_driver(self.cfg)
        self.driver.open()
        self.out = Stream.create(cam["stream"], tuple(cam["shape"]), np.dtype(cam["dtype"]),
                                 cbsize=cam["cbsize"], mode=self.cfg["stream_mode"])
        self.watched_streams = [self.out]   # deleted or replaced: no one sees the frames
        self.skipped = 0
        self.write_us = TimingRing()
        self.timeouts_in_row = 0

    def step(self) -> None:
        try:
            # a few frame periods of the driver's current rate (a fixed 0.1 s timed out
            # every read of an OCAM2K run slower than 10 frames/s)
            frame = self.driver.read(timeout_s=self.driver.frame_timeout_s)
        except CameraTimeout as exc:
            # the driver's words (the frame grabber timed out, the same frame again): the
            # camera process said nothing while the camera sent no frame
            self.stalls += 1
            self.timeouts_in_row += 1
            if worth_logging(self.timeouts_in_row):
                log.warning("%s (%d timeouts in a row)", exc, self.timeouts_in_row)
            return
        if self.timeouts_in_row:
            log.info("camera frames again after %d timeouts", self.timeouts_in_row)
            self.timeouts_in_row = 0
        t0 = time.perf_counter()
        number = frame.frame_number if frame.sequence is None else frame.sequence
        self.out.write(frame.image, atime_ns=frame.acquisition_time_ns,
                       cnt1=number & 0xFFFFFFFFFFFFFFFF)   # uint64 in the stream
        self.write_us.add((time.perf_counter() - t0) * 1e6)
        self.skipped += frame.skipped
        self.frames += 1

    def teardown(self) -> None:
        if getattr(self, "driver", None) is not None:
            self.driver.close()
        if getattr(self, "out", None) is not None:
            self.out.close()

    def status(self) -> dict:
        d = getattr(self, "driver", None)
        return {"stream": self.cfg["camera"]["stream"], "skipped": getattr(self, "skipped", 0),
                "write_us": self.write_us.summary() if hasattr(self, "write_us") else None,
                "driver": d.status() if d is not None else None}
