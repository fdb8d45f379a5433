"""The operator console on the live view: Foxglove services (``ewb/estop``, ``ewb/arm``, ...) in
the live-view process, each a thin client of the control socket.

Rule: the live-view process holds no authority of its own. A service call is one control request,
the one ``ewbctl`` sends for the same verb (the protocol's field names: ``{"value": 1000}`` for
``ewb/setpoint``), with ``origin`` naming the Foxglove client; the daemon validates, refuses,
defers and logs it exactly as it does ewbctl's. Its reply comes back as the response (JSON), a
refusal as the service's error with the daemon's one-line reason.

The connections (``ControlLink``, one request at a time each): E-stop and disarm have one of
their own (``urgent``), so they never wait behind another call's deferred reply (an arm waiting
for the gate); the other commands share ``calls``; status and the parameter polls use ``reads``.
The control server's budget (service.max_requests_per_s) bounds them all; a request is at most
the server's line limit. foxglove-sdk runs each call's handler in a thread of its own, at most
32 at a time per client ("Too many requests" beyond): a flooding client delays no other's E-stop.
The console forwards at most CALLS_PER_S of the other calls (all clients, the parameter sets
included; an operator's clicks): the server's budget (1000/s) is the daemon's defence, but a
flood at that rate measurably delays the loop (its threads share the GIL: bench/bench_live_control.py),
and one from Foxglove is refused here first ("busy"), after BUSY_DELAY_S: the flooding client's
calls then wait in its 32 places, and foxglove-sdk refuses the rest itself, in Rust, without this
process's GIL, which the E-stop's handler needs. E-stop and disarm are never refused here.

Parameters: ewbd/service/console_params.py.
"""
from __future__ import annotations

import json
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from ewbd.service.client import ClientError, ControlClient
from ewbd.service.protocol import COMMANDS, READS, URGENT, RequestError

__all__ = ["BUSY", "CallBudget", "CallLog", "Console", "ControlLink", "MAX_REQUEST_BYTES", "MODES", "SERVICES",
           "ServiceRefused", "ServiceSpec", "foxglove_services", "refusal_type", "request_body", "services_for"]

MODES = ("off", "safe", "full")
#: the control server's line limit (ControlServer.max_line_bytes): a longer request is refused here
MAX_REQUEST_BYTES = 65536
#: calls forwarded per second, E-stop and disarm aside (all clients together; bursts of CALLS_BURST)
CALLS_PER_S = 20.0
CALLS_BURST = 10.0
#: a call refused for the rate is answered after this long (a flood holds its own places meanwhile)
BUSY_DELAY_S = 0.25
#: the call log's lines per second on stderr (the journal); beyond, counted in one summary line
MAX_LOG_LINES_PER_S = 100  # (journald drops a unit above 10000 in 30 s)


@dataclass(frozen=True)
class ServiceSpec:
    """A Foxglove service: its name, the control command it sends, the least live_control mode
    that serves it, its request's JSON Schema and what it does (the schema's description)."""

    name: str
    cmd: str
    mode: str
    request: dict
    what: str


def _empty(what: str) -> dict:
    return {"type": "object", "description": what, "properties": {}, "additionalProperties": False}


_SETPOINT = {"type": "object", "required": ["value"], "additionalProperties": False,
             "description": "hold a constant force setpoint (the loop must be armed)",
             "properties": {"value": {"type": "number", "description": "force in N, within service.min_setpoint_n "
                                                                       ".. service.max_setpoint_n"}}}
_RUN = {"type": "object", "required": ["profile"], "additionalProperties": False,
        "description": "run a profile (the loop must be armed)",
        "properties": {"profile": {"description": "step:FORCE_N[@T_S], programme, or a table",
                                   "oneOf": [{"type": "string", "maxLength": 64},
                                             {"type": "object", "required": ["points"],
                                              "properties": {"points": {"type": "array", "items": {
                                                  "type": "array", "items": {"type": "number"},
                                                  "minItems": 2, "maxItems": 2}},
                                                  "name": {"type": "string", "maxLength": 128}}}]}}}

SERVICES: tuple[ServiceSpec, ...] = (
    ServiceSpec("ewb/estop", "estop", "safe", _empty("E-stop: PC_EStop and the safe state at the next tick, latched "
                                                     "until reset; never queued, never refused"), "E-stop"),
    ServiceSpec("ewb/disarm", "disarm", "safe", _empty("to the safe state: 0 V, output disabled; never refused"),
                "disarm"),
    ServiceSpec("ewb/status", "status", "safe", _empty("the loop's state and figures (ewbctl status)"), "status"),
    ServiceSpec("ewb/arm", "arm", "full", _empty("arm (may wait for the arming gate up to service.arm_wait_s)"),
                "arm"),
    ServiceSpec("ewb/reset", "reset", "full", _empty("clear a latched fault (disarmed afterwards)"), "reset"),
    ServiceSpec("ewb/setpoint", "setpoint", "full", _SETPOINT, "setpoint"),
    ServiceSpec("ewb/run", "run", "full", _RUN, "run a profile"),
)

