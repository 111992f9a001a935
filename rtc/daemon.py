"""The rtcd daemon: command channel, supervision, shutdown.

One thread, one ZeroMQ poll loop over three sockets:

- the request ROUTER (clients: rtcctl), which decodes, validates, and either
  answers at once (status), forwards to the process concerned (gain, swap,
  ...), or runs a job in a thread (record);
- the workers ROUTER, over which each process reports status, readiness and
  the replies to forwarded commands;
- the PUB socket, on which status and events (process exited, loop opened)
  are published.

Commands (``cmd`` on the wire; ``args``):
    status                      -> state of every process, loop, gains, model
    loop {state: close|open}    -> forwarded to the controller
    zero | gain | leak | tt_gain | tt_leak {value} | modal_gains {gains}
    swap {path}                 -> forwarded to the reconstructor
    record {frames, out, streams?, token?, wait_s?}
    record_cancel {token?}      -> cancel one recording (by its token) or all
    restart {name}
    reset_stats
    stop
"""

from __future__ import annotations

import copy
import logging
import os
import queue
import signal
import threading
import time
import uuid

import numpy as np
import zmq

from streams import Stream, StreamError, pid_alive, stream_path
from streams.stream import leftover_temporaries

from . import protocol
from .config import loop_streams
from .paths import endpoints, ipc_path
from .supervisor import Supervisor, child_specs

log = logging.getLogger("rtcd")

REFUSING = ("refuses non-finite or absurd commands (a channel holds NaN, Inf or a value "
            "beyond 10 full strokes: the DM's log names it)")
CONTROLLER_CMDS = {"loop", "zero", "gain", "leak", "tt_gain", "tt_leak", "modal_gains"}
FORWARD_TIMEOUT_S = {"swap": 60.0}

DAEMON_OPEN_WAIT_S = 5.0
"""How long the daemon takes the loop as open after sending the controller an open,
whatever its heartbeats say, if the controller does not answer the open."""



