"""Codec for the EWB CAN protocol (bench PC <-> EWB motor driver).

Everything -- frame IDs, DLCs, signal layout and scaling, ranges, enums, cycle
times, senders/receivers -- comes from ``ewb.dbc`` (loaded once with cantools,
``strict=True``).  There is no second table in Python.

E2E protection (AUTOSAR E2E Profile 1 style, see :mod:`firmware_protocol.e2e`):
each frame has a ``<prefix>_CRC`` signal (8 bit, byte aligned) and a
``<prefix>_Counter`` signal (4 bit).  The codec finds them by the name suffix.
The CRC is CRC-8 SAE J1850 over the CAN ID (low byte, high byte) then every
payload byte except the CRC byte; the counter runs 0..15 modulo 16.

Cycle times: ``GenMsgCycleTime`` is nominal at 1 kHz.  Frames with the DBC
attribute ``EWB_CycleFollowsRate = Yes`` (command, telemetry) scale with the
control rate (1 ms at 1 kHz -> 5 ms at 200 Hz); the others (status, 10 ms)
keep their absolute cycle time.  Event frames have no cycle time (``None``);
``GenMsgDelayTime`` is their minimum repetition interval.

Typical use::

    proto = get_protocol()
    can_id, data = proto.encode("PC_DriverCmd",
                                {"Cmd_Voltage": 3.2, "Cmd_OutputEnable": 1, "Cmd_Mode": 0},
                                counter=5)
    frame = proto.decode(can_id, data)      # DecodedFrame(name, signals, counter, frame_id)
"""

from __future__ import annotations

import enum
import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import cantools

from .e2e import COUNTER_MODULUS, CounterChecker, e2e_crc
from .errors import (CrcError, LengthError, ProtocolDefinitionError,
                     ProtocolEncodeError, UnknownFrameError)
from .value_tables import DBC_PATH

CRC_SUFFIX = "_CRC"
COUNTER_SUFFIX = "_Counter"
FAULT_MARKER = "_Flt_"
NOMINAL_RATE_HZ = 1000.0

PC_NODE = "BENCH_PC"
DRIVER_NODE = "EWB_DRIVER"


class DecodedFrame(NamedTuple):
    name: str
    signals: dict[str, Any]
    counter: int
    frame_id: int


@dataclass(frozen=True)
class SignalSpec:
    name: str
    minimum: float
    maximum: float
    unit: str | None
    choices: Mapping[str, int]   # choice name -> raw number
    is_float: bool               # scaled value is not necessarily integral


@dataclass(frozen=True)
class FrameSpec:
    name: str
    frame_id: int
    dlc: int
    senders: tuple[str, ...]
    receivers: tuple[str, ...]
    send_type: str               # "Cyclic" / "Event"
    cycle_time_ms: int | None    # nominal at 1 kHz; None for event frames
    delay_time_ms: int | None    # minimum repetition interval of event frames
    follows_rate: bool
    crc_signal: str
    counter_signal: str
    crc_byte: int
    counter_byte: int
    counter_shift: int
    signals: Mapping[str, SignalSpec] = field(repr=False)
    message: Any = field(repr=False, compare=False)   # cantools Message

    @property
    def user_signals(self) -> tuple[str, ...]:
        """Signals the caller supplies to encode() (everything but counter and CRC)."""
        return tuple(n for n in self.signals if n not in (self.crc_signal, self.counter_signal))


def _attr(obj_dbc: Any, defs: Mapping[str, Any], name: str) -> Any:
    """Value of a DBC attribute (with its default), enum attributes as their string."""
    attrs = obj_dbc.attributes if obj_dbc is not None else {}
    definition = defs.get(name)
    if name in attrs:
        value = attrs[name].value
    elif definition is not None:
        value = definition.default_value
    else:
        return None
    if definition is not None and definition.type_name == "ENUM" and isinstance(value, int):
        value = definition.choices[value]
    return value


def _find_one(message: Any, suffix: str) -> Any:
    found = [s for s in message.signals if s.name.endswith(suffix)]
    if len(found) != 1:
        raise ProtocolDefinitionError(
            f"{message.name}: expected exactly one signal named '*{suffix}', found "
            f"{[s.name for s in found]}")
    return found[0]


