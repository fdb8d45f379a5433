"""The writer process: drains the shared-memory ring, encodes, writes the MCAP file.

Runs in a separate (spawned) process.  Ignores SIGINT/SIGTERM; finishes the file (summary +
footer) when the doorbell pipe reaches EOF, i.e. when the parent closes it *or dies*.
"""
from __future__ import annotations

import mmap
import os
import select
import signal
import time
from typing import Any

import numpy as np

from . import _ring
from ._encode import TickEncoder
from .cdr import encode_log
from .records import TICK_DTYPE, TICK_SIZE
from .schemas import (
    EVENTS_TOPIC,
    LOG_SCHEMA,
    LOG_SCHEMA_NAME,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    schema_bytes,
    topic_schema,
    topics_for,
)

LIBRARY = "ewbd.mcaplog"
#: the tick fields `ewbd run` hands back in memory for its step table (ewbd.tools.report.signals reads these)
KEPT_FIELDS = ("log_time_ns", "sample_time_ns", "setpoint_n", "force_n", "voltage_cmd_v", "current_a", "saturated",
               "encoder_angle_rad", "loop_state", "output_enabled", "lateness_us", "omega_m_radps")
KEEP_TICKS_MAX = 300_000  # 5 min at 1 kHz, ~60 MB of packed ticks; a longer run's step table is read from its file


WRITER_NICE = 10  # CFS weight ~1/10 of the loop's; see lower_priority


def lower_priority() -> str | None:
    """The writer never competes with the loop: nice WRITER_NICE (any user may lower its own).

    At SCHED_OTHER a waking loop thread then preempts the writer at once, and at equal demand
    the writer gets about a tenth of the CPU the loop gets -- far more than it needs (under 1 %
    of a core at 1 kHz).  Not SCHED_IDLE: on a machine busy with other work an idle-class writer
    can starve for seconds, its ring fills and ticks are dropped, and no chunk is flushed (a
    killed run would lose more than its last 0.5 s)."""
    try:
        os.nice(max(0, WRITER_NICE - os.nice(0)))
        return None
    except OSError as exc:
        return f"nice {WRITER_NICE} not applied ({exc})"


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

    def result(self) -> dict | None:
        if self.parts is None:
            return None
        rows = np.frombuffer(b"".join(self.parts), dtype=TICK_DTYPE)
        return {"columns": {f: np.ascontiguousarray(rows[f]) for f in KEPT_FIELDS}, "events": self.events}


class _FastIndex:
    """Stand-in for mcap.records.MessageIndex holding pre-packed (log_time, offset) pairs."""

    __slots__ = ("channel_id", "parts", "nbytes")

    def __init__(self, channel_id: int):
        self.channel_id = channel_id
        self.parts: list[bytes] = []
        self.nbytes = 0

    def write(self, stream):  # same bytes as MessageIndex.write
        from mcap.opcode import Opcode

        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(self.nbytes)
        for p in self.parts:
            stream.write(p)
        stream.finish_record()


