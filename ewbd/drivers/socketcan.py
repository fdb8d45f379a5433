"""The CAN backends: the real driver board over SocketCAN (``socketcan``, can0) or a
firmware simulator on a virtual CAN interface (``vcan``, vcan0).

Everything about frames comes from the DBC through :mod:`firmware_protocol` (no IDs
or scalings here). The loop thread does all the I/O itself:

* ``read(now_s)`` drains every frame waiting in the socket without blocking
  (``bus.recv(timeout=0)`` until empty; no Notifier thread), checks length, CRC and
  alive counter of each, unwraps the encoder and keeps the newest valid telemetry.
  The sample's ``time_s`` is the frame's kernel receive timestamp (CLOCK_REALTIME)
  moved onto the loop's clock (``time.monotonic``) by the offset realtime - monotonic
  measured at ``open()``.
* ``command_voltage(v)`` sends one PC_DriverCmd at once from the caller, with the
  enable bit, alive counter and CRC. Never a kernel periodic (BCM) task: a stalled
  loop must stop feeding the firmware's command watchdog.

Kernel receive filters (``Protocol.can_filters(PC_NODE)``) are installed on a real
SocketCAN interface. On python-can's ``virtual`` interface (in-process tests) they are
NOT installed: python-can would only emulate them in ``recv()``, and its emulation
returns None from ``recv(timeout=0)`` on the first filtered frame, which would end the
drain early. There, frames the PC does not receive are counted in ``unknown_frames``.

The jobs are split as moteus splits transport from device: the bus, its filters and
sending with alive counters (``firmware_protocol.bus``, shared with the firmware-sim);
the E2E receive checks (``can_link``); the error frames and bus state (``can_errors``);
and here only the device's meaning: telemetry into samples, the heartbeat, faults, E-stop.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict
from typing import Any

from ewbd.drivers.base import DriverHealth, DriverState, MotorDriver, TelemetrySample, register
from ewbd.drivers.can_errors import BUS_ERROR_ACTIVE, BUS_ERROR_PASSIVE, BUS_ERROR_WARNING, BUS_OFF, BusErrors
from ewbd.canlog import FrameRecorder
from ewbd.drivers.can_link import E2EReceiver, LinkCounters
from ewbd.errors import EwbdError, InterfaceError
from firmware_protocol import DRIVER_NODE, PC_NODE, EncoderUnwrapper, get_protocol
from firmware_protocol.bus import BusUnavailable, FrameSender, interface_hint, open_bus
from firmware_protocol.bus import check_interface as _check_interface

#: fault_bits value when telemetry says a fault is active but no DRV_Status has told
#: which yet (bit 15: beyond the DBC's 9 fault bits)
FAULT_PENDING = 1 << 15

_TWO_PI = 2.0 * math.pi


class NoHeartbeatError(EwbdError):
    """No valid DRV_Status heartbeat from the driver at start-up."""

    exit_code = 3


class ProtocolVersionError(EwbdError):
    """The firmware implements another protocol version than the DBC (a setup problem)."""

    exit_code = 2


def _realtime_minus_monotonic() -> float:
    """Offset CLOCK_REALTIME - CLOCK_MONOTONIC, from the tightest of a few bracketed reads."""
    best_w, best = float("inf"), 0.0
    mono, real = time.monotonic, time.time
    for _ in range(5):
        a = mono()
        r = real()
        b = mono()
        if b - a < best_w:
            best_w, best = b - a, r - (a + b) * 0.5
    return best


def check_interface(channel: str, bitrate: int, sys_class_net: str = "/sys/class/net") -> None:
    """Raise InterfaceError (one line) when ``channel`` is missing or down."""
    try:
        _check_interface(channel, bitrate, sys_class_net)
    except BusUnavailable as exc:
        raise InterfaceError(str(exc)) from None


@register
class SocketCanDriver(MotorDriver):
    """The driver board over SocketCAN. ``interface="virtual"`` for in-process tests."""

    name = "socketcan"
    default_channel = "can0"
    supports_fast = False
    records_frames = True

    def __init__(self, config, channel: str | None = None, interface: str = "socketcan", **_ignored: Any):
        self.config = config
        self.channel = channel or config.can.channel or self.default_channel
        self.interface = interface
        self.proto = proto = get_protocol()
        self.bus = None
        self.sender: FrameSender | None = None
        self.kernel_filtered = False
        self._rad_per_count = _TWO_PI / config.sensors.encoder_counts_per_rev
        self._enabled = False
        self._clock_offset = _realtime_minus_monotonic()
        self._tlm_id = proto.frame_id("DRV_Telemetry")
        self._sts_id = proto.frame_id("DRV_Status")
        self._drv_estop_id = proto.frame_id("DRV_EStop")
        self._estop_fault_bit = 1 << next(i for i, n in enumerate(proto.fault_signals("DRV_Status"))
                                          if n.endswith("_EStop"))
        self._v_lo, self._v_hi = proto.signal_range("PC_DriverCmd", "Cmd_Voltage")
        self.last_voltage_v = 0.0
        self.frames = FrameRecorder()  # the raw bus of the current tick (ewbd/canlog.py)
        self._reset_rx_state()

    # ------------------------------------------------------------------ state
    def _reset_rx_state(self) -> None:
        self.link = LinkCounters()
        self.errors = BusErrors()
        self._rx = E2EReceiver(self.proto, PC_NODE, self.link)
        self._unwrap = EncoderUnwrapper()
        self._sample: TelemetrySample | None = None
        self._tlm_time = None          # loop-clock time of the newest valid telemetry
        self._tlm_signals = None       # its decoded signals, turned into a sample lazily
        self._tlm_counts = 0
        self.telemetry_counter: int | None = None   # alive counter of the newest valid telemetry
        # newest status (heartbeat)
        self.status: dict | None = None
        self.status_time_s: float | None = None
        self.status_fault_bits = 0
        self.driver_state = DriverState.DISARMED
        self.output_enabled = False
        self.firmware_version: int | None = None
        self.driver_estop = False

    def counters(self) -> dict[str, Any]:
        """All link-health counters, for logging and status."""
        out = {**asdict(self.link), **asdict(self.errors)}
        out.pop("last_error_frame")
        s = self.sender
        out.update(tx_frames=s.tx_frames if s else 0, tx_errors=s.tx_errors if s else 0,
                   raw_frames_not_logged=self.frames.dropped)
        return out

    def active_faults(self) -> list[str]:
        """Short names of the fault bits in the newest DRV_Status."""
        return self.proto.active_faults(self.status or {})

    # ------------------------------------------------------------ open/close
    def open(self) -> None:
        if self.bus is not None:
            return
        import can  # lazy: the model backend never pays for python-can
        self._can = can
        cfg = self.config.can
        try:
            self.bus, self.kernel_filtered = open_bus(PC_NODE, self.channel, cfg.bitrate, self.interface,
                                                      self.proto, receive_own_messages=False)
        except BusUnavailable as exc:
            raise InterfaceError(str(exc)) from None
        self.sender = FrameSender(self.bus, PC_NODE, self.proto)
        self.sender.on_sent = self.frames.sent  # the raw bus, both directions, into the log
        self._clock_offset = _realtime_minus_monotonic()
        self._reset_rx_state()
        self._enabled = False
        try:
            self._wait_heartbeat(cfg.heartbeat_wait_s)
        except BaseException:
            self._shutdown_bus()
            raise

    def _wait_heartbeat(self, wait_s: float) -> None:
        deadline = time.monotonic() + wait_s
        bus = self.bus
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            msg = bus.recv(timeout=min(left, 0.05))
            if msg is None:
                continue
            before = self.link.status_frames
            self._handle(msg)
            if self.link.status_frames != before:
                if self.firmware_version != self.proto.version:
                    raise ProtocolVersionError(
                        f"driver on {self.channel} implements CAN protocol version {self.firmware_version}, "
                        f"the DBC is version {self.proto.version}: update the firmware or ewbd")
                # drain what else is waiting so the first read() starts fresh
                self.read(time.monotonic())
                return
        raise NoHeartbeatError(f"no heartbeat (DRV_Status) from the driver on {self.channel} "
                               f"within {wait_s:g} s")

    def _shutdown_bus(self) -> None:
        bus, self.bus = self.bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - closing: nothing left to report to
                pass

    def close(self) -> None:
        if self.bus is None:
            return
        self._enabled = False
        try:
            self._send_cmd(0.0)
        finally:
            self._shutdown_bus()

    # ------------------------------------------------------------- commands
    def enable(self) -> None:
        self._enabled = True

    def disable(self) -> None:
        self._enabled = False
        if self.bus is not None:
            self._send_cmd(0.0)

    @property
    def enabled(self) -> bool:
        return self._enabled

    def command_voltage(self, voltage_v: float) -> None:
        self._send_cmd(voltage_v)

    @property
    def command_counter(self) -> int:
        """Alive counter of the PC_DriverCmd sent last (for logging)."""
        return self.sender.last_counter("PC_DriverCmd") if self.sender else -1

    def _send_cmd(self, voltage_v: float) -> bool:
        v = float(voltage_v)
        if not math.isfinite(v):
            self.link.invalid_commands += 1
            v = 0.0
        enabled = self._enabled
        if not enabled:
            v = 0.0
        lo, hi = self._v_lo, self._v_hi
        v = lo if v < lo else hi if v > hi else v
        self.last_voltage_v = v
        if self.bus is None:
            return False
        return self.sender.send("PC_DriverCmd", {"Cmd_Voltage": v, "Cmd_OutputEnable": 1 if enabled else 0,
                                                 "Cmd_Mode": 0})

    def estop(self) -> bool:
        """Send PC_EStop (active) now and disable subsequent commands. Repeating it is the
        caller's choice (the DBC allows at most every GenMsgDelayTime)."""
        self._enabled = False
        return self.bus is not None and self.sender.send("PC_EStop", {"PcEStop_Active": 1})

    def reset_faults(self) -> bool:
        """Send PC_FaultReset now: the driver clears latched faults and goes DISARMED."""
        return self.bus is not None and self.sender.send("PC_FaultReset", {"FltRst_Request": 1})

    # ----------------------------------------------------------------- receive
    def read(self, now_s: float) -> TelemetrySample | None:
        bus = self.bus
        if bus is None:
            return self._sample
        recv = bus.recv
        handle = self._handle
        link = self.link
        tlm_before = link.telemetry_frames
        received = self.frames.received
        while True:
            msg = recv(0.0)
            if msg is None:
                break
            received(msg)
            handle(msg)
        if link.telemetry_frames != tlm_before:
            s = self._tlm_signals
            fault = self.status_fault_bits if s["Tlm_FaultActive"] else 0
            if s["Tlm_FaultActive"] and not fault:
                fault = FAULT_PENDING
            if self.driver_estop:
                fault |= self._estop_fault_bit
            counts = self._tlm_counts
            self._sample = TelemetrySample(self._tlm_time, s["Tlm_Current"], counts, counts * self._rad_per_count,
                                           s["Tlm_ClampForce"], DriverState(s["Tlm_DriverState"]), fault,
                                           bool(s["Tlm_OutputEnabled"]))
        return self._sample

    def take_frames(self) -> bytes:
        """The frames received and sent since the last call, packed (ewbd/canlog.py): the loop hands
        them to the log with its tick."""
        return self.frames.take()

    def sample_age_s(self, now_s: float) -> float:
        t = self._tlm_time
        return float("inf") if t is None else max(0.0, now_s - t)

    @property
    def e2e_errors(self) -> int:
        return self.link.e2e_errors

    def health(self, now_s: float) -> DriverHealth:
        if self.bus is None or self.sender.net_down:
            state = "down"
        elif self.errors.bus_state == BUS_ERROR_ACTIVE:
            state = "ok"
        else:
            state = self.errors.bus_state
        return DriverHealth(self.sample_age_s(now_s), self.heartbeat_age_s(now_s), self.link.e2e_errors, state)

    def alive_counters(self) -> tuple[int, int]:
        t = self.telemetry_counter
        return (-1 if t is None else t), self.command_counter

    def loop_time(self, kernel_timestamp: float) -> float:
        """A frame's kernel receive time (CLOCK_REALTIME) on the loop's clock (monotonic)."""
        return kernel_timestamp - self._clock_offset

    def heartbeat_age_s(self, now_s: float) -> float:
        """Age of the newest valid DRV_Status on the loop clock (inf before the first)."""
        t = self.status_time_s
        return float("inf") if t is None else max(0.0, now_s - t)

    def _handle(self, msg) -> None:
        """One received frame: the E2E checks, then what it means for the device."""
        if msg.is_error_frame:
            self.errors.on_error_frame(msg.arbitration_id, msg.data)
            return
        frame = self._rx.accept(msg)
        if frame is None:
            return
        t = self.loop_time(msg.timestamp)
        sig = frame.signals
        fid = msg.arbitration_id
        if fid == self._tlm_id:
            self.link.telemetry_frames += 1
            self._tlm_counts = self._unwrap.update(sig["Tlm_EncoderCounts"])
            self._tlm_signals = sig
            self._tlm_time = t
            self.telemetry_counter = frame.counter
            self.driver_state = DriverState(sig["Tlm_DriverState"])
            self.output_enabled = bool(sig["Tlm_OutputEnabled"])
        elif fid == self._sts_id:
            self.link.status_frames += 1
            self.status = sig
            self.status_time_s = t
            self.status_fault_bits = self.proto.fault_mask(sig)
            if self.driver_estop and not sig.get("Sts_Flt_EStop", 0):
                self.driver_estop = False  # DRV_EStop is only sent while active: the status says when it ends
            self.driver_state = DriverState(sig["Sts_DriverState"])
            self.output_enabled = bool(sig["Sts_OutputEnabled"])
            v = int(sig["Sts_ProtocolVersion"])
            if v != self.proto.version and v != self.firmware_version:
                self.link.version_mismatches += 1
            self.firmware_version = v
        elif fid == self._drv_estop_id:
            self.driver_estop = bool(sig["DrvEStop_Active"])


@register
class VcanDriver(SocketCanDriver):
    """The same backend on a virtual CAN interface (vcan0), for the firmware simulator."""

    name = "vcan"
    default_channel = "vcan0"


__all__ = ["SocketCanDriver", "VcanDriver", "NoHeartbeatError", "ProtocolVersionError", "check_interface",
           "interface_hint", "FAULT_PENDING", "DRIVER_NODE", "PC_NODE", "BUS_ERROR_ACTIVE", "BUS_ERROR_PASSIVE",
           "BUS_ERROR_WARNING", "BUS_OFF"]
