"""The common frame of every rtcd process: real-time setup, control thread, hot loop.

A worker runs one hot loop (``step``: wait on its input stream, compute,
write its output stream) in the main thread. A control thread owns the
ZeroMQ socket to the daemon: it reports status every heartbeat, answers
queries at once, and stages parameter changes, which the hot loop applies
between two frames (:meth:`Worker.stage`); the reply then names the frame at
which the change took effect.

Started as ``python -m rtc.worker SPEC.json`` by the daemon.
"""

from __future__ import annotations

import ctypes
import gc
import json
import logging
import os
import queue
import signal
import sys
import threading
import time

import numpy as np
import zmq

from . import protocol

log = logging.getLogger("rtcd.worker")

MCL_CURRENT, MCL_FUTURE = 1, 2


def below_the_hot_loop() -> dict:
    """Put the calling thread (the control thread) below the process's hot loop.

    The control thread loads models, answers status and sends replies. Made by
    the hot loop's thread after :func:`apply_realtime`, it would inherit its
    SCHED_FIFO priority, and on the loop's own CPU a same-priority FIFO thread
    is never preempted: the hot loop would wait out a whole model load
    (hundreds of ms). Here it takes SCHED_OTHER, which a FIFO hot loop
    preempts at once. Its nice value is left as it is: a nicer control thread
    was preempted by the other processes while it held the interpreter lock,
    and the hot loop then waited for it (a linear swap at 500 Hz on 2 cores
    cost more frames, not fewer).
    """
    tid = threading.get_native_id()
    got = {}
    try:
        if os.sched_getscheduler(tid) != os.SCHED_OTHER:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        got["scheduler"] = "SCHED_OTHER"
        got["nice"] = os.getpriority(os.PRIO_PROCESS, tid)
    except OSError as exc:
        log.warning("the control thread could not be put below the hot loop: %s", exc)
        got["error"] = str(exc)
    return got


