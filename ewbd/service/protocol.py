"""The control protocol: one JSON object per line each way; validation as pure functions.

Requests (``id`` is optional on every request and echoed in the reply; ``origin``, optional too,
names who sent it, e.g. ``"foxglove client 3"``: the daemon's log event of the call names it)::

    {"cmd": "status"}
    {"cmd": "parameters"}                                      # the controller's values and the settable bounds
    {"cmd": "arm"} / {"cmd": "disarm"} / {"cmd": "reset"} / {"cmd": "stop"} / {"cmd": "log_rotate"}
                                                               # arm: answered once armed or refused
                                                               # (it may wait for the arming gate)
    {"cmd": "estop"}                                           # never queued, never refused: latched until reset
    {"cmd": "setpoint", "value": 5000.0}                      # N, finite, within the limits
    {"cmd": "run", "profile": "step:5000@0.2"}                 # or "programme"
    {"cmd": "run", "profile": {"points": [[0, 0], [0.1, 5000]], "name": "ramp.yaml"}}
    {"cmd": "set", "key": "controller.kp", "value": 2.5e-4}    # only keys in limits.settable
    {"cmd": "gains", "controller": {"kp": 8.6e-4, "ki": 2.45e-3, "anti_windup": "clamping"}}
                                                               # a controller section: numbers within
                                                               # limits.settable, choices as the schema has them

Replies: ``{"ok": true, ...}`` or ``{"ok": false, "error": "one line"}``.

A profile given as a string is a built-in spec only: the daemon never opens a path a
client names (the client, ``ewbctl run FILE.yaml``, reads the file and sends its points).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from typing import Literal, get_origin

from ewbd.controller import ControllerParams
from ewbd.errors import ProfileError
from ewbd.profiles import (REFERENCE_FULL_FORCE_N, Profile, check_profile_forces, force_limit_error, parse_profile,
                           table_from_data)

__all__ = ["COMMANDS", "Command", "Limits", "READS", "RequestError", "URGENT", "error_reply", "origin_of",
           "validate_request"]

PROTOCOL_VERSION = 1
MAX_SPEC_CHARS = 64
MAX_NAME_CHARS = 128
MAX_ORIGIN_CHARS = 64


class RequestError(ValueError):
    """A request the daemon refuses; ``str(exc)`` is the one-line error sent back."""


@dataclass(frozen=True)
class Limits:
    """Bounds the handler validates against (the daemon builds it from its ``service:`` config).

    Any object with these attributes works (e.g. the pydantic config section)."""

    min_setpoint_n: float = 0.0
    max_setpoint_n: float = REFERENCE_FULL_FORCE_N
    max_profile_points: int = 100_000
    max_profile_duration_s: float = 3600.0
    settable: Mapping[str, tuple[float, float]] = field(default_factory=dict)  # key -> (min, max), inclusive


@dataclass(frozen=True)
class Command:
    name: str
    value: float | None = None  # setpoint [N], or the new value for `set`
    profile: Profile | None = None  # run
    key: str | None = None  # set
    controller: Mapping[str, object] | None = None  # gains: controller key -> new value
    origin: str | None = None  # who sent it (the request's "origin")


# command -> allowed keys besides "cmd" and "id"
COMMANDS: dict[str, frozenset[str]] = {
    "status": frozenset(), "arm": frozenset(), "disarm": frozenset(), "reset": frozenset(),
    "stop": frozenset(), "log_rotate": frozenset(), "estop": frozenset(),
    "setpoint": frozenset({"value"}), "run": frozenset({"profile"}), "set": frozenset({"key", "value"}),
    "gains": frozenset({"controller"}), "parameters": frozenset(),
}
#: never queued, never refused: a flag the loop reads every tick (the control server's urgent path)
URGENT = frozenset({"estop", "disarm"})
#: answered from what the daemon knows, changing nothing
READS = frozenset({"status", "parameters"})
_REQUIRED = {"setpoint": ("value",), "run": ("profile",), "set": ("key", "value"), "gains": ("controller",)}
#: controller keys whose value is a choice (the schema checks it), not a number within bounds
_CHOICE_KEYS = frozenset(k for k, f in ControllerParams.model_fields.items() if get_origin(f.annotation) is Literal)


def error_reply(message: str, req_id: object = None) -> dict:
    r = {"ok": False, "error": message}
    if req_id is not None:
        r["id"] = req_id
    return r


def _number(v: object, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RequestError(f"{what}: expected a number, got {type(v).__name__}")
    try:
        x = float(v)
    except OverflowError:
        raise RequestError(f"{what}: out of range") from None
    if not math.isfinite(x):
        raise RequestError(f"{what}: must be finite")
    return x


def _check_force(x: float, limits, what: str) -> None:
    error = force_limit_error(x, limits, what)
    if error is not None:
        raise RequestError(error)


def _profile(p: object, limits) -> Profile:
    if isinstance(p, str):
        if len(p) > MAX_SPEC_CHARS:
            raise RequestError(f"profile: spec longer than {MAX_SPEC_CHARS} characters")
        if not (p == "programme" or p.startswith("step:")):
            # anything else would make parse_profile open a file on the daemon's side
            raise RequestError(f"profile {p!r}: expected step:FORCE_N[@T_S] or programme "
                               "(send a table as {\"points\": [[t_s, force_n], ...]})")
        try:
            prof = parse_profile(p)
        except ProfileError as exc:
            raise RequestError(str(exc)) from None
    elif isinstance(p, dict):
        name = p.get("name", "client table")
        if not isinstance(name, str) or not name or len(name) > MAX_NAME_CHARS or not name.isprintable():
            raise RequestError(f"profile name: expected printable text of 1..{MAX_NAME_CHARS} characters")
        pts = p.get("points")
        if isinstance(pts, list) and len(pts) > limits.max_profile_points:
            raise RequestError(f"profile {name}: {len(pts)} points, more than {limits.max_profile_points}")
        try:
            prof = table_from_data(p, name)
        except ProfileError as exc:
            raise RequestError(str(exc)) from None
        except OverflowError:
            raise RequestError(f"profile {name}: a number is out of range") from None
    else:
        raise RequestError(f"profile: expected a spec string or {{\"points\": ...}}, got {type(p).__name__}")
    if prof.duration_s > limits.max_profile_duration_s:
        raise RequestError(f"profile {prof.name}: {prof.duration_s:g} s, longer than {limits.max_profile_duration_s:g} s")
    try:
        check_profile_forces(prof, limits)
    except ProfileError as exc:
        raise RequestError(str(exc)) from None
    return prof


def _gains(section: object, limits) -> dict[str, object]:
    """A controller section: every key a controller key; numbers finite and within the
    service's settable bounds (a key without bounds is not settable); choices passed on
    for the schema to check with the whole section."""
    if not isinstance(section, dict) or not section:
        raise RequestError("gains: expected a non-empty mapping of controller keys (a controller: section)")
    settable = limits.settable or {}
    out: dict[str, object] = {}
    for key, value in section.items():
        if not isinstance(key, str) or key not in ControllerParams.model_fields:
            raise RequestError(f"gains: unknown controller key {str(key)[:40]!r} "
                               f"(keys: {', '.join(ControllerParams.model_fields)})")
        if key in _CHOICE_KEYS:
            if not isinstance(value, str) or len(value) > MAX_NAME_CHARS:
                raise RequestError(f"gains {key}: expected one of the schema's choices, got {str(value)[:40]!r}")
            out[key] = value
            continue
        bounds = settable.get(f"controller.{key}")
        if bounds is None:
            raise RequestError(f"gains {key}: not settable at run time (service.settable has no bounds for "
                               f"controller.{key})")
        x = _number(value, f"gains {key}")
        lo, hi = (float(b) for b in bounds)
        if not lo <= x <= hi:
            raise RequestError(f"gains {key} {x:g}: outside [{lo:g}, {hi:g}] (service.settable)")
        out[key] = x
    return out


def origin_of(req: object) -> str | None:
    """The request's ``origin`` when it is well formed (printable text of 1..MAX_ORIGIN_CHARS), else None."""
    origin = req.get("origin") if isinstance(req, dict) else None
    if isinstance(origin, str) and 0 < len(origin) <= MAX_ORIGIN_CHARS and origin.isprintable():
        return origin
    return None


