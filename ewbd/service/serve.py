"""`ewbd serve`: the service mode under systemd.

The loop runs until stopped, never arms by itself, and takes its setpoints and profiles
from the control socket. Threads: the loop (the only one touching the driver and the
controller); the control server (validates requests, hands them to the loop through a
bounded queue and waits briefly for the loop's answer); the supervisor (READY/STATUS for
systemd, log rotation and retention); the watchdog monitor (WATCHDOG=1 only while the
loop's tick count advances).
"""
from __future__ import annotations

import copy
import json
import os
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
import queue
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path


from ewbd.config import ControllerChangeError
from ewbd.controller import PID
from ewbd.errors import LogPathError
from ewbd.loop.runner import INFO, WARNING
from ewbd.loop.sink import LogSink
from ewbd.loop.setpoint import SetpointSource
from ewbd.runtime import EarlySignals, make_runner, new_logger, open_backend, run_threaded, safe_close, start_live_view
from ewbd.safety import LoopState
from ewbd.service.control import ControlServer
from ewbd.service.notify import LoopNotifier, Notifier
from ewbd.service.protocol import READS, URGENT, RequestError, error_reply, origin_of, validate_request



class RotatingSink(LogSink):
    """The loop's logger: forwards to the current MCAP logger, which the supervisor swaps
    between ticks (through the request queue) on rotation."""

    def __init__(self):
        self.current: LogSink = LogSink()
        self.path: Path | None = None

    def log_tick(self, values: tuple) -> None:
        self.current.log_tick(values)

    def log_event(self, log_time_ns: int, level: int, name: str, message: str) -> None:
        self.current.log_event(log_time_ns, level, name, message)

    def log_frames(self, frames: bytes) -> None:
        self.current.log_frames(frames)

    def flush_pending(self) -> None:
        self.current.flush_pending()

    @property
    def writer_error(self):
        return self.current.writer_error

    @property
    def dropped_ticks(self) -> int:
        return self.current.dropped_ticks

    def close(self):
        return self.current.close()


def _check_log_dir(d: Path) -> None:
    """The log directory exists and is writable, or can be made (without making it yet)."""
    p = d
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    if not p.is_dir():
        raise LogPathError(f"log directory {d}: {p} is not a directory")
    if not os.access(p, os.W_OK):
        raise LogPathError(f"log directory {d}: not writable" + (f" (nor can it be made in {p})" if p != d else ""))


