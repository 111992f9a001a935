"""Shared fixtures: every test gets its own stream directory on tmpfs."""

import os
import shutil
import tempfile

import pytest


def _tmpfs_root():
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None


@pytest.fixture
def shm_dir(monkeypatch):
    """A private MILK_SHM_DIR on tmpfs, removed after the test."""
    d = tempfile.mkdtemp(prefix="rtcd-test-", dir=_tmpfs_root())
    monkeypatch.setenv("MILK_SHM_DIR", d)
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(autouse=True)
def _private_runtime_dir(monkeypatch):
    """Every test's default runtime directory is its own (RTCD_RUNTIME_DIR): tests that
    build a daemon or a client without one made /tmp/rtcd-<uid> and left it behind. A
    test's own setting (rtc_env's, monkeypatch) still wins."""
    d = tempfile.mkdtemp(prefix="rtcd-run-")
    monkeypatch.setenv("RTCD_RUNTIME_DIR", d)
    yield d
    shutil.rmtree(d, ignore_errors=True)
