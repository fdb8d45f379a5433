"""The settable keys (service.settable: ``controller.kp``, ...) as Foxglove parameters, with the
loop's state, fault, backend and rate read-only beside them (live_control full).

Rule: as for the services (ewbd/service/console.py), a set is the request ``ewbctl set`` sends,
with the Foxglove client as its origin: the daemon bounds, applies (bumplessly, between two
ticks), logs it and writes it into the next file's metadata. The live view holds no authority.

foxglove-sdk calls the parameter callbacks in its server's own thread: one that waits stalls
every client, E-stops included. So they never wait for the daemon: a get answers from the
values last polled; a set is judged with the daemon's own validation (``validate_request``, the
bounds the daemon sent) and answered at once -- in range, the new value, and the request goes to
the daemon; out of range, the unchanged value, with the reason as a warning status (the
parameters API has no per-request error) -- and the daemon's answer corrects the value if it
differs. The values are polled every POLL_PERIOD_S: a change by ewbctl, ``ewbctl gains`` or
gain scheduling reaches subscribed clients within two polls.
"""
from __future__ import annotations

import json
import queue
import threading
from collections.abc import Callable

from ewbd.service.client import ClientError
from ewbd.service.console import BUSY, Console
from ewbd.service.protocol import Limits, RequestError, validate_request

__all__ = ["POLL_PERIOD_S", "READ_ONLY", "ParameterBoard"]

POLL_PERIOD_S = 0.2
READ_ONLY = ("state", "fault", "backend", "loop.rate_hz")
#: sets waiting for the daemon; beyond, a set is answered unchanged ("busy")
MAX_PENDING_SETS = 16


def _jsonable(value: object) -> bool:
    try:
        json.dumps(value, allow_nan=False)
        return True
    except (TypeError, ValueError):
        return False


