"""``ewbctl``: talk to ``ewbd serve`` over its control socket.

    ewbctl [--socket PATH] [--json] [--timeout S] COMMAND ...
    commands: status | arm | disarm | estop | reset | stop | setpoint N | run PROFILE | log rotate | set KEY VALUE

``arm`` may wait for the daemon's arming gate (up to ``service.arm_wait_s``, 1.5 s, below the
default ``--timeout``). ``estop`` sends ``{"cmd": "estop"}``: the daemon never refuses it (it
bypasses the request queue), sends PC_EStop and puts the loop in the safe state within one tick,
latched as a fault until ``reset``. ``--timeout S`` is the reply timeout, more than 0 and at most
3600 s.

PROFILE is ``step:FORCE_N[@T_S]``, ``programme``, or a YAML file that ewbctl reads itself
and sends as ``{"points": ...}`` (the daemon never opens a client's path).

Exit status: 0 ok, 1 the daemon refused (error reply), 2 usage, file or connection error.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from ewbd.service import DEFAULT_SOCKET
from ewbd.service.client import ClientError, ControlClient, request

__all__ = ["ClientError", "ControlClient", "main", "request"]


def _read_yaml(path: str, what: str, check=None):
    """A YAML file the client reads (the daemon never opens a client's path): its data, after
    ``check(data)``; every problem one ClientError line."""
    from ewbd.config import parse_yaml
    from ewbd.errors import EwbdError
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ClientError(f"{what} file {path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None
    try:
        data = parse_yaml(text, path)
        if check is not None:
            check(data)
    except EwbdError as exc:
        raise ClientError(str(exc)) from None
    return data


def profile_arg(spec: str) -> object:
    """A built-in spec as is; a YAML file read here and sent as {"points": ..., "name": ...}."""
    if spec == "programme" or spec.startswith("step:"):
        return spec
    from ewbd.profiles import table_from_data
    # the same check as the daemon's, with the file's name
    data = _read_yaml(spec, "profile", lambda d: table_from_data(d, spec))
    points = data["points"] if isinstance(data, dict) else data
    return {"points": points, "name": Path(spec).name}


def gains_arg(path: str) -> dict:
    """The ``controller:`` section of a YAML file (e.g. what ``ewbd tune --write`` wrote), read
    and checked here; the daemon validates the values."""
    data = _read_yaml(path, "gains")
    section = data.get("controller") if isinstance(data, dict) else None
    if not isinstance(section, dict) or not section:
        raise ClientError(f"gains file {path}: no controller: section (expected controller: {{kp: ..., ...}})")
    return section


def build_request(args) -> dict:
    c = args.command
    if c == "setpoint":
        return {"cmd": "setpoint", "value": args.value}
    if c == "run":
        return {"cmd": "run", "profile": profile_arg(args.profile)}
    if c == "log":
        return {"cmd": "log_rotate"}
    if c == "set":
        return {"cmd": "set", "key": args.key, "value": args.value}
    if c == "gains":
        return {"cmd": "gains", "controller": gains_arg(args.file)}
    return {"cmd": c}


def _flatten(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict) and v:
            yield from _flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def format_reply(req: dict, rep: dict) -> str:
    body = {k: v for k, v in rep.items() if k not in ("ok", "id")}
    msg = body.pop("message", None)
    lines = [str(msg) if msg else f"{req['cmd'].replace('_', ' ')}: ok"]
    width = max((len(k) for k, _ in _flatten(body)), default=0)
    for k, v in _flatten(body):
        if isinstance(v, float):
            v = f"{v:g}"
        elif isinstance(v, (list, dict)) or v is None:
            v = json.dumps(v)
        lines.append(f"  {k:<{width}}  {v}")
    return "\n".join(lines)


def _finite(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if x != x or x in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return x


MAX_TIMEOUT_S = 3600.0  # the socket's timeout must fit the platform's time_t; an hour is plenty for a reply


def _timeout(text: str) -> float:
    x = _finite(text)
    if not 0 < x <= MAX_TIMEOUT_S:
        raise argparse.ArgumentTypeError(f"{text!r} is not within (0, {MAX_TIMEOUT_S:g}] s")
    return x


class _OneLineParser(argparse.ArgumentParser):
    """A usage error is one line and exit 2 (not argparse's usage block)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    p = _OneLineParser(prog="ewbctl", description="Control a running `ewbd serve` over its socket.")
    p.add_argument("--socket", metavar="PATH", default=os.environ.get("EWBD_SOCKET") or DEFAULT_SOCKET,
                   help=f"control socket (default: $EWBD_SOCKET or {DEFAULT_SOCKET})")
    p.add_argument("--json", action="store_true", help="print the raw JSON reply")
    p.add_argument("--timeout", type=_timeout, default=5.0, metavar="S",
                   help="reply timeout in seconds, in (0, 3600] (default 5)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    sub.add_parser("status", help="state, setpoint, force, loop figures")
    sub.add_parser("arm", help="arm (the loop checks the driver is healthy and waits up to service.arm_wait_s "
                               "for the arming gate)")
    sub.add_parser("disarm", help="to the safe state: 0 V, output disabled")
    sub.add_parser("estop", help="emergency stop: PC_EStop, safe state within one tick, latched until reset; "
                                 "never refused")
    sub.add_parser("reset", help="clear a latched fault (disarmed afterwards)")
    sub.add_parser("stop", help="stop the running profile (setpoint to 0 N)")
    s = sub.add_parser("setpoint", help="hold a constant force setpoint")
    s.add_argument("value", type=_finite, metavar="N", help="force in N")
    r = sub.add_parser("run", help="run a profile")
    r.add_argument("profile", metavar="PROFILE", help="step:FORCE_N[@T_S], programme, or a YAML table file")
    lg = sub.add_parser("log", help="log rotate: close the current log file and start a new one")
    lg.add_argument("action", choices=["rotate"])
    st = sub.add_parser("set", help="change a run-time value within its configured bounds")
    st.add_argument("key", help="e.g. controller.kp")
    st.add_argument("value", type=_finite)
    g = sub.add_parser("gains", help="apply a whole controller: section between ticks, bumplessly")
    g.add_argument("file", metavar="FILE.yaml", help="a YAML file with a controller: section (ewbd tune --write)")
    return p


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2)
        return int(exc.code or 0)
    try:
        req = build_request(args)
        rep = request(args.socket, req, args.timeout)
    except ClientError as exc:
        print(f"ewbctl: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rep))
    elif rep.get("ok") is True:
        print(format_reply(req, rep))
    if rep.get("ok") is not True:
        if not args.json:
            print(f"ewbctl: {req['cmd'].replace('_', ' ')}: {rep.get('error', 'refused')}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
