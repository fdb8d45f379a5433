"""CAN checks for the bus backends (socketcan, vcan): the interface as ip reports it (exists and
up, bitrate, error state and counters, transmit queue), then the driver board on it. The
interface facts come from one ``ip`` snapshot shared by the checks; the board is asked through
the real backend (ewbd.drivers.socketcan), which sends nothing but a disabled 0 V command on close.
"""
from __future__ import annotations

import time
from abc import abstractmethod
from collections.abc import Callable

from ewbd.check.base import Check, Result, Status
from ewbd.check.iplink import CanLink, IpUnavailable, LinkSource
from ewbd.config import CanParams
from ewbd.drivers.socketcan import SocketCanDriver
from ewbd.errors import EwbdError
from firmware_protocol.bus import BusUnavailable, check_interface, interface_hint

#: the transmit queue the project sets (systemd/network/80-can0.link): the kernel's default 10
#: frames overflows (ENOBUFS) on a burst at 1 kHz
MIN_TXQUEUELEN = 64
#: error counters at which a CAN controller goes error-warning (96) and error-passive (128)
BERR_WARNING, BERR_PASSIVE = 96, 128
WIRING = ("check the termination (120 ohm at both ends), the wiring and the bitrate, and that the driver board "
          "is powered (alone on the bus, every frame goes unacknowledged)")


class LinkSnapshot:
    """The interface's ip facts, read once (on first use) for all the CAN checks."""

    def __init__(self, source: LinkSource, channel: str):
        self.source, self.channel = source, channel
        self._read = False
        self._link: CanLink | None = None
        self._error: str | None = None

    def get(self) -> tuple[CanLink | None, str | None]:
        """(the link or None if it does not exist, why ip could not tell or None)."""
        if not self._read:
            self._read = True
            try:
                d = self.source.link(self.channel)
                self._link = None if d is None else CanLink.of(d)
            except IpUnavailable as exc:
                self._error = str(exc)
        return self._link, self._error


class CanInterfaceCheck(Check):
    name = "can.interface"

    def __init__(self, snapshot: LinkSnapshot, bitrate: int, sys_class_net: str = "/sys/class/net"):
        self.snap, self.bitrate, self.sys_class_net = snapshot, bitrate, sys_class_net

    def run(self) -> Result:
        ch = self.snap.channel
        hint = interface_hint(ch, self.bitrate)
        link, why = self.snap.get()
        if why is not None:  # no ip: what /sys/class/net says (exists, up)
            try:
                check_interface(ch, self.bitrate, self.sys_class_net)
            except BusUnavailable as exc:
                return Result(Status.FAIL, str(exc).split(";")[0], "exists and up", hint)
            return Result(Status.WARN, f"{ch} exists and is up; {why}", "exists and up",
                          "install iproute2 for the bitrate, error state and counters")
        if link is None:
            made_by = ("" if ch.startswith("vcan") else
                       "connect the CAN adapter (its kernel driver makes the interface), then ")
            return Result(Status.FAIL, f"{ch} does not exist", "exists and up", made_by + hint)
        figures = {"kind": link.kind, "up": link.up, "carrier": link.carrier, "operstate": link.operstate}
        if not link.up:
            return Result(Status.FAIL, f"{ch} ({link.kind}) is down", "exists and up", hint, figures)
        return Result(Status.OK, f"{ch} ({link.kind}) up, operstate {link.operstate}", "exists and up",
                      figures=figures)


class _LinkCheck(Check):
    """A check of one fact of an interface that exists (can.interface passed)."""

    needs = ("can.interface",)

    def __init__(self, snapshot: LinkSnapshot):
        self.snap = snapshot

    def run(self) -> Result:
        link, why = self.snap.get()
        if link is None:
            return Result(Status.WARN, f"not read: {why}", "-", "install iproute2")
        return self.judge(link)

    @abstractmethod
    def judge(self, link: CanLink) -> Result:
        """The verdict on this fact of ``link``."""


