"""Checks of `ewbd serve`'s control socket (service.socket, service.socket_group): whether a service
already answers on it (the bus checks must not run beside it) and whether `ewbd serve` could make
it. A connect is the only thing done to the socket: nothing is sent, nothing created. And, with
service.live_control on, what the live view's console exposes (a warning: read from the config).
"""
from __future__ import annotations

import errno
import grp
import os
import pwd
import socket
from pathlib import Path

from ewbd.check.base import Check, Result, Status
from ewbd.config import is_loopback_host


def _connects(path: str) -> tuple[bool, str | None]:
    """(a server accepted, why it could not be told or None)."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(path)
        return True, None
    except (FileNotFoundError, ConnectionRefusedError, NotADirectoryError):
        return False, None
    except OSError as exc:
        if exc.errno in (errno.ENOENT, errno.ECONNREFUSED, errno.ENOTSOCK):
            return False, None
        return False, exc.strerror or str(exc)
    finally:
        s.close()


class ServiceRunningCheck(Check):
    """An `ewbd serve` already running: on a bus backend the check's driver and loop would send
    commands beside it (counter errors, a latched fault on the board), so they wait for this."""

    name = "service.running"

    def __init__(self, socket_path: str, on_bus: bool):
        self.path, self.on_bus = socket_path, on_bus

    def run(self) -> Result:
        running, why = _connects(self.path)
        limit = "no ewbd serve running" + (" on this bus" if self.on_bus else "")
        stop = "stop it first: `systemctl stop ewbd` (or end the `ewbd serve` by hand)"
        if why is not None:
            return Result(Status.FAIL if self.on_bus else Status.WARN, f"cannot tell: {self.path}: {why}", limit,
                          "run ewbd check as root or as a member of the socket's group")
        if running and self.on_bus:
            return Result(Status.FAIL, f"ewbd serve answers on {self.path}: the check would drive the bus beside "
                          "it", limit, stop)
        if running:
            return Result(Status.WARN, f"ewbd serve answers on {self.path}: the timing measured here shares the "
                          "machine with it", limit, stop)
        return Result(Status.OK, f"none on {self.path}", limit)


class ControlSocketCheck(Check):
    """The socket's directory exists and is writable, and its group exists."""

    name = "service.socket"

    def __init__(self, socket_path: str, group: str | None):
        self.path, self.group = socket_path, group

    def _group(self) -> tuple[Status, str, str]:
        """(status, what, remedy) of service.socket_group."""
        g = self.group
        if g is None:
            return Status.OK, "group: the service's own (Group= of the unit)", ""
        try:
            gr = grp.getgrgid(int(g)) if g.isdigit() else grp.getgrnam(g)
        except KeyError:
            return (Status.FAIL, f"group {g!r} does not exist: ewbd serve refuses to start",
                    f"create it (`groupadd {g}`) or set service.socket_group: null")
        try:
            me = pwd.getpwuid(os.getuid()).pw_name
        except KeyError:  # a uid without a passwd entry (a container)
            me = str(os.getuid())
        member = os.getuid() == 0 or gr.gr_gid in os.getgroups() or me in gr.gr_mem
        members = ", ".join(gr.gr_mem) or "none listed"
        if not member:
            return (Status.WARN, f"group {gr.gr_name} (members: {members}); {me} is not in it: ewbd serve run as "
                    f"{me} cannot give the socket that group",
                    f"SupplementaryGroups={gr.gr_name} in the unit, or `usermod -aG {gr.gr_name} {me}`")
        return Status.OK, f"group {gr.gr_name} (members: {members})", ""

    def run(self) -> Result:
        d = Path(os.path.dirname(os.path.abspath(self.path)))
        limit = "directory exists and is writable; the group exists"
        g_status, g_what, g_remedy = self._group()
        if not d.exists():
            status = Status.FAIL if g_status is Status.FAIL else Status.WARN
            return Result(status, f"{d} does not exist (systemd's RuntimeDirectory=ewbd makes /run/ewbd when "
                          f"ewbd.service starts); {g_what}", limit,
                          g_remedy or f"for `ewbd serve` by hand: mkdir -p {d}, or service.socket elsewhere")
        if not d.is_dir():
            return Result(Status.FAIL, f"{d} is not a directory; {g_what}", limit, "set service.socket elsewhere")
        if not os.access(d, os.W_OK | os.X_OK):
            return Result(Status.FAIL, f"{d} is not writable by this user; {g_what}", limit,
                          "run as the service's user, or set service.socket in a writable directory")
        return Result(g_status, f"{d} writable; {g_what}", limit, g_remedy)


class LiveControlCheck(Check):
    """service.live_control safe or full: foxglove-sdk's WebSocket server has no authentication, so
    the control socket's group does not decide who operates the brake: any process that reaches the
    live view's port does. Always a warning (the operator decides); built only with control on."""

    name = "service.live_control"

    def __init__(self, mode: str, host: str, port: int):
        self.mode, self.host, self.port = mode, host, port

    def run(self) -> Result:
        can = ("E-stop and disarm the brake" if self.mode == "safe"
               else "operate the brake (arm, setpoints, profiles, the settable gains)")
        where = ("loopback: every process on this PC" if is_loopback_host(self.host)
                 else "beyond loopback (live_control_remote: true): every machine that reaches it")
        value = (f"live_control {self.mode} on {self.host}:{self.port}, no authentication (foxglove-sdk's server): "
                 f"any process that reaches the port can {can}, whatever service.socket_group allows; reachable "
                 f"from {where}")
        remedy = ("keep service.live_host on loopback and reach it from another machine by SSH port forwarding "
                  f"(ssh -L {self.port}:127.0.0.1:{self.port} USER@BENCH-PC); live_control safe serves only "
                  "E-stop, disarm and status; off serves none")
        return Result(Status.WARN, value, "off, or only trusted processes can reach the port", remedy,
                      figures={"mode": self.mode, "host": self.host, "port": self.port,
                               "loopback": is_loopback_host(self.host)})
