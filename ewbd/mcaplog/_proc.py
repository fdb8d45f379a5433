"""The writer process: drains the shared-memory ring, encodes, writes the MCAP file.

Runs in a separate process (started by ewbd.mcaplog._spawn).  Ignores SIGINT/SIGTERM; finishes
the file (summary + footer) when the doorbell pipe reaches EOF, i.e. when the parent closes it
*or dies*.  Rule: its life is four jobs in order, each its own code -- set up (``_LogFile``: the
file and its channels; a failure is ``start_failed``), the loop (``_Writer.drain``: each slot
into the file, a flush at least every flush interval), finish (``_LogFile.finish``: summary,
footer, fsync) and report (``_Writer.report``: the counts, to the parent).
"""
from __future__ import annotations

import mmap
import os
import select
import signal
import time
from dataclasses import asdict, dataclass
from functools import partial
from typing import Any

import numpy as np

from ewbd.canlog import CAN_SCHEMA_NAME, CAN_TOPIC, FRAME_SCHEMA, FRAME_SIZE, encode_frames
from ewbd.loop.realtime import lower_priority

from ._fastpath import FastPath
from .cdr import encode_log
from .encode import EncodedBatch, TickEncoder
from .live_forward import LiveForward
from .records import TICK_DTYPE, TICK_SIZE
from .ring import KIND_FRAMES, KIND_TICKS, RingView, unpack_event
from .schemas import ChannelDecl, register_log_channels, schema_bytes

LIBRARY = "ewbd.mcaplog"
#: the tick fields `ewbd run` hands back in memory for its step table (ewbd.tools.report.signals reads these)
KEPT_FIELDS = ("log_time_ns", "sample_time_ns", "setpoint_n", "force_n", "voltage_cmd_v", "current_a", "saturated",
               "encoder_angle_rad", "loop_state", "output_enabled", "lateness_us", "omega_m_radps")
KEEP_TICKS_MAX = 300_000  # 5 min at 1 kHz, ~60 MB of packed ticks; a longer run's step table is read from its file


class _KeptColumns:
    """The ticks written (their packed batches), up to KEEP_TICKS_MAX (then none): at the end the
    columns of KEPT_FIELDS, extracted once for all."""

    def __init__(self, enabled: bool):
        self.parts: list[bytes] | None = [] if enabled else None
        self.n = 0
        self.events: list[tuple[int, int, str, str]] = []

    def add(self, blob: bytes) -> None:
        if self.parts is None:
            return
        self.n += len(blob) // TICK_SIZE
        if self.n > KEEP_TICKS_MAX:
            self.parts = None
            return
        self.parts.append(blob)

    def add_event(self, event: tuple[int, int, str, str]) -> None:
        if self.parts is not None:
            self.events.append(event)

    def result(self) -> dict | None:
        if self.parts is None:
            return None
        rows = np.frombuffer(b"".join(self.parts), dtype=TICK_DTYPE)
        return {"columns": {f: np.ascontiguousarray(rows[f]) for f in KEPT_FIELDS}, "events": self.events}


def _register(w, ch: ChannelDecl) -> int:
    """A channel (and its schema) in the MCAP file; its channel id."""
    return w.register_channel(ch.topic, ch.message_encoding, w.register_schema(ch.schema_name, ch.schema_encoding,
                                                                                ch.schema_data))