def validate_request(req: dict, limits) -> Command:
    """The request as a ``Command``, or ``RequestError`` naming what is wrong. Pure: no side effects."""
    cmd = _validate(req, limits)
    origin = origin_of(req)
    return cmd if origin is None else replace(cmd, origin=origin)


def _validate(req: dict, limits) -> Command:
    if not isinstance(req, dict):
        raise RequestError(f"request: expected a JSON object, got {type(req).__name__}")
    cmd = req.get("cmd")
    if cmd is None:
        raise RequestError("request: missing \"cmd\"")
    if not isinstance(cmd, str):
        raise RequestError(f"cmd: expected a string, got {type(cmd).__name__}")
    if cmd not in COMMANDS:
        raise RequestError(f"unknown command {cmd[:40]!r} (known: {', '.join(COMMANDS)})")
    rid = req.get("id")
    if rid is not None and (isinstance(rid, bool) or not isinstance(rid, (str, int)) or len(str(rid)) > 64):
        raise RequestError("id: expected a string or an integer (at most 64 characters)")
    origin = origin_of(req)
    if "origin" in req and origin is None:
        raise RequestError(f"origin: expected printable text of 1..{MAX_ORIGIN_CHARS} characters")
    extra = set(req) - COMMANDS[cmd] - {"cmd", "id", "origin"}
    if extra:
        raise RequestError(f"{cmd}: unknown keys {sorted(str(k)[:40] for k in extra)}"
                           + (f" (allowed: {', '.join(sorted(COMMANDS[cmd]))})" if COMMANDS[cmd] else ""))
    for k in _REQUIRED.get(cmd, ()):
        if k not in req:
            raise RequestError(f"{cmd}: missing \"{k}\"")
    if cmd == "setpoint":
        x = _number(req["value"], "setpoint value")
        _check_force(x, limits, "setpoint")
        return Command("setpoint", value=x)
    if cmd == "run":
        return Command("run", profile=_profile(req["profile"], limits))
    if cmd == "set":
        key = req["key"]
        if not isinstance(key, str):
            raise RequestError(f"set key: expected a string, got {type(key).__name__}")
        settable = limits.settable or {}
        if key not in settable:
            raise RequestError(f"set {key[:60]!r}: not settable at run time"
                               + (f" (settable: {', '.join(sorted(settable))})" if settable else ""))
        x = _number(req["value"], f"set {key}")
        lo, hi = (float(b) for b in settable[key])
        if not lo <= x <= hi:
            raise RequestError(f"set {key} {x:g}: outside [{lo:g}, {hi:g}]")
        return Command("set", value=x, key=key)
    if cmd == "gains":
        return Command("gains", controller=_gains(req["controller"], limits))
    return Command(cmd)