def rtcd_process(pid: int) -> str | None:
    """The command line of process ``pid`` when it is one of rtcd's (the daemon, one of
    its processes or jobs), else None (another program, or gone)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = [a.decode(errors="replace") for a in f.read().split(b"\0") if a]
    except OSError:
        return None
    ours = any(a in ("rtc.worker", "rtc.record_job", "rtc.cli.rtcd") for a in argv) or \
        any(os.path.basename(a) == "rtcd" for a in argv[:2])
    return " ".join(argv)[:200] if ours else None


def describe_rtcd(cmdline: str) -> tuple:
    """``(who, how to stop it)`` of an rtcd process from its command line: a daemon's
    process names its spec file, ``<runtime dir>/<instance>.<process>.json``."""
    spec = next((a for a in cmdline.split() if a.endswith(".json")), None)
    if spec is None:
        return cmdline, "rtcctl stop, with its --instance and --runtime-dir"
    run_dir, instance = os.path.dirname(spec), os.path.basename(spec).split(".")[0]
    return (f"instance {instance!r}, runtime directory {run_dir}",
            f"rtcctl --instance {instance} --runtime-dir {run_dir} stop")


class Daemon:
    """A running controller for one configuration."""

    def __init__(self, cfg: dict):
        self.cfg = cfg
        if cfg["stream_dir"]:
            os.makedirs(cfg["stream_dir"], exist_ok=True)
            os.environ["MILK_SHM_DIR"] = cfg["stream_dir"]
        cmd = cfg["command"]
        self.ep = endpoints(cfg["instance"], cfg["runtime_dir"], cmd["endpoint"], cmd["publish"])
        self.sup = Supervisor(child_specs(cfg, self.ep), self.ep["runtime_dir"], cfg["instance"],
                              cfg["supervision"]["restart"], cfg["supervision"]["max_restarts"])
        self.streams = loop_streams(cfg)
        self._stop = threading.Event()
        self._pending = {}   # forwarded request id -> (client identity, client request id, deadline)
        # loop opens the daemon itself sent (a crash, a trip, a restart), id -> deadline: until
        # the controller answers one, a heartbeat it sent before applying it says "closed"
        self._daemon_opens = {}
        self._jobs: queue.Queue = queue.Queue()
        self._recordings = {}   # token -> (cancel event, deadline, bytes held)
        self._record_threads = []
        self._stale_streams = {}   # name -> creator PID, left by a previous rtcd that died
        self._stale_pids = set()   # that rtcd's processes, dead (their half-built files go)
        self._restarting = {}      # name -> (client identity, request id, SIGTERM monotonic)
        self._restart_notes = {}   # name -> what the restart's reply adds (the loop opened)
        self._readying = {}        # name -> (client identity, request id, spawn monotonic,
        #                                     the reply): a restarted process not ready yet
        self.events = []
        self.started = time.time()
        self.install_signals = True

    def stop(self) -> None:
        """Ask the serving loop to stop (from another thread)."""
        self._stop.set()

    # ------------------------------------------------------------------ sockets
    def _bind(self):
        ctx = zmq.Context.instance()
        for key in ("request", "publish", "workers"):
            path = ipc_path(self.ep[key])
            if path and os.path.exists(path):
                if self._socket_in_use(self.ep["request"]) and key == "request":
                    raise RuntimeError(f"another rtcd is already running at {self.ep['request']}")
                if key == "request":
                    self._adopt_stale_streams()
                os.unlink(path)
        self.req = ctx.socket(zmq.ROUTER)
        self.req.setsockopt(zmq.LINGER, 0)
        self.req.bind(self.ep["request"])
        self.pub = ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.bind(self.ep["publish"])
        self.wk = ctx.socket(zmq.ROUTER)
        self.wk.setsockopt(zmq.LINGER, 0)
        self.wk.bind(self.ep["workers"])
        for key in ("request", "publish", "workers"):
            path = ipc_path(self.ep[key])
            if path:
                os.chmod(path, 0o600)

    @staticmethod
    def _socket_in_use(endpoint: str) -> bool:
        from .client import Client, TransportError
        try:
            Client(endpoint, timeout_s=0.5).call("ping")
            return True
        except TransportError:
            return False
        except protocol.CommandError:
            return True

    def _close_sockets(self):
        for s in (getattr(self, "req", None), getattr(self, "pub", None),
                  getattr(self, "wk", None)):
            if s is not None:
                s.close()
        for key in ("request", "publish", "workers"):
            path = ipc_path(self.ep[key])
            if path and os.path.exists(path):
                os.unlink(path)

    def event(self, kind: str, **fields) -> None:
        msg = {"v": protocol.VERSION, "event": kind, "time": time.time(), **fields}
        self.events.append(msg)
        del self.events[:-50]
        log.info("event %s %s", kind, fields)
        self.pub.send_multipart([b"event", protocol.encode(msg)])

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        """Start everything, serve until stopped, clean up. Returns the exit code."""
        if self.install_signals:
            signal.signal(signal.SIGTERM, lambda *a: self._stop.set())
            signal.signal(signal.SIGINT, lambda *a: self._stop.set())
        self._bind()
        try:
            self.refuse_another_rtcds_streams()
        except RuntimeError:
            self._close_sockets()
            raise
        self._note_pid(os.getpid(), first=True)
        self.sup.on_spawn = self._note_pid
        from streams import shm_dir
        log.info("rtcd %s: requests on %s, streams in %s", self.cfg["instance"],
                 self.ep["request"], shm_dir())
        try:
            for child in self.sup.children.values():
                self.sup.spawn(child)
            self._serve()
        finally:
            self._shutdown()
        return 0

    def _serve(self) -> None:
        poller = zmq.Poller()
        poller.register(self.req, zmq.POLLIN)
        poller.register(self.wk, zmq.POLLIN)
        next_pub = 0.0
        while not self._stop.is_set():
            for sock, _ in poller.poll(20):
                if sock is self.req:
                    self._on_request(*self.req.recv_multipart())
                else:
                    frames = self.wk.recv_multipart()
                    try:
                        self._on_worker(*frames)
                    except Exception:  # noqa: BLE001 - one bad message must not stop rtcd
                        log.exception("handling a message from %s failed", frames[0])
            self._finish_jobs()
            self._expire_recordings()
            self._progress_restarts()
            self._check_children()
            self._expire_pending()
            now = time.monotonic()
            if now >= next_pub:
                self.pub.send_multipart([b"status", protocol.encode(self._status())])
                next_pub = now + 1.0

    # ------------------------------------------------------------------ requests
    def _reply(self, ident: bytes, msg: dict) -> None:
        self.req.send_multipart([ident, b"", protocol.encode(msg)])

    def _on_request(self, ident: bytes, *frames) -> None:
        try:
            msg = protocol.decode(frames[-1])
        except protocol.ProtocolError as exc:
            self._reply(ident, protocol.reply_error(None, "bad_request", str(exc)))
            return
        req_id, cmd, args = msg.get("id"), msg.get("cmd"), msg.get("args") or {}
        if not isinstance(cmd, str) or not isinstance(args, dict):
            self._reply(ident, protocol.reply_error(req_id, "bad_request",
                                                    "a request needs 'cmd' (str) and 'args' "
                                                    "(object)"))
            return
        try:
            result = self._dispatch(ident, req_id, cmd, args)
        except protocol.CommandError as exc:
            _log_refusal(cmd, {"code": exc.code, "message": str(exc)})
            self._reply(ident, protocol.reply_error(req_id, exc.code, str(exc)))
            return
        except Exception as exc:  # noqa: BLE001 - the daemon must keep serving
            log.exception("command %s failed", cmd)
            self._reply(ident, protocol.reply_error(req_id, "failed", f"{type(exc).__name__}: "
                                                                      f"{exc}"))
            return
        if result is not _DEFERRED:
            self._reply(ident, protocol.reply_ok(req_id, result))

    def _dispatch(self, ident, req_id, cmd: str, args: dict):
        if cmd == "ping":
            return {"pong": True}
        if cmd == "status":
            return self._status()
        if cmd == "loop" and args.get("state") == "close":
            self._check_loop_can_close()
        if cmd in CONTROLLER_CMDS:
            return self._forward("controller", ident, req_id, cmd, args)
        if cmd == "swap":
            if self.cfg["reconstructor"]["external"]:
                raise protocol.CommandError(
                    "not_ready", f"the reconstructor is external (reconstructor.external): "
                                 f"change it in the program that writes {self.streams['modes']}")
            path = args.get("path")
            if not isinstance(path, str) or not path.strip():
                raise protocol.CommandError("bad_value", f"swap needs 'path', a model file "
                                                         f"name, got {path!r}")
            limit = args.get("load_timeout_s", FORWARD_TIMEOUT_S["swap"])
            if isinstance(limit, bool) or not isinstance(limit, (int, float)) \
                    or not 1 <= limit <= 3600:
                raise protocol.CommandError("bad_value", f"load_timeout_s must be 1..3600 s, "
                                                         f"got {limit!r}")
            args = {"path": os.path.abspath(path), "timeout_s": float(limit)}
            return self._forward("reconstructor", ident, req_id, cmd, args, timeout_s=limit)
        if cmd == "reset_stats":
            for name in ("reconstructor", "controller"):
                c = self.sup.children.get(name)
                if c is not None and c.alive():
                    self._send_worker(name, {"v": 1, "id": uuid.uuid4().hex, "cmd": cmd})
            return {"reset": True}
        if cmd == "record":
            return self._record(ident, req_id, args)
        if cmd == "record_cancel":
            token = args.get("token")
            if token is not None and not isinstance(token, str):
                raise protocol.CommandError("bad_value", f"token must be a str, got {token!r}")
            hit = [t for t in self._recordings if token is None or t == token]
            for t in hit:
                self._recordings[t][0].set()
            return {"cancelled": len(hit)}
        if cmd == "restart":
            name = args.get("name")
            c = self.sup.children.get(name) if isinstance(name, str) else None
            if c is None:
                raise protocol.CommandError("bad_value", f"no process {name!r}; processes: "
                                            + ", ".join(self.sup.children))
            if self._being_restarted(name):
                raise protocol.CommandError("not_ready", f"the {name} process is being "
                                                         "restarted already")
            # as when it dies: the loop opens (a restarted controller starts open), and
            # what waits for an answer from it is told now, not at its timeout
            opened = c.last_status.get("loop") == "closed" or \
                bool(c.last_status.get("loop_scheduled"))
            if name == "controller":
                self._daemon_opens.clear()    # the new controller starts open
                if opened:
                    c.last_status["loop"] = "open"
                    c.last_status["loop_scheduled"] = None
                    self.event("loop_opened", reason="rtcctl restart controller; the mirrors "
                                                     "hold their last commands")
            else:
                self._open_loop(f"rtcctl restart {name}")
            self._fail_pending(name, f"the {name} process was restarted")
            self._restart_notes[name] = {"loop_opened": True} if opened else {}
            if self.sup.begin_terminate(c):
                # answered when it has exited and its successor runs: the daemon serves
                # meanwhile (one that ignores SIGTERM is killed after 3 s)
                self._restarting[name] = (ident, req_id, time.monotonic())
                return _DEFERRED
            self._readying[name] = (ident, req_id, time.monotonic(), self._respawn(c))
            return _DEFERRED
        if cmd == "stop":
            self._stop.set()
            return {"stopping": True}
        raise protocol.CommandError("bad_request", f"unknown command {cmd!r}")

    def _being_restarted(self, name: str) -> bool:
        """An rtcctl restart of ``name`` is not answered yet (stopping or starting)."""
        return name in self._restarting or name in self._readying

    def _respawn(self, c) -> dict:
        c.manual_restarts += 1      # not charged to supervision.max_restarts
        self.sup.spawn(c)
        self.event("process_restarted", name=c.name, pid=c.pid)
        return {"restarted": c.name, "pid": c.pid, **self._restart_notes.pop(c.name, {})}

    def _progress_restarts(self) -> None:
        """Start the successor of each process being restarted once it has exited, and
        answer the client that asked once the successor is ready (so that ``rtcctl
        restart P && rtcctl loop close`` works), has failed, or has not reported ready
        in ``supervision.restart_ready_wait_s`` (then ``"ready": false``; it goes on
        starting)."""
        for name, (ident, req_id, since) in list(self._restarting.items()):
            c = self.sup.children[name]
            if self.sup.finish_terminate(c, since):
                del self._restarting[name]
                self._readying[name] = (ident, req_id, time.monotonic(), self._respawn(c))
        for name, (ident, req_id, spawned, res) in list(self._readying.items()):
            c = self.sup.children[name]
            waited = time.monotonic() - spawned
            if c.pid == res["pid"] and c.state == "running":
                reply = protocol.reply_ok(req_id, dict(res, ready=True,
                                                       ready_s=round(waited, 2)))
            elif c.pid != res["pid"] or c.state not in ("starting", "running"):
                # (one that died is still "starting" until the supervisor's next poll)
                reply = protocol.reply_error(
                    req_id, "failed", f"the new {name} process (pid {res['pid']}) "
                    f"{'was replaced' if c.pid != res['pid'] else c.state} before it was "
                    f"ready (rtcctl status; rtcd's log says why)")
            elif waited > self.cfg["supervision"]["restart_ready_wait_s"]:
                reply = protocol.reply_ok(req_id, dict(res, ready=False,
                                                       ready_s=round(waited, 2)))
            else:
                continue
            del self._readying[name]
            self._reply(ident, reply)

    def _check_loop_can_close(self) -> None:
        """Refuse to close (now or scheduled) while a process the loop needs is not
        running, or a mirror refuses or has tripped: the integrator would wind up with
        nothing behind it."""
        from .calibrate import test_channel_busy
        channel = f"{self.cfg['dms']['tweeter']['name']}disp02"
        if test_channel_busy(stream_path(channel)):
            raise protocol.CommandError(
                "not_ready", f"cannot close the loop: a calibration or dataset job is poking "
                             f"{channel} (the loop would fight its pokes); wait for it or stop "
                             "it")
        ctl = self.sup.children.get("controller")
        if self.cfg["reconstructor"]["external"] and ctl is not None and ctl.alive():
            since = ctl.last_status.get("seconds_since_input")
            if since is None or since > EXTERNAL_STALE_S:
                raise protocol.CommandError(
                    "not_ready", f"cannot close the loop: the external reconstructor has "
                                 f"written no frame to {self.streams['modes']} "
                                 + ("yet" if since is None else f"for {since:.1f} s"))
        for name in ("camera", "reconstructor", "controller", "tweeter", "woofer"):
            c = self.sup.children.get(name)
            if c is None:
                continue
            if c.state != "running" or not c.alive():
                hint = ("wait until it runs (rtcctl status)"
                        if c.state in ("new", "starting", "stopping") and c.alive()
                        or self._being_restarted(name) else f"rtcctl restart {name}")
                raise protocol.CommandError(
                    "not_ready", f"cannot close the loop: the {name} process is {c.state} "
                                 f"({hint})")
            if c.last_status.get("replaced_streams"):
                raise protocol.CommandError(
                    "not_ready", f"cannot close the loop: the {name}'s stream(s) "
                                 f"{', '.join(c.last_status['replaced_streams'])} were deleted, "
                                 f"re-created or overwritten by another program (rtcctl "
                                 f"restart {name})")
            if c.role == "dm" and (c.last_status.get("tripped") or
                                   c.last_status.get("refusing")):
                why = (f"has tripped on persistent saturation (rtcctl restart {name} "
                       f"clears it)"
                       if c.last_status.get("tripped") else REFUSING)
                raise protocol.CommandError("not_ready", f"cannot close the loop: the {name} "
                                                         f"{why}")

    def _seconds_since_frame(self) -> float | None:
        """From the reconstructor (the controller without one), and only while it runs:
        a dead process's last report would show the loop fed (None then; its state says
        why)."""
        for name, key in (("reconstructor", "seconds_since_frame"),
                          ("controller", "seconds_since_input")):
            c = self.sup.children.get(name)
            if c is not None:
                return c.last_status.get(key) if c.state == "running" and c.alive() else None
        return None

    def _recent_rate(self) -> float | None:
        """Camera frames per second over the last few seconds (the reconstructor's without
        a camera process): a stall shows at once, not diluted by the whole uptime."""
        for name in ("camera", "reconstructor", "controller"):   # a stream camera and an
            c = self.sup.children.get(name)                         # external reconstructor:
            if c is not None and c.state == "running":              # the controller's
                return c.recent_rate()
        return None

    def _send_worker(self, name: str, msg: dict) -> None:
        self.wk.send_multipart([name.encode(), protocol.encode(msg)])

    def _forward(self, name: str, ident, req_id, cmd: str, args: dict,
                 timeout_s: float | None = None):
        c = self.sup.children.get(name)
        if c is None:
            raise protocol.CommandError("not_ready", f"no {name} process: the configuration "
                                                     "has no reconstructor.model (no loop)")
        if c.state != "running" or not c.alive():
            state = c.state
            raise protocol.CommandError("not_ready", f"the {name} process is {state}")
        wid = uuid.uuid4().hex
        deadline = time.monotonic() + (timeout_s or FORWARD_TIMEOUT_S.get(cmd, 10.0))
        self._pending[wid] = (ident, req_id, deadline, name, cmd, args)
        self._send_worker(name, {"v": protocol.VERSION, "id": wid, "cmd": cmd, "args": args})
        return _DEFERRED

    def _expire_pending(self) -> None:
        now = time.monotonic()
        for wid, (ident, req_id, deadline, name, cmd, _) in list(self._pending.items()):
            if now > deadline:
                del self._pending[wid]
                why = f"the {name} process did not answer '{cmd}' in time"
                _log_refusal(cmd, {"code": "timeout", "message": why})
                self._reply(ident, protocol.reply_error(req_id, "timeout", why))

    # ------------------------------------------------------------------ workers
    def _on_worker(self, ident: bytes, data: bytes) -> None:
        name = ident.decode(errors="replace")
        try:
            msg = protocol.decode(data)
        except protocol.ProtocolError as exc:
            log.warning("bad message from %s: %s", name, exc)
            return
        c = self.sup.children.get(name)
        if c is None:
            return
        pid = msg.get("pid")
        replaced = isinstance(pid, int) and c.pid is not None and pid != c.pid
        if replaced or c.state == "stopping":
            return      # the last words of a process replaced by rtcctl restart
        c.last_seen = time.monotonic()
        kind = msg.get("type")
        if kind == "ready":
            c.state = "running"
            c.last_status = msg
            c.note_counters(msg)
            if c.role == "reconstructor" and msg.get("model_sha256") \
                    and not c.spec.get("model_sha256"):
                # the file it runs: a restarted one refuses that file rewritten meanwhile
                c.spec = {**c.spec, "model_sha256": msg["model_sha256"]}
            self.event("process_ready", name=name, pid=c.pid)
            return
        if kind in ("status", "exit"):
            if c.name == "controller" and self._opening_loop():
                # sent before the controller applied the daemon's open: the loop is open
                msg["loop"], msg["loop_scheduled"] = "open", None
            c.last_status = msg
            c.note_counters(msg)
            c.note_frames(msg.get("frames"), c.last_seen)
            if msg.get("tripped") and c.role == "dm":
                # the loop ran away: its commands, which saturate the mirror, go too (the
                # mirror keeps its flat and the other channels)
                self._open_loop(f"saturation trip on the {name}; the loop's commands "
                                f"zeroed", zero=True)
            elif msg.get("refusing") and c.role == "dm":
                self._open_loop(f"the {name} {REFUSING}; it holds its last good shape")
            if msg.get("replaced_streams"):
                self._open_loop(f"stream(s) {', '.join(msg['replaced_streams'])} of the {name} "
                                f"were deleted, re-created or overwritten by another program "
                                f"(rtcctl restart {name})")
            return
        if "staged" in msg:
            return
        wid = msg.get("id")
        if self._daemon_opens.pop(wid, None) is not None:
            return      # the controller applied (or refused) an open the daemon sent
        pending = self._pending.pop(wid, None)
        if pending is None:
            return
        ident_c, req_id = pending[0], pending[1]
        if pending[4] == "loop" and msg.get("ok"):
            self._note_loop_reply(c, msg.get("result") or {})
        elif msg.get("ok") and pending[4] == "modal_gains":
            self._keep_modal_gains(c, pending[5].get("gains"))
        elif msg.get("ok"):
            self._note_setting(c, pending[4], msg.get("result") or {})
            if pending[4] == "swap" and isinstance(msg.get("result"), dict):
                self._warn_of_other_optics(msg["result"])
                self._warn_of_a_slow_model(msg["result"])
        else:
            _log_refusal(pending[4], msg.get("error"))
        msg["id"] = req_id
        self._reply(ident_c, msg)

    @staticmethod
    def _note_loop_reply(ctl, result: dict) -> None:
        """Take the loop state from the controller's answer at once, not from its
        next heartbeat: a child crashing right after a close (now or scheduled)
        must find it in order to open the loop and cancel the schedule."""
        if "scheduled" in result:
            ctl.last_status["loop_scheduled"] = {"state": result["scheduled"],
                                                 "at_frame": result.get("at_frame")}
        elif "closed" in result:
            ctl.last_status["loop"] = "closed" if result["closed"] else "open"
            ctl.last_status["loop_scheduled"] = None

    @staticmethod
    def _note_setting(proc, cmd: str, result: dict) -> None:
        """Take an acknowledged setting (applied at a frame boundary before the reply)
        into the process's status at once, so that ``status`` right after the reply
        shows it rather than the previous heartbeat's value."""
        if cmd in ("gain", "leak", "tt_gain", "tt_leak") and cmd in result:
            proc.last_status[cmd] = result[cmd]
        elif cmd == "swap" and "model" in result:
            proc.last_status["model"] = result["model"]
            if "kind" in result:
                proc.last_status["kind"] = result["kind"]
        else:
            return
        # a restarted process comes back with the settings in use, not the configuration's
        # (a restarted reconstructor ran the configured model again, with the loop closed)
        cfg = copy.deepcopy(proc.spec["config"])
        extra = {}
        if cmd == "swap":
            cfg["reconstructor"]["model"] = result["model"]
            extra["model_sha256"] = result.get("model_sha256")
        elif cmd in ("gain", "leak"):
            cfg["controller"][cmd] = result[cmd]
        else:
            cfg["controller"]["tip_tilt"][cmd[3:]] = result[cmd]
        proc.spec = {**proc.spec, "config": cfg, **extra}

    def _warn_of_a_slow_model(self, result: dict) -> None:
        """A swapped-in model slower than the camera's frames: applied, and the reply says
        so (``warning``): it said only its warm-up time, and the loop went on answering a
        frame in several, counted in ``dropped`` alone."""
        line = slow_model_warning(result.get("model"), result.get("warmup_ms_per_frame"),
                                  self._recent_rate())
        if line:
            result["warning"] = "; ".join(filter(None, (result.get("warning"), line)))
            log.warning("%s", line)

    def _warn_of_other_optics(self, result: dict) -> None:
        """A swapped-in model trained on other simulated optics than this bench's: applied
        (it may be meant), and the reply says so (``warning``)."""
        from .config import model_optics_warnings
        optics = result.pop("training_optics", None)
        if optics is None:
            return
        lines = model_optics_warnings(self.cfg, optics, "swap-reconstructor",
                                      result.get("model"))
        if lines:
            result["warning"] = "; ".join(filter(None, (result.get("warning"), lines[0])))
            log.warning("%s", lines[0])

    def _modal_gains_file(self) -> str:
        return os.path.join(self.ep["runtime_dir"], f"{self.cfg['instance']}.modal_gains.npy")

    def _keep_modal_gains(self, proc, gains) -> None:
        """The modal gains the controller applied, in a file of the runtime directory that
        its successor reads (``controller.modal_gains``): a restarted controller came
        back with the configuration's gains (all 1 without a file) and said nothing."""
        import numpy as np
        path = self._modal_gains_file()
        tmp = path + ".tmp.npy"
        try:
            np.save(tmp, np.asarray(gains, dtype=np.float32))
            os.replace(tmp, path)
        except (OSError, TypeError, ValueError) as exc:
            log.warning("the modal gains in use could not be kept for a restart: %s", exc)
            return
        cfg = copy.deepcopy(proc.spec["config"])
        cfg["controller"]["modal_gains"] = path
        proc.spec = {**proc.spec, "config": cfg}

    def _open_loop(self, reason: str, zero: bool = False) -> None:
        """Open the loop if it is closed (or a close is scheduled); with ``zero``, also
        zero its commands (the controller's ``zero``, applied after the open), so that
        the mirrors do not hold them (those of a saturation trip)."""
        ctl = self.sup.children.get("controller")
        st = ctl.last_status if ctl else {}
        scheduled = st.get("loop_scheduled")
        if ctl is not None and ctl.alive() and (st.get("loop") == "closed" or scheduled):
            # an immediate open also cancels a close scheduled for a later frame
            wid = uuid.uuid4().hex
            self._send_worker("controller", {"v": 1, "id": wid, "cmd": "loop",
                                             "args": {"state": "open"}})
            self._daemon_opens[wid] = time.monotonic() + DAEMON_OPEN_WAIT_S
            if zero:    # its reply matches no request: ignored
                self._send_worker("controller", {"v": 1, "id": uuid.uuid4().hex,
                                                 "cmd": "zero", "args": {}})
            ctl.last_status["loop"] = "open"
            ctl.last_status["loop_scheduled"] = None
            self.event("loop_opened", reason=reason)

    def _opening_loop(self) -> bool:
        """Whether an open the daemon sent the controller is still unanswered."""
        if not self._daemon_opens:
            return False
        now = time.monotonic()
        for wid, deadline in list(self._daemon_opens.items()):
            if now > deadline:
                del self._daemon_opens[wid]
        return bool(self._daemon_opens)

    def _fail_pending(self, name: str, why: str) -> None:
        """Answer the requests waiting for process ``name`` with ``why``."""
        for wid, p in list(self._pending.items()):
            if p[3] == name:
                del self._pending[wid]
                self._reply(p[0], protocol.reply_error(p[1], "failed", why))

    def _check_children(self) -> None:
        for c, code in self.sup.poll():
            how = describe_exit(code)
            if code != 0 and not c.last_status.get("error"):
                c.last_status["error"] = how     # what status shows for the dead process
            self.event("process_exited", name=c.name, code=code, state=c.state, how=how)
            self._fail_pending(c.name, f"the {c.name} process exited")
            if c.name == "controller":
                self._daemon_opens.clear()    # a new controller starts open anyway
            if c.name != "controller":
                self._open_loop(f"the {c.name} process {how}")
            elif c.last_status.get("loop") == "closed" or c.last_status.get("loop_scheduled"):
                # nothing integrates any more: the loop is open, the mirrors hold their
                # last commands (a restarted controller starts open unless closed_at_start)
                c.last_status["loop"] = "open"
                c.last_status["loop_scheduled"] = None
                self.event("loop_opened", reason=f"the controller process {how}; the "
                                                 "mirrors hold their last commands")
            if c.state == "crashed" and self.sup.may_restart(c):
                c.restarts += 1
                self.sup.spawn(c)
                self.event("process_restarted", name=c.name, pid=c.pid, policy="on-failure")
        now = time.monotonic()
        limit = self.cfg["supervision"]["start_timeout_s"]
        for c in self.sup.children.values():
            if c.state == "starting" and now - c.started_at > limit + 5:
                log.error("%s did not report ready in %.0f s", c.name, limit)
                c.state = "stalled"

    # ------------------------------------------------------------------ record
    RECORD_MEMORY_FRACTION = 0.5
    """Recordings may hold at most this fraction of the memory available (all together)."""

    def _record(self, ident, req_id, args):
        from streams import shm_dir

        from . import record_job
        from .telemetry import TelemetryError, memory_available_bytes, record_bytes
        n = args.get("frames")
        out = args.get("out")
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_RECORD_FRAMES:
            raise protocol.CommandError("bad_value", f"record needs frames in 1.."
                                                     f"{MAX_RECORD_FRAMES}, got {n!r}")
        out = _record_path(out, overwrite=args.get("overwrite") is True)
        names = args.get("streams")
        if names is None:
            names = [self.streams["input"], self.streams["modes"]]
            ctl = self.sup.children.get("controller")
            if ctl is not None and ctl.last_status.get("loop") == "closed":
                names.append(self.streams["tweeter_loop"])   # written only while closed
        elif not (isinstance(names, list) and names and all(isinstance(x, str) for x in names)):
            raise protocol.CommandError("bad_value", f"streams must be a list of stream names, "
                                                     f"got {names!r}")
        for s in names:
            if not s or "/" in s or not stream_path(s).exists():
                raise protocol.CommandError("bad_value", f"no stream {s!r} to record")
        token = args.get("token") or uuid.uuid4().hex
        if not isinstance(token, str) or token in self._recordings:
            raise protocol.CommandError("bad_value", f"token {token!r}: a new str is needed")
        wait = args.get("wait_s", 30.0 + n / 100)   # how long the client waits for it
        if isinstance(wait, bool) or not isinstance(wait, (int, float)) or not wait > 0:
            raise protocol.CommandError("bad_value", f"wait_s must be > 0, got {wait!r}")
        try:
            need = record_bytes(names, n)
        except TelemetryError as exc:
            raise protocol.CommandError("bad_value", str(exc)) from None
        available = memory_available_bytes()
        if available is not None:
            held = sum(r[2] for r in self._recordings.values())
            limit = int(self.RECORD_MEMORY_FRACTION * available) - held
            if need > limit:
                most = max(int(n * max(limit, 0) / need), 0)
                raise protocol.CommandError(
                    "bad_value", f"recording {n} frames of {', '.join(names)} would hold "
                                 f"{need / 2**30:.2f} GiB until the file is written; at most "
                                 f"{max(limit, 0) / 2**30:.2f} GiB may be (half the memory "
                                 f"available now, less the recordings running): record at "
                                 f"most {most} frames per file")
        cancel = threading.Event()
        self._recordings[token] = (cancel, time.monotonic() + float(wait), need)

        def job():
            try:
                # in a child process: a stream truncated under it kills that, not rtcd
                res = record_job.run(names, n, out, directory=str(shm_dir()), timeout_s=5.0,
                                     cancel=cancel)
                return protocol.reply_ok(req_id, res)
            except Exception as exc:  # noqa: BLE001 - reported to the client
                return protocol.reply_error(req_id, "failed", f"record: {exc}")

        t = threading.Thread(target=lambda: self._jobs.put((ident, token, job())), daemon=True)
        t.start()
        self._record_threads = [r for r in self._record_threads if r.is_alive()] + [t]
        return _DEFERRED

    def _expire_recordings(self) -> None:
        """Cancel a recording whose client has stopped waiting for it (its timeout
        passed): a client killed mid-record must not leave it filling memory."""
        now = time.monotonic()
        for token, (cancel, deadline, _) in self._recordings.items():
            if now > deadline and not cancel.is_set():
                log.warning("recording %s outlived its client's timeout: cancelled", token)
                cancel.set()

    def _finish_jobs(self) -> None:
        while True:
            try:
                ident, token, msg = self._jobs.get_nowait()
            except queue.Empty:
                return
            self._recordings.pop(token, None)
            self._reply(ident, msg)

    # ------------------------------------------------------------------ status
    def _status(self) -> dict:
        procs = {}
        for c in self.sup.children.values():
            st = {k: v for k, v in c.last_status.items() if k not in ("v", "type", "name")}
            procs[c.name] = {"state": c.state, "pid": c.pid, "exit_code": c.exit_code,
                             "restarts": c.restarts + c.manual_restarts,
                             "crash_restarts": c.restarts, **st}
        ctl = procs.get("controller", {})
        rec = procs.get("reconstructor", {})
        cam = procs.get("camera", {})
        up = max(time.time() - self.started, 1e-9)
        return {"instance": self.cfg["instance"], "config": self.cfg["config_file"],
                "simulated": self.cfg.get("simulated", False), "uptime_s": up,
                "loop": ctl.get("loop", "unknown"), "gain": ctl.get("gain"),
                "leak": ctl.get("leak"), "tt_gain": ctl.get("tt_gain"),
                "reconstructor": (f"external ({self.streams['modes']})"
                                  if self.cfg["reconstructor"]["external"] else rec.get("model")),
                "frame_rate_hz": self._recent_rate(),
                "seconds_since_frame": self._seconds_since_frame(),
                "dropped": {"reconstructor": rec.get("missed"),
                            "controller": ctl.get("missed"),
                            "camera_skipped": cam.get("skipped")},
                # since rtcd started: over restarts and reset-stats (a night's count)
                "dropped_total": {"reconstructor": self._total("reconstructor", "missed"),
                                  "controller": self._total("controller", "missed"),
                                  "camera_skipped": self._total("camera", "skipped")},
                "processes": procs, "streams": self.streams, "events": self.events[-10:],
                "setup": self._setup(procs)}

    def _total(self, name: str, key: str):
        c = self.sup.children.get(name)
        return None if c is None else c.counter_total(key)

    def _setup(self, procs: dict) -> dict:
        """What a dataset recorded through this rtcd is recorded against (``rtcctl
        dataset`` stores it with the set): the dark the loop subtracts
        (``reconstructor.dark``, with the sha256 of the file the reconstructor loaded;
        null when none runs), each DM's flat with the sha256 of the file its process
        wrote, and the camera's settings as its driver reports them (null where
        unknown)."""
        cfg, cam = self.cfg, self.cfg["camera"]
        dark = cfg["reconstructor"]["dark"]
        flats = {}
        for which in ("woofer", "tweeter"):
            d = cfg["dms"][which]
            flats[which] = {"dm": d["name"], "path": d["flat"],
                            "sha256": (procs.get(which) or {}).get("flat_sha256")} \
                if d["flat"] else None
        driver = (procs.get("camera") or {}).get("driver")
        driver = driver if isinstance(driver, dict) else {}
        settings = {"driver": cam["driver"], "frame_rate_hz": None, "em_gain": None,
                    "binning": None, "photons_per_count": cam["photons_per_count"]}
        if cam["driver"] == "ocam2k":
            opts = cam["ocam2k"] or {}
            settings.update({"frame_rate_hz": driver.get("fps", opts.get("fps")),
                             "em_gain": driver.get("em_gain", opts.get("em_gain")),
                             "binning": driver.get("binning", opts.get("binning"))})
        elif cam["driver"] in ("replay", "sim"):
            settings["frame_rate_hz"] = driver.get("rate_hz", cam["rate_hz"])
        if cam["driver"] == "sim":
            settings["photons_per_count"] = 1.0     # the bench's frames are photo-electrons
        return {"dark": {"path": dark, "sha256": (procs.get("reconstructor") or {})
                         .get("dark_sha256")} if dark else None,
                "camera": settings, "flats": flats}

    # ------------------------------------------------------------------ shutdown
    def _shutdown(self) -> None:
        log.info("stopping")
        for ident, req_id, *_ in list(self._restarting.values()) + list(self._readying.values()):
            self._reply(ident, protocol.reply_error(req_id, "failed", "rtcd is stopping"))
        self._restarting.clear()
        self._readying.clear()
        self._stop_recordings()
        self.sup.terminate_all(["camera", "reconstructor", "controller", "tweeter", "woofer"])
        if not self.cfg["keep_streams"]:
            self._remove_streams()
        for c in self.sup.children.values():
            spec = os.path.join(self.ep["runtime_dir"], f"{self.cfg['instance']}.{c.name}.json")
            if os.path.exists(spec):
                os.unlink(spec)
        if os.path.exists(self._modal_gains_file()):
            os.unlink(self._modal_gains_file())
        if os.path.exists(self._pid_file()):
            os.unlink(self._pid_file())
        self._close_sockets()
        log.info("stopped")

    def _stop_recordings(self) -> None:
        """Cancel the recordings still running and answer their clients (a recording
        child must not outlive rtcd, nor its client wait for a reply that never comes)."""
        for cancel, _, _ in self._recordings.values():
            cancel.set()
        deadline = time.monotonic() + 6.0
        for t in self._record_threads:
            t.join(max(0.0, deadline - time.monotonic()))
        self._finish_jobs()

    def _stream_names(self) -> set:
        """Every stream name this configuration's processes may create."""
        names = set(self.streams.values())
        for which in ("woofer", "tweeter"):
            prefix = self.cfg["dms"][which]["name"]
            names.add(f"{prefix}disp")
            names.add(f"{prefix}disp_src")
            names.update(f"{prefix}disp{k:02d}" for k in range(self.cfg["dms"]["channels"]))
        return names

    def _stream_creators(self) -> list:
        """``(name, creator PID)`` of each of this configuration's streams that exists
        and opens as a stream, in name order."""
        out = []
        for name in sorted(self._stream_names()):
            try:
                s = Stream.open(name)
            except StreamError:
                continue
            try:
                out.append((name, int(s.header["creatorPID"])))
            finally:
                s.close()
        return out

    def refuse_another_rtcds_streams(self) -> None:
        """Refuse to start where a live process of another rtcd (another instance or
        runtime directory, a calibration or dataset job) made one of this loop's
        streams: the two would write each other's streams and delete them at their
        stops. A stream another program made (CACAO's modal stream, a MagAO-X DM's
        channels) is written in place, as before."""
        from streams import shm_dir
        found = [(name, pid) for name, pid in self._stream_creators()
                 if pid != os.getpid() and pid_alive(pid) and rtcd_process(pid)]
        if found:
            shown = ", ".join(f"{n} (PID {p})" for n, p in found[:4])
            more = f" and {len(found) - 4} more" if len(found) > 4 else ""
            who, stop = describe_rtcd(rtcd_process(found[0][1]) or "")
            raise RuntimeError(
                f"another rtcd ({who}) is using this loop's streams in {shm_dir()}: "
                f"{shown}{more} were made by its running processes; stop it first "
                f"({stop}), or give this one another MILK_SHM_DIR")

    def _adopt_stale_streams(self) -> None:
        """A previous rtcd of this instance did not stop cleanly (its request socket is
        left and nothing listens on it): the streams of ours whose creator is dead are
        its leftovers. Our processes reuse them; note them so that they are removed at
        our stop like the ones we create."""
        previous = self._read_pid_file()
        for name, pid in self._stream_creators():
            # only what that rtcd's own processes created: a dead creator alone may be a
            # foreign program's (a milk stream outlives the process that made it)
            if pid in previous and not pid_alive(pid):
                self._stale_streams[name] = pid
        self._stale_pids = {p for p in previous if not pid_alive(p)}
        if self._stale_streams:
            log.warning("a previous rtcd %s did not stop cleanly; reusing its streams %s "
                        "(removed at stop)", self.cfg["instance"],
                        ", ".join(self._stale_streams))
        # its last loop commands and test pokes: the DM processes would send them to the
        # mirrors at start, with the loop open and a controller that starts from zero
        commands = [self.streams["tweeter_loop"], self.streams["woofer_loop"]] + \
            [f"{self.cfg['dms'][w]['name']}disp02" for w in ("tweeter", "woofer")]
        zeroed = []
        for name in commands:
            if name not in self._stale_streams:
                continue
            try:
                s = Stream.open(name)
            except StreamError:
                continue
            try:
                if s.data.any():
                    s.write(np.zeros(s.shape, s.dtype))
                    zeroed.append(name)
            finally:
                s.close()
        if zeroed:
            log.warning("zeroed the previous rtcd's commands left in %s", ", ".join(zeroed))

    def _pid_file(self) -> str:
        return os.path.join(self.ep["runtime_dir"], f"{self.cfg['instance']}.pids")

    def _read_pid_file(self) -> set:
        """The PIDs a previous rtcd of this instance and its processes had (see
        :meth:`_note_pid`); empty when it left none."""
        try:
            with open(self._pid_file()) as f:
                return {int(x) for x in f.read().split() if x.strip().isdigit()}
        except OSError:
            return set()

    def _note_pid(self, pid: int, first: bool = False) -> None:
        """Keep the PIDs of this rtcd and every process it starts in the runtime folder:
        after a crash, the next rtcd takes over the streams those made, and only those."""
        with open(self._pid_file(), "w" if first else "a") as f:
            f.write(f"{pid}\n")

    def _remove_streams(self) -> None:
        """Delete the stream files our processes created, and those a previous rtcd of
        this instance left behind (never foreign ones)."""
        ours = self.sup.all_pids()
        for name in sorted(self._stream_names()):
            # a process stopped (or killed) between building a stream file and renaming
            # it into place leaves the half-built file under a name with its PID
            for pid, path in leftover_temporaries(name).items():
                if pid in ours or pid in self._stale_pids:
                    try:
                        os.unlink(path)
                    except OSError:
                        pass
            try:
                s = Stream.open(name)
            except StreamError:
                continue
            pid = int(s.header["creatorPID"])
            if pid in ours or self._stale_streams.get(name) == pid:
                s.destroy()
            else:
                s.close()