class _LogFile:
    """The MCAP file being written: set up whole on construction (raises if it cannot be), written
    tick batch by tick batch, finished once."""

    def __init__(self, cfg: dict[str, Any]):
        from mcap.writer import CompressionType, Writer

        self.raw = open(cfg["path"], "wb", buffering=1 << 20)
        w = self.w = Writer(self.raw, chunk_size=cfg["chunk_size"], compression=CompressionType.ZSTD)
        w.start(profile="", library=LIBRARY)
        for name, data in cfg["metadata"].items():
            w.add_metadata(name, {str(k): str(v) for k, v in data.items()})
        now = time.time_ns()
        for name, media_type, data in cfg["attachments"]:
            w.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)
        register = partial(_register, w)
        tick_channels, self.events_channel = register_log_channels(register, cfg["with_plant"])
        self.can_channel = None
        if cfg["with_bus"]:  # the raw bus (ewbd/canlog.py)
            self.can_channel = register(ChannelDecl(CAN_TOPIC, CAN_SCHEMA_NAME, schema_bytes(FRAME_SCHEMA)))
        w.flush()
        self.encoder = TickEncoder(tick_channels)
        try:
            self.fast: FastPath | None = FastPath(w)
        except (AttributeError, ImportError):  # not the mcap internals it knows: the public API
            self.fast = None

    def write_ticks(self, enc: EncodedBatch) -> None:
        if self.fast is not None:
            self.fast.add(enc)
            return
        for i, body in enumerate(self.encoder.bodies(enc)):
            self.w.add_message(int(enc.chans[i]), int(enc.log_t[i]), body, int(enc.pub_t[i]), sequence=0)

    def finish(self, status: _Status) -> int:
        """Summary and footer, flushed and fsynced, the file closed: its size (what it has, after a failure)."""
        bytes_written = 0
        if status.error is None:
            try:
                self.w.finish()
                self.raw.flush()
                os.fsync(self.raw.fileno())
                bytes_written = self.raw.tell()
            except Exception as e:  # noqa: BLE001 - reported to the parent
                status.fail(e)
        try:
            if status.error is not None:
                try:
                    bytes_written = self.raw.tell()
                except Exception:  # noqa: BLE001
                    pass
            self.raw.close()
        except Exception:  # noqa: BLE001
            pass
        return bytes_written


class _Status:
    """The writer's reports to the parent; the first error also raises the ring's error flag."""

    def __init__(self, conn, ring: RingView):
        self.conn, self.ring = conn, ring
        self.error: str | None = None

    def fail(self, exc: Exception) -> None:
        if self.error is None:
            self.error = f"{type(exc).__name__}: {exc}"
            self.ring.set_error()
            self.send("error", self.error)

    def send(self, kind: str, body) -> None:
        try:
            self.conn.send((kind, body))
        except OSError:  # the parent is gone: nobody to tell
            pass


@dataclass
class _Counts:
    """What the writer took from the ring: written, or discarded after an error."""
    ticks_logged: int = 0
    events_logged: int = 0
    ticks_discarded: int = 0
    events_discarded: int = 0
    frames_logged: int = 0
    frames_discarded: int = 0


