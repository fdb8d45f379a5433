"""The writer's fast path: pre-encoded Message records fed straight into mcap.Writer's chunk builder.

Rule: the file is byte for byte what ``Writer.add_message`` would write for the same messages; if
mcap's internals are not as expected, :class:`FastPath` raises on construction and the writer
takes the public ``Writer.add_message`` instead.
"""
from __future__ import annotations

import numpy as np

from .encode import EncodedBatch


def _widened(start: int, end: int, count: int, t_min: int, t_max: int) -> tuple[int, int]:
    """A message time range (start, end) with [t_min, t_max] added; with no message yet (count 0)
    the start is t_min, as mcap's own Writer sets it."""
    return (t_min if count == 0 else min(start, t_min)), max(end, t_max)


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


class FastPath:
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

    def add(self, enc: EncodedBatch) -> None:
        cb, st = self.cb, self.stats
        n_msgs = enc.n_ticks * enc.n_topics
        if n_msgs == 0:
            return
        base = cb.record_writer.count
        cb.record_writer.write(enc.records)
        t_min = int(enc.log_t.min())
        t_max = int(enc.log_t.max())
        cb.message_start_time, cb.message_end_time = _widened(cb.message_start_time, cb.message_end_time,
                                                              cb.num_messages, t_min, t_max)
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
        st.message_start_time, st.message_end_time = _widened(st.message_start_time, st.message_end_time,
                                                              st.message_count, t_min, t_max)
        st.message_count += n_msgs
        self.maybe_finalize()
