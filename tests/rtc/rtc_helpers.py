"""Helpers shared by the daemon tests (a unique module name: conftest is not importable)."""

import os
import signal
import subprocess
import sys
import time

import yaml

from rtc.client import Client, TransportError


def write_config(path, assets, **sections):
    cfg = {
        "instance": "test",
        "camera": {"driver": "replay", "rate_hz": 100.0, "replay": {"file": assets["cube"]}},
        "reconstructor": {"model": assets["model"]},
        "controller": {"m2c": assets["m2c"]},
        "supervision": {"heartbeat_s": 0.1},
    }
    for k, v in sections.items():
        if isinstance(v, dict) and isinstance(cfg.get(k), dict):
            cfg[k] = {**cfg[k], **v}
        else:
            cfg[k] = v
    with open(path, "w") as f:
        yaml.safe_dump(cfg, f)
    return str(path)


def write_bench_config(path, **camera_sim):
    """The simulated bench as the camera; the loop uses the calibration in ``cal/``."""
    cfg = {
        "instance": "test",
        "camera": {"driver": "sim", "rate_hz": 2000.0, "sim": {"seed": 1, **camera_sim}},
        "reconstructor": {"model": "cal/linear.npz"},
        "controller": {"m2c": "cal/m2c.npy", "gain": 0.4, "leak": 0.01,
                       "tip_tilt": {"matrix_file": "cal/tt_matrix.json"}},
        "supervision": {"heartbeat_s": 0.2},
    }
    with open(path, "w") as f:
        yaml.safe_dump(cfg, f)
    return str(path)


def processes_mentioning(text):
    """(pid, command line) of the live processes whose command line contains ``text``."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            found.append((int(pid), cmd))
    return found


class Rtcd:
    """An rtcd subprocess for one test."""

    def __init__(self, config, env_dirs, extra_args=()):
        self.env = env_dirs
        self.log_path = os.path.join(env_dirs["root"], "rtcd.log")
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "rtc.cli.rtcd", "start", "--config",
                                      config, *extra_args], stdout=self.log,
                                     stderr=subprocess.STDOUT)
        self.client = Client(instance="test", timeout_s=10)
        self.pids = set()

    def wait_running(self, timeout=40):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"rtcd exited with {self.proc.returncode}:\n{self.logs()}")
            try:
                st = self.client.call("status", timeout_s=2)
                self.pids |= {p["pid"] for p in st["processes"].values() if p.get("pid")}
                if all(p["state"] == "running" for p in st["processes"].values()):
                    return st
            except TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"rtcd did not get running:\n{self.logs()}")

    def call(self, cmd, **args):
        return self.client.call(cmd, **args)

    def logs(self):
        self.log.flush()
        with open(self.log_path) as f:
            return f.read()

    def stop(self):
        if self.proc.poll() is None:
            try:
                self.client.call("stop", timeout_s=5)
            except Exception:  # noqa: BLE001
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.log.close()


def pid_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purposes
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def wait_until(cond, timeout=5.0) -> bool:
    """Poll ``cond()`` every 50 ms until it is true (True) or ``timeout`` s pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False