class _Writer:
    """The loop and the report: each slot taken from the ring goes to the file, the live view and
    the kept columns; after an error the rest is only counted."""

    def __init__(self, log_file: _LogFile, ring: RingView, status: _Status, live: LiveForward, kept: _KeptColumns):
        self.file, self.ring, self.status, self.live, self.kept = log_file, ring, status, live, kept
        self.counts = _Counts()

    def drain(self, doorbell_fd: int, flush_interval_s: float) -> None:
        """Until the doorbell's EOF and the last slot: take what it announces, flush every flush_interval_s."""
        next_flush = time.monotonic() + flush_interval_s
        dirty = False  # written since the last flush
        pending = 0  # slots announced, not taken yet
        eof = False
        while True:
            if not eof:
                timeout = max(0.0, next_flush - time.monotonic()) if dirty else flush_interval_s
                r, _, _ = select.select([doorbell_fd], [], [], timeout if pending == 0 else 0)
                if r:
                    data = os.read(doorbell_fd, 65536)
                    if not data:
                        eof = True
                    else:
                        pending += len(data)
            while pending:
                kind, payload = self.ring.pop()
                pending -= 1
                dirty = self._take(kind, payload) or dirty
                if time.monotonic() >= next_flush:
                    break  # flush below even under sustained load
            now = time.monotonic()
            if now >= next_flush or (eof and not pending):
                if dirty and self.status.error is None:
                    try:
                        self.file.w.flush()
                    except Exception as e:  # noqa: BLE001
                        self.status.fail(e)
                    dirty = False
                next_flush = now + flush_interval_s
            if eof and not pending:
                return

    def _take(self, kind: int, payload: bytes) -> bool:
        """One slot into the file; True if written."""
        if self.status.error is not None:
            self._discard(kind, payload)
            return False
        try:
            if kind == KIND_TICKS:
                self._ticks(payload)
            elif kind == KIND_FRAMES:
                self._frames(payload)
            else:
                self._event(payload)
        except Exception as e:  # noqa: BLE001 - reported to the parent
            self.status.fail(e)
            return False
        return True

    def _discard(self, kind: int, payload: bytes) -> None:
        if kind == KIND_TICKS:
            self.counts.ticks_discarded += len(payload) // TICK_SIZE
        elif kind == KIND_FRAMES:
            self.counts.frames_discarded += len(payload) // FRAME_SIZE
        else:
            self.counts.events_discarded += 1

    def _ticks(self, payload: bytes) -> None:
        enc = self.file.encoder.encode(payload)
        self.kept.add(payload)
        self.live.ticks(payload, TICK_SIZE)
        self.file.write_ticks(enc)
        self.counts.ticks_logged += enc.n_ticks

    def _frames(self, payload: bytes) -> None:
        if self.file.can_channel is not None:  # one CDR message per frame, at its own time
            times, bodies = encode_frames(payload)
            for t, body in zip(times.tolist(), bodies):
                self.file.w.add_message(self.file.can_channel, t, body, t)
            self.counts.frames_logged += len(bodies)

    def _event(self, payload: bytes) -> None:
        t, level, name, msg = unpack_event(payload)
        self.live.event(payload)
        self.file.w.add_message(self.file.events_channel, t, encode_log(t, level, name, msg), t)
        self.kept.add_event((t, level, name, msg))
        self.counts.events_logged += 1

    def report(self, bytes_written: int) -> None:
        """The last message to the parent: the counts, and the kept columns if all went well."""
        error = self.status.error
        self.status.send("done", {**asdict(self.counts), "bytes_written": bytes_written, "writer_error": error,
                                  "kept": self.kept.result() if error is None else None,
                                  "live_dropped": self.live.dropped})


def _map_ring(cfg: dict[str, Any]) -> tuple[mmap.mmap, RingView]:
    shm_fd = os.open(cfg["shm_path"], os.O_RDWR)
    mm = mmap.mmap(shm_fd, cfg["shm_size"])
    os.close(shm_fd)
    return mm, RingView(mm, cfg["n_slots"], cfg["slot_size"])


def writer_main(cfg: dict[str, Any], doorbell_fd: int, status_conn) -> None:
    """The writer process's life: set up, the loop until the doorbell's EOF, finish, report."""
    # a real-time run's writer must not compete with the loop; a --fast run's loop waits for it instead
    priority_note = lower_priority() if cfg["lower_priority"] else None
    mm, ring = _map_ring(cfg)
    try:
        log_file = _LogFile(cfg)
    except Exception as e:  # noqa: BLE001 - reported to the parent
        try:
            status_conn.send(("start_failed", f"{type(e).__name__}: {e}"))
        finally:
            ring.mv.release()
            mm.close()
        return
    status_conn.send(("ready", {"fast_path": log_file.fast is not None, "priority": priority_note}))
    # the live view gets what the file gets, never waited for
    writer = _Writer(log_file, ring, _Status(status_conn, ring), LiveForward(cfg["live_socket"]),
                     _KeptColumns(bool(cfg["keep_columns"])))
    writer.drain(doorbell_fd, cfg["flush_interval_s"])
    bytes_written = log_file.finish(writer.status)
    ring.mv.release()
    mm.close()
    writer.report(bytes_written)


def main() -> None:
    """Entry of the writer process (ewbd.mcaplog._spawn): everything is imported by now; wait for
    the configuration on stdin (EOF: the run was refused, nothing to write)."""
    import pickle
    import sys
    from multiprocessing.connection import Connection

    import mcap.writer  # noqa: F401  (imported before the configuration arrives: start-up overlaps the parent's)

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    data = sys.stdin.buffer.read()
    if not data:
        return
    cfg = pickle.loads(data)
    status = Connection(cfg["status_fd"], readable=False)
    writer_main(cfg, cfg["doorbell_fd"], status)
    # the file is closed and the report sent: skip the interpreter's teardown (tens of ms of
    # module and numpy clean-up the parent would wait for in close())
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