#: every response: the daemon's reply object, "ok" true (a refusal is the call's error instead)
RESPONSE_SCHEMA = {"type": "object", "required": ["ok"], "properties": {"ok": {"const": True}},
                   "additionalProperties": True, "description": "the control socket's reply (ewbctl --json)"}


def services_for(mode: str) -> tuple[ServiceSpec, ...]:
    """The services a live_control mode serves: none (off), the fail-safe ones (safe), all (full)."""
    if mode not in MODES:
        raise ValueError(f"live_control {mode!r}: expected one of {', '.join(MODES)}")
    return () if mode == "off" else tuple(s for s in SERVICES if mode == "full" or s.mode == "safe")


class ServiceRefused(Exception):
    """A call the daemon refused (or that could not reach it). foxglove-sdk sends a handler's
    exception to the client as "TYPE: message", so each service raises a subclass named after its
    command (``refusal_type``): the client reads ewbctl's line, "arm: cannot arm: ..."."""


_REFUSALS: dict[str, type[ServiceRefused]] = {}


def refusal_type(cmd: str) -> type[ServiceRefused]:
    if cmd not in _REFUSALS:
        _REFUSALS[cmd] = type(cmd, (ServiceRefused,), {"__module__": __name__, "__qualname__": cmd})
    return _REFUSALS[cmd]


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


def request_body(cmd: str, encoding: str, payload: bytes) -> dict:
    """A service call's payload as the control request's fields (no "cmd", "id" or "origin": the
    service names the command, the live view the origin); ``RequestError`` if it is not one."""
    if len(payload) > MAX_REQUEST_BYTES:
        raise RequestError(f"{cmd}: request of {len(payload)} bytes, longer than {MAX_REQUEST_BYTES} bytes")
    if encoding != "json":
        raise RequestError(f"{cmd}: request encoding {encoding[:40]!r}, expected json")
    try:
        text = payload.decode()
        body = json.loads(text, parse_constant=_reject_constant) if text.strip() else {}
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise RequestError(f"{cmd}: malformed JSON: {str(exc).splitlines()[0][:200] if str(exc) else exc}") from None
    if not isinstance(body, dict):
        raise RequestError(f"{cmd}: request must be a JSON object, got {type(body).__name__}")
    reserved = sorted(k for k in body if k in ("cmd", "id", "origin"))
    if reserved:
        allowed = sorted(COMMANDS[cmd])
        raise RequestError(f"{cmd}: unknown keys {reserved}" + (f" (allowed: {', '.join(allowed)})" if allowed else ""))
    return body


class ControlLink:
    """One connection to the control socket, one request at a time (a lock). Reconnected when the
    daemon has closed it; kept from idling out (the server closes a connection quiet for
    service.client_timeout_s) by ``keepalive``."""

    def __init__(self, path: str, timeout_s: float, keepalive_s: float):
        self.path, self.timeout_s, self.keepalive_s = path, timeout_s, keepalive_s
        self._client: ControlClient | None = None
        self._lock = threading.Lock()
        self._used_s = 0.0

    def call(self, req: dict, *, retry: bool) -> dict:
        """The reply; ClientError if the daemon cannot be reached. A connection found closed is
        opened again and, if ``retry`` (a request that may be applied twice: E-stop, disarm, a
        read), the request sent again."""
        with self._lock:
            for attempt in (0, 1):
                fresh = self._client is None
                if fresh:
                    self._client = ControlClient(self.path, self.timeout_s)
                try:
                    rep = self._client.call(req)
                    self._used_s = time.monotonic()
                    return rep
                except ClientError:
                    self._client.close()
                    self._client = None
                    if fresh or attempt == 1 or not retry:
                        raise
            raise AssertionError("unreachable")

    def keepalive(self) -> None:
        """A status request if the connection has been quiet for ``keepalive_s`` (never waits for
        a call in progress: that one keeps it alive)."""
        if self._client is None or time.monotonic() - self._used_s < self.keepalive_s:
            return
        if self._lock.acquire(blocking=False):
            try:
                self._client.call({"cmd": "status"})
                self._used_s = time.monotonic()
            except ClientError:
                self._client.close()
                self._client = None
            finally:
                self._lock.release()

    def close(self) -> None:
        with self._lock:
            if self._client is not None:
                self._client.close()
                self._client = None


