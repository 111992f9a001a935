"""Where rtcd puts its sockets: the runtime directory and endpoints."""

from __future__ import annotations

import os
from pathlib import Path


def runtime_dir(configured: str | None = None) -> Path:
    """The runtime directory, resolved now.

    ``configured`` (the config's ``runtime_dir``), else ``$RTCD_RUNTIME_DIR``,
    else ``$XDG_RUNTIME_DIR/rtcd``, else ``/tmp/rtcd-<uid>``. Created with mode
    0700 when missing: the ipc sockets inside are guarded by its permissions.
    """
    if configured:
        d = Path(configured)
    elif os.environ.get("RTCD_RUNTIME_DIR"):
        d = Path(os.environ["RTCD_RUNTIME_DIR"])
    elif os.environ.get("XDG_RUNTIME_DIR"):
        d = Path(os.environ["XDG_RUNTIME_DIR"]) / "rtcd"
    else:
        d = Path(f"/tmp/rtcd-{os.getuid()}")
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    return d


def endpoints(instance: str, configured_dir: str | None = None,
              request: str | None = None, publish: str | None = None) -> dict:
    """The request, publish and worker endpoints of an instance."""
    d = runtime_dir(configured_dir)
    return {
        "request": request or f"ipc://{d}/{instance}.ctl",
        "publish": publish or f"ipc://{d}/{instance}.pub",
        "workers": f"ipc://{d}/{instance}.workers",
        "runtime_dir": str(d),
    }


def ipc_path(endpoint: str) -> str | None:
    """Filesystem path of an ipc:// endpoint, None for other transports."""
    return endpoint[len("ipc://"):] if endpoint.startswith("ipc://") else None
