"""Read an ewbd MCAP log into numpy arrays (tolerates a file cut short: up to its last chunk).

The reading path is vectorised end to end, which is what makes `ewbd report` fast: the file
is walked record by record only at the top level (a few hundred chunks); inside a chunk the
Message records of a tick repeat with a fixed period (one record per topic, fixed CDR
bodies), so once one period is walked the reader *checks* every further period at once with
numpy (opcode, length and channel of each record at its predicted offset -- the same walk,
proven instead of stepped) and gathers each channel's bodies, which one ``np.frombuffer``
with the schema's CDR dtype decodes.  Records that break the pattern (events, schemas, any
other writer's layout) are walked one by one, and messages that are not fixed structs are
decoded by :class:`ewbd.mcaplog.cdr.Decoder`; logs of the earlier JSON encoding still read.
Rule: every byte offset into a record comes from the record layouts of mcap_layout.py.
"""
from __future__ import annotations

import json
import mmap
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cdr import CDR_BE, CDR_LE, Decoder, SchemaError, fixed_dtype
from .mcap_layout import (ATTACHMENT_HEAD, CHANNEL_HEAD, CHUNK_HEAD, MAGIC, MESSAGE_HEADER, MESSAGE_HEADER_SIZE,
                          MESSAGE_KEY, MESSAGE_LENGTH_BEFORE_BODY, OP_ATTACHMENT, OP_CHANNEL, OP_CHUNK, OP_FOOTER,
                          OP_MESSAGE, OP_METADATA, OP_SCHEMA, RECORD_PREFIX, SCHEMA_HEAD)
from .records import BOOL_FIELDS, INT_FIELDS
from .schemas import EVENTS_TOPIC, FIELD_TYPES

_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")


@dataclass
class TopicData:
    topic: str
    fields: dict[str, np.ndarray]
    log_time: np.ndarray
    publish_time: np.ndarray

    def __getitem__(self, name: str) -> np.ndarray:
        return self.fields[name]

    def __len__(self) -> int:
        return len(self.log_time)


@dataclass
class Event:
    log_time_ns: int
    level: int
    name: str
    message: str


@dataclass
class LogData:
    topics: dict[str, TopicData]
    metadata: dict[str, dict[str, str]]
    events: list[Event]
    attachments: dict[str, tuple[str, bytes]] = field(default_factory=dict)
    schemas: dict[str, tuple[str, str, bytes]] = field(default_factory=dict)  # topic -> (name, enc, data)
    truncated: bool = False
    truncation_error: str | None = None

    def __getitem__(self, topic: str) -> TopicData:
        return self.topics[topic]


class _Truncated(Exception):
    pass


# ------------------------------------------------------------------ record fields
def _prefixed(buf, off: int, length: struct.Struct = _U32) -> tuple[bytes, int]:
    """The bytes at ``off`` after their length (u32: strings, maps, schema data; u64: chunk records,
    attachment data); the offset after them."""
    (n,) = length.unpack_from(buf, off)
    start = off + length.size
    return bytes(buf[start:start + n]), start + n


def _str(buf, off: int) -> tuple[str, int]:
    data, off = _prefixed(buf, off)
    return data.decode("utf-8", "replace"), off


def _map(buf, off: int) -> dict[str, str]:
    (n,) = _U32.unpack_from(buf, off)
    off += _U32.size
    end, out = off + n, {}
    while off < end:
        k, off = _str(buf, off)
        v, off = _str(buf, off)
        out[k] = v
    return out


def as_column(name: str, values) -> np.ndarray:
    """A field's column as read_log returns it: int64, bool, or float64 (float32 fields through float32)."""
    if name in INT_FIELDS:
        return np.asarray(values, dtype=np.int64)
    if name in BOOL_FIELDS:
        return np.asarray(values, dtype=bool)
    if FIELD_TYPES.get(name) == "float32":
        return np.asarray(values, dtype=np.float32).astype(np.float64)
    return np.asarray(values, dtype=np.float64)


class _Channel:
    __slots__ = ("id", "topic", "encoding", "schema", "parts")

    def __init__(self, cid: int, topic: str, encoding: str, schema):
        self.id, self.topic, self.encoding, self.schema = cid, topic, encoding, schema
        self.parts: list[tuple[np.ndarray, int, int, int]] = []  # (chunk bytes, first record, count, stride)