class CanBitrateCheck(_LinkCheck):
    name = "can.bitrate"

    def __init__(self, snapshot: LinkSnapshot, bitrate: int):
        super().__init__(snapshot)
        self.bitrate = bitrate

    def judge(self, link: CanLink) -> Result:
        limit = f"can.bitrate {self.bitrate}"
        figures = {"bitrate": link.bitrate, "sample_point": link.sample_point, "configured": self.bitrate}
        if link.kind != "can":
            return Result(Status.OK, f"{link.kind}: no bit timing (a virtual bus has none)", limit, figures=figures)
        if link.bitrate is None:
            return Result(Status.WARN, "the controller reports no bit timing", limit,
                          f"ip link set {link.name} down && ip link set {link.name} up type can bitrate {self.bitrate}",
                          figures)
        sp = f", sample point {link.sample_point:g}" if link.sample_point is not None else ""
        if link.bitrate != self.bitrate:
            return Result(Status.FAIL, f"{link.bitrate} bit/s{sp}", limit,
                          f"ip link set {link.name} down && ip link set {link.name} up type can bitrate {self.bitrate} "
                          "(systemd/network/80-can0.network: BitRate=), or can.bitrate if the bus really runs at "
                          f"{link.bitrate}", figures)
        return Result(Status.OK, f"{link.bitrate} bit/s{sp}", limit, figures=figures)


class CanStateCheck(_LinkCheck):
    """The controller's error state and counters now, and the error history since it came up."""

    name = "can.state"

    def judge(self, link: CanLink) -> Result:
        figures = {"state": link.state, "berr_tx": link.berr_tx, "berr_rx": link.berr_rx,
                   "restart_ms": link.restart_ms, "xstats": link.xstats, "rx_errors": link.rx_errors,
                   "tx_errors": link.tx_errors, "rx_dropped": link.rx_dropped, "tx_dropped": link.tx_dropped}
        limit = f"ERROR-ACTIVE, error counters < {BERR_WARNING}, no errors since up"
        findings: list[tuple[Status, str, str]] = []  # (status, what, remedy)
        counters = f" (error counters tx {link.berr_tx}, rx {link.berr_rx})" if link.berr_tx is not None else ""
        if link.state in ("BUS-OFF", "STOPPED"):
            findings.append((Status.FAIL, f"{link.state}{counters}",
                             f"{WIRING}; then `ip link set {link.name} type can restart` (or restart-ms 100)"))
        elif link.state == "ERROR-PASSIVE" or max(link.berr_tx or 0, link.berr_rx or 0) >= BERR_PASSIVE:
            findings.append((Status.FAIL, f"{link.state}{counters}", WIRING))
        elif link.state == "ERROR-WARNING" or max(link.berr_tx or 0, link.berr_rx or 0) >= BERR_WARNING:
            findings.append((Status.WARN, f"{link.state}{counters}", WIRING))
        history = {k: v for k, v in {**link.xstats, "rx errors": link.rx_errors, "tx errors": link.tx_errors,
                                     "rx dropped": link.rx_dropped, "tx dropped": link.tx_dropped}.items() if v}
        if history:
            findings.append((Status.WARN, "since up: " + ", ".join(f"{k.replace('_', ' ')} {v}"
                                                                   for k, v in history.items()),
                             f"{WIRING} (the counts restart with `ip link set {link.name} down/up`)"))
        if link.kind == "can" and link.restart_ms == 0:
            findings.append((Status.WARN, "restart-ms 0: after a bus-off the interface stays off",
                             f"ip link set {link.name} type can restart-ms 100 (80-can0.network: RestartSec=100ms)"))
        if not findings:
            now = link.state or f"no controller state ({link.kind})"
            return Result(Status.OK, f"{now}{counters}, no errors since up", limit, figures=figures)
        worst = Status.FAIL if any(s is Status.FAIL for s, _, _ in findings) else Status.WARN
        return Result(worst, "; ".join(w for _, w, _ in findings), limit,
                      "; ".join(dict.fromkeys(r for s, _, r in findings if s is worst)), figures)