class _FastPath:
    """Feeds pre-encoded Message records straight into mcap.Writer's chunk builder.

    This uses mcap.writer.Writer internals (name-mangled ``__chunk_builder``,
    ``__statistics``, ``__maybe_finalize_chunk``; checked against mcap 1.6).  If they are not
    found the writer falls back to the public ``Writer.add_message``.
    """

    def __init__(self, w):
        from mcap._chunk_builder import ChunkBuilder

        self.w = w
        self.cb = getattr(w, "_Writer__chunk_builder")
        self.stats = getattr(w, "_Writer__statistics")
        self.maybe_finalize = getattr(w, "_Writer__maybe_finalize_chunk")
        if not isinstance(self.cb, ChunkBuilder) or not hasattr(self.cb, "record_writer"):
            raise AttributeError("unexpected mcap ChunkBuilder")
        for a in ("num_messages", "message_indices", "message_start_time", "message_end_time"):
            getattr(self.cb, a)
        for a in ("message_count", "channel_message_counts", "message_start_time", "message_end_time"):
            getattr(self.stats, a)

    def add(self, enc, np) -> None:
        cb, st = self.cb, self.stats
        n_msgs = enc.n_ticks * enc.n_topics
        if n_msgs == 0:
            return
        base = cb.record_writer.count
        cb.record_writer.write(enc.records)
        t_min = int(enc.log_t.min())
        t_max = int(enc.log_t.max())
        if cb.num_messages == 0:
            cb.message_start_time = t_min
        else:
            cb.message_start_time = min(cb.message_start_time, t_min)
        cb.message_end_time = max(cb.message_end_time, t_max)
        cb.num_messages += n_msgs
        k = enc.n_topics
        pairs = np.empty((n_msgs, 2), dtype="<u8")
        pairs[:, 0] = enc.log_t
        pairs[:, 1] = enc.rel + base
        for j in range(k):
            cid = int(enc.chans[j])
            idx = cb.message_indices.get(cid)
            if idx is None:
                idx = cb.message_indices[cid] = _FastIndex(cid)
            b = pairs[j::k].tobytes()
            idx.parts.append(b)
            idx.nbytes += len(b)
            st.channel_message_counts[cid] += enc.n_ticks
        if st.message_count == 0:
            st.message_start_time = t_min
        else:
            st.message_start_time = min(st.message_start_time, t_min)
        st.message_end_time = max(st.message_end_time, t_max)
        st.message_count += n_msgs
        self.maybe_finalize()