class _Reader:
    def __init__(self):
        self.schemas: dict[int, tuple[str, str, bytes]] = {}
        self.channels: dict[int, _Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, tuple[str, bytes]] = {}
        self.footer = False

    # -------------------------------------------------------------- top level
    def read(self, buf) -> None:
        n = len(buf)
        if bytes(buf[:len(MAGIC)]) != MAGIC:
            raise _Truncated("no MCAP magic")
        off = len(MAGIC)
        while off < n:
            if off + RECORD_PREFIX.size > n:
                raise _Truncated(f"record header cut at byte {off}")
            op, ln = RECORD_PREFIX.unpack_from(buf, off)
            start = off + RECORD_PREFIX.size
            end = start + ln
            if end > n:
                raise _Truncated(f"record (opcode 0x{op:02x}) cut at byte {off}")
            if op == OP_CHUNK:
                self._chunk(buf, start, end)
            elif op == OP_FOOTER:
                self.footer = True
                return
            else:
                self._record(op, buf, start, end, None, off)
            off = end
        raise _Truncated("no footer")

    def _chunk(self, buf, start: int, end: int) -> None:
        _start_time, _end_time, usize, _crc = CHUNK_HEAD.unpack_from(buf, start)
        compression, off = _str(buf, start + CHUNK_HEAD.size)
        data, records_end = _prefixed(buf, off, _U64)
        if records_end > end:
            raise _Truncated("chunk records beyond the chunk")
        if compression == "zstd":
            import zstandard
            raw = zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=usize)
        elif compression == "":
            raw = bytes(data)
        elif compression == "lz4":
            import lz4.frame
            raw = lz4.frame.decompress(bytes(data))
        else:
            raise _Truncated(f"chunk compression {compression!r} not supported")
        if len(raw) != usize:
            raise _Truncated("chunk size mismatch")
        self._records(raw)

    def _record(self, op: int, buf, start: int, end: int, u8, off: int) -> None:
        if op == OP_SCHEMA:
            (sid,) = SCHEMA_HEAD.unpack_from(buf, start)
            name, o = _str(buf, start + SCHEMA_HEAD.size)
            enc, o = _str(buf, o)
            self.schemas[sid] = (name, enc, _prefixed(buf, o)[0])
        elif op == OP_CHANNEL:
            cid, sid = CHANNEL_HEAD.unpack_from(buf, start)
            topic, o = _str(buf, start + CHANNEL_HEAD.size)
            enc, o = _str(buf, o)
            if cid not in self.channels:
                self.channels[cid] = _Channel(cid, topic, enc, sid)
        elif op == OP_MESSAGE:
            (cid,) = _U16.unpack_from(buf, start)
            if u8 is None:  # outside a chunk: a copy (the file's mmap is closed after reading)
                u8, off = np.frombuffer(bytes(buf[off:end]), dtype=np.uint8), 0
            self._add_messages(cid, u8, off)
        elif op == OP_METADATA:
            name, o = _str(buf, start)
            self.metadata[name] = _map(buf, o)
        elif op == OP_ATTACHMENT:
            name, o = _str(buf, start + ATTACHMENT_HEAD.size)
            media, o = _str(buf, o)
            self.attachments[name] = (media, _prefixed(buf, o, _U64)[0])

    def _add_messages(self, cid: int, u8, first: int, count: int = 1, stride: int = 0) -> None:
        """``count`` Message records of channel ``cid`` at ``first``, ``first + stride``, ... in ``u8``."""
        ch = self.channels.get(cid)
        if ch is None:
            raise _Truncated(f"message on channel {cid} before its channel record")
        ch.parts.append((u8, first, count, stride))

    # -------------------------------------------------------------- inside a chunk
    def _records(self, raw: bytes) -> None:
        u8 = np.frombuffer(raw, dtype=np.uint8)
        n = len(raw)
        off = 0
        run: list[tuple[int, int, int]] = []  # (offset, length, channel) of the Message records walked in a row
        seen: dict[tuple[int, int], int] = {}  # (length, channel) -> its index in run
        while off < n:
            op, ln = RECORD_PREFIX.unpack_from(raw, off)
            start = off + RECORD_PREFIX.size
            end = start + ln
            if end > n:
                raise _Truncated("record beyond its chunk")
            if op != OP_MESSAGE:
                self._flush_run(u8, run)
                run, seen = [], {}
                self._record(op, raw, start, end, u8, off)
                off = end
                continue
            (cid,) = _U16.unpack_from(raw, start)
            j = seen.get((ln, cid))
            if j is not None:  # this record repeats run[j]: try run[j:] as the period
                periods = self._periods(u8, raw, off, run[j:])
                if periods:
                    period = off - run[j][0]
                    self._flush_run(u8, run[:j])
                    self._flush_run(u8, run[j:], periods + 1, period)
                    run, seen = [], {}
                    off += periods * period
                    continue
                self._flush_run(u8, run)
                run, seen = [], {}
            seen[(ln, cid)] = len(run)
            run.append((off, ln, cid))
            off = end
        self._flush_run(u8, run)

    @staticmethod
    def _periods(u8: np.ndarray, raw: bytes, at: int, run: list) -> int:
        """How many whole periods of the pattern ``run`` repeat from ``at`` (each record checked)."""
        period = at - run[0][0]
        count = (len(raw) - at) // period
        if count < 1:
            return 0
        ok = np.ones(count, dtype=bool)
        for off, ln, cid in run:
            key = _headers(u8, at + off - run[0][0], count, period, MESSAGE_KEY)
            ok &= key["op"] == OP_MESSAGE
            ok &= key["len"] == ln
            ok &= key["chan"] == cid
        bad = np.flatnonzero(~ok)
        return int(bad[0]) if len(bad) else count

    def _flush_run(self, u8, run: list, repeats: int = 1, period: int = 0) -> None:
        for off, _ln, cid in run:
            self._add_messages(cid, u8, off, repeats, period)

    # -------------------------------------------------------------- decoding
    def decode(self) -> tuple[dict[str, TopicData], list[Event], dict[str, tuple[str, str, bytes]]]:
        topics: dict[str, TopicData] = {}
        events: list[Event] = []
        topic_schemas: dict[str, tuple[str, str, bytes]] = {}
        for ch in self.channels.values():
            sc = self.schemas.get(ch.schema)
            if sc is not None:
                topic_schemas[ch.topic] = sc
            bodies, log_t, pub_t = _gather(ch.parts)
            if ch.topic == EVENTS_TOPIC:
                for lt, d in zip(log_t.tolist(), _decode_each(ch, sc, bodies)):
                    events.append(Event(lt, int(d.get("level", 0)), d.get("name", ""), d.get("message", "")))
                continue
            topics[ch.topic] = TopicData(ch.topic, _decode_columns(ch, sc, bodies), log_t, pub_t)
        events.sort(key=lambda e: e.log_time_ns)
        return topics, events, topic_schemas


