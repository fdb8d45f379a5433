"""The raw bus in the log (/ewb/can): one frame's record layout, packing and encoding.

On the SocketCAN backend every frame the daemon receives (error frames too) and every frame it
sends goes into the MCAP on a channel of its own, through the same writer path as the ticks:
the driver packs each frame into ``FRAME_STRUCT`` as it drains or sends it (no allocation of
a message object per frame), the loop hands the packed frames of a tick to the log sink with
the tick, the logger hands them to the writer process with the tick batch, and the writer
writes one CDR message per frame (``FRAME_SCHEMA``, a fixed struct Foxglove decodes).

Timestamps (stated, as the issue asks): received frames carry the kernel's receive timestamp
(SO_TIMESTAMP, CLOCK_REALTIME: python-can's ``Message.timestamp``); sent frames carry the time
of the send call on CLOCK_REALTIME (``time.time_ns()`` right after ``bus.send`` returned), not a
kernel transmit timestamp -- the daemon does not receive its own frames back
(``receive_own_messages`` would double the receive path's work every tick).

The rule: this module is the frame record and nothing that reads a log -- the drivers and the
log writer (layer 3) import it, so it imports nothing above them. `ewbd can-export`, which
reads the frames back out of a log, is an offline tool: ewbd/tools/can_export.py.
"""
from __future__ import annotations

import struct
import time

import numpy as np

CAN_TOPIC = "/ewb/can"
CAN_SCHEMA_NAME = "ewb_msgs/msg/CanFrame"
#: one frame as the driver packs it: time [ns, CLOCK_REALTIME], id, flags, dlc, 8 data bytes
FRAME_STRUCT = struct.Struct("<QIBB8s")
FRAME_SIZE = FRAME_STRUCT.size
FRAME_DTYPE = np.dtype([("timestamp_ns", "<u8"), ("id", "<u4"), ("flags", "u1"), ("dlc", "u1"), ("data", "u1", 8)])
assert FRAME_DTYPE.itemsize == FRAME_SIZE
FLAG_EXTENDED, FLAG_RX, FLAG_ERROR, FLAG_REMOTE = 1, 2, 4, 8
#: frames kept between two ticks at most (a flood beyond is counted, not kept)
MAX_FRAMES_PER_TICK = 2048

FRAME_SCHEMA = (
    "uint64 timestamp_ns  # received: kernel receive time; sent: time of the send call (CLOCK_REALTIME) [ns]\n"
    "uint32 id  # arbitration id (an error frame: its error class bits)\n"
    "bool extended  # 29-bit id\n"
    "bool rx  # true: received by ewbd, false: sent by ewbd\n"
    "bool error_frame  # a CAN error frame (SocketCAN CAN_ERR_FLAG)\n"
    "bool remote_frame  # RTR\n"
    "uint8 dlc  # data length code\n"
    + "".join(f"uint8 d{i}  # data byte {i} (0 beyond dlc)\n" for i in range(8))
)


def pack_frame(msg, rx: bool, timestamp_ns: int | None = None) -> bytes:
    """A python-can Message as one FRAME_STRUCT record (``timestamp_ns``: default the message's own)."""
    flags = ((FLAG_EXTENDED if msg.is_extended_id else 0) | (FLAG_RX if rx else 0)
             | (FLAG_ERROR if msg.is_error_frame else 0) | (FLAG_REMOTE if msg.is_remote_frame else 0))
    t = round(msg.timestamp * 1e9) if timestamp_ns is None else timestamp_ns
    return FRAME_STRUCT.pack(t, msg.arbitration_id, flags, msg.dlc, bytes(msg.data[:8]))


class FrameRecorder:
    """The driver's side: the frames of the current tick, packed; ``take`` hands them over."""

    __slots__ = ("buf", "n", "dropped")

    def __init__(self):
        self.buf = bytearray()
        self.n = 0
        self.dropped = 0

    def received(self, msg) -> None:
        if self.n >= MAX_FRAMES_PER_TICK:
            self.dropped += 1
            return
        self.buf += pack_frame(msg, True)
        self.n += 1

    def sent(self, msg) -> None:
        if self.n >= MAX_FRAMES_PER_TICK:
            self.dropped += 1
            return
        self.buf += pack_frame(msg, False, time.time_ns())
        self.n += 1

    def take(self) -> bytes:
        out = bytes(self.buf)
        self.buf.clear()
        self.n = 0
        return out


def encode_frames(blob: bytes) -> tuple[np.ndarray, list[bytes]]:
    """The writer's side: (log times, CDR bodies) of a blob of FRAME_STRUCT records."""
    from ewbd.mcaplog.cdr import CDR_LE_HEADER, fixed_dtype
    fr = np.frombuffer(blob, dtype=FRAME_DTYPE)
    body = fixed_dtype(FRAME_SCHEMA)
    out = np.zeros(len(fr), dtype=body)
    raw = out.view(np.uint8).reshape(len(fr), body.itemsize)
    raw[:, :4] = np.frombuffer(CDR_LE_HEADER, np.uint8)
    out["timestamp_ns"] = fr["timestamp_ns"]
    out["id"] = fr["id"]
    for name, bit in (("extended", FLAG_EXTENDED), ("rx", FLAG_RX), ("error_frame", FLAG_ERROR),
                      ("remote_frame", FLAG_REMOTE)):
        out[name] = (fr["flags"] & bit) != 0
    out["dlc"] = fr["dlc"]
    for i in range(8):
        out[f"d{i}"] = fr["data"][:, i]
    return fr["timestamp_ns"], [bytes(r) for r in raw]
