"""One ``rtcctl record`` in its own process: ``python -m rtc.record_job ARGS_JSON``.

The daemon maps no stream a recording asks for: a stream another program
truncates under a mapping kills the process that touches it (SIGBUS), and a
recording may name any stream of the directory. So :func:`run` records in a
child process. The child prints the result of :func:`rtc.telemetry.record`
as one JSON line, or an error line and exits 3; SIGTERM cancels it cleanly
(nothing written).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

_CANCELLED_RC = 4
KILL_AFTER_S = 3.0
"""A recording told to stop that is still running this long after is killed."""
PR_SET_PDEATHSIG = 1


def run(names: list, n_frames: int, out: str, *, directory: str, timeout_s: float = 5.0,
        cancel: threading.Event | None = None) -> dict:
    """Record in a child process; the result dict of :func:`rtc.telemetry.record`.

    Raises
    ------
    RuntimeError
        The recording failed (the message is the child's, or how it died).
    rtc.telemetry.RecordCancelled
        ``cancel`` was set (the child was stopped; nothing written).
    """
    from .telemetry import RecordCancelled
    args = json.dumps({"names": names, "frames": int(n_frames), "out": out,
                       "directory": directory, "timeout_s": timeout_s,
                       "parent": os.getpid()})
    from .supervisor import child_env
    child = subprocess.Popen([sys.executable, "-m", "rtc.record_job", args],
                             env=child_env(1, directory),
                             stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    stopped = None
    while child.poll() is None:
        if cancel is not None and cancel.is_set() and stopped is None:
            child.send_signal(signal.SIGTERM)
            stopped = time.monotonic()
        elif stopped is not None and time.monotonic() - stopped > KILL_AFTER_S:
            child.kill()        # stopped (SIGSTOP) or stuck: it must not outlive the request
        time.sleep(0.05)
    out_text, err_text = child.communicate()
    code = child.returncode
    if code == 0:
        return json.loads(out_text.strip().splitlines()[-1])
    if code == _CANCELLED_RC or (stopped is not None and code in (-signal.SIGTERM,
                                                                  -signal.SIGKILL)):
        raise RecordCancelled(*_progress(err_text, n_frames))
    if code < 0:
        from .daemon import describe_exit
        raise RuntimeError(f"the process recording {', '.join(names)} "
                           f"{describe_exit(code)}; nothing written (the daemon and the loop "
                           "go on)")
    lines = [ln for ln in err_text.strip().splitlines() if ln.strip()]
    raise RuntimeError(lines[-1] if lines else f"the recording process exited with {code}")


def _progress(err_text: str, n_frames: int) -> tuple:
    for line in reversed(err_text.strip().splitlines()):
        if line.startswith("cancelled "):
            got = line.split()[1]
            if got.isdigit():
                return int(got), n_frames
    return 0, n_frames


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    a = json.loads(argv[0])
    cancel = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: cancel.set())
    # the daemon gone (killed, even by SIGKILL), the recording stops: nobody would get it
    import ctypes
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if os.getppid() != a.get("parent", os.getppid()):
        return _CANCELLED_RC     # it died before the request above took effect
    from .telemetry import RecordCancelled, record
    try:
        res = record(a["names"], a["frames"], a["out"], directory=a["directory"],
                     timeout_s=a["timeout_s"], cancel=cancel)
    except RecordCancelled as exc:
        print(f"cancelled {exc.got}", file=sys.stderr)
        return _CANCELLED_RC
    except Exception as exc:  # noqa: BLE001 - the parent reports this line
        print(str(exc).replace("\n", " "), file=sys.stderr)
        return 3
    print(json.dumps(res, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
