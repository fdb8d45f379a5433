"""Encoder count wrap handling.

The driver sends the low 16 bits of its (unbounded) motor-shaft encoder count
in ``DRV_Telemetry.Tlm_EncoderCounts`` (4096 counts per motor revolution).  At
the 733 rad/s no-load speed the shaft moves < 500 counts per ms (< 2500 per
5 ms at 200 Hz), far below the +-32768 unambiguous range of a 16-bit
difference.

Invariant: ``wrap_counts(unwrapper.update(raw)) == raw`` -- the unwrapped total
is congruent to the raw value mod 2**16. The first sample is read as a signed
16-bit number (the total starts in -32768..32767): the driver counts from its
power-on position, the brake's rest, and the bench PC starts while the wedge is
near it, a count or two either side (one count below rest must read -1, not
65535 = +100.5 rad, which would shift the travel window and the plausibility
check by that much).
"""

from __future__ import annotations

COUNTS_BITS = 16


def wrap_counts(total: int, bits: int = COUNTS_BITS) -> int:
    """Driver side: unbounded count -> low ``bits`` bits as sent on the bus."""
    return int(total) & ((1 << bits) - 1)


class EncoderUnwrapper:
    """PC side: 16-bit wrapped counts -> unbounded int (shortest-path unwrap)."""

    __slots__ = ("_last", "_total", "_mod", "_half")

    def __init__(self, bits: int = COUNTS_BITS) -> None:
        self._mod = 1 << bits
        self._half = self._mod >> 1
        self._total: int | None = None
        self._last = 0

    def reset(self) -> None:
        """Forget the history; the next sample restarts the total at its signed value."""
        self._total = None

    @property
    def total(self) -> int | None:
        return self._total

    def update(self, raw: int) -> int:
        raw = int(raw)
        if not 0 <= raw < self._mod:
            raise ValueError(f"raw encoder count {raw} outside 0..{self._mod - 1}")
        if self._total is None:
            self._total = raw - self._mod if raw >= self._half else raw
        else:
            delta = (raw - self._last) % self._mod
            if delta >= self._half:
                delta -= self._mod
            self._total += delta
        self._last = raw
        return self._total