class ParameterBoard:
    """The parameters of one live view. ``publish(values)`` and ``warn(text, id)`` reach the
    clients (the WebSocket server's publish_parameter_values and publish_status)."""

    def __init__(self, console: Console):
        self.console = console
        self.publish: Callable[[dict[str, object]], None] = lambda values: None
        self.warn: Callable[[str, str], None] = lambda text, status_id: None
        self._lock = threading.Lock()
        self._values: dict[str, object] = {}  # what the clients were last shown
        self._pending: dict[str, int] = {}    # sets in flight, per key: a poll leaves these alone
        self._limits: Limits | None = None    # the daemon's settable bounds (first poll)
        self._sets: queue.Queue = queue.Queue(maxsize=MAX_PENDING_SETS)
        # the warnings, published from the sets' thread: one sent from the callback delays its answer
        # (foxglove-sdk sends them as two frames; the second waits ~40 ms for the first's TCP ACK)
        self._warnings: queue.Queue = queue.Queue(maxsize=64)

    def attach(self, publish: Callable[[dict[str, object]], None], warn: Callable[[str, str], None]) -> None:
        self.publish, self.warn = publish, warn

    # ---------------------------------------------------------------- the daemon's values
    def poll(self) -> None:
        """The daemon's status and parameters; the values that changed, published. Raises
        ClientError if the daemon cannot be reached."""
        link = self.console.links["reads"]
        st = link.call({"cmd": "status"}, retry=True)
        pr = link.call({"cmd": "parameters"}, retry=True)
        if st.get("ok") is not True or pr.get("ok") is not True:
            return
        values: dict[str, object] = {k: pr["controller"][k.split(".", 1)[1]] for k in pr["settable"]}
        values.update({"state": st["state"], "fault": st["fault"] or "none", "backend": st["backend"],
                       "loop.rate_hz": st["rate_hz"]})
        with self._lock:
            if self._limits is None:
                self._limits = Limits(settable={k: (float(lo), float(hi)) for k, (lo, hi) in pr["settable"].items()})
            changed = {k: v for k, v in values.items() if not self._pending.get(k) and self._values.get(k, self) != v}
            self._values.update(changed)
        if changed:
            self.publish(changed)

    def get(self, names: list[str]) -> dict[str, object]:
        """The values last polled: those named (all if none are)."""
        with self._lock:
            return {k: v for k, v in self._values.items() if not names or k in names}

    # ---------------------------------------------------------------- sets
    def set(self, client_id: int, changes: list[tuple[str, object]]) -> dict[str, object]:
        """The answer to a client's set: each parameter's value now (never waits for the daemon)."""
        origin = f"foxglove client {client_id}"
        out: dict[str, object] = {}
        for name, value in changes:
            shown = self._set_one(origin, name, value)
            if shown is not None:
                out[name] = shown
        return out

    def _set_one(self, origin: str, name: str, value: object) -> object:
        with self._lock:
            current, limits = self._values.get(name), self._limits
        if limits is None or name not in limits.settable:
            why = "read-only" if name in READ_ONLY else "not a parameter of ewbd"
            self._refused(origin, name, f"set {name[:60]}: {why}", current)
            return current
        req = {"cmd": "set", "key": name, "value": value, "origin": origin}
        try:
            predicted, error = validate_request(req, limits).value, None
        except RequestError as exc:
            predicted, error = None, str(exc)
        if not _jsonable(value):  # nothing the control protocol can carry: refused here, as the daemon would
            self._refused(origin, name, error or f"set {name}: not a JSON value", current)
            return current
        if not self.console.budget.take():
            self._refused(origin, name, f"set {name}: {BUSY}", current)
            return current
        try:
            self._sets.put_nowait((req, predicted))
        except queue.Full:
            self._refused(origin, name, f"set {name}: busy: {MAX_PENDING_SETS} sets wait for the daemon", current)
            return current
        if error is not None:
            self._warn(f"{origin}: {error}; {name} unchanged at {current!r}", f"ewbd-set-{name}")
            return current
        with self._lock:
            self._pending[name] = self._pending.get(name, 0) + 1
            self._values[name] = predicted
        return predicted

    def _refused(self, origin: str, name: str, error: str, current: object) -> None:
        self.console.log.call(origin, f"set {name[:60]}", {"ok": False, "error": error})
        self._warn(f"{origin}: {error}; {name[:60]} unchanged" + ("" if current is None else f" at {current!r}"),
                   f"ewbd-set-{name[:60]}")

    def _warn(self, text: str, status_id: str) -> None:
        try:
            self._warnings.put_nowait((text, status_id))
        except queue.Full:
            return  # a flood of refused sets: 64 warnings waiting are enough
        try:
            self._sets.put_nowait(None)  # wakes the sets' thread
        except queue.Full:
            pass  # it is busy with sets: it publishes the warnings after the next one

    def run_sets(self, stop: threading.Event) -> None:
        """Until ``stop``: each set sent to the daemon, its answer logged; a value the daemon did
        not apply as predicted corrected (published again by the next poll)."""
        while not stop.is_set():
            try:
                item = self._sets.get(timeout=POLL_PERIOD_S)
            except queue.Empty:
                item = None
            while not self._warnings.empty():
                self.warn(*self._warnings.get_nowait())
            if item is None:  # a wake-up for the warnings, or none
                continue
            req, predicted = item
            try:
                rep, reached = self.console.links["calls"].call(req, retry=False), True
            except ClientError as exc:
                rep, reached = {"ok": False, "error": str(exc)}, False
            # the daemon logs the sets it answers (its control event): the line here only for one it did not
            self.console.log.call(req["origin"], f"set {req['key']}", rep, show=not reached)
            key = req["key"]
            with self._lock:
                self._pending[key] -= 1
                applied = rep.get(key) if rep.get("ok") is True else None
                if applied != predicted:
                    self._values.pop(key, None)  # the next poll publishes the value in force
            if predicted is not None and applied is None:
                self.warn(f"{req['origin']}: {rep.get('error', 'refused')}; {key} unchanged", f"ewbd-set-{key}")