def writer_main(cfg: dict[str, Any], doorbell_fd: int, status_conn) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # a real-time run's writer must not compete with the loop; a --fast run's loop waits for it instead
    priority_note = lower_priority() if cfg.get("lower_priority") else None
    from mcap.writer import CompressionType, Writer

    ticks_logged = events_logged = ticks_discarded = events_discarded = 0
    frames_logged = frames_discarded = 0
    error: str | None = None
    f = raw = None
    shm_fd = os.open(cfg["shm_path"], os.O_RDWR)
    mm = mmap.mmap(shm_fd, cfg["shm_size"])
    os.close(shm_fd)
    ring = _ring.RingView(mm, cfg["n_slots"], cfg["slot_size"])

    def set_error(msg: str) -> None:
        nonlocal error
        if error is None:
            error = msg
            ring.set_error()
            try:
                status_conn.send(("error", msg))
            except OSError:
                pass

    try:
        raw = open(cfg["path"], "wb", buffering=1 << 20)
        f = raw
        w = Writer(f, chunk_size=cfg["chunk_size"], compression=CompressionType.ZSTD)
        w.start(profile="", library=LIBRARY)
        for name, data in cfg["metadata"].items():
            w.add_metadata(name, {str(k): str(v) for k, v in data.items()})
        now = time.time_ns()
        for name, media_type, data in cfg["attachments"]:
            w.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)
        channels = []
        for spec in topics_for(cfg["with_plant"]):
            sid = w.register_schema(spec.schema_name, SCHEMA_ENCODING, schema_bytes(topic_schema(spec)))
            channels.append((w.register_channel(spec.topic, MESSAGE_ENCODING, sid), spec))
        lsid = w.register_schema(LOG_SCHEMA_NAME, SCHEMA_ENCODING, schema_bytes(LOG_SCHEMA))
        ev_chan = w.register_channel(EVENTS_TOPIC, MESSAGE_ENCODING, lsid)
        can_chan = None
        if cfg.get("with_bus"):  # the raw bus (ewbd/canlog.py)
            from ewbd.canlog import CAN_SCHEMA_NAME, CAN_TOPIC, FRAME_SCHEMA, encode_frames
            csid = w.register_schema(CAN_SCHEMA_NAME, SCHEMA_ENCODING, schema_bytes(FRAME_SCHEMA))
            can_chan = w.register_channel(CAN_TOPIC, MESSAGE_ENCODING, csid)
        w.flush()
        encoder = TickEncoder(channels)
        fast = None
        if not cfg.get("public_api_only"):
            try:
                fast = _FastPath(w)
            except (AttributeError, ImportError):
                fast = None
    except Exception as e:  # noqa: BLE001 - reported to the parent
        try:
            status_conn.send(("start_failed", f"{type(e).__name__}: {e}"))
        finally:
            ring.mv.release()
            mm.close()
        return
    status_conn.send(("ready", {"fast_path": fast is not None, "priority": priority_note}))
    from ewbd.live import LiveForward
    live = LiveForward(cfg.get("live_socket"))  # the live view gets what the file gets, never waited for
    kept = _KeptColumns(bool(cfg.get("keep_columns")))

    fd = doorbell_fd
    flush_interval = cfg["flush_interval_s"]
    next_flush = time.monotonic() + flush_interval
    dirty = False
    pending = 0
    eof = False
    while True:
        if not eof:
            timeout = max(0.0, next_flush - time.monotonic()) if dirty else flush_interval
            r, _, _ = select.select([fd], [], [], timeout if pending == 0 else 0)
            if r:
                data = os.read(fd, 65536)
                if not data:
                    eof = True
                else:
                    pending += len(data)
        while pending:
            kind, payload = ring.pop()
            pending -= 1
            if error is not None:
                if kind == _ring.KIND_TICKS:
                    ticks_discarded += len(payload) // TICK_SIZE
                elif kind == _ring.KIND_FRAMES:
                    frames_discarded += len(payload) // 22  # ewbd.canlog.FRAME_SIZE
                else:
                    events_discarded += 1
                continue
            try:
                if kind == _ring.KIND_TICKS:
                    enc = encoder.encode(payload)
                    kept.add(payload)
                    live.ticks(payload, TICK_SIZE)
                    if fast is not None:
                        fast.add(enc, np)
                    else:
                        for i, body in enumerate(encoder.bodies(enc)):
                            w.add_message(
                                int(enc.chans[i]),
                                int(enc.log_t[i]),
                                body,
                                int(enc.pub_t[i]),
                                sequence=0,
                            )
                    ticks_logged += enc.n_ticks
                elif kind == _ring.KIND_FRAMES:
                    if can_chan is not None:  # one CDR message per frame, at its own time
                        times, bodies = encode_frames(payload)
                        for t, body in zip(times.tolist(), bodies):
                            w.add_message(can_chan, t, body, t)
                        frames_logged += len(bodies)
                else:
                    t, level, name, msg = _ring.unpack_event(payload)
                    live.event(payload)
                    w.add_message(ev_chan, t, encode_log(t, level, name, msg), t)
                    if kept.parts is not None:
                        kept.events.append((t, level, name, msg))
                    events_logged += 1
                dirty = True
            except Exception as e:  # noqa: BLE001
                set_error(f"{type(e).__name__}: {e}")
            if time.monotonic() >= next_flush:
                break  # flush below even under sustained load
        now = time.monotonic()
        if now >= next_flush or (eof and not pending):
            if dirty and error is None:
                try:
                    w.flush()
                except Exception as e:  # noqa: BLE001
                    set_error(f"{type(e).__name__}: {e}")
                dirty = False
            next_flush = now + flush_interval
        if eof and not pending:
            break

    bytes_written = 0
    if error is None:
        try:
            w.finish()
            raw.flush()
            if cfg.get("fsync", True):
                os.fsync(raw.fileno())
            bytes_written = raw.tell()
        except Exception as e:  # noqa: BLE001
            set_error(f"{type(e).__name__}: {e}")
    try:
        if error is not None:
            try:
                bytes_written = raw.tell()
            except Exception:  # noqa: BLE001
                pass
        raw.close()
    except Exception:  # noqa: BLE001
        pass
    ring.mv.release()
    mm.close()
    try:
        status_conn.send(
            (
                "done",
                {
                    "ticks_logged": ticks_logged,
                    "events_logged": events_logged,
                    "ticks_discarded": ticks_discarded,
                    "events_discarded": events_discarded,
                    "bytes_written": bytes_written,
                    "writer_error": error,
                    "kept": kept.result() if error is None else None,
                    "live_dropped": live.dropped,
                    "frames_logged": frames_logged,
                    "frames_discarded": frames_discarded,
                },
            )
        )
    except OSError:
        pass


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
