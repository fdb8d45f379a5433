"""Single-producer / single-consumer ring of fixed-size slots in a shared mmap.

Layout: [0:8] read count (consumer), [8:12] error flag (consumer), [64:72] write count
(producer, informational), slots from offset 128.  A slot is ``<II`` (kind, length) + payload.
Publication is signalled by one byte per slot on a pipe (the doorbell), so the consumer only
touches a slot after a syscall that orders it after the producer's writes; the consumer
copies a slot's payload before advancing the read count.  At most ``n_slots`` slots are in
flight, so the doorbell pipe (64 KiB) can never fill and the producer's write never blocks.
"""
from __future__ import annotations

import struct

KIND_TICKS = 1
KIND_EVENT = 2
KIND_FRAMES = 3  # raw bus frames (ewbd.canlog.FRAME_STRUCT records)
HEADER = 128
_SLOT_HDR = struct.Struct("<II")
_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_EVENT = struct.Struct("<qBII")


def shm_size(n_slots: int, slot_size: int) -> int:
    return HEADER + n_slots * slot_size


class RingView:
    def __init__(self, mm, n_slots: int, slot_size: int):
        self.mm = mm
        self.n = n_slots
        self.slot_size = slot_size
        self.mv = memoryview(mm)
        self.r = _U64.unpack_from(mm, 0)[0]

    # consumer side
    def pop(self) -> tuple[int, bytes]:
        off = HEADER + (self.r % self.n) * self.slot_size
        kind, length = _SLOT_HDR.unpack_from(self.mm, off)
        payload = bytes(self.mv[off + 8 : off + 8 + length])
        self.r += 1
        _U64.pack_into(self.mm, 0, self.r)
        return kind, payload

    def set_error(self) -> None:
        _U32.pack_into(self.mm, 8, 1)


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
