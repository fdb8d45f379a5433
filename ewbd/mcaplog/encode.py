"""Writer-side encoding of packed tick batches into MCAP Message records (ROS 2 CDR bodies).

Every periodic message is a fixed CDR struct (schemas.py), so one tick's records -- for each
topic the Message header (mcap_layout.MESSAGE_HEADER: opcode, length, channel, sequence, log
and publish time) followed by the CDR body -- are one fixed-size numpy structured record.
Rule: a batch is encoded by assigning the tick columns to a structured array of that dtype; its
``tobytes()`` is the records, ready for the chunk.  No per-tick Python code runs.
"""
from __future__ import annotations

import numpy as np

from .cdr import CDR_LE_HEADER, fixed_dtype
from .mcap_layout import MESSAGE_HEADER, MESSAGE_HEADER_SIZE, MESSAGE_LENGTH_BEFORE_BODY, OP_MESSAGE
from .records import TICK_DTYPE
from .schemas import TELEMETRY, TopicSpec, topic_schema

_ENCAP = np.frombuffer(CDR_LE_HEADER, "<u4")[0]


class EncodedBatch:
    __slots__ = ("records", "log_t", "pub_t", "chans", "rel", "n_ticks", "n_topics", "body_slices")

    def __init__(self, records, log_t, pub_t, chans, rel, n_ticks, n_topics, body_slices):
        self.records = records
        self.log_t = log_t          # per message, tick-major
        self.pub_t = pub_t
        self.chans = chans
        self.rel = rel              # each message record's offset in ``records``
        self.n_ticks = n_ticks
        self.n_topics = n_topics
        self.body_slices = body_slices  # per topic: (offset in the tick group, body length)


class TickEncoder:
    """Encodes batches of packed ticks for a fixed list of (channel_id, TopicSpec)."""

    def __init__(self, channels: list[tuple[int, TopicSpec]]):
        self.channels = channels
        self.n_topics = len(channels)
        names, formats, offsets = [], [], []
        self._assign: list[tuple[str, str]] = []  # (group field, tick field)
        self._pub_from_sample: list[str] = []
        self._const: list[tuple[str, int]] = []
        self.body_slices: list[tuple[int, int]] = []
        base = 0
        for j, (cid, spec) in enumerate(channels):
            body = fixed_dtype(topic_schema(spec))
            assert body is not None and body.names == spec.fields
            for h in MESSAGE_HEADER.names:
                fmt, off = MESSAGE_HEADER.fields[h][:2]
                names.append(f"{j}.{h}")
                formats.append(fmt)
                offsets.append(base + off)
            names.append(f"{j}.encap")
            formats.append("<u4")
            offsets.append(base + MESSAGE_HEADER_SIZE)
            for f in spec.fields:
                fmt, off = body.fields[f]
                names.append(f"{j}.{f}")
                formats.append(fmt)
                offsets.append(base + MESSAGE_HEADER_SIZE + off)
                self._assign.append((f"{j}.{f}", f))
            rec_len = MESSAGE_LENGTH_BEFORE_BODY + body.itemsize
            self._const += [(f"{j}.op", OP_MESSAGE), (f"{j}.len", rec_len), (f"{j}.chan", cid),
                            (f"{j}.encap", int(_ENCAP))]
            if spec.topic == TELEMETRY.topic:
                self._pub_from_sample.append(f"{j}.pub")
            self.body_slices.append((base + MESSAGE_HEADER_SIZE, body.itemsize))
            base += MESSAGE_HEADER_SIZE + body.itemsize
        self.group_size = base
        self.group_dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": base})
        self.chan_ids = np.array([c for c, _s in channels], dtype=np.uint16)
        self._rel_in_group = np.array([s - MESSAGE_HEADER_SIZE for s, _n in self.body_slices], dtype=np.int64)
        self._buf: np.ndarray | None = None

    def _buffer(self, n: int) -> np.ndarray:
        """A reused group array of at least n rows with the constant fields set once (zeroed padding)."""
        if self._buf is None or len(self._buf) < n:
            self._buf = np.zeros(max(n, 2 * len(self._buf) if self._buf is not None else n), dtype=self.group_dtype)
            for name, value in self._const:
                self._buf[name] = value
        return self._buf[:n]

    def encode_ticks(self, batch: np.ndarray) -> np.ndarray:
        """The tick group records of a structured tick batch (TICK_DTYPE); valid until the next call."""
        out = self._buffer(len(batch))
        for j in range(self.n_topics):
            out[f"{j}.seq"] = batch["tick"] & 0xFFFFFFFF
            out[f"{j}.log"] = batch["log_time_ns"]
            out[f"{j}.pub"] = batch["log_time_ns"]
        for name in self._pub_from_sample:
            out[name] = batch["sample_time_ns"]
        for name, f in self._assign:
            out[name] = batch[f]
        return out

    def encode(self, blob: bytes | memoryview) -> EncodedBatch:
        batch = np.frombuffer(blob, dtype=TICK_DTYPE)
        n, k = len(batch), self.n_topics
        groups = self.encode_ticks(batch)
        log_t = np.repeat(batch["log_time_ns"].astype(np.uint64), k)
        pub_t = log_t.copy()
        for j, (_cid, spec) in enumerate(self.channels):
            if spec.topic == TELEMETRY.topic:
                pub_t[j::k] = batch["sample_time_ns"]
        rel = (np.arange(n, dtype=np.int64)[:, None] * self.group_size + self._rel_in_group).ravel()
        return EncodedBatch(groups.tobytes(), log_t, pub_t, np.tile(self.chan_ids, n), rel, n, k, self.body_slices)

    def bodies(self, enc: EncodedBatch) -> list[bytes]:
        """Each message's CDR body, tick-major (for the public ``Writer.add_message`` path)."""
        mv = memoryview(enc.records)
        out = []
        for i in range(enc.n_ticks):
            g = i * self.group_size
            out.extend(bytes(mv[g + off:g + off + ln]) for off, ln in enc.body_slices)
        return out
