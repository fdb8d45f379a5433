"""E2E protection for the EWB CAN protocol -- AUTOSAR E2E Profile 1 style.

* CRC: CRC-8 SAE J1850 (polynomial 0x1D, init 0xFF, final XOR 0xFF, no
  reflection; check value of b"123456789" is 0x4B), computed over the 16-bit
  data ID (the frame's CAN ID, low byte then high byte) followed by all payload
  bytes except the CRC byte itself.
* Alive counter: 4 bit, incremented by one per transmission of a frame,
  modulo 16 (0..15, all values valid -- a deliberate simplification of
  Profile 1, which uses 0..14).

The CRC byte and counter positions are *not* defined here: the codec finds the
``*_CRC`` and ``*_Counter`` signals in the DBC.  The firmware has the same
algorithm in ``c/ewb_e2e.c``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF
COUNTER_MODULUS = 16


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ CRC8_POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_TABLE = _make_table()


def crc8_sae_j1850(data: bytes | bytearray | memoryview, crc: int = CRC8_INIT,
                   xor_out: int = CRC8_XOR_OUT) -> int:
    """Plain CRC-8 SAE J1850 over ``data`` (init 0xFF, final XOR 0xFF)."""
    table = CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ xor_out


def e2e_crc(data_id: int, payload_without_crc: bytes | bytearray) -> int:
    """E2E CRC: CRC-8 J1850 over (data_id low byte, data_id high byte, payload)."""
    table = CRC8_TABLE
    crc = table[CRC8_INIT ^ (data_id & 0xFF)]
    crc = table[crc ^ ((data_id >> 8) & 0xFF)]
    for b in payload_without_crc:
        crc = table[crc ^ b]
    return crc ^ CRC8_XOR_OUT


def next_counter(counter: int) -> int:
    """The alive counter following ``counter`` (mod 16)."""
    return (counter + 1) % COUNTER_MODULUS


class CounterStatus(enum.Enum):
    INITIAL = "initial"    # first frame seen (or after reset): nothing to compare
    OK = "ok"              # counter advanced by exactly one
    REPEATED = "repeated"  # same counter as last time: replayed / stale frame
    JUMP = "jump"          # counter advanced by more than one: frames lost


@dataclass(frozen=True, slots=True)
class CounterResult:
    status: CounterStatus
    lost: int = 0           # frames lost (JUMP only): delta - 1
    counter: int = 0

    @property
    def ok(self) -> bool:
        return self.status in (CounterStatus.OK, CounterStatus.INITIAL)


_INITIAL = {c: CounterResult(CounterStatus.INITIAL, 0, c) for c in range(COUNTER_MODULUS)}
_OK = {c: CounterResult(CounterStatus.OK, 0, c) for c in range(COUNTER_MODULUS)}
_REPEATED = {c: CounterResult(CounterStatus.REPEATED, 0, c) for c in range(COUNTER_MODULUS)}


class CounterChecker:
    """Alive-counter supervision for ONE message (keep one instance per frame).

    ``check(counter)`` classifies the received counter against the previous one:

    * delta == 1 (mod 16)  -> OK
    * delta == 0           -> REPEATED (replayed or stale frame; the reference
      is kept)
    * delta in 2..15       -> JUMP with ``lost = delta - 1`` frames lost; the
      checker resynchronises to the new counter.

    A 4-bit counter cannot tell 1 lost frame from 17, nor an old frame replayed
    out of order (delta 15) from 14 lost frames; the daemon should combine the
    counter with its reception timeout.  ``max_lost`` is the number of lost
    frames still tolerated (``result.ok`` is False for JUMP regardless; use
    ``tolerated(result)`` for the Profile-1 "OK, some lost" notion).
    """

    __slots__ = ("_last", "max_lost", "modulus")

    def __init__(self, max_lost: int = 1, modulus: int = COUNTER_MODULUS) -> None:
        self._last: int | None = None
        self.max_lost = max_lost
        self.modulus = modulus

    def reset(self) -> None:
        self._last = None

    @property
    def last(self) -> int | None:
        return self._last

    def check(self, counter: int) -> CounterResult:
        if not 0 <= counter < self.modulus:
            raise ValueError(f"alive counter {counter} outside 0..{self.modulus - 1}")
        last = self._last
        if last is None:
            self._last = counter
            return _INITIAL[counter]
        delta = (counter - last) % self.modulus
        if delta == 1:
            self._last = counter
            return _OK[counter]
        if delta == 0:
            return _REPEATED[counter]
        self._last = counter
        return CounterResult(CounterStatus.JUMP, delta - 1, counter)

    def tolerated(self, result: CounterResult) -> bool:
        return result.ok or (result.status is CounterStatus.JUMP and result.lost <= self.max_lost)