class Protocol:
    """The EWB CAN protocol, derived from the DBC."""

    def __init__(self, dbc_path: str | Path = DBC_PATH) -> None:
        self.dbc_path = Path(dbc_path)
        self.db = cantools.database.load_file(str(self.dbc_path), strict=True)
        dbc = self.db.dbc
        gdefs = dbc.attribute_definitions if dbc else {}
        self.bus_type: str | None = _attr(dbc, gdefs, "BusType")
        self.bitrate: int = int(_attr(dbc, gdefs, "Baudrate") or 1_000_000)
        self.version: int = int(_attr(dbc, gdefs, "EWB_ProtocolVersion") or 0)
        self.nodes: tuple[str, ...] = tuple(n.name for n in self.db.nodes)
        self.frames: dict[str, FrameSpec] = {}
        self._by_id: dict[int, FrameSpec] = {}
        for msg in self.db.messages:
            spec = self._make_spec(msg, gdefs)
            self.frames[msg.name] = spec
            self._by_id[msg.frame_id] = spec
        # precompiled decode paths: frame_id -> tuple used by decode()
        self._dec = {
            fid: (s.name, s.dlc, s.crc_byte, s.counter_byte, s.counter_shift,
                  s.message.decode)
            for fid, s in self._by_id.items()
        }

    # ------------------------------------------------------------------ setup
    @staticmethod
    def _make_spec(msg: Any, gdefs: Mapping[str, Any]) -> FrameSpec:
        if msg.is_extended_frame or msg.is_fd or msg.is_multiplexed():
            raise ProtocolDefinitionError(f"{msg.name}: only classic 11-bit, non-multiplexed frames")
        crc = _find_one(msg, CRC_SUFFIX)
        ctr = _find_one(msg, COUNTER_SUFFIX)
        if (crc.byte_order != "little_endian" or crc.length != 8 or crc.start % 8
                or crc.is_signed or crc.scale != 1 or crc.offset != 0):
            raise ProtocolDefinitionError(f"{msg.name}.{crc.name}: CRC must be one unscaled, byte-aligned byte")
        cshift = ctr.start % 8
        if (ctr.byte_order != "little_endian" or ctr.length != 4 or cshift > 4
                or ctr.is_signed or ctr.scale != 1 or ctr.offset != 0):
            raise ProtocolDefinitionError(f"{msg.name}.{ctr.name}: counter must be 4 unscaled bits in one byte")
        send_type = msg.send_type or _attr(msg.dbc, gdefs, "GenMsgSendType") or "NoMsgSendType"
        mdefs = gdefs
        cycle = msg.cycle_time or None
        delay = _attr(msg.dbc, mdefs, "GenMsgDelayTime") or None
        follows = _attr(msg.dbc, mdefs, "EWB_CycleFollowsRate") == "Yes"
        sigs = {}
        for s in msg.signals:
            raw_lo = -(1 << (s.length - 1)) if s.is_signed else 0
            raw_hi = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
            phys = sorted((raw_lo * s.scale + s.offset, raw_hi * s.scale + s.offset))
            lo = phys[0] if s.minimum is None else max(s.minimum, phys[0])
            hi = phys[1] if s.maximum is None else min(s.maximum, phys[1])
            choices = {str(v): int(k) for k, v in (s.choices or {}).items()}
            is_float = bool(s.is_float or s.scale != int(s.scale) or s.offset != int(s.offset))
            sigs[s.name] = SignalSpec(s.name, lo, hi, s.unit, choices, is_float)
        return FrameSpec(
            name=msg.name, frame_id=msg.frame_id, dlc=msg.length,
            senders=tuple(msg.senders), receivers=tuple(sorted(msg.receivers)),
            send_type=str(send_type), cycle_time_ms=cycle, delay_time_ms=delay,
            follows_rate=follows, crc_signal=crc.name, counter_signal=ctr.name,
            crc_byte=crc.start // 8, counter_byte=ctr.start // 8, counter_shift=cshift,
            signals=sigs, message=msg)

    # ---------------------------------------------------------------- lookups
    def spec(self, message_name: str) -> FrameSpec:
        try:
            return self.frames[message_name]
        except KeyError:
            raise UnknownFrameError(f"unknown frame {message_name!r}", -1, b"") from None

    def frame_id(self, message_name: str) -> int:
        return self.spec(message_name).frame_id

    def frame_name(self, frame_id: int) -> str:
        try:
            return self._by_id[frame_id].name
        except KeyError:
            raise UnknownFrameError(f"unknown frame id 0x{frame_id:03X}", frame_id, b"") from None

    def tx_frames(self, node: str) -> list[str]:
        """Names of the frames ``node`` sends."""
        self._check_node(node)
        return [s.name for s in self.frames.values() if node in s.senders]

    def rx_frames(self, node: str) -> list[str]:
        """Names of the frames ``node`` receives."""
        self._check_node(node)
        return [s.name for s in self.frames.values() if node in s.receivers]

    def tx_ids(self, node: str) -> list[int]:
        return sorted(self.frame_id(n) for n in self.tx_frames(node))

    def rx_ids(self, node: str) -> list[int]:
        """CAN IDs ``node`` receives (for kernel receive filters), ascending."""
        return sorted(self.frame_id(n) for n in self.rx_frames(node))

    def can_filters(self, node: str) -> list[dict[str, Any]]:
        """python-can ``can_filters`` (exact 11-bit matches) for what ``node`` receives."""
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.rx_ids(node)]

    def _check_node(self, node: str) -> None:
        if node not in self.nodes:
            raise ValueError(f"unknown node {node!r}; DBC nodes: {self.nodes}")

    def cycle_time_s(self, message_name: str, rate_hz: float = NOMINAL_RATE_HZ) -> float | None:
        """Cycle time in s at control rate ``rate_hz``; None for event frames.

        Frames with ``EWB_CycleFollowsRate = Yes`` scale with the rate
        (nominal GenMsgCycleTime at 1 kHz); the others keep their absolute time.
        """
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        spec = self.spec(message_name)
        if spec.cycle_time_ms is None:
            return None
        t = spec.cycle_time_ms / 1000.0
        return t * (NOMINAL_RATE_HZ / rate_hz) if spec.follows_rate else t

    def signal_range(self, message_name: str, signal: str) -> tuple[float, float]:
        s = self.spec(message_name).signals[signal]
        return s.minimum, s.maximum

    def choices(self, message_name: str, signal: str) -> dict[str, int]:
        """Value table of an enum signal: name -> number (from VAL_)."""
        return dict(self.spec(message_name).signals[signal].choices)

    def enum(self, message_name: str, signal: str) -> type[enum.IntEnum]:
        """An IntEnum built from the signal's VAL_ table."""
        return _make_enum(self, message_name, signal)

    def enum_named(self, name: str, message_name: str, signal: str) -> type[enum.IntEnum]:
        """As ``enum``, under the given class name."""
        ch = self.choices(message_name, signal)
        if not ch:
            raise ValueError(f"{message_name}.{signal} has no value table")
        return enum.IntEnum(name, sorted(ch.items(), key=lambda kv: kv[1]))  # type: ignore[return-value]

    def fault_signals(self, message_name: str = "DRV_Status") -> list[str]:
        """The fault bit signals (``*_Flt_*``), in bit order (fault bit 0 first)."""
        msg = self.spec(message_name).message
        return [s.name for s in sorted(msg.signals, key=lambda s: s.start)
                if FAULT_MARKER in s.name]

    def active_faults(self, signals: Mapping[str, Any], message_name: str = "DRV_Status") -> list[str]:
        """Short names (e.g. 'Overcurrent') of the fault bits set in decoded ``signals``."""
        return [n.split(FAULT_MARKER, 1)[1] for n in self.fault_signals(message_name) if signals.get(n)]

    def fault_mask(self, signals: Mapping[str, Any], message_name: str = "DRV_Status") -> int:
        """Fault bits as an int, bit i = i-th ``*_Flt_*`` signal in DBC bit order."""
        return sum(1 << i for i, n in enumerate(self.fault_signals(message_name)) if signals.get(n))

    def counter_checker(self, message_name: str, max_lost: int = 1) -> CounterChecker:
        self.spec(message_name)
        return CounterChecker(max_lost=max_lost, modulus=COUNTER_MODULUS)

    def counter_checkers(self, node: str, max_lost: int = 1) -> dict[str, CounterChecker]:
        """One CounterChecker per frame ``node`` receives."""
        return {n: self.counter_checker(n, max_lost) for n in self.rx_frames(node)}

    # ----------------------------------------------------------------- encode
    def encode(self, message_name: str, signals: Mapping[str, Any], counter: int) -> tuple[int, bytes]:
        """Pack ``signals`` (physical values, without counter/CRC) into (can_id, data).

        The alive counter (0..15) and the E2E CRC are filled in.  Raises
        ProtocolEncodeError for missing, unknown, non-numeric or out-of-range
        values (naming the signal and its allowed range).
        """
        spec = self.spec(message_name)
        if not (isinstance(counter, int) and 0 <= counter < COUNTER_MODULUS):
            raise ProtocolEncodeError(message_name, spec.counter_signal, f"counter {counter!r} invalid",
                                      counter, 0, COUNTER_MODULUS - 1)
        values: dict[str, Any] = {}
        sspecs = spec.signals
        for name, value in signals.items():
            s = sspecs.get(name)
            if s is None or name == spec.crc_signal or name == spec.counter_signal:
                if name == spec.counter_signal or name == spec.crc_signal:
                    raise ProtocolEncodeError(message_name, name, "is filled by the codec; pass counter= instead")
                raise ProtocolEncodeError(message_name, name,
                                          f"unknown signal; expected {list(spec.user_signals)}")
            if isinstance(value, str):
                try:
                    value = s.choices[value]
                except KeyError:
                    raise ProtocolEncodeError(message_name, name,
                                              f"unknown choice {value!r}; choices {list(s.choices)}",
                                              value) from None
            elif isinstance(value, enum.Enum):
                value = value.value
            try:
                ok = s.minimum <= value <= s.maximum
            except TypeError:
                raise ProtocolEncodeError(message_name, name, f"value {value!r} is not a number",
                                          value, s.minimum, s.maximum) from None
            if not ok:  # also catches NaN
                raise ProtocolEncodeError(message_name, name, f"value {value!r} out of range",
                                          value, s.minimum, s.maximum)
            if not s.is_float and isinstance(value, float) and not value.is_integer():
                raise ProtocolEncodeError(message_name, name, f"value {value!r} must be an integer",
                                          value, s.minimum, s.maximum)
            values[name] = value
        if len(values) != len(sspecs) - 2:
            missing = [n for n in spec.user_signals if n not in values]
            raise ProtocolEncodeError(message_name, ",".join(missing), "missing signal(s)")
        values[spec.counter_signal] = counter
        values[spec.crc_signal] = 0
        try:
            raw = bytearray(spec.message.encode(values, scaling=True, padding=False, strict=False))
        except cantools.database.EncodeError as exc:   # pragma: no cover - ranges pre-checked above (same limits as strict=True, plus raw limits)
            raise ProtocolEncodeError(message_name, "?", str(exc)) from exc
        cb = spec.crc_byte
        raw[cb] = e2e_crc(spec.frame_id, raw[1:] if cb == 0 else raw[:cb] + raw[cb + 1:])
        return spec.frame_id, bytes(raw)

    # ----------------------------------------------------------------- decode
    def decode(self, arbitration_id: int, data: bytes | bytearray) -> DecodedFrame:
        """Check and unpack one received frame.

        Raises UnknownFrameError (ID not in the DBC), LengthError (len(data) !=
        DLC; classic CAN, exact length required), CrcError (E2E CRC mismatch).
        Signals are physical values (scaled), enums as plain ints; the dict
        includes the counter and CRC signals.  Counter supervision is up to the
        caller (``counter_checker``).
        """
        try:
            name, dlc, cb, ctb, csh, decode = self._dec[arbitration_id]
        except KeyError:
            raise UnknownFrameError(f"unknown frame id 0x{arbitration_id:03X}",
                                    arbitration_id, data) from None
        if len(data) != dlc:
            raise LengthError(f"{name} (0x{arbitration_id:03X}): {len(data)} data bytes, DBC DLC is {dlc}",
                              arbitration_id, data)
        crc = e2e_crc(arbitration_id, data[1:] if cb == 0 else bytes(data[:cb]) + bytes(data[cb + 1:]))
        if crc != data[cb]:
            raise CrcError(f"{name} (0x{arbitration_id:03X}): CRC 0x{data[cb]:02X}, expected 0x{crc:02X}",
                           arbitration_id, data, crc, data[cb])
        signals = decode(data, decode_choices=False, scaling=True)
        return DecodedFrame(name, signals, (data[ctb] >> csh) & 0x0F, arbitration_id)


@functools.lru_cache(maxsize=None)
def _make_enum(proto: Protocol, message_name: str, signal: str) -> type[enum.IntEnum]:
    ch = proto.choices(message_name, signal)
    if not ch:
        raise ValueError(f"{message_name}.{signal} has no value table")
    return enum.IntEnum(signal, ch)  # type: ignore[return-value]


@functools.lru_cache(maxsize=None)
def get_protocol(dbc_path: str | None = None) -> Protocol:
    """The shared Protocol instance (the DBC is loaded once per process)."""
    return Protocol(dbc_path or DBC_PATH)


def cycle_time_s(message_name: str, rate_hz: float = NOMINAL_RATE_HZ) -> float | None:
    return get_protocol().cycle_time_s(message_name, rate_hz)


def frame_id(message_name: str) -> int:
    return get_protocol().frame_id(message_name)


def rx_ids(node: str) -> list[int]:
    return get_protocol().rx_ids(node)


def encode(message_name: str, signals: Mapping[str, Any], counter: int) -> tuple[int, bytes]:
    return get_protocol().encode(message_name, signals, counter)


def decode(arbitration_id: int, data: bytes | bytearray) -> DecodedFrame:
    return get_protocol().decode(arbitration_id, data)
