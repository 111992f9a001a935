"""Start an rtcd for a benchmark, wait until every process runs, stop it."""

from __future__ import annotations

import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from rtc.client import Client, TransportError  # noqa: E402


def start(args: list, env: dict, instance: str, runtime_dir: str, log_path: str,
          timeout_s: float = 120.0):
    """``rtcd start ARGS`` in the background; returns (process, client, log file)."""
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "rtc.cli.rtcd", "start", *args], env=env,
                            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
    client = Client(instance=instance, runtime_dir=runtime_dir, timeout_s=10)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            st = client.call("status", timeout_s=2)
            if all(p["state"] == "running" for p in st["processes"].values()):
                return proc, client, log
        except TransportError:
            pass
        if time.monotonic() > deadline or proc.poll() is not None:
            stop(proc, client, log)
            raise RuntimeError(f"rtcd did not start; see {log_path}")
        time.sleep(0.2)


def stop(proc, client, log) -> None:
    try:
        client.call("stop", timeout_s=5)
    except Exception:  # noqa: BLE001 - fall back to a signal
        proc.terminate()
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()
