"""The DM process: combines the 12 channels and drives one mirror.

Creates (or attaches to) ``<name>disp00`` .. ``<name>disp11``; whenever a
channel changes it writes their sum to ``<name>disp`` (CACAO's DM
combination) and sends it to the driver. It blocks on the loop channel's
semaphore, so a loop command goes out at once, and checks the other channels
(calibration pokes, turbulence, flat) every millisecond (every 0.25 ms with the
simulated bench). After each sum it writes ``<name>disp_src``: the cnt0 of
every channel the sum contains, and in its keyword ``CLIPPED`` the actuators the
driver clipped in it (a calibration or dataset job flags the pokes beyond the stroke).

A command with NaN or Inf is refused by the driver and the mirror holds its
last good shape (``<name>disp`` keeps showing it: a refused sum is not
published); a refusing driver, and persistent saturation, which trips it,
are turned by the daemon into an open loop.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from drivers.base import DriverError, SimDMDriver
from models.metadata import load_npy_sha256
from streams import Reader, Stream, StreamError, StreamNotFound

from ..worker import TimingRing, Worker

log = logging.getLogger("rtcd.dm")

CLIPPED_KEYWORD = "CLIPPED"
"""Keyword of ``<name>disp_src``: the actuators the driver clipped in the sum those
counters describe (set before the counters are written)."""


def make_dm_driver(cfg: dict, which: str):
    """The driver named by ``dms.<which>.driver``."""
    d = cfg["dms"][which]
    kind = d["driver"]
    shape = tuple(d["shape"])
    key = f"dms.{which}.driver"
    if kind == "sim":
        return SimDMDriver(shape)
    if kind == "stream":
        from drivers.foreign import StreamDM
        return StreamDM(d["target"], shape)
    if kind == "alpao":
        from drivers.alpao import AlpaoDM
        opts = dict(d.get("alpao") or {})
        return AlpaoDM(config_key=key, **opts)
    if kind == "bmc":
        from drivers.bmc import BmcDM
        opts = dict(d.get("bmc") or {})
        map_file = opts.pop("map_file", None)
        if map_file is not None:
            opts["actuator_map"] = np.load(map_file, allow_pickle=False)
        return BmcDM(config_key=key, **opts)
    raise DriverError(f"{key}: unknown DM driver {kind!r}")


class DMWorker(Worker):
    role = "dm"

    def setup(self) -> None:
        self.which = self.spec["dm"]
        d = self.cfg["dms"][self.which]
        self.shape = tuple(d["shape"])
        self.driver = make_dm_driver(self.cfg, self.which)
        self.driver.open()
        mode, cb = self.cfg["stream_mode"], self.cfg["stream_cb_frames"]
        n = self.cfg["dms"]["channels"]
        self.channels = []
        for k in range(n):
            name = f"{d['name']}disp{k:02d}"
            try:
                s = Stream.open(name)
                if s.shape != self.shape or s.dtype != np.float32:
                    raise DriverError(f"existing channel {name} has shape {s.shape} "
                                      f"{s.dtype}, expected {self.shape} float32")
            except StreamNotFound:
                s = Stream.create(name, self.shape, np.float32, mode=mode, cbsize=cb)
            except StreamError as exc:   # a corrupt file there: say so, then replace it
                log.warning("replacing %s, not a valid stream: %s", name, exc.problem)
                s = Stream.create(name, self.shape, np.float32, mode=mode, cbsize=cb)
            self.channels.append(s)
        self.flat_sha256 = None
        if d.get("flat"):    # the bias the mirror rests at, under every other channel
            flat, self.flat_sha256 = load_npy_sha256(d["flat"])   # names the shape written
            self.channels[0].write(flat.astype(np.float32))
            log.info("flat %s written to %s", d["flat"], self.channels[0].name)
        self.loop_index = (self.cfg["controller"]["tweeter_channel"] if self.which == "tweeter"
                           else self.cfg["controller"]["tip_tilt"]["woofer_channel"])
        self.loop_reader = Reader(self.channels[self.loop_index])
        self.seen = [s.cnt0 for s in self.channels]
        self.out = Stream.create(f"{d['name']}disp", self.shape, np.float32, mode=mode,
                                 cbsize=cb)
        # cnt0 of every channel that went into the last sum, written just before the sum:
        # lets a lockstep simulation know which commands the mirror shape contains
        self.sources = Stream.create(f"{d['name']}disp_src", (n,), np.uint64, mode=mode,
                                     cbsize=cb)
        self.watched_streams = [*self.channels, self.out, self.sources]
        self.src = np.zeros(n, np.uint64)
        self.sum = np.zeros(self.shape, np.float32)
        self.sum64 = np.zeros(self.shape, np.float64)
        self.combine_us = TimingRing()
        self.poll_s = 0.00025 if self.cfg["camera"]["driver"] == "sim" else 0.001
        self.updates = 0
        self.refusing = False
        self.clipped = None       # the CLIPPED keyword of <name>disp_src, set when it changes
        self._combine(time.clock_gettime_ns(time.CLOCK_REALTIME), 0)

    def _combine(self, atime_ns: int, cnt1: int, loop: bool = False) -> None:
        """Sum the channels, send the sum, publish it; ``loop``: the loop's command
        alone changed, which does not wait for the CLIPPED keyword (about 50 us to set; the
        jobs that read it poke with the loop open)."""
        t0 = time.perf_counter()
        for k, s in enumerate(self.channels):
            self.src[k] = s._cnt0[0]
        acc = self.sum
        np.copyto(acc, self.channels[0].data)
        for s in self.channels[1:]:
            np.add(acc, s.data, out=acc)
        np.copyto(self.sum64, acc)
        self.refusing = not self.driver.send(self.sum64)
        if not self.refusing:   # <name>disp says what the mirror holds: not a refused sum
            self.out.write(acc, atime_ns=atime_ns, cnt1=cnt1)
            if not loop and self.driver.saturated_last != self.clipped:   # before the counters
                self.clipped = int(self.driver.saturated_last)
                self.sources.set_keyword(CLIPPED_KEYWORD, self.clipped,
                                         "actuators clipped in this sum")
        # after the sum: whoever sees these counters finds them in dm<XX>disp already
        self.sources.write(self.src, atime_ns=atime_ns, cnt1=cnt1)
        self.updates += 1
        self.combine_us.add((time.perf_counter() - t0) * 1e6)

    def step(self) -> None:
        loop = self.channels[self.loop_index]
        woke = loop.sems.timedwait(self.loop_reader.index, self.poll_s)
        changed = False
        others = False            # a channel besides the loop's changed
        for k, s in enumerate(self.channels):
            c = s._cnt0[0]
            if c != self.seen[k]:
                self.seen[k] = int(c)
                changed = True
                others |= k != self.loop_index
        if changed:
            if woke:
                self._combine(loop.atime_ns, loop.cnt1, loop=not others)
            else:
                self._combine(time.clock_gettime_ns(time.CLOCK_REALTIME), 0)
            self.frames += 1

    def teardown(self) -> None:
        if getattr(self, "loop_reader", None) is not None:
            self.loop_reader.close()
        for s in getattr(self, "channels", []):
            s.close()
        for attr in ("out", "sources"):
            if getattr(self, attr, None) is not None:
                getattr(self, attr).close()
        if getattr(self, "driver", None) is not None:
            self.driver.close()

    def status(self) -> dict:
        if not hasattr(self, "driver"):
            return {}
        return {"dm": self.which, "updates": self.updates, "driver": self.driver.status(),
                "flat_sha256": getattr(self, "flat_sha256", None),
                "tripped": bool(self.driver.tripped), "refusing": bool(self.refusing),
                "combine_us": self.combine_us.summary()}
