"""Fixtures for daemon tests: assets, a private stream/runtime directory, a running rtcd."""

import os
import shutil
import tempfile

import pytest

from rtc_helpers import Rtcd, pid_alive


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
