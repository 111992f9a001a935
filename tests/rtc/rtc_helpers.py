"""Helpers shared by the daemon tests (a unique module name: conftest is not importable)."""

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
