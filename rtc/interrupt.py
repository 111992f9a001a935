"""SIGTERM as an exception, for the commands that run a bench in-process.

``rtcd dataset`` and ``rtcd calibrate`` start the camera and DM processes
from a daemon in a thread of their own process. SIGTERM's default action
would end that process at once and leave the processes, streams and sockets
behind; raising :class:`Terminated` instead unwinds through the commands'
``finally`` blocks, which stop the daemon and clean up.
"""

from __future__ import annotations

import signal
import threading


class Terminated(SystemExit):
    """SIGTERM arrived; its code is 128 + the signal number, the shell's convention."""


def raise_terminated(signum, frame):
    """Signal handler: ignore further SIGTERMs (the cleanup must run) and raise."""
    signal.signal(signum, signal.SIG_IGN)
    raise Terminated(128 + signum)


class terminate_raises:
    """Context manager: within it, SIGTERM raises :class:`Terminated` (main thread only)."""

    def __enter__(self):
        self.main = threading.current_thread() is threading.main_thread()
        self.previous = signal.signal(signal.SIGTERM, raise_terminated) if self.main else None
        return self

    def __exit__(self, exc_type, exc, tb):
        # after a SIGTERM, further ones stay ignored while the caller cleans up
        if self.main and not (exc_type is not None and issubclass(exc_type, Terminated)):
            signal.signal(signal.SIGTERM, self.previous)
        return False