_DEFERRED = object()


def _log_refusal(cmd: str, error) -> None:
    """A command refused, failed or timed out goes into rtcd's log as a warning (the
    changes it makes are logged; an attempted bad swap or a refused loop close left no
    trace in a night's log). Queries that only read are not logged."""
    if cmd in ("status", "ping"):
        return
    error = error if isinstance(error, dict) else {}
    log.warning("command %s refused (%s): %s", cmd, error.get("code", "error"),
                error.get("message", ""))

MAX_RECORD_FRAMES = 10 ** 9
"""Frames one recording may ask for (about six days at 2 kHz; memory limits it first)."""


def slow_model_warning(path, warm_ms, rate_hz) -> str | None:
    """What a model taking ``warm_ms`` a frame (its warm-up's) does to a loop whose camera
    sends ``rate_hz`` frames a second, when it cannot keep up; else None."""
    if not isinstance(warm_ms, (int, float)) or not rate_hz or rate_hz <= 0 \
            or warm_ms <= 1e3 / rate_hz:
        return None
    return (f"{path} took {warm_ms:.3g} ms a frame in its warm-up, longer than the "
            f"{1e3 / rate_hz:.3g} ms between the camera's frames ({rate_hz:.0f} Hz): the "
            "reconstructor answers one frame in about "
            f"{max(2, round(warm_ms * rate_hz / 1e3))} and skips the others (rtcctl status: "
            "dropped), or a lockstep bench slows down")


