"""`ewbd can-export LOG.mcap --format log|asc|blf [-o FILE]`: a log's raw bus as a bus tool's file.

The frames of the log's /ewb/can channel (ewbd/canlog.py: logged on the SocketCAN backend) go
through python-can's writers (candump ``-L`` log, Vector ASC, BLF), in timestamp order, for
can-utils (``canplayer``), CANalyzer/CANoe and SavvyCAN.

The rule: every refusal (format, output path, a log without frames) comes before anything is
written, and the output is written to ``FILE.part`` and renamed, so a failed export leaves no
file behind.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ewbd.canlog import CAN_TOPIC
from ewbd.errors import LogPathError
from ewbd.tools.report import LogReadError, load

#: format -> the extension its file must have
FORMATS = {"log": ".log", "asc": ".asc", "blf": ".blf"}


def frames_of(log, path: str) -> list:
    """The log's /ewb/can frames as python-can Messages, in timestamp order (stable)."""
    import can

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
    """``frames`` into ``out`` with python-can's writer for ``fmt`` (a key of FORMATS)."""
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


def checked_output(src: Path, output: str | None, fmt: str, overwrite: bool) -> Path:
    """The output file (``output``, else the log's name with the format's extension), refused
    before anything is read or written: a wrong extension, the log itself, an existing file
    without ``overwrite``, a missing directory."""
    out = Path(output) if output else src.with_suffix(FORMATS[fmt])
    if out.suffix.lower() != FORMATS[fmt]:
        raise LogPathError(f"output file {out}: the {fmt} format wants the extension {FORMATS[fmt]}")
    if out.resolve() == src.resolve():
        raise LogPathError(f"output file {out}: is the log itself")
    if out.exists() and not overwrite:
        raise LogPathError(f"output file {out}: exists (not overwritten; give --overwrite to replace it)")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise LogPathError(f"output file {out}: directory {parent} does not exist")
    return out


def cmd_can_export(args: argparse.Namespace) -> int:
    fmt = args.format
    src = Path(args.log)
    out = checked_output(src, args.output, fmt, args.overwrite)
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


__all__ = ["FORMATS", "add_parsers", "checked_output", "cmd_can_export", "frames_of", "write_frames"]
