"""Helpers shared by the daemon tests (a unique module name: conftest is not importable)."""

import os

import yaml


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
