"""Run ``rtcd start`` as a child process and wait until every process runs.

Used by the experiments and the benchmarks: each gets its own stream and
runtime directories through the environment it passes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

from .client import Client, TransportError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def start(args: list, env: dict, instance: str, runtime_dir: str, log_path: str,
          timeout_s: float = 120.0, cwd: str = ROOT, poll_s: float = 0.2):
    """``rtcd start ARGS`` in the background, run from ``cwd`` (the checkout whose rtcd
    runs, with ``env``'s PYTHONPATH); returns (process, client, log file) once every
    process runs, checked every ``poll_s``.

    Raises
    ------
    RuntimeError
        The daemon exited or did not report every process running within
        ``timeout_s``; the message names the log file, whose tail it quotes.
    """
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "rtc.cli.rtcd", "start", *args], env=env,
                            cwd=cwd, stdout=log, stderr=subprocess.STDOUT)
    client = Client(instance=instance, runtime_dir=runtime_dir, timeout_s=10)
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            try:
                st = client.call("status", timeout_s=2)
                if all(p["state"] == "running" for p in st["processes"].values()):
                    return proc, client, log
            except TransportError:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                stop(proc, client, log)
                with open(log_path) as f:
                    tail = "".join(f.readlines()[-5:]).strip()
                raise RuntimeError(f"rtcd did not start (see {log_path}): {tail}")
            time.sleep(poll_s)
    except BaseException:
        # interrupted while it starts (Ctrl-C, SIGTERM): the caller never gets the process,
        # so it is stopped here, not left running with its workers
        if proc.poll() is None:
            stop(proc, client, log)
        raise


def stop(proc, client, log) -> None:
    """``rtcctl stop``, falling back to SIGTERM and then SIGKILL; close the log."""
    if proc.poll() is not None:
        log.close()
        return
    try:
        client.call("stop", timeout_s=5)
    except Exception:  # noqa: BLE001 - fall back to a signal
        proc.terminate()
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
    log.close()