class CanTxQueueCheck(_LinkCheck):
    name = "can.txqueuelen"

    def judge(self, link: CanLink) -> Result:
        limit = f">= {MIN_TXQUEUELEN} frames (systemd/network/80-can0.link)"
        figures = {"txqlen": link.txqlen}
        if link.kind != "can":
            return Result(Status.OK, f"{link.txqlen} ({link.kind}: frames are not queued for a bus)", limit,
                          figures=figures)
        if link.txqlen is None or link.txqlen < MIN_TXQUEUELEN:
            return Result(Status.WARN, f"{link.txqlen} frames: a burst of commands overflows it (ENOBUFS)", limit,
                          f"ip link set {link.name} txqueuelen {MIN_TXQUEUELEN} "
                          "(or install systemd/network/80-can0.link)", figures)
        return Result(Status.OK, f"{link.txqlen} frames", limit, figures=figures)


class DriverCheck(Check):
    """The driver board answers: its heartbeat within can.heartbeat_wait_s of opening, then, over
    ``window_s``, no heartbeat gap beyond can.heartbeat_timeout_s, telemetry within
    can.telemetry_timeout_s, and no fault bits. Ages are from the frames' kernel receive times, so
    this process's own scheduling does not count in them."""

    name = "can.driver"
    needs = ("can.interface", "service.running")

    def __init__(self, open_driver: Callable[[], SocketCanDriver], can: CanParams, window_s: float,
                 poll_s: float = 0.001):
        self.open_driver, self.can, self.window_s, self.poll_s = open_driver, can, window_s, poll_s

    def run(self) -> Result:
        can = self.can
        limit = (f"heartbeat within can.heartbeat_wait_s {can.heartbeat_wait_s:g} s, then gaps <= "
                 f"heartbeat_timeout_s {can.heartbeat_timeout_s:g} s, telemetry <= {can.telemetry_timeout_s:g} s, "
                 "no fault bits")
        t0 = time.monotonic()
        try:
            driver = self.open_driver()
        except EwbdError as exc:
            return Result(Status.FAIL, str(exc), limit,
                          "power the driver board and check the bus; without the board: "
                          "`ewbd firmware-sim --channel IF` (never on the rig)")
        first_s = time.monotonic() - t0
        try:
            hb_max, tlm_max, sample = self._watch(driver)
            faults = driver.active_faults()
            figures = {"first_heartbeat_s": first_s, "heartbeat_age_s_max": hb_max, "telemetry_age_s_max": tlm_max,
                       "firmware_version": driver.firmware_version, "fault_bits": faults, **driver.counters()}
        finally:
            driver.close()
        value = (f"heartbeat after {first_s:.2f} s (firmware protocol v{driver.firmware_version}); over "
                 f"{self.window_s:g} s: heartbeat age max {hb_max * 1e3:.0f} ms, telemetry age max "
                 + (f"{tlm_max * 1e3:.0f} ms" if sample else "- (no telemetry)"))
        if sample is None:
            return Result(Status.FAIL, value, limit, "the board sends DRV_Status but no DRV_Telemetry: check "
                          "its firmware and the DBC version", figures)
        if faults:
            return Result(Status.FAIL, f"{value}; fault bits set: {', '.join(faults)}", limit,
                          "`ewbctl reset` (PC_FaultReset) clears a latched fault; a fault that stays set is the "
                          "board's own (see its fault bit in firmware_protocol/ewb.dbc)", figures)
        if hb_max > can.heartbeat_timeout_s or tlm_max > can.telemetry_timeout_s:
            return Result(Status.FAIL, f"{value}: the loop would fault stale", limit,
                          "a board or bus that stalls: check the bus load (`ewbd protocol --bus-load`), the "
                          "wiring; or raise can.heartbeat_timeout_s / can.telemetry_timeout_s", figures)
        return Result(Status.OK, value, limit, figures=figures)

    def _watch(self, driver: SocketCanDriver) -> tuple[float, float, object]:
        """(max heartbeat age, max telemetry age once there was one, the newest sample) over the window."""
        hb_max = tlm_max = 0.0
        sample = None
        end = time.monotonic() + self.window_s
        while (now := time.monotonic()) < end:
            sample = driver.read(now)
            hb_max = max(hb_max, driver.heartbeat_age_s(now))
            if sample is not None:
                tlm_max = max(tlm_max, driver.sample_age_s(now))
            time.sleep(self.poll_s)
        return hb_max, tlm_max, sample