EXTERNAL_STALE_S = 2.0
"""The loop closes on an external reconstructor only if it wrote a frame this recently
(the controller's status, sent every heartbeat, says when it last did)."""


_SIGNAL_HINTS = {
    signal.SIGBUS: "a shared-memory stream it maps was truncated or replaced?",
    signal.SIGKILL: "out of memory, or killed by hand?",
    signal.SIGSEGV: "a crash in native code",
}


def describe_exit(code: int) -> str:
    """How a process ended, in words: its exit code, or the signal that killed it."""
    if code is None or code >= 0:
        return f"exited with code {code}"
    try:
        sig = signal.Signals(-code)
    except ValueError:
        return f"was killed by signal {-code}"
    hint = _SIGNAL_HINTS.get(sig)
    return f"was killed by signal {-code} ({sig.name}" + (f": {hint})" if hint else ")")


def _record_path(out, overwrite: bool = False) -> str:
    """The absolute FITS path of a record request, checked before any frame is taken: a
    regular file to be (the file is written beside it and renamed onto it, which would
    replace a device, a pipe or a symbolic link, not write through them), new unless
    ``overwrite``, in a folder where a file can be made (tried: as root, os.access says
    yes to /proc and to read-only mounts)."""
    import stat
    if not isinstance(out, str) or not out.strip():
        raise protocol.CommandError("bad_value", f"record needs 'out', a FITS file name, "
                                                 f"got {out!r}")
    path = os.path.abspath(out)
    if os.path.isdir(path):
        raise protocol.CommandError("bad_value", f"record: {path} is a directory; name a "
                                                 "FITS file")
    if os.path.islink(path):
        raise protocol.CommandError("bad_value", f"record: {path} is a symbolic link, which "
                                    f"the recording would replace; name its target "
                                    f"({os.path.realpath(path)}) or another file")
    if os.path.lexists(path):
        mode = os.lstat(path).st_mode
        if not stat.S_ISREG(mode):
            kind = {stat.S_IFCHR: "a character device", stat.S_IFBLK: "a block device",
                    stat.S_IFIFO: "a named pipe", stat.S_IFSOCK: "a socket"}.get(
                        stat.S_IFMT(mode), "not a regular file")
            raise protocol.CommandError("bad_value", f"record: {path} is {kind}, which the "
                                                     "recording would replace; name a FITS file")
        if not overwrite:
            raise protocol.CommandError("bad_value", f"record: {path} exists; give "
                                                     "--overwrite to replace it")
    parent = os.path.dirname(path)
    if not os.path.isdir(parent):
        raise protocol.CommandError("bad_value", f"record: the folder {parent} does not exist")
    probe = os.path.join(parent, f".{os.path.basename(path)}.{os.getpid()}.probe")
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(probe)
    except OSError as exc:
        raise protocol.CommandError("bad_value", f"record: no file can be written in the "
                                                 f"folder {parent} ({exc.strerror})") from None
    return path