def _strided(u8: np.ndarray, first: int, count: int, stride: int, width: int) -> np.ndarray:
    """``count`` rows of ``width`` bytes, ``stride`` apart from ``first`` (a view, no copy)."""
    return np.lib.stride_tricks.as_strided(u8[first:], shape=(count, width), strides=(stride, 1), writeable=False)


def _headers(u8: np.ndarray, first: int, count: int, stride: int, layout: np.dtype) -> np.ndarray:
    """``count`` record headers of ``layout``, ``stride`` apart from ``first`` (a copy)."""
    rows = np.ascontiguousarray(_strided(u8, first, count, stride, layout.itemsize))
    return rows.view(layout).ravel()


def _gather(parts: list) -> tuple[list, np.ndarray, np.ndarray]:
    """The bodies (per run of equal lengths a 2-D uint8 array), log and publish times of ``parts``."""
    bodies, log_t, pub_t = [], [], []
    for u8, first, count, stride in parts:
        hdr = _headers(u8, first, count, stride, MESSAGE_HEADER)
        log_t.append(hdr["log"])
        pub_t.append(hdr["pub"])
        body_len = int(hdr["len"][0]) - MESSAGE_LENGTH_BEFORE_BODY  # a strided part has one length (checked by _periods)
        rows = _strided(u8, first + MESSAGE_HEADER_SIZE, count, stride, body_len)
        if bodies and bodies[-1][-1].shape[1] == body_len:  # merge runs of one body length
            bodies[-1].append(rows)
        else:
            bodies.append([rows])
    bodies = [np.concatenate(b) if len(b) > 1 else np.ascontiguousarray(b[0]) for b in bodies]
    cat = lambda xs: np.concatenate(xs).view(np.int64) if xs else np.zeros(0, np.int64)  # noqa: E731
    return bodies, cat(log_t), cat(pub_t)


def _rows(bodies: list) -> list[bytes]:
    return [r.tobytes() for b in bodies for r in b]