def _stderr_line(line: str) -> None:
    """One write: the daemon writes to the same stderr (the journal), lines must not interleave."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


class CallLog:
    """One line per control call on stderr (the journal under systemd), naming the Foxglove client:
    at most MAX_LOG_LINES_PER_S a second, the rest counted in one line. Written by a thread of its
    own through a bounded queue: a stderr that blocks (a pipe nobody reads, a busy journald) delays
    no call, an E-stop least of all (a full queue drops the line, counted in ``dropped``)."""

    def __init__(self, write: Callable[[str], None] | None = None):
        self._write = write or _stderr_line
        self._lock = threading.Lock()
        self._second, self._lines, self._hidden = 0, 0, 0
        self._out: queue.Queue = queue.Queue(maxsize=256)
        self.calls = 0
        self.refused = 0
        self.dropped = 0
        threading.Thread(target=self._writer, name="ewbd-console-log", daemon=True).start()

    def _writer(self) -> None:
        while True:
            self._write(self._out.get())

    def _put(self, line: str) -> None:
        try:
            self._out.put_nowait(line)
        except queue.Full:
            self.dropped += 1

    def call(self, origin: str, what: str, rep: dict, *, show: bool = True) -> None:
        """Count the call; its line too, if ``show`` (the daemon logs the calls it answers that
        change something itself: its ``control`` event, in the log file and the journal)."""
        ok = rep.get("ok") is True
        with self._lock:
            self.calls += 1
            self.refused += not ok
            if not show:
                return
            second = int(time.monotonic())
            if second != self._second:
                if self._hidden:
                    self._put(f"ewbd live: {self._hidden} more control calls in the last second not shown")
                self._second, self._lines, self._hidden = second, 0, 0
            if self._lines >= MAX_LOG_LINES_PER_S:
                self._hidden += 1
                return
            self._lines += 1
        self._put(f"ewbd live: {origin}: {what}: " + ("ok" if ok else f"refused: {rep.get('error', 'refused')}"))


class CallBudget:
    """A token bucket that never waits: ``take()`` is True while the rate allows a call."""

    def __init__(self, rate_per_s: float, burst: float):
        self.rate, self.burst = rate_per_s, burst
        self._tokens, self._t = burst, time.monotonic()
        self._lock = threading.Lock()

    def take(self) -> bool:
        with self._lock:
            now = time.monotonic()
            self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate)
            self._t = now
            if self._tokens < 1.0:
                return False
            self._tokens -= 1.0
            return True


BUSY = f"busy: the live view forwards at most {CALLS_PER_S:g} calls a second (E-stop and disarm are never refused)"


class Console:
    """The live view's services, on three control links; the parameters (full mode) beside them."""

    def __init__(self, mode: str, socket_path: str, timeout_s: float, keepalive_s: float,
                 log: CallLog | None = None):
        self.specs = services_for(mode)
        self.mode = mode
        self.links = {name: ControlLink(socket_path, timeout_s, keepalive_s) for name in ("urgent", "calls", "reads")}
        self.log = log or CallLog()
        self.budget = CallBudget(CALLS_PER_S, CALLS_BURST)

    def link_for(self, cmd: str) -> ControlLink:
        return self.links["urgent" if cmd in URGENT else "reads" if cmd in READS else "calls"]

    def call(self, spec: ServiceSpec, client_id: int, encoding: str, payload: bytes) -> dict:
        """The daemon's reply to one service call (a refusal too: {"ok": false, "error": ...})."""
        origin = f"foxglove client {client_id}"
        reached = False
        try:
            req = {"cmd": spec.cmd, **request_body(spec.cmd, encoding, payload), "origin": origin}
            if spec.cmd not in URGENT and not self.budget.take():
                time.sleep(BUSY_DELAY_S)
                raise RequestError(BUSY)
            rep = self.link_for(spec.cmd).call(req, retry=spec.cmd in URGENT or spec.cmd in READS)
            reached = True
        except (RequestError, ClientError) as exc:
            rep = {"ok": False, "error": str(exc)}
        self.log.call(origin, spec.name, rep, show=not reached or spec.cmd in READS)
        return rep

    def handler(self, spec: ServiceSpec) -> Callable:
        """The service's handler (foxglove-sdk calls it in a thread of its own): the reply as JSON,
        or the refusal raised."""
        refused = refusal_type(spec.cmd)

        def handle(request) -> bytes:
            rep = self.call(spec, request.client_id, request.encoding, request.payload)
            if rep.get("ok") is not True:
                raise refused(str(rep.get("error", "refused")))
            return json.dumps({k: v for k, v in rep.items() if k != "id"}, separators=(",", ":")).encode()
        return handle

    def keepalive(self) -> None:
        for link in self.links.values():
            link.keepalive()

    def close(self) -> None:
        for link in self.links.values():
            link.close()


def foxglove_services(console: Console) -> list:
    """The console's services as foxglove-sdk ``Service`` objects, JSON requests and responses with
    their JSON Schemas advertised."""
    from foxglove import Schema
    from foxglove.websocket import MessageSchema, Service, ServiceSchema

    def schema(name: str, body: dict) -> MessageSchema:
        return MessageSchema(encoding="json", schema=Schema(name=name, encoding="jsonschema",
                                                            data=json.dumps(body).encode()))
    return [Service(s.name, schema=ServiceSchema(name=f"ewbd/{s.cmd}", request=schema(f"ewbd/{s.cmd}/request",
                                                                                       s.request),
                                                 response=schema(f"ewbd/{s.cmd}/response", RESPONSE_SCHEMA)),
                    handler=console.handler(s))
            for s in console.specs]
