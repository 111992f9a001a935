"""Start an rtcd for a benchmark, wait until every process runs, stop it."""

from __future__ import annotations

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from rtc.launch import start, stop  # noqa: E402,F401


def scratch_dir(prefix: str) -> str:
    """A new folder for a benchmark's streams and files, on tmpfs when there is one
    (on disk, page writeback adds jitter to every latency figure)."""
    import tempfile
    return tempfile.mkdtemp(prefix=prefix, dir="/dev/shm" if os.path.isdir("/dev/shm") else None)


def pin_reconstructor(cfg: dict, rt_priority: int = 0) -> None:
    """The instrument's layout on two CPUs: the reconstructor alone on CPU 1 (with
    SCHED_FIFO ``rt_priority`` when > 0), every other process on CPU 0."""
    rec = cfg["reconstructor"].setdefault("process", {})
    rec["cpus"] = [1]
    if rt_priority:
        rec["rt_priority"] = rt_priority
    for sec in (cfg["controller"], cfg["camera"]):
        sec.setdefault("process", {})["cpus"] = [0]
    cfg["dms"] = {w: {"process": {"cpus": [0]}} for w in ("woofer", "tweeter")}
