"""Client of the rtcd command channel: request ids, timeouts, clear transport errors."""

from __future__ import annotations

import errno
import os
import socket

import zmq

from . import protocol
from .paths import endpoints, ipc_path


class TransportError(Exception):
    """No daemon answered (none running, or it did not reply in time)."""


class Client:
    """Send commands to a running rtcd.

    Parameters
    ----------
    endpoint : str, optional
        Request endpoint; default the ipc socket of ``instance`` in the
        runtime directory.
    instance : str
        Instance name (the config's ``instance``).
    timeout_s : float
        Default reply timeout.
    """

    def __init__(self, endpoint: str | None = None, instance: str = "rtcd",
                 runtime_dir: str | None = None, timeout_s: float = 5.0):
        self.endpoint = endpoint or endpoints(instance, runtime_dir)["request"]
        self.timeout_s = timeout_s
        self._ctx = zmq.Context.instance()

    def call(self, cmd: str, timeout_s: float | None = None, **args):
        """Send one command and return its result.

        Raises
        ------
        TransportError
            No daemon at the endpoint, or no reply within the timeout.
        protocol.CommandError
            The daemon refused the command or it failed.
        """
        path = ipc_path(self.endpoint)
        if path is not None and not os.path.exists(path):
            raise TransportError(f"no rtcd running: no socket at {path}")
        if path is not None and not _listening(path):
            raise TransportError(f"no rtcd running: {path} is left from one that did not stop "
                                 "cleanly (nothing listens on it; the next rtcd start of this "
                                 "instance replaces it)")
        req = protocol.request(cmd, **args)
        sock = self._ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        try:
            try:
                sock.connect(self.endpoint)
            except zmq.ZMQError as exc:
                raise TransportError(f"cannot connect to {self.endpoint!r}: {exc}") from None
            sock.send_multipart([b"", protocol.encode(req)])
            t = self.timeout_s if timeout_s is None else timeout_s
            if not sock.poll(int(min(t, 2e6) * 1000)):   # zmq takes an int of ms
                raise TransportError(f"no reply from rtcd at {self.endpoint} within {t:g} s "
                                     "(is it running?)")
            frames = sock.recv_multipart()
        finally:
            sock.close()
        msg = protocol.decode(frames[-1])
        if msg.get("id") != req["id"]:
            raise TransportError(f"reply id {msg.get('id')} does not match request {req['id']}")
        if not msg.get("ok"):
            err = msg.get("error") or {}
            raise protocol.CommandError(err.get("code", "failed"), err.get("message", "?"))
        return msg.get("result")


def _listening(path: str) -> bool:
    """Whether a process accepts connections on the unix socket ``path`` (a socket
    left by a killed daemon refuses them)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.settimeout(1.0)
        s.connect(path)
        return True
    except OSError as exc:
        return exc.errno not in (errno.ECONNREFUSED, errno.ENOENT, errno.ENOTSOCK)
    finally:
        s.close()
