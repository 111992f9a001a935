"""Starting, watching and stopping the rtcd processes."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("rtcd.supervisor")


RATE_WINDOW_S = 3.0
"""The frame rate in status is measured over about this many seconds."""


COUNTERS = ("missed", "skipped")
"""The frames a process's status counts as dropped (the reconstructor's and the
controller's ``missed``, the camera's ``skipped``), kept over its lifetimes by
:meth:`Child.note_counters` for status's ``dropped_total``."""


@dataclass
class Child:
    """One supervised process."""

    name: str
    role: str
    spec: dict
    popen: subprocess.Popen | None = None
    state: str = "new"           # new, starting, running, exited, crashed, stopped
    restarts: int = 0            # after a crash (on-failure): what max_restarts limits
    manual_restarts: int = 0     # rtcctl restart
    exit_code: int | None = None
    last_status: dict = field(default_factory=dict)
    last_seen: float = 0.0
    started_at: float = 0.0
    pids: list = field(default_factory=list)
    killed: bool = False         # SIGKILLed while being stopped (rtcctl restart)
    rate_samples: list = field(default_factory=list)   # (monotonic s, frames) of recent statuses
    counted: dict = field(default_factory=dict)   # COUNTERS: the last value reported
    counted_before: dict = field(default_factory=dict)   # COUNTERS: earlier lifetimes' sums

    def note_counters(self, status: dict) -> None:
        """Keep :data:`COUNTERS` over the process's restarts and `rtcctl reset-stats`
        (each starts a process's own count at 0 again): a count lower than the last
        one reported adds the last one to what came before."""
        for key in COUNTERS:
            v = status.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            last = self.counted.get(key, 0)
            if v < last:
                self.counted_before[key] = self.counted_before.get(key, 0) + last
            self.counted[key] = v

    def counter_total(self, key: str):
        """``key`` counted since rtcd started (None before the process reported it)."""
        if key not in self.counted:
            return None
        return self.counted_before.get(key, 0) + self.counted[key]

    def note_frames(self, frames, now: float) -> None:
        """Keep the frame counts of the last few seconds' statuses (for a recent rate)."""
        if not isinstance(frames, (int, float)):
            return
        if self.rate_samples and frames < self.rate_samples[-1][1]:
            self.rate_samples.clear()          # a restarted process counts from 0
        self.rate_samples.append((now, frames))
        while len(self.rate_samples) > 2 and now - self.rate_samples[0][0] > RATE_WINDOW_S:
            self.rate_samples.pop(0)

    def recent_rate(self) -> float | None:
        """Frames per second over the last RATE_WINDOW_S (None before two statuses)."""
        if len(self.rate_samples) < 2:
            return None
        (t0, f0), (t1, f1) = self.rate_samples[0], self.rate_samples[-1]
        return (f1 - f0) / (t1 - t0) if t1 > t0 else None

    @property
    def pid(self):
        return self.popen.pid if self.popen else None

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None


def child_specs(cfg: dict, ep: dict) -> list:
    """The processes of a configuration, in start order (DMs first, camera last)."""
    common = {"config": cfg, "workers_endpoint": ep["workers"],
              "heartbeat_s": cfg["supervision"]["heartbeat_s"],
              "stream_dir": cfg["stream_dir"] or os.environ.get("MILK_SHM_DIR"),
              "log_level": logging.getLevelName(logging.getLogger("rtcd").getEffectiveLevel())}
    out = []
    for which in ("woofer", "tweeter"):
        if cfg["dms"][which]["driver"] != "external":   # external: another program's DM app
            out.append({**common, "name": which, "role": "dm", "dm": which,
                        "process": cfg["dms"][which]["process"]})
    rec = cfg["reconstructor"]
    if rec["model"] is not None or rec["external"]:   # neither: camera and DMs only
        if cfg["controller"]["enabled"]:
            out.append({**common, "name": "controller", "role": "controller",
                        "process": cfg["controller"]["process"]})
        if not rec["external"]:          # external: another program reconstructs
            out.append({**common, "name": "reconstructor", "role": "reconstructor",
                        "process": rec["process"]})
    if cfg["camera"]["driver"] != "stream":
        out.append({**common, "name": "camera", "role": "camera",
                    "process": cfg["camera"]["process"]})
    return out