def apply_realtime(proc: dict) -> dict:
    """Apply a process section (cpus, rt_priority, threads, mlock); report what was got.

    Nothing here fails: a refused setting is logged as a warning and reported.
    """
    got = {"pid": os.getpid()}
    cpus = proc.get("cpus")
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
            got["cpus"] = sorted(os.sched_getaffinity(0))
        except (OSError, ValueError) as exc:
            log.warning("CPU affinity %s refused: %s", cpus, exc)
            got["cpus_error"] = str(exc)
    else:
        got["cpus"] = sorted(os.sched_getaffinity(0))
    prio = int(proc.get("rt_priority") or 0)
    if prio > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            got["scheduler"] = f"SCHED_FIFO {prio}"
        except (OSError, PermissionError) as exc:
            log.warning("SCHED_FIFO priority %d refused: %s", prio, exc)
            got["scheduler"] = f"SCHED_OTHER (SCHED_FIFO {prio} refused: {exc})"
    else:
        got["scheduler"] = "SCHED_OTHER"
    if proc.get("mlock"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            got["mlock"] = True
        else:
            err = os.strerror(ctypes.get_errno())
            log.warning("mlockall refused: %s", err)
            got["mlock"] = f"refused: {err}"
    else:
        got["mlock"] = False
    threads = int(proc.get("threads") or 1)
    got["threads"] = threads
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(threads)
        from threadpoolctl import threadpool_info
        got["blas_threads"] = [i.get("num_threads") for i in threadpool_info()]
    except ImportError:
        got["blas_threads"] = "threadpoolctl not installed; set by the environment rtcd gave"
    return got


class TimingRing:
    """The last ``n`` values of a per-frame timing, microseconds, preallocated."""

    def __init__(self, n: int = 1 << 16):
        self.values = np.zeros(n, np.float64)
        self.count = 0
        self.last = 0.0

    def add(self, us: float) -> None:
        self.values[self.count % len(self.values)] = us
        self.count += 1
        self.last = us

    def summary(self) -> dict:
        n = min(self.count, len(self.values))
        if n == 0:
            return {"n": 0}
        v = self.values[:n]
        return {"n": int(self.count), "p50": float(np.percentile(v, 50)),
                "p99": float(np.percentile(v, 99)), "max": float(v.max()),
                "mean": float(v.mean())}

    def reset(self) -> None:
        self.count = 0


class Worker:
    """Base of the rtcd processes. Subclasses implement setup, step, teardown."""

    role = "worker"

    def __init__(self, spec: dict):
        self.spec = spec
        self.cfg = spec["config"]
        self.name = spec["name"]
        self.frames = 0
        self.stalls = 0
        self.started = time.time()
        self._stop = threading.Event()
        self._staged: list = []
        self._staged_lock = threading.Lock()
        self._replies: queue.Queue = queue.Queue()
        self._last_error = None
        self._current_req = None
        self.realtime = {}
        # the daemon that started this process: when it is gone (killed, crashed) this
        # process is reparented and stops, leaving its DM to its driver's safe close
        self.daemon_pid = int(spec.get("daemon_pid") or os.getppid())
        self.daemon_lost = False
        # streams the loop meets other programs on: when one is deleted or re-created
        # under this process, its reads or writes no longer reach them (checked each s)
        self.watched_streams: list = []
        self.replaced_streams: list = []

    # -------------------------------------------------------------- to override
    def setup(self) -> None:
        """Open streams and devices (before the loop; may block until inputs exist)."""

    def step(self) -> None:
        """One frame: wait on the input, compute, write the output."""
        raise NotImplementedError

    def teardown(self) -> None:
        """Release streams and devices."""

    def status(self) -> dict:
        return {}

    def command(self, cmd: str, args: dict):
        """Handle a command in the control thread.

        Return a result dict for an immediate reply, or call :meth:`stage`
        and return :data:`STAGED` to reply once the hot loop applied it.
        """
        raise protocol.CommandError("bad_request", f"{self.name}: unknown command {cmd!r}")

    def control_idle(self) -> None:
        """Housekeeping in the control thread, every 10 ms or so (off the hot path)."""

    # -------------------------------------------------------------- staging
    def stage(self, fn) -> object:
        """Queue ``fn()`` to run between two frames; its return value is the reply.

        Call from :meth:`command` and return what this returns.
        """
        with self._staged_lock:
            self._staged.append((self._current_req, fn))
        return STAGED

    def apply_staged(self) -> None:
        """Run the staged changes (called by the hot loop at a frame boundary)."""
        if not self._staged:
            return
        with self._staged_lock:
            todo, self._staged = self._staged, []
        for req_id, fn in todo:
            try:
                self._replies.put(protocol.reply_ok(req_id, fn()))
            except protocol.CommandError as exc:
                self._replies.put(protocol.reply_error(req_id, exc.code, str(exc)))
            except Exception as exc:  # noqa: BLE001 - reported to the client, loop goes on
                log.exception("%s: staged change failed", self.name)
                self._replies.put(protocol.reply_error(req_id, "failed", f"{self.name}: {exc}"))

    # -------------------------------------------------------------- control thread
    def _control(self, endpoint: str, heartbeat_s: float) -> None:
        self.realtime["control_thread"] = below_the_hot_loop()
        ctx = zmq.Context.instance()
        sock = ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.IDENTITY, self.name.encode())
        sock.setsockopt(zmq.LINGER, 500)
        sock.connect(endpoint)
        next_beat = next_watch = 0.0
        try:
            while not self._stop.is_set():
                if os.getppid() != self.daemon_pid:
                    self.daemon_lost = True
                    self._last_error = f"the daemon (pid {self.daemon_pid}) is gone"
                    log.error("%s: the daemon (pid %d) is gone: stopping", self.name,
                              self.daemon_pid)
                    self._stop.set()
                    break
                now = time.monotonic()
                if now >= next_watch:
                    try:
                        self._check_streams()
                    except Exception:  # noqa: BLE001 - the control thread must live on
                        log.exception("%s: checking the streams failed", self.name)
                    next_watch = now + 1.0
                if now >= next_beat:
                    sock.send(protocol.encode(self._status_message("status")))
                    next_beat = now + heartbeat_s
                while True:
                    try:
                        sock.send(protocol.encode(self._replies.get_nowait()))
                    except queue.Empty:
                        break
                try:
                    self.control_idle()
                except Exception:  # noqa: BLE001 - the control thread must live on
                    log.exception("%s: control-thread housekeeping failed", self.name)
                if not sock.poll(10):
                    continue
                try:
                    msg = protocol.decode(sock.recv())
                except protocol.ProtocolError as exc:
                    log.warning("%s: bad control message: %s", self.name, exc)
                    continue
                sock.send(protocol.encode(self._handle(msg)))
        finally:
            if not self.daemon_lost:        # nobody is left to read them otherwise
                try:
                    while True:
                        sock.send(protocol.encode(self._replies.get_nowait()))
                except queue.Empty:
                    pass
                sock.send(protocol.encode(self._status_message("exit")))
            sock.close(linger=0 if self.daemon_lost else None)

    def _check_streams(self) -> None:
        """Note the watched streams that another program deleted, re-created,
        truncated or overwrote the header of."""
        gone, spoilt = [], []
        for s in list(self.watched_streams):
            try:
                if s.replaced():
                    gone.append(s.name)
                else:
                    problem = s.header_problem()
                    if problem:
                        spoilt.append(f"{s.name} ({problem})")
            except (OSError, ValueError, AttributeError, TypeError):  # closed meanwhile
                continue
        names = gone + [p.split(" (", 1)[0] for p in spoilt]
        new = [n for n in names if n not in self.replaced_streams]
        if new:   # kept until a restart: what a process no longer meets stays lost
            self.replaced_streams = self.replaced_streams + new
            parts = []
            if gone:
                parts.append(f"stream(s) {', '.join(gone)} deleted or re-created (by another "
                             "program, or by a restart of the process that makes them): this "
                             "process no longer meets them")
            if spoilt:
                parts.append(f"stream(s) {', '.join(spoilt)} overwritten by another program")
            self._last_error = "; ".join(parts) + f" (rtcctl restart {self.name})"
            log.error("%s: %s", self.name, self._last_error)

    def _handle(self, msg: dict) -> dict:
        req_id, cmd, args = msg.get("id"), msg.get("cmd"), msg.get("args") or {}
        self._current_req = req_id
        try:
            if cmd == "stop":
                self._stop.set()
                return protocol.reply_ok(req_id, {"stopping": self.name})
            if cmd == "status":
                return protocol.reply_ok(req_id, self._status_message("status"))
            result = self.command(cmd, args)
            if result is STAGED:
                return {"v": protocol.VERSION, "id": req_id, "staged": True}
            return protocol.reply_ok(req_id, result)
        except protocol.CommandError as exc:
            return protocol.reply_error(req_id, exc.code, str(exc))
        except Exception as exc:  # noqa: BLE001 - never let a command kill the process
            log.exception("%s: command %s failed", self.name, cmd)
            return protocol.reply_error(req_id, "failed", f"{self.name}: {exc}")

    def _status_message(self, kind: str) -> dict:
        try:
            st = self.status()
        except Exception as exc:  # noqa: BLE001
            st = {"status_error": str(exc)}
        return {"v": protocol.VERSION, "type": kind, "name": self.name, "role": self.role,
                "pid": os.getpid(), "frames": self.frames, "stalls": self.stalls,
                "uptime_s": time.time() - self.started, "realtime": self.realtime,
                "replaced_streams": list(self.replaced_streams),
                "error": self._last_error, **st}

    # -------------------------------------------------------------- main
    def run(self) -> int:
        self.hot_tid = threading.get_native_id()
        self._in_setup = False

        def on_signal(*_):
            self._stop.set()
            if self._in_setup:      # waiting for a stream or a device: stop now, not at its end
                raise StoppedWhileStarting()
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        sys.setswitchinterval(0.0005)
        self.realtime = apply_realtime(self.spec.get("process") or {})
        ctl = threading.Thread(target=self._control, name="control", daemon=True,
                               args=(self.spec["workers_endpoint"], self.spec["heartbeat_s"]))
        ctl.start()
        code = 0
        try:
            self._in_setup = True
            if self._stop.is_set():      # a signal came before this point
                raise StoppedWhileStarting()
            self.setup()
            self._in_setup = False
            self.realtime["frozen_objects"] = settle_heap()
            self._replies.put(self._status_message("ready"))
            while not self._stop.is_set():
                self.step()
                self.apply_staged()
        except StoppedWhileStarting:
            self._in_setup = False
            log.warning("%s: stopped while starting (before its first frame)", self.name)
        except Exception as exc:  # noqa: BLE001 - reported, then the process exits non-zero
            log.exception("%s failed", self.name)
            self._last_error = f"{type(exc).__name__}: {exc}"
            code = 1
        finally:
            try:
                self.teardown()
            except Exception:  # noqa: BLE001
                log.exception("%s: teardown failed", self.name)
            self._stop.set()
            ctl.join(2)
        return 1 if self.daemon_lost else code


