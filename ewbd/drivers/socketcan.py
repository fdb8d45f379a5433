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

Error frames: python-can's socketcan bus enables them itself
(``CAN_RAW_ERR_FILTER = CAN_ERR_MASK``; its only knob is ``ignore_rx_error_frames``,
no per-class ``can_err_mask``); they bypass the ID filters in the kernel. They are
decoded per ``linux/can/error.h`` into counters and ``bus_state``.
"""
from __future__ import annotations

import errno
import math
import os
import time
from typing import Any

from ewbd.drivers.base import DriverHealth, DriverState, MotorDriver, TelemetrySample, register
from ewbd.errors import EwbdError, InterfaceError
from firmware_protocol import (DRIVER_NODE, PC_NODE, CounterStatus, CrcError, EncoderUnwrapper,
                               LengthError, get_protocol)

# ------------------------------------------------------------------ linux/can/error.h
CAN_ERR_TX_TIMEOUT = 0x001   # TX timeout (by netdevice driver)
CAN_ERR_LOSTARB = 0x002      # lost arbitration    / data[0]
CAN_ERR_CRTL = 0x004         # controller problems / data[1]
CAN_ERR_PROT = 0x008         # protocol violations / data[2..3]
CAN_ERR_TRX = 0x010          # transceiver status  / data[4]
CAN_ERR_ACK = 0x020          # received no ACK on transmission
CAN_ERR_BUSOFF = 0x040       # bus off
CAN_ERR_BUSERROR = 0x080     # bus error (may flood!)
CAN_ERR_RESTARTED = 0x100    # controller restarted
CAN_ERR_CNT = 0x200          # TX error counter / data[6], RX error counter / data[7]
# data[1] (CAN_ERR_CRTL)
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

BUS_ERROR_ACTIVE = "error-active"
BUS_ERROR_WARNING = "error-warning"
BUS_ERROR_PASSIVE = "error-passive"
BUS_OFF = "bus-off"

#: fault_bits value when telemetry says a fault is active but no DRV_Status has told
#: which yet (bit 15: beyond the DBC's 9 fault bits)
FAULT_PENDING = 1 << 15

_IFF_UP = 0x1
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


def interface_hint(channel: str, bitrate: int) -> str:
    """The commands that create / bring up ``channel``."""
    if channel.startswith("vcan"):
        return f"ip link add dev {channel} type vcan && ip link set up {channel}"
    return f"ip link set {channel} up type can bitrate {bitrate}"


def check_interface(channel: str, bitrate: int, sys_class_net: str = "/sys/class/net") -> None:
    """Raise InterfaceError (one line) when ``channel`` is missing or down."""
    sysdir = f"{sys_class_net}/{channel}"
    hint = interface_hint(channel, bitrate)
    if not os.path.isdir(sysdir):
        raise InterfaceError(f"CAN interface {channel} does not exist; create it with: {hint}")
    try:
        with open(f"{sysdir}/flags") as f:
            flags = int(f.read().strip(), 16)
    except (OSError, ValueError):
        return  # cannot tell: let the bus try
    if not flags & _IFF_UP:
        raise InterfaceError(f"CAN interface {channel} is down; bring it up with: {hint}")


@register
class SocketCanDriver(MotorDriver):
    """The driver board over SocketCAN. ``interface="virtual"`` for in-process tests."""

    name = "socketcan"
    default_channel = "can0"
    supports_fast = False

    def __init__(self, config, channel: str | None = None, interface: str = "socketcan", **_ignored: Any):
        self.config = config
        self.channel = channel or config.can.channel or self.default_channel
        self.interface = interface
        self.proto = proto = get_protocol()
        self.bus = None
        self.kernel_filtered = False
        self._rad_per_count = _TWO_PI / config.sensors.encoder_counts_per_rev
        self._enabled = False
        self._clock_offset = _realtime_minus_monotonic()
        # frame names and IDs from the DBC
        self._cmd_id = proto.frame_id("PC_DriverCmd")
        self._tlm_id = proto.frame_id("DRV_Telemetry")
        self._sts_id = proto.frame_id("DRV_Status")
        self._drv_estop_id = proto.frame_id("DRV_EStop")
        self._rx_ids = frozenset(proto.rx_ids(PC_NODE))
        self._fault_names = tuple(proto.fault_signals("DRV_Status"))
        self._estop_fault_bit = 1 << next(i for i, n in enumerate(self._fault_names) if n.endswith("_EStop"))
        self._tx_counters = {n: 0 for n in proto.tx_frames(PC_NODE)}
        self._reset_rx_state()
        # transmit side
        self.tx_frames = 0
        self.tx_errors = 0
        self.last_tx_error: str | None = None
        self.invalid_commands = 0   # non-finite voltages (sent as 0 V)
        self._net_down = False      # the last send failed with ENETDOWN (interface went down)
        self.last_voltage_v = 0.0

    # ------------------------------------------------------------------ state
    def _reset_rx_state(self) -> None:
        proto = self.proto
        self._checkers = proto.counter_checkers(PC_NODE)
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
        self.version_mismatches = 0
        self.driver_estop = False
        # receive counters
        self.rx_frames = 0
        self.telemetry_frames = 0
        self.status_frames = 0
        self.crc_errors = 0
        self.length_errors = 0
        self.counter_repeats = 0     # stale / replayed frames (rejected)
        self.counter_jumps = 0       # counter advanced by > 1 (one lost frame tolerated; more, or out of order: rejected)
        self.lost_frames = 0
        self.unknown_frames = 0      # IDs the PC does not receive (or remote / extended frames)
        # error frames (linux/can/error.h)
        self.error_frames = 0
        self.bus_off = False
        self.bus_off_events = 0
        self.bus_state = BUS_ERROR_ACTIVE
        self.tx_timeouts = 0
        self.lost_arbitration = 0
        self.controller_errors = 0
        self.rx_overflows = 0
        self.tx_overflows = 0
        self.protocol_violations = 0
        self.transceiver_errors = 0
        self.ack_errors = 0
        self.bus_errors = 0
        self.restarts = 0
        self.tx_error_counter: int | None = None
        self.rx_error_counter: int | None = None
        self.last_error_frame: tuple[int, bytes] | None = None

    def counters(self) -> dict[str, Any]:
        """All link-health counters, for logging and status."""
        keys = ("rx_frames", "telemetry_frames", "status_frames", "crc_errors", "length_errors",
                "counter_repeats", "counter_jumps", "lost_frames", "unknown_frames", "error_frames",
                "bus_off", "bus_off_events", "bus_state", "tx_timeouts", "lost_arbitration",
                "controller_errors", "rx_overflows", "tx_overflows", "protocol_violations",
                "transceiver_errors", "ack_errors", "bus_errors", "restarts", "tx_error_counter",
                "rx_error_counter", "tx_frames", "tx_errors", "invalid_commands", "version_mismatches")
        return {k: getattr(self, k) for k in keys}

    def active_faults(self) -> list[str]:
        """Short names of the fault bits in the newest DRV_Status."""
        return [n.split("_Flt_", 1)[1] for i, n in enumerate(self._fault_names) if self.status_fault_bits >> i & 1]

    # ------------------------------------------------------------ open/close
    def open(self) -> None:
        if self.bus is not None:
            return
        import can  # lazy: the model backend never pays for python-can
        self._can = can
        cfg = self.config.can
        if self.interface == "socketcan":
            check_interface(self.channel, cfg.bitrate)
            filters = self.proto.can_filters(PC_NODE)
        else:
            filters = None  # see the module docstring
        try:
            bus = can.Bus(interface=self.interface, channel=self.channel, can_filters=filters,
                          receive_own_messages=False)
        except (OSError, can.CanError) as exc:
            raise InterfaceError(f"CAN interface {self.channel}: cannot open ({exc}); "
                                 f"create it with: {interface_hint(self.channel, cfg.bitrate)}") from None
        if filters is not None and not getattr(bus, "_is_filtered", False):
            # python-can fell back to software filtering, which ends a recv(0) drain at the
            # first filtered frame: filter ourselves instead
            bus.set_filters(None)
        self.kernel_filtered = bool(filters is not None and getattr(bus, "_is_filtered", False))
        self.bus = bus
        self._clock_offset = _realtime_minus_monotonic()
        self._reset_rx_state()
        self._enabled = False
        self._cmd_msg = can.Message(arbitration_id=self._cmd_id, is_extended_id=False,
                                    data=bytes(self.proto.spec("PC_DriverCmd").dlc))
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
            before = self.status_frames
            self._handle(msg)
            if self.status_frames != before:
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

    def _send(self, name: str, signals: dict, msg=None) -> bool:
        """Encode and send one frame now; the counter advances only when it was sent."""
        bus = self.bus
        if bus is None:
            return False
        counter = self._tx_counters[name]
        can_id, data = self.proto.encode(name, signals, counter)
        if msg is None:
            msg = self._can.Message(arbitration_id=can_id, is_extended_id=False, data=data)
        else:
            msg.data = bytearray(data)
        try:
            bus.send(msg, timeout=0)
        except (self._can.CanError, OSError) as exc:
            self.tx_errors += 1
            self.last_tx_error = f"{name}: {exc}"
            self._net_down = getattr(exc, "error_code", None) == errno.ENETDOWN or \
                getattr(exc, "errno", None) == errno.ENETDOWN
            return False
        self._net_down = False
        self._tx_counters[name] = (counter + 1) & 0x0F
        self.tx_frames += 1
        return True

    @property
    def command_counter(self) -> int:
        """Alive counter of the PC_DriverCmd sent last (for logging)."""
        return (self._tx_counters["PC_DriverCmd"] - 1) & 0x0F

    def _send_cmd(self, voltage_v: float) -> bool:
        v = float(voltage_v)
        if not math.isfinite(v):
            self.invalid_commands += 1
            v = 0.0
        enabled = self._enabled
        if not enabled:
            v = 0.0
        lo, hi = self.proto.signal_range("PC_DriverCmd", "Cmd_Voltage")
        v = lo if v < lo else hi if v > hi else v
        self.last_voltage_v = v
        return self._send("PC_DriverCmd", {"Cmd_Voltage": v, "Cmd_OutputEnable": 1 if enabled else 0,
                                            "Cmd_Mode": 0}, self._cmd_msg)

    def estop(self) -> bool:
        """Send PC_EStop (active) now and disable subsequent commands. Repeating it is the
        caller's choice (the DBC allows at most every GenMsgDelayTime)."""
        self._enabled = False
        return self._send("PC_EStop", {"PcEStop_Active": 1})

    def reset_faults(self) -> bool:
        """Send PC_FaultReset now: the driver clears latched faults and goes DISARMED."""
        return self._send("PC_FaultReset", {"FltRst_Request": 1})

    # ----------------------------------------------------------------- receive
    def read(self, now_s: float) -> TelemetrySample | None:
        bus = self.bus
        if bus is None:
            return self._sample
        recv = bus.recv
        handle = self._handle
        tlm_before = self.telemetry_frames
        while True:
            msg = recv(0.0)
            if msg is None:
                break
            handle(msg)
        if self.telemetry_frames != tlm_before:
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

    def sample_age_s(self, now_s: float) -> float:
        t = self._tlm_time
        return float("inf") if t is None else max(0.0, now_s - t)

    @property
    def e2e_errors(self) -> int:
        """Cumulative: CRC and length errors, rejected (repeated) counters, counter jumps."""
        return self.crc_errors + self.length_errors + self.counter_repeats + self.counter_jumps

    def health(self, now_s: float) -> DriverHealth:
        if self.bus is None or self._net_down:
            state = "down"
        elif self.bus_state == BUS_ERROR_ACTIVE:
            state = "ok"
        else:
            state = self.bus_state
        return DriverHealth(self.sample_age_s(now_s), self.heartbeat_age_s(now_s), self.e2e_errors, state)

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
        """One received frame: check it, account for it, keep what is valid."""
        if msg.is_error_frame:
            self._error_frame(msg)
            return
        self.rx_frames += 1
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or fid not in self._rx_ids:
            self.unknown_frames += 1
            return
        try:
            frame = self.proto.decode(fid, msg.data)
        except CrcError:
            self.crc_errors += 1
            return
        except LengthError:
            self.length_errors += 1
            return
        res = self._checkers[frame.name].check(frame.counter)
        st = res.status
        if st is CounterStatus.REPEATED:
            self.counter_repeats += 1
            return
        if st is CounterStatus.JUMP:
            self.counter_jumps += 1
            self.lost_frames += res.lost
            if not self._checkers[frame.name].tolerated(res):
                # more lost than tolerated, or an old frame replayed out of order (a 4-bit
                # counter cannot tell them apart): never use it as fresh data
                return
        t = self.loop_time(msg.timestamp)
        sig = frame.signals
        if fid == self._tlm_id:
            self.telemetry_frames += 1
            self._tlm_counts = self._unwrap.update(sig["Tlm_EncoderCounts"])
            self._tlm_signals = sig
            self._tlm_time = t
            self.telemetry_counter = frame.counter
            self.driver_state = DriverState(sig["Tlm_DriverState"])
            self.output_enabled = bool(sig["Tlm_OutputEnabled"])
        elif fid == self._sts_id:
            self.status_frames += 1
            self.status = sig
            self.status_time_s = t
            bits = 0
            for i, n in enumerate(self._fault_names):
                if sig[n]:
                    bits |= 1 << i
            self.status_fault_bits = bits
            if self.driver_estop and not sig.get("Sts_Flt_EStop", 0):
                self.driver_estop = False  # DRV_EStop is only sent while active: the status says when it ends
            self.driver_state = DriverState(sig["Sts_DriverState"])
            self.output_enabled = bool(sig["Sts_OutputEnabled"])
            v = int(sig["Sts_ProtocolVersion"])
            if v != self.proto.version and v != self.firmware_version:
                self.version_mismatches += 1
            self.firmware_version = v
        elif fid == self._drv_estop_id:
            self.driver_estop = bool(sig["DrvEStop_Active"])

    def _error_frame(self, msg) -> None:
        self.error_frames += 1
        cls = msg.arbitration_id
        d = bytes(msg.data) + bytes(8 - len(msg.data)) if len(msg.data) < 8 else bytes(msg.data)
        self.last_error_frame = (cls, d)
        if cls & CAN_ERR_TX_TIMEOUT:
            self.tx_timeouts += 1
        if cls & CAN_ERR_LOSTARB:
            self.lost_arbitration += 1
        if cls & CAN_ERR_CRTL:
            self.controller_errors += 1
            c = d[1]
            if c & CAN_ERR_CRTL_RX_OVERFLOW:
                self.rx_overflows += 1
            if c & CAN_ERR_CRTL_TX_OVERFLOW:
                self.tx_overflows += 1
            if c & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                self.bus_state = BUS_ERROR_PASSIVE
            elif c & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
                self.bus_state = BUS_ERROR_WARNING
            elif c & CAN_ERR_CRTL_ACTIVE:
                self.bus_state = BUS_ERROR_ACTIVE
        if cls & CAN_ERR_PROT:
            self.protocol_violations += 1
        if cls & CAN_ERR_TRX:
            self.transceiver_errors += 1
        if cls & CAN_ERR_ACK:
            self.ack_errors += 1
        if cls & CAN_ERR_BUSERROR:
            self.bus_errors += 1
        if cls & CAN_ERR_CNT:
            self.tx_error_counter, self.rx_error_counter = d[6], d[7]
        if cls & CAN_ERR_BUSOFF:
            if not self.bus_off:
                self.bus_off_events += 1
            self.bus_off = True
            self.bus_state = BUS_OFF
        if cls & CAN_ERR_RESTARTED:
            self.restarts += 1
            self.bus_off = False
            self.bus_state = BUS_ERROR_ACTIVE


@register
class VcanDriver(SocketCanDriver):
    """The same backend on a virtual CAN interface (vcan0), for the firmware simulator."""

    name = "vcan"
    default_channel = "vcan0"


__all__ = ["SocketCanDriver", "VcanDriver", "NoHeartbeatError", "ProtocolVersionError", "check_interface",
           "interface_hint", "FAULT_PENDING", "DRIVER_NODE", "PC_NODE"]
