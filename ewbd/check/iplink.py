"""A network interface as `ip -details -statistics -json link show IF` reports it (iproute2): the
one source of the CAN checks' interface facts. ``IpCommand`` runs ip; a test hands the checks
any other ``LinkSource`` (e.g. recorded outputs).
"""
from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass
from typing import Any, Protocol


class IpUnavailable(Exception):
    """ip cannot be run or its output not read; ``str()`` says why."""


class LinkSource(Protocol):
    def link(self, ifname: str) -> dict[str, Any] | None:
        """The interface's JSON object, or None when it does not exist."""


class IpCommand:
    """``ip -details -statistics -json link show IF``."""

    def __init__(self, exe: str | None = None):
        self.exe = exe if exe is not None else shutil.which("ip")

    def link(self, ifname: str) -> dict[str, Any] | None:
        if self.exe is None:
            raise IpUnavailable("ip (iproute2) is not installed")
        try:
            p = subprocess.run([self.exe, "-details", "-statistics", "-json", "link", "show", ifname],
                               capture_output=True, text=True, timeout=10, stdin=subprocess.DEVNULL)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise IpUnavailable(f"{self.exe}: {exc}") from None
        if p.returncode != 0:
            if "does not exist" in p.stderr:
                return None
            raise IpUnavailable(f"ip link show {ifname}: exit {p.returncode}: {p.stderr.strip()}")
        return parse_link(p.stdout, ifname)


def parse_link(text: str, ifname: str) -> dict[str, Any]:
    try:
        links = json.loads(text)
    except json.JSONDecodeError as exc:
        raise IpUnavailable(f"ip link show {ifname}: output is not JSON ({exc})") from None
    if not isinstance(links, list) or not links or not isinstance(links[0], dict):
        raise IpUnavailable(f"ip link show {ifname}: no interface in its output")
    return links[0]


@dataclass(frozen=True)
class CanLink:
    """The facts the checks judge, read from one ip JSON object (absent keys: None)."""

    name: str
    kind: str | None              # linkinfo.info_kind: "can", "vcan", ...
    up: bool                      # administratively up (flag UP)
    carrier: bool                 # LOWER_UP (a CAN controller in bus-off has none)
    operstate: str | None
    txqlen: int | None
    bitrate: int | None           # info_data.bittiming.bitrate (real CAN only)
    sample_point: float | None
    state: str | None             # info_data.state: ERROR-ACTIVE, ERROR-WARNING, ERROR-PASSIVE, BUS-OFF, STOPPED
    berr_tx: int | None           # the controller's error counters now (berr_counter)
    berr_rx: int | None
    restart_ms: int | None
    xstats: dict[str, int]        # info_xstats: restarts, bus_error, arbitration_lost, error_*, bus_off
    rx_errors: int
    tx_errors: int
    rx_dropped: int
    tx_dropped: int

    @classmethod
    def of(cls, d: dict[str, Any]) -> "CanLink":
        info = d.get("linkinfo", {})
        data = info.get("info_data", {})
        bt = data.get("bittiming", {})
        berr = data.get("berr_counter", {})
        stats = d.get("stats64", d.get("stats", {}))
        rx, tx = stats.get("rx", {}), stats.get("tx", {})
        flags = d.get("flags", [])
        sp = bt.get("sample_point")
        return cls(name=d.get("ifname", "?"), kind=info.get("info_kind"), up="UP" in flags,
                   carrier="LOWER_UP" in flags, operstate=d.get("operstate"), txqlen=d.get("txqlen"),
                   bitrate=bt.get("bitrate"), sample_point=None if sp is None else float(sp),
                   state=data.get("state"), berr_tx=berr.get("tx"), berr_rx=berr.get("rx"),
                   restart_ms=data.get("restart_ms"), xstats=dict(info.get("info_xstats", {})),
                   rx_errors=rx.get("errors", 0), tx_errors=tx.get("errors", 0),
                   rx_dropped=rx.get("dropped", 0), tx_dropped=tx.get("dropped", 0))
