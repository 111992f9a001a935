"""The runtime directory of the sockets is refused when another user could replace them."""

import os
import subprocess
import sys

import pytest
import yaml

from rtc.paths import RuntimeDirError, runtime_dir, runtime_dir_problem


def test_a_world_writable_directory_is_refused(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    os.chmod(d, 0o777)
    with pytest.raises(RuntimeDirError, match=r"writable by every user \(mode 0777\)"):
        runtime_dir(str(d))
    os.chmod(d, 0o1777)                   # sticky: others may still create the socket names
    with pytest.raises(RuntimeDirError, match="writable by every user"):
        runtime_dir(str(d))


def test_a_group_may_share_it_and_a_new_one_is_private(tmp_path):
    d = tmp_path / "shared"
    d.mkdir()
    os.chmod(d, 0o770)
    assert runtime_dir(str(d)) == d
    new = tmp_path / "new" / "run"
    assert runtime_dir(str(new)) == new
    assert new.stat().st_mode & 0o777 == 0o700


def test_another_user_s_default_directory_is_refused_a_given_one_is_not(tmp_path,
                                                                       monkeypatch):
    d = tmp_path / "theirs"
    d.mkdir(mode=0o750)
    owner = d.stat().st_uid
    monkeypatch.setattr(os, "geteuid", lambda: owner + 4242)     # as if we were another user
    # as /tmp/rtcd-<uid>, made by someone else first: refused
    assert f"belongs to uid {owner}, not to this user" in runtime_dir_problem(d, True)
    # given explicitly (the service's directory, shared with its group): used
    assert runtime_dir_problem(d) is None
    assert runtime_dir(str(d)) == d


def test_a_file_in_its_place_is_named(tmp_path):
    f = tmp_path / "run"
    f.write_text("")
    with pytest.raises(RuntimeDirError, match="exists and is not a directory"):
        runtime_dir(str(f))


def test_rtcd_and_rtcctl_refuse_it_with_one_line(tmp_path, assets):
    d = tmp_path / "open"
    d.mkdir()
    os.chmod(d, 0o777)
    shm = tmp_path / "shm"
    shm.mkdir()
    cfg = tmp_path / "rtcd.yaml"
    cfg.write_text(yaml.safe_dump({
        "instance": "test", "stream_dir": str(shm), "runtime_dir": str(d),
        "camera": {"driver": "replay", "rate_hz": 100.0, "replay": {"file": assets["cube"]}},
        "reconstructor": {"model": assets["model"]}, "controller": {"m2c": assets["m2c"]}}))
    env = dict(os.environ, MILK_SHM_DIR=str(shm))
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcd", "start", "--config", str(cfg)],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 1, r.stderr
    assert "writable by every user" in r.stderr and "Traceback" not in r.stderr
    assert os.listdir(d) == [] and os.listdir(shm) == []
    r = subprocess.run([sys.executable, "-m", "rtc.cli.rtcctl", "--runtime-dir", str(d),
                        "status"], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 1 and "rtcctl: runtime directory" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
