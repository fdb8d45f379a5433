"""The receive side's E2E checks: which frames a node takes, and which it rejects.

Each received frame is checked for ID, length, CRC and alive counter (per frame, from the
DBC through :mod:`firmware_protocol`); the verdicts are counted in ``LinkCounters``. A
repeated counter (stale or replayed frame) is rejected; a jump of one lost frame is
tolerated; more, or an old frame replayed out of order (a 4-bit counter cannot tell them
apart), is counted and never used as fresh data.
"""
from __future__ import annotations

from dataclasses import dataclass

from firmware_protocol import CounterStatus, CrcError, DecodedFrame, LengthError, Protocol


@dataclass
class LinkCounters:
    rx_frames: int = 0
    telemetry_frames: int = 0
    status_frames: int = 0
    crc_errors: int = 0
    length_errors: int = 0
    counter_repeats: int = 0     # stale / replayed frames (rejected)
    counter_jumps: int = 0       # counter advanced by > 1 (one lost frame tolerated)
    lost_frames: int = 0
    unknown_frames: int = 0      # IDs the node does not receive (or remote / extended frames)
    version_mismatches: int = 0
    invalid_commands: int = 0    # non-finite voltages asked of the driver (sent as 0 V)

    @property
    def e2e_errors(self) -> int:
        """Cumulative: CRC and length errors, rejected (repeated) counters, counter jumps."""
        return self.crc_errors + self.length_errors + self.counter_repeats + self.counter_jumps


class E2EReceiver:
    """``accept(msg)``: the decoded frame if ``node`` takes it as fresh data, else None (counted)."""

    def __init__(self, proto: Protocol, node: str, counters: LinkCounters, max_lost: int = 1):
        self.proto = proto
        self.counters = counters
        self._rx_ids = frozenset(proto.rx_ids(node))
        self._checkers = proto.counter_checkers(node, max_lost)

    def accept(self, msg) -> DecodedFrame | None:
        c = self.counters
        c.rx_frames += 1
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or fid not in self._rx_ids:
            c.unknown_frames += 1
            return None
        try:
            frame = self.proto.decode(fid, msg.data)
        except CrcError:
            c.crc_errors += 1
            return None
        except LengthError:
            c.length_errors += 1
            return None
        checker = self._checkers[frame.name]
        res = checker.check(frame.counter)
        if res.status is CounterStatus.REPEATED:
            c.counter_repeats += 1
            return None
        if res.status is CounterStatus.JUMP:
            c.counter_jumps += 1
            c.lost_frames += res.lost
            if not checker.tolerated(res):
                return None
        return frame
