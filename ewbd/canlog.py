"""The raw bus in the log (/ewb/can) and `ewbd can-export`.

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

`ewbd can-export LOG.mcap --format log|asc|blf [-o FILE]` writes the frames with python-can's
writers (candump ``-L`` log, Vector ASC, BLF), in timestamp order, for can-utils
(``canplayer``), CANalyzer/CANoe and SavvyCAN.
"""
from __future__ import annotations

import struct
import time
from pathlib import Path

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


# ---------------------------------------------------------------------------------- can-export
FORMATS = {"log": ".log", "asc": ".asc", "blf": ".blf"}


def frames_of(log, path: str) -> list:
    """The log's /ewb/can frames as python-can Messages, in timestamp order (stable)."""
    import can

    from ewbd.tools.report import LogReadError
    td = log.topics.get(CAN_TOPIC)
    if td is None or len(td) == 0:
        backend = log.metadata.get("config", {}).get("backend", "?")
        raise LogReadError(f"log file {path}: no {CAN_TOPIC} frames (the raw bus is logged on the SocketCAN "
                           f"backend; this log's backend: {backend})")
    order = np.argsort(td["timestamp_ns"], kind="stable")
    data = np.stack([td[f"d{i}"] for i in range(8)], axis=1).astype(np.uint8)
    out = []
    for k in order.tolist():
        dlc = int(td["dlc"][k])
        out.append(can.Message(timestamp=int(td["timestamp_ns"][k]) / 1e9, arbitration_id=int(td["id"][k]),
                               is_extended_id=bool(td["extended"][k]), is_error_frame=bool(td["error_frame"][k]),
                               is_remote_frame=bool(td["remote_frame"][k]), is_rx=bool(td["rx"][k]), dlc=dlc,
                               data=bytes(data[k, :dlc]), check=False))
    return out


def write_frames(frames: list, fmt: str, out: Path, channel: str) -> None:
    import can
    writer_cls = {"log": can.CanutilsLogWriter, "asc": can.ASCWriter, "blf": can.BLFWriter}[fmt]
    w = writer_cls(str(out), channel=channel) if fmt == "log" else writer_cls(str(out))
    try:
        for m in frames:
            if fmt != "log":
                m.channel = 1  # Vector tools number channels from 1
            w.on_message_received(m)
    finally:
        w.stop()


def cmd_can_export(args) -> int:
    import sys

    from ewbd.errors import LogPathError
    from ewbd.tools.report import load
    fmt = args.format
    src = Path(args.log)
    out = Path(args.output) if args.output else src.with_suffix(FORMATS[fmt])
    if out.suffix.lower() != FORMATS[fmt]:
        raise LogPathError(f"output file {out}: the {fmt} format wants the extension {FORMATS[fmt]}")
    if out.resolve() == src.resolve():
        raise LogPathError(f"output file {out}: is the log itself")
    if out.exists() and not args.overwrite:
        raise LogPathError(f"output file {out}: exists (not overwritten; give --overwrite to replace it)")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise LogPathError(f"output file {out}: directory {parent} does not exist")
    log = load(src)
    frames = frames_of(log, str(src))
    channel = log.metadata.get("config", {}).get("channel") or "can0"
    tmp = out.with_name(out.name + ".part")
    try:
        write_frames(frames, fmt, tmp, channel)
        tmp.replace(out)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise LogPathError(f"output file {out}: cannot write ({exc.strerror or exc})") from None
    rx = sum(1 for m in frames if m.is_rx)
    print(f"ewbd can-export: {len(frames)} frames ({rx} received, {len(frames) - rx} sent) -> {out}"
          + (" (the log is truncated: frames up to its last chunk)" if log.truncated else ""), file=sys.stderr)
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("can-export", help="the raw bus of a SocketCAN log as candump .log, Vector ASC or BLF")
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--format", choices=tuple(FORMATS), required=True)
    p.add_argument("-o", "--output", metavar="FILE", help="default: the log's name with the format's extension")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.set_defaults(func=cmd_can_export)