def _decode_each(ch: _Channel, sc, bodies: list) -> list[dict]:
    rows = _rows(bodies)
    if ch.encoding == "json":
        return [json.loads(r) for r in rows]
    if ch.encoding != "cdr" or sc is None or sc[1] != "ros2msg":
        raise SchemaError(f"{ch.topic}: message encoding {ch.encoding!r} not supported")
    dec = Decoder(sc[2].decode(), sc[0])
    return [dec.decode(r) for r in rows]


def _schema_fields(ch: _Channel, sc) -> list[str]:
    if sc is None:
        return []
    if sc[1] == "jsonschema":
        return list(json.loads(sc[2]).get("properties", {}).keys())
    dt = fixed_dtype(sc[2].decode())
    return list(dt.names) if dt is not None else []


def _decode_columns(ch: _Channel, sc, bodies: list) -> dict[str, np.ndarray]:
    if ch.encoding == "cdr" and sc is not None and sc[1] == "ros2msg":
        text = sc[2].decode()
        le, be = fixed_dtype(text), fixed_dtype(text, big_endian=True)
        if le is not None and all(b.shape[1] >= le.itemsize for b in bodies):
            parts: dict[str, list[np.ndarray]] = {f: [] for f in le.names}
            for b in bodies:
                kinds = b[:, :2]
                is_le = np.all(kinds == np.frombuffer(CDR_LE, np.uint8), axis=1)
                is_be = np.all(kinds == np.frombuffer(CDR_BE, np.uint8), axis=1)
                if not np.all(is_le | is_be):
                    raise SchemaError(f"{ch.topic}: a message is not plain CDR")
                rec_le = np.ndarray(len(b), dtype=le, buffer=np.ascontiguousarray(b), strides=(b.shape[1],))
                rec_be = rec_le.view(be) if not np.all(is_le) else None
                for f in le.names:
                    col = rec_le[f] if rec_be is None else np.where(is_le, rec_le[f], rec_be[f].astype(rec_le[f].dtype))
                    parts[f].append(col)
            return {f: as_column(f, np.concatenate(v) if v else np.zeros(0, le.fields[f][0]))
                    for f, v in parts.items()}
    decoded = _decode_each(ch, sc, bodies)
    names = _schema_fields(ch, sc) or (list(decoded[0].keys()) if decoded else [])
    out = {}
    for n in names:
        vals = [d.get(n) for d in decoded]
        if n not in INT_FIELDS and n not in BOOL_FIELDS:
            vals = [np.nan if v is None else v for v in vals]
        out[n] = as_column(n, vals)
    return out


def read_log(path: str | Path) -> LogData:
    r = _Reader()
    truncated, err = True, None
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        try:
            try:
                r.read(buf)
                truncated = not r.footer
            except (_Truncated, struct.error, ValueError, IndexError) as e:  # a broken tail ends the log
                err = str(e) if isinstance(e, _Truncated) else f"{type(e).__name__}: {e}"
            topics, events, schemas = r.decode()
        finally:
            if size:
                buf.close()
    if truncated and err is None:
        err = "no footer"
    return LogData(topics, r.metadata, events, r.attachments, schemas, truncated, err if truncated else None)


def log_from_columns(columns: dict[str, np.ndarray], events: list[tuple[int, int, str, str]],
                     metadata: dict[str, dict], attachments: list[tuple[str, str, bytes]],
                     with_plant: bool) -> LogData:
    """The LogData that read_log returns for the report's fields, from the columns the writer kept
    (`ewbd run` feeds its step table without reading its file back): same dtypes, same values."""
    from .schemas import CONTROL, LOOP, PLANT, TELEMETRY
    lt = np.asarray(columns["log_time_ns"], dtype=np.int64)
    topics = {}
    for spec in (TELEMETRY, CONTROL, LOOP, PLANT):
        cols = {f: as_column(f, columns[f]) for f in spec.fields if f in columns}
        if spec is PLANT and not with_plant:
            continue  # no /ewb/plant channel in the file
        pub = np.asarray(columns["sample_time_ns"], np.int64) if spec is TELEMETRY else lt
        topics[spec.topic] = TopicData(spec.topic, cols, lt, pub)
    evs = sorted((Event(int(t), int(lv), n, m) for t, lv, n, m in events), key=lambda e: e.log_time_ns)
    meta = {name: {str(k): str(v) for k, v in d.items()} for name, d in metadata.items()}
    return LogData(topics, meta, evs, {n: (mt, bytes(d)) for n, mt, d in attachments}, {}, False, None)
