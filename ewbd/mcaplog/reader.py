"""Read an ewbd MCAP log into numpy arrays (tolerates a truncated file)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from .records import BOOL_FIELDS, INT_FIELDS
from .schemas import EVENTS_TOPIC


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


def _column(name: str, values: list) -> np.ndarray:
    if name in INT_FIELDS:
        return np.array(values, dtype=np.int64)
    if name in BOOL_FIELDS:
        return np.array(values, dtype=bool)
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def read_log(path: str | Path) -> LogData:
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    rows: dict[int, list[bytes]] = {}
    times: dict[int, list[tuple[int, int]]] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, tuple[str, bytes]] = {}
    truncated = True
    err: str | None = None
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Message):
                    rows.setdefault(rec.channel_id, []).append(rec.data)
                    times.setdefault(rec.channel_id, []).append((rec.log_time, rec.publish_time))
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    attachments[rec.name] = (rec.media_type, bytes(rec.data))
                elif isinstance(rec, Footer):
                    truncated = False
        except Exception as e:  # noqa: BLE001 - a broken tail ends the stream
            truncated = True
            err = f"{type(e).__name__}: {e}"
    if truncated and err is None:
        err = "no footer"
    topics: dict[str, TopicData] = {}
    events: list[Event] = []
    topic_schemas: dict[str, tuple[str, str, bytes]] = {}
    for cid, ch in channels.items():
        sc = schemas.get(ch.schema_id)
        if sc is not None:
            topic_schemas[ch.topic] = (sc.name, sc.encoding, bytes(sc.data))
        data = rows.get(cid, [])
        t = np.array(times.get(cid, []), dtype=np.uint64).reshape(-1, 2).view(np.int64)
        decoded = [json.loads(d) for d in data]
        if ch.topic == EVENTS_TOPIC:
            for (lt, _pt), d in zip(t.tolist(), decoded):
                events.append(Event(lt, int(d.get("level", 0)), d.get("name", ""), d.get("message", "")))
            continue
        if sc is not None:
            names = list(json.loads(sc.data).get("properties", {}).keys())
        else:
            names = list(decoded[0].keys()) if decoded else []
        cols = {n: _column(n, [d.get(n) for d in decoded]) for n in names}
        topics[ch.topic] = TopicData(ch.topic, cols, t[:, 0].copy(), t[:, 1].copy())
    events.sort(key=lambda e: e.log_time_ns)
    return LogData(topics, metadata, events, attachments, topic_schemas, truncated, err if truncated else None)
