"""Single-producer / single-consumer ring of fixed-size slots in a shared mmap.

Layout: [0:8] read count (consumer), [8:12] error flag (consumer), [64:72] write count
(producer, informational), slots from offset 128.  A slot is ``<II`` (kind, length) + payload.
Publication is signalled by one byte per slot on a pipe (the doorbell), so the consumer only
touches a slot after a syscall that orders it after the producer's writes; the consumer
copies a slot's payload before advancing the read count.  At most ``n_slots`` slots are in
flight, so the doorbell pipe (64 KiB) can never fill and the producer's write never blocks.
Rule: the layout is declared here only; the producer (writer.py) and the consumer (_proc.py) take
its offsets and the event payload's format (which the live view's datagrams carry too) from here.
"""
from __future__ import annotations

import struct

KIND_TICKS = 1
KIND_EVENT = 2
KIND_FRAMES = 3  # raw bus frames (ewbd.canlog.FRAME_STRUCT records)
HEADER = 128
READ_COUNT_AT, ERROR_FLAG_AT, WRITE_COUNT_AT = 0, 8, 64
COUNT = struct.Struct("<Q")  # the read and write counts
FLAG = struct.Struct("<I")  # the error flag
SLOT_HEADER = struct.Struct("<II")  # kind, payload length
_EVENT = struct.Struct("<qBII")


def shm_size(n_slots: int, slot_size: int) -> int:
    return HEADER + n_slots * slot_size


class RingView:
    """The consumer's side of the ring (the writer process): pop each slot the doorbell announced."""

    def __init__(self, mm, n_slots: int, slot_size: int):
        self.mm = mm
        self.n = n_slots
        self.slot_size = slot_size
        self.mv = memoryview(mm)
        self.r = COUNT.unpack_from(mm, READ_COUNT_AT)[0]

    # consumer side
    def pop(self) -> tuple[int, bytes]:
        off = HEADER + (self.r % self.n) * self.slot_size
        kind, length = SLOT_HEADER.unpack_from(self.mm, off)
        start = off + SLOT_HEADER.size
        payload = bytes(self.mv[start : start + length])
        self.r += 1
        COUNT.pack_into(self.mm, READ_COUNT_AT, self.r)
        return kind, payload

    def set_error(self) -> None:
        FLAG.pack_into(self.mm, ERROR_FLAG_AT, 1)


def pack_event(log_time_ns: int, level: int, name: str, message: str, max_len: int) -> bytes:
    nb = name.encode("utf-8", "replace")[:1024]
    mb = message.encode("utf-8", "replace")
    room = max_len - _EVENT.size - len(nb)
    if len(mb) > room:
        mb = mb[: max(0, room - 3)] + b"..."
    return _EVENT.pack(int(log_time_ns), int(level) & 0xFF, len(nb), len(mb)) + nb + mb


def unpack_event(payload: bytes) -> tuple[int, int, str, str]:
    t, level, ln, lm = _EVENT.unpack_from(payload, 0)
    o = _EVENT.size
    name = payload[o : o + ln].decode("utf-8", "replace")
    msg = payload[o + ln : o + ln + lm].decode("utf-8", "replace")
    return t, level, name, msg
