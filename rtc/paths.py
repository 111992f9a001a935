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
    shared_tmp = False     # the default in /tmp, which anyone can make first
    if configured:
        d = Path(configured)
    elif os.environ.get("RTCD_RUNTIME_DIR"):
        d = Path(os.environ["RTCD_RUNTIME_DIR"])
    elif os.environ.get("XDG_RUNTIME_DIR"):
        d = Path(os.environ["XDG_RUNTIME_DIR"]) / "rtcd"
    else:
        d = Path(f"/tmp/rtcd-{os.getuid()}")
        shared_tmp = True
    try:
        d.mkdir(mode=0o700, parents=True, exist_ok=True)
    except FileExistsError:
        raise RuntimeDirError(f"runtime directory {d} exists and is not a directory; set "
                              "runtime_dir (or RTCD_RUNTIME_DIR) to another") from None
    except OSError as exc:
        raise RuntimeDirError(f"runtime directory {d} cannot be made: "
                              f"{exc.strerror or exc}") from None
    problem = runtime_dir_problem(d, shared_tmp=shared_tmp)
    if problem:
        raise RuntimeDirError(f"runtime directory {d} {problem}: another user could replace "
                              "or impersonate rtcd's sockets there; set runtime_dir (or "
                              "RTCD_RUNTIME_DIR) to a directory of your own, or fix its "
                              "owner and mode")
    return d


class RuntimeDirError(RuntimeError):
    """The runtime directory cannot hold rtcd's sockets safely (named in the message)."""


def runtime_dir_problem(d: Path, shared_tmp: bool = False) -> str | None:
    """Why ``d`` is unsafe for the sockets, or None: writable by every user, or, for the
    default ``/tmp/rtcd-<uid>`` (``shared_tmp``: anyone can make it first), owned by
    another user. A directory given explicitly may belong to another account (the
    service's, shared with its operators' group)."""
    st = d.stat()
    uid = os.geteuid()
    if shared_tmp and uid != 0 and st.st_uid != uid:
        return f"belongs to uid {st.st_uid}, not to this user (uid {uid})"
    if st.st_mode & 0o002:
        return f"is writable by every user (mode {st.st_mode & 0o7777:04o})"
    return None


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


def stream_dir_problem() -> str | None:
    """Why the stream directory is not the one asked for, or None: ``MILK_SHM_DIR`` set to
    what is not a directory, which milk's rule (``streams.shm_dir``) passes over for
    ``/milk/shm`` (the instrument's live streams, where it exists) or ``/tmp``."""
    env = os.environ.get("MILK_SHM_DIR")
    if not env or os.path.isdir(env):
        return None
    what = "does not exist" if not os.path.lexists(env) else "is not a directory"
    fallback = "/milk/shm" if os.path.isdir("/milk/shm") else "/tmp"
    return (f"MILK_SHM_DIR={env} {what}: the streams would go to {fallback} instead; "
            "make that folder, or unset MILK_SHM_DIR to use the default on purpose")