STAGED = object()


class StoppedWhileStarting(BaseException):
    """Raised by SIGTERM/SIGINT while a process is still in its setup (a BaseException,
    so no ``except Exception`` on the way swallows it): a process waiting for its input
    stream or its device stops at once, through its teardown, instead of being killed
    after the daemon's grace period (3 s), which skipped a DM's safe close."""


def thread_ids() -> set:
    """The native ids of this process's threads."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


def like_the_hot_loop(tids, hot_tid: int) -> int:
    """Give threads the hot loop's scheduling (policy, priority, nice); the number given.

    For the threads a model makes when the control thread loads it (an
    onnxruntime session with several intra-op threads): they inherit the
    control thread's SCHED_OTHER, and the hot loop runs them.
    """
    tids = list(tids)
    if not tids:
        return 0
    try:
        policy, param = os.sched_getscheduler(hot_tid), os.sched_getparam(hot_tid)
        nice = os.getpriority(os.PRIO_PROCESS, hot_tid)
    except OSError:
        return 0
    done = 0
    for tid in tids:
        try:
            os.sched_setscheduler(tid, policy, param)
            os.setpriority(os.PRIO_PROCESS, tid, nice)
            done += 1
        except OSError:
            continue
    return done


def settle_heap() -> int:
    """Collect the garbage and freeze what is left out of the cyclic collector's reach.

    Called when a process has built what its hot loop uses (after setup, after a
    swap's model is loaded). The objects of numpy, zmq, onnx and the model (tens of
    thousands) are then never scanned again: a full collection over them held the
    interpreter lock for 15-20 ms here, long enough to drop frames at 500 Hz, and
    the loading of a model (many small protobuf objects) is what set one off.
    Objects freed by their reference count (all the hot loop makes) are unaffected.
    The collection itself scans only what was made since the last call (0.1 ms
    after a model load here). Returns the number of frozen objects.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def make_worker(spec: dict) -> Worker:
    role = spec["role"]
    if role == "camera":
        from .procs.camera import CameraWorker
        return CameraWorker(spec)
    if role == "reconstructor":
        from .procs.reconstructor import ReconstructorWorker
        return ReconstructorWorker(spec)
    if role == "controller":
        from .procs.controller import ControllerWorker
        return ControllerWorker(spec)
    if role == "dm":
        from .procs.dm import DMWorker
        return DMWorker(spec)
    raise ValueError(f"unknown worker role {role!r}")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    with open(argv[0]) as f:
        spec = json.load(f)
    logging.basicConfig(level=spec.get("log_level", "INFO"), stream=sys.stderr,
                        format=f"%(asctime)s {spec['name']} %(levelname)s %(message)s")
    if spec.get("stream_dir"):
        os.environ["MILK_SHM_DIR"] = spec["stream_dir"]
    return make_worker(spec).run()


if __name__ == "__main__":
    sys.exit(main())
