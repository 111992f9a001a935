"""Fixtures for daemon tests: assets, a private stream/runtime directory, a running rtcd."""

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import pytest

from rtc.client import Client, TransportError


@pytest.fixture(scope="session")
def assets(tmp_path_factory):
    """Synthetic replay cube, fitted linear model (20 modes) and m2c."""
    from rtc.demo import make_assets
    d = tmp_path_factory.mktemp("assets")
    return make_assets(str(d), n_modes=20, n_frames=64, seed=3)


@pytest.fixture
def rtc_env(monkeypatch):
    """Private MILK_SHM_DIR and RTCD_RUNTIME_DIR on tmpfs; checks nothing is left behind."""
    root = tempfile.mkdtemp(prefix="rtcd-e2e-", dir="/dev/shm" if os.path.isdir("/dev/shm")
                            else None)
    shm, run = os.path.join(root, "shm"), os.path.join(root, "run")
    os.makedirs(shm)
    os.makedirs(run)
    monkeypatch.setenv("MILK_SHM_DIR", shm)
    monkeypatch.setenv("RTCD_RUNTIME_DIR", run)
    monkeypatch.delenv("RTCD_INSTANCE", raising=False)
    yield {"root": root, "shm": shm, "run": run}
    shutil.rmtree(root, ignore_errors=True)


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


@pytest.fixture
def rtcd_factory(rtc_env):
    """Start rtcd instances; at teardown stop them and check nothing is left."""
    started = []

    def start(config, extra_args=()):
        d = Rtcd(config, rtc_env, extra_args)
        started.append(d)
        return d

    yield start
    for d in started:
        d.stop()
        assert d.proc.returncode == 0, d.logs()
        left = [p for p in d.pids if pid_alive(p)]
        assert not left, f"processes left behind: {left}"
    assert os.listdir(rtc_env["shm"]) == [], "stream files left behind"
    assert os.listdir(rtc_env["run"]) == [], "runtime files left behind"