class Service:
    def __init__(self, config, raw_config: dict, backend: str, channel: str | None, config_file: str | None):
        self.config, self.raw, self.backend, self.config_file = config, raw_config, backend, config_file
        self.sv = config.service
        self.log_dir = Path(config.logging.directory)
        self.notifier = Notifier(unset_environment=True)  # the writer subprocess must not inherit NOTIFY_SOCKET
        self.sink = RotatingSink()
        self.requests: queue.Queue = queue.Queue(maxsize=64)
        self.started_s = time.monotonic()
        self.rotations = 0
        self.deleted_logs = 0
        self._log_opened_s = 0.0
        self._rotate_now = threading.Event()
        self._done = threading.Event()
        self._received_s = 0.0  # of the request the loop applies (``_apply``)
        self.view = None  # the live view (ewbd/live.py, service.live_view): one for every log file
        self.live_dropped = 0  # batches the writers of the closed files could not hand to it
        _check_log_dir(self.log_dir)  # made only once the control socket exists
        self.driver = open_backend(config, backend, channel, fast=False)
        self.pid = PID(config.controller, config.dt_s)
        self.runner = make_runner(config, self.driver, self.pid, None, fast=False, n_ticks=None,
                                  sink=self.sink, auto_arm=False, live=False, requests=self.requests)
        self.source: SetpointSource = self.runner.source

    # ------------------------------------------------------------------ logs
    def _new_log_path(self) -> Path:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
        return self.log_dir / f"ewbd-{stamp}.mcap"

    def _open_logger(self):
        path = self._new_log_path()
        lg = new_logger(path, self.config, self.raw, self.pid, self.driver, blocking=False,
                        config_file=self.config_file, run_info={"backend": self.backend, "mode": "serve"},
                        live_socket=self.view.socket_path if self.view is not None else None)
        lg.start()
        return lg, path

    def rotate(self) -> Path:
        """A new file: opened here (off the loop), swapped in between two ticks, the old one closed here."""
        new, path = self._open_logger()
        old = self.sink.current

        def swap(runner, now_s):
            old.flush_pending()  # the old logger's loop-side batch, from the loop thread
            self.sink.current, self.sink.path = new, path
            # the parameters in force, exact (json: repr floats), as the new file's first event: a `set`
            # while the file was being opened is in its config metadata's past, and `ewbd replay` needs it
            runner.event(now_s, INFO, "controller", json.dumps(runner.pid.params.model_dump()))
            return {"ok": True}
        if self.runner.tick_count == 0 or not self._call_loop(swap)["ok"]:
            self.sink.current, self.sink.path = new, path
        self._log_opened_s = time.monotonic()
        self.rotations += 1
        self.live_dropped += old.close().live_dropped
        self._retention()
        return path

    def _retention(self) -> None:
        files = sorted((p for p in self.log_dir.glob("ewbd-*.mcap") if p != self.sink.path),
                       key=lambda p: p.stat().st_mtime)
        now = time.time()
        total = sum(p.stat().st_size for p in files)
        for p in files:
            st = p.stat()
            if now - st.st_mtime > self.sv.log_keep_days * 86400 or total > self.sv.log_keep_gb * 1e9:
                try:
                    p.unlink()
                    total -= st.st_size
                    self.deleted_logs += 1
                except OSError:
                    pass

    # ------------------------------------------------------------------ requests
    def _submit(self, fn) -> "Future | dict":
        """fn(runner, now_s) for the loop thread, between two ticks: the Future of its answer
        (the control server waits for it without blocking), or the busy reply. fn may answer
        with a Future of its own (a deferred reply, e.g. an arm waiting for the gate): the
        answer is that one's result, whenever the loop gives it."""
        reply: Future = Future()

        def answer(result) -> None:
            if isinstance(result, Future):
                result.add_done_callback(lambda done: reply.set_result(done.result()))
            else:
                reply.set_result(result)
        try:
            self.requests.put_nowait((fn, answer))
        except queue.Full:
            return {"ok": False, "error": "busy: too many requests queued for the control loop"}
        return reply

    def _call_loop(self, fn) -> dict:
        """As ``_submit``, waiting for the answer (threads other than the server's)."""
        reply = self._submit(fn)
        if isinstance(reply, dict):
            return reply
        try:
            return reply.result(self.sv.request_timeout_s)
        except FutureTimeout:
            return {"ok": False, "error": f"the control loop did not answer within {self.sv.request_timeout_s:g} s"}

    def status(self) -> dict:
        r, s = self.runner, self.runner.cycle.sample
        # read from the server thread: an E-stop or fault taken at this tick's start has set the
        # setpoint to 0 N before the tick's hold phase writes it, so a loop not armed reports 0 N
        state = r.safety.state
        setpoint_n = r.cycle.setpoint_n if state is LoopState.ARMED else 0.0
        return {"ok": True, "state": state.value, "fault": r.safety.fault_cause, "releasing": r.releasing,
                "tick": r.tick_count,
                "rate_hz": self.config.loop.rate_hz, "overruns": r.overruns, "setpoint_n": setpoint_n,
                "force_n": None if s is None else s.force_n, "source": self.source.describe(),
                "backend": self.backend, "log_file": str(self.sink.path) if self.sink.path else None,
                "log_dropped_ticks": self.sink.dropped_ticks, "uptime_s": time.monotonic() - self.started_s,
                "faults": dict(r.safety.counts), "live_view": self.view.url if self.view is not None else None,
                **self._controller_status(r)}

    @staticmethod
    def _controller_status(r) -> dict:
        """The controller's output and integral (what a bumpless change must keep), 0 while disarmed
        (a self_locking fault's active release drives the controller: reported as it is)."""
        armed = r.safety.state is LoopState.ARMED or r.releasing
        return {"voltage_cmd_v": r.pid.voltage_cmd_v if armed else 0.0, "i_term_v": r.pid.i_term_v if armed else 0.0}

    def handle(self, req: dict) -> "dict | Future":
        """The control server's handler: the reply, or the Future of it. A request that names its
        origin (the live view's Foxglove clients) and changes something is logged with its answer."""
        rep = self._handle(req)
        origin, cmd = origin_of(req), req.get("cmd")
        if origin is not None and not (isinstance(cmd, str) and cmd in READS):  # (a list is no set member)
            self._log_call(origin, req, rep)
        return rep

    def _log_call(self, origin: str, req: dict, rep: "dict | Future") -> None:
        """One ``control`` event naming the origin, the request and its answer, once the answer is
        known (a deferred reply: from the thread that gives it, the loop's)."""
        args = {k: v for k, v in req.items() if k not in ("cmd", "id", "origin")}
        what = str(req.get("cmd"))[:40]
        if args:
            what += " " + json.dumps(args, separators=(",", ":"), default=str)[:200]

        def log(answer: dict) -> None:
            ok = answer.get("ok") is True
            r = self.runner
            r.event(r.clock.now(), INFO if ok else WARNING, "control",
                    f"{origin}: {what}: " + ("ok" if ok else f"refused: {answer.get('error')}"))
        if isinstance(rep, Future):
            rep.add_done_callback(lambda done: log(done.result()))
        else:
            log(rep)

    def _handle(self, req: dict) -> "dict | Future":
        try:
            cmd = validate_request(req, self.sv)
        except RequestError as exc:
            return error_reply(str(exc))
        in_server = self.IN_SERVER.get(cmd.name)
        if in_server is not None:
            return in_server(self, cmd)
        received_s = self.runner.clock.now()
        return self._submit(lambda runner, now_s: self._apply(cmd, runner, now_s, received_s))

    # the commands answered here, in the control server's thread
    def _status(self, _cmd) -> dict:
        return self.status()

    def _parameters(self, _cmd) -> dict:
        """The controller's values in force (the loop swaps the whole set between ticks: one read
        here sees one set) and the keys that may change, with their bounds."""
        return {"ok": True, "controller": self.runner.pid.params.model_dump(),
                "settable": {k: [float(lo), float(hi)] for k, (lo, hi) in self.sv.settable.items()}}

    def _estop(self, _cmd) -> Future:
        return self._loop_flag(self.runner.request_estop)

    def _disarm(self, _cmd) -> Future:
        return self._loop_flag(self.runner.request_disarm)

    @staticmethod
    def _loop_flag(request) -> Future:
        """estop, disarm: never queued, never refused: a flag the loop reads every tick."""
        reply: Future = Future()
        request(lambda state: reply.set_result({"ok": True, "state": state}))
        return reply

    def _log_rotate(self, _cmd) -> dict:
        self._rotate_now.set()
        return {"ok": True, "message": "rotation requested"}

    def _apply(self, cmd, runner, now_s, received_s: float) -> "dict | Future":
        """In the loop thread: the state changes a request asks for. ``received_s``: when the server
        took it (loop clock), kept for the handler's call (loop thread only, one request at a time)."""
        self._received_s = received_s
        return self.IN_LOOP[cmd.name](self, cmd, runner, now_s)

    # the commands applied in the loop thread, between two ticks
    def _arm(self, _cmd, runner, now_s) -> "dict | Future":
        """Armed now, or refused with the reason; while only the arming gate is closed, a deferred
        reply: the loop waits for the gate until service.arm_wait_s after the server took the
        request (so the answer comes before request_timeout_s), then arms or refuses with the
        gate's figures."""
        if runner.safety.state is LoopState.ARMED:
            return {"ok": True, "state": "armed", "message": "already armed"}
        answer: Future = Future()
        wait_s = self._received_s + self.sv.arm_wait_s - now_s  # what is left of it (the queue, a late tick)
        runner.arm_waiting(now_s, wait_s, lambda why: answer.set_result(
            {"ok": False, "error": f"cannot arm: {why}"} if why else {"ok": True, "state": "armed", "setpoint_n": 0.0}))
        return answer.result() if answer.done() else answer

    def _reset(self, _cmd, runner, now_s) -> dict:
        if not runner.reset_fault(now_s):
            return {"ok": False, "error": f"no latched fault (state {runner.safety.state.value})"}
        runner.driver.reset_faults()  # and the driver board's own latch
        return {"ok": True, "state": runner.safety.state.value}

    @staticmethod
    def _not_armed(name: str, runner) -> dict | None:
        """The refusal of a setpoint or a profile while disarmed: arming never moves the brake,
        a setpoint waits for no one."""
        state = runner.safety.state
        if state is LoopState.ARMED:
            return None
        return {"ok": False, "error": f"{name} refused: the loop is {state.value}; arm first "
                                      "(after arm the setpoint is 0 N until one is sent)"}

    def _setpoint(self, cmd, runner, now_s) -> dict:
        refused = self._not_armed(cmd.name, runner)
        if refused is not None:
            return refused
        self.source.hold(cmd.value)
        # in force from this tick on (the update phase would set it the same): a `status` answered
        # before that phase runs reports the setpoint the reply confirmed, not the one before it
        runner.cycle.setpoint_n = cmd.value
        runner.event(now_s, INFO, "setpoint", f"setpoint {cmd.value!r} N")
        return {"ok": True, "setpoint_n": cmd.value}

    def _run(self, cmd, runner, now_s) -> dict:
        refused = self._not_armed(cmd.name, runner)
        if refused is not None:
            return refused
        self.source.start(cmd.profile, now_s - runner.start_s)
        runner.event(now_s, INFO, "profile", f"profile {cmd.profile.name} started ({cmd.profile.duration_s:g} s)")
        return {"ok": True, "profile": cmd.profile.name, "duration_s": cmd.profile.duration_s}

    def _stop(self, _cmd, runner, now_s) -> dict:
        self.source.cancel()
        runner.cycle.setpoint_n = 0.0  # as in _setpoint: the status after the reply says 0 N
        runner.event(now_s, INFO, "profile", "stopped: setpoint 0 N")
        return {"ok": True, "setpoint_n": 0.0}

    def _retune(self, cmd, runner, now_s) -> dict:
        """set (one key) and gains (a controller section): merged, bumpless."""
        name = cmd.name
        changes = cmd.controller if name == "gains" else {cmd.key.split(".", 1)[1]: float(cmd.value)}
        try:  # the whole section's own rules still hold (limits ordered, tf with forward Euler, ...)
            params = runner.pid.params.updated(changes)
        except ControllerChangeError as exc:
            return {"ok": False, "error": f"{name} refused: {exc}"}
        runner.retune_bumpless(params)
        # the next log file's config metadata shows the effective values, exactly
        self.raw = copy.deepcopy(self.raw)
        self.raw.setdefault("controller", {}).update(changes)
        text = ", ".join(f"controller.{k} = {v!r}" for k, v in changes.items())
        runner.event(now_s, WARNING, name, text)
        return {"ok": True, **{f"controller.{k}": v for k, v in changes.items()}}

    #: every command of ``COMMANDS`` (ewbd/service/protocol.py) is in exactly one of these tables
    #: (tests/test_serve.py): answered in the server's thread, or applied by the loop's
    IN_SERVER = {"status": _status, "parameters": _parameters, "estop": _estop, "disarm": _disarm,
                 "log_rotate": _log_rotate}
    IN_LOOP = {"arm": _arm, "reset": _reset, "setpoint": _setpoint, "run": _run, "stop": _stop,
               "set": _retune, "gains": _retune}

    def _report_previous_exit(self) -> None:
        """Why the previous instance ended, into the log and the journal at the first tick: the
        unit's ExecStopPost= leaves "$SERVICE_RESULT $EXIT_CODE $EXIT_STATUS" in
        $STATE_DIRECTORY/last-exit (systemd gives ExecStart= no restart count or previous result)."""
        state_dir = (os.environ.get("STATE_DIRECTORY") or "").split(":")[0]
        if not state_dir:
            return
        path = Path(state_dir) / "last-exit"  # left in place: every stop rewrites it
        try:
            words = path.read_text().split()
        except OSError:
            return
        if not words:
            return
        result, rest = words[0], " ".join(words[1:])
        level, text = (INFO, f"previous run ended: {result} ({rest})") if result == "success" else \
            (WARNING, f"restarted after: {result} ({rest})")

        def log(runner, now_s):
            runner.event(now_s, level, "service", text)
            return {"ok": True}
        self.requests.put_nowait((log, lambda _r: None))

    def _start_live_view(self):
        """The live view (ewbd/live.py); with service.live_control, its console on the control
        socket (a client of it like ewbctl: its replies within request_timeout_s, and kept from
        the server's idle timeout)."""
        sv = self.sv
        if sv.live_control == "off":
            return start_live_view(sv.live_host, sv.live_port, self.driver)
        from ewbd.live import LiveControl
        control = LiveControl(sv.live_control, sv.socket, timeout_s=sv.request_timeout_s + 2.0,
                              keepalive_s=sv.client_timeout_s / 3)
        view = start_live_view(sv.live_host, sv.live_port, self.driver, control)
        can = "E-stop and disarm the brake" if sv.live_control == "safe" else "operate the brake"
        print(f"ewbd: live_control {sv.live_control}: any process that reaches {sv.live_host}:{view.port} can "
              f"{can} (foxglove-sdk's server has no authentication)", file=sys.stderr, flush=True)
        return view

    # ------------------------------------------------------------------ supervisor
    def _describe(self) -> str:
        return f"{self.source.describe()}; log {self.sink.path.name if self.sink.path else '-'}"

    def _supervise(self) -> None:
        """Log rotation and retention (READY/STATUS/WATCHDOG: the LoopNotifier)."""
        r = self.runner
        period = self.config.loop.status_interval_s
        while not self._done.wait(period):
            too_old = time.monotonic() - self._log_opened_s > self.sv.log_rotate_minutes * 60
            try:
                too_big = self.sink.path is not None and self.sink.path.stat().st_size > self.sv.log_rotate_mb * 1e6
            except OSError:
                too_big = False
            if self._rotate_now.is_set() or too_old or too_big:
                self._rotate_now.clear()
                try:
                    path = self.rotate()
                    r.event(r.clock.now(), INFO, "log", f"rotated to {path.name}")
                except Exception as exc:  # noqa: BLE001  the old file keeps going
                    r.event(r.clock.now(), WARNING, "log", f"rotation failed: {exc}")

    def serve(self, early: EarlySignals | None = None) -> dict:
        """Serve until stopped. ``early``: the stop signals the command line installed first (it
        restores them); else installed here."""
        server = None
        notify = LoopNotifier(self.notifier, self.runner, self.config.loop.status_interval_s, self._describe)
        supervisor = threading.Thread(target=self._supervise, name="ewbd-supervisor", daemon=True)
        own_signals = early is None
        if early is None:
            early = EarlySignals().install()  # a stop during start-up: honoured once the loop runs
        try:
            sv = self.sv
            # the socket first: a second instance or a bad socket path leaves no log file behind
            server = ControlServer(sv.socket, self.handle, mode=sv.socket_mode_bits, group=sv.socket_group,
                                   max_clients=sv.max_clients, client_timeout_s=sv.client_timeout_s,
                                   max_requests_per_s=sv.max_requests_per_s, reply_timeout_s=sv.request_timeout_s,
                                   urgent=URGENT)
            server.start()
            if sv.live_view:  # before the first file: every writer hands its ticks to the same server
                self.view = self._start_live_view()
            try:
                self.log_dir.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise LogPathError(f"log directory {self.log_dir}: cannot create ({exc.strerror or exc})") from None
            lg, path = self._open_logger()
            self.sink.current, self.sink.path = lg, path
            self._log_opened_s = time.monotonic()
            self._report_previous_exit()
            supervisor.start()
            notify.start()
            # a busy server thread must not keep the loop off the GIL for the default 5 ms
            sys.setswitchinterval(2e-4)
            rep = run_threaded(self.runner, self.config, False, [],
                               on_signal=lambda s: self.notifier.stopping("stopping: safe state"), early=early)
        finally:
            notify.stop()
            self._done.set()
            if server is not None:
                server.stop()
            stats = safe_close(self.driver, self.sink)
            live = self.view.stop() if self.view is not None else None
            if own_signals:
                early.restore()  # only now: a stop signal until here must not kill a log being closed
        return {"stopped_by": rep.stopped_by, "final_state": rep.final_state, "fault_kind": self.runner.safety.fault_kind,
                "ticks": rep.ticks,
                "rotations": self.rotations, "log": str(self.sink.path), "writer_error": stats.writer_error,
                "live": None if live is None else {**live, "dropped": self.live_dropped + stats.live_dropped}}