def child_env(threads: int, stream_dir: str | None) -> dict:
    """The environment of a Python process rtcd starts (a worker, a recording): this
    tree first on its path, its stream directory, its BLAS pools sized before numpy
    loads there."""
    env = dict(os.environ)
    n = str(threads)
    env.update({"OPENBLAS_NUM_THREADS": n, "OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n})
    if stream_dir:
        env["MILK_SHM_DIR"] = stream_dir
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                else "")
    return env


class Supervisor:
    """Starts the children as ``python -m rtc.worker SPEC``, watches, stops them."""

    def __init__(self, specs: list, runtime_dir: str, instance: str, restart_policy: str,
                 max_restarts: int):
        self.children = {s["name"]: Child(s["name"], s["role"], s) for s in specs}
        self.runtime_dir = Path(runtime_dir)
        self.instance = instance
        self.restart_policy = restart_policy
        self.max_restarts = max_restarts
        self.on_spawn = None     # called with each new child's PID

    def spawn(self, child: Child) -> None:
        spec_path = self.runtime_dir / f"{self.instance}.{child.name}.json"
        spec_path.write_text(json.dumps({**child.spec, "daemon_pid": os.getpid()}))
        env = child_env(child.spec["process"]["threads"], child.spec.get("stream_dir"))
        child.popen = subprocess.Popen([sys.executable, "-m", "rtc.worker", str(spec_path)],
                                       env=env, stdin=subprocess.DEVNULL)
        child.pids.append(child.popen.pid)
        if self.on_spawn is not None:
            self.on_spawn(child.popen.pid)
        child.state = "starting"
        child.exit_code = None
        child.started_at = time.monotonic()
        log.info("started %s (pid %d)", child.name, child.popen.pid)

    def poll(self) -> list:
        """Children that exited since the last poll, as (child, code)."""
        gone = []
        for c in self.children.values():
            if c.popen is not None and c.state in ("starting", "running"):
                code = c.popen.poll()
                if code is not None:
                    c.exit_code = code
                    c.state = "exited" if code == 0 else "crashed"
                    gone.append((c, code))
        return gone

    def may_restart(self, child: Child) -> bool:
        return self.restart_policy == "on-failure" and child.restarts < self.max_restarts

    def begin_terminate(self, child: Child) -> bool:
        """SIGTERM ``child`` and mark it stopping, without waiting (the daemon goes on
        serving; :meth:`finish_terminate` completes it). False if it was not running."""
        p = child.popen
        if p is None or p.poll() is not None:
            return False
        p.send_signal(signal.SIGTERM)
        child.state = "stopping"
        return True

    def finish_terminate(self, child: Child, since: float, grace_s: float = 3.0) -> bool:
        """One step of stopping a child :meth:`begin_terminate` signalled at monotonic
        ``since``: True once it has exited (state "stopped"); SIGKILL once ``grace_s``
        has passed."""
        p = child.popen
        if p.poll() is None:
            if time.monotonic() - since < grace_s:
                return False
            if not child.killed:
                log.warning("%s did not stop in %.1f s: killing it", child.name, grace_s)
                p.kill()
                child.killed = True
            try:
                p.wait(0.05)
            except subprocess.TimeoutExpired:
                return False
        child.killed = False
        child.exit_code = p.returncode
        child.state = "stopped"
        return True

    def terminate_all(self, order: list, grace_s: float = 3.0) -> None:
        """SIGTERM every child (in ``order``), then wait for all; kill what is left."""
        running = [self.children[n] for n in order if n in self.children]
        for c in running:
            if c.alive():
                c.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for c in running:
            if c.popen is None:
                continue
            try:
                c.popen.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.1f s: killing it", c.name, grace_s)
                c.popen.kill()
                c.popen.wait(2)
            c.exit_code = c.popen.returncode
            c.state = "stopped"

    def all_pids(self) -> set:
        return {pid for c in self.children.values() for pid in c.pids}
