"""The vectorised reading path (ewbd.mcaplog.reader) decodes exactly what message-by-message
decoding does: mcap's stream reader plus the reference ROS 2 decoder (mcap-ros2-support), on a
complete log, on a log cut mid-chunk, on events interleaved with the ticks and on a file whose
records break the tick pattern; and `ewbd run`'s in-memory columns equal what the file holds."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from ewbd.mcaplog.reader import as_column, read_log
from tests.test_mcaplog import TOPIC_FIELDS, logger, make_tick


def reference_read(path):
    """(topics {topic: (fields, log_time, publish_time)}, events, truncated), one message at a time."""
    channels, schemas, decoders = {}, {}, {}
    rows: dict[str, list] = {}
    times: dict[str, list] = {}
    footer = False
    factory = DecoderFactory()
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels[rec.channel_id]
                    dec = decoders.get(ch.id) or decoders.setdefault(
                        ch.id, factory.decoder_for(ch.message_encoding, schemas[ch.schema_id]))
                    rows.setdefault(ch.topic, []).append(dec(rec.data))
                    times.setdefault(ch.topic, []).append((rec.log_time, rec.publish_time))
                elif isinstance(rec, Footer):
                    footer = True
        except Exception:  # noqa: BLE001  the cut tail
            pass
    topics, events = {}, []
    for topic, objs in rows.items():
        t = np.array(times[topic], dtype=np.int64).reshape(-1, 2)
        if topic == "/ewb/events":
            events = [(int(lt), o.level, o.name, o.message) for (lt, _p), o in zip(t.tolist(), objs)]
            continue
        fields = {f: as_column(f, [getattr(o, f) for o in objs]) for f in objs[0].__slots__}
        topics[topic] = (fields, t[:, 0], t[:, 1])
    return topics, sorted(events, key=lambda e: e[0]), not footer


def assert_same(path):
    got = read_log(path)
    ref_topics, ref_events, ref_truncated = reference_read(path)
    assert got.truncated == ref_truncated
    assert set(got.topics) == set(ref_topics)
    for topic, (fields, lt, pt) in ref_topics.items():
        td = got[topic]
        assert list(td.fields) == list(fields) == TOPIC_FIELDS[topic]
        for f, col in fields.items():
            assert td[f].dtype == col.dtype, (topic, f)
            np.testing.assert_array_equal(td[f], col, err_msg=f"{topic}.{f}")  # NaN == NaN here
        np.testing.assert_array_equal(td.log_time, lt)
        np.testing.assert_array_equal(td.publish_time, pt)
    assert [(e.log_time_ns, e.level, e.name, e.message) for e in got.events] == ref_events
    return got


def _ticks(n: int):
    out = []
    for i in range(n):
        t = make_tick(i)
        if i % 97 == 5:  # non-finite values in a few ticks
            t = t[:6] + (math.nan,) + t[7:9] + (math.inf,) + t[10:]
        out.append(t)
    return out


@pytest.mark.parametrize("with_plant", [True, False])
def test_reader_equals_reference_on_complete_and_cut_logs(tmp_path, with_plant):
    p = tmp_path / "a.mcap"
    lg = logger(p, with_plant=with_plant, chunk_size=40_000, batch_ticks=37, keep_columns=True)
    lg.start()
    for i, t in enumerate(_ticks(6000)):
        lg.log_tick(t)
        if i % 450 == 3:  # events between tick batches break the records' period
            lg.log_event(t[1], 3, "loop", f"event {i} \u00e9")
    st = lg.close()
    assert st.writer_error is None
    full = assert_same(p)
    assert not full.truncated and len(full["/ewb/loop"]) == 6000 and len(full.events) == 14
    raw = p.read_bytes()
    for frac in (0.3, 0.77):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(raw[: int(len(raw) * frac)])
        d = assert_same(cut)
        assert d.truncated and 0 < len(d["/ewb/loop"]) < 6000
        np.testing.assert_array_equal(d["/ewb/loop"]["tick"], np.arange(len(d["/ewb/loop"])))

    # what `ewbd run` keeps in memory for its step table is what the file holds
    kept = st.log
    assert set(kept.topics) == set(full.topics)
    for topic, td in kept.topics.items():
        assert td.fields, topic
        for f, col in td.fields.items():
            assert col.dtype == full[topic][f].dtype
            np.testing.assert_array_equal(col, full[topic][f], err_msg=f"{topic}.{f}")
        np.testing.assert_array_equal(td.log_time, full[topic].log_time)
        np.testing.assert_array_equal(td.publish_time, full[topic].publish_time)
    assert [(e.log_time_ns, e.level, e.name, e.message) for e in kept.events] == \
        [(e.log_time_ns, e.level, e.name, e.message) for e in full.events]
    assert kept.metadata == full.metadata


def test_reader_walks_records_that_break_the_pattern(tmp_path):
    """One tick's topics written in a changing order and with an odd message in between (another
    writer's layout): the checked-period shortcut must not take any of them for a period."""
    from mcap.writer import CompressionType, Writer

    from ewbd.mcaplog.encode import TickEncoder
    from ewbd.mcaplog.records import TICK_STRUCT
    from ewbd.mcaplog.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, topic_schema, topics_for

    p = tmp_path / "odd.mcap"
    with open(p, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=8_000)
        w.start()
        chans = []
        for spec in topics_for(True):
            sid = w.register_schema(spec.schema_name, SCHEMA_ENCODING, topic_schema(spec).encode())
            chans.append((w.register_channel(spec.topic, MESSAGE_ENCODING, sid), spec))
        enc = TickEncoder(chans)
        rng = np.random.default_rng(3)
        for i, t in enumerate(_ticks(900)):
            e = enc.encode(TICK_STRUCT.pack(*t))
            bodies = enc.bodies(e)
            order = rng.permutation(4) if i % 7 == 0 else range(4)
            for j in order:
                w.add_message(int(e.chans[j]), int(e.log_t[j]), bodies[j], int(e.pub_t[j]), sequence=i)
            if i % 50 == 0:  # a body one byte longer than the schema needs (allowed trailing bytes)
                w.add_message(chans[2][0], t[1], bodies[2] + b"\0", t[1], sequence=i)
        w.finish()
    d = assert_same(p)
    assert len(d["/ewb/loop"]) == 900 + 18


def test_reader_reads_the_earlier_json_logs(tmp_path):
    """Logs written before the CDR switch (JSON with JSON Schema) still read."""
    import json

    from mcap.writer import CompressionType, Writer
    p = tmp_path / "old.mcap"
    with open(p, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        sid = w.register_schema("ewb.Loop", "jsonschema", json.dumps(
            {"type": "object", "properties": {"tick": {}, "lateness_us": {}, "compute_us": {}, "overruns": {}}}).encode())
        cid = w.register_channel("/ewb/loop", "json", sid)
        for i in range(10):
            w.add_message(cid, i, json.dumps({"tick": i, "lateness_us": None if i == 3 else 1.5, "compute_us": 2.0,
                                              "overruns": 0}).encode(), i)
        w.finish()
    d = read_log(p)
    np.testing.assert_array_equal(d["/ewb/loop"]["tick"], np.arange(10))
    assert math.isnan(d["/ewb/loop"]["lateness_us"][3]) and d["/ewb/loop"]["lateness_us"][4] == 1.5


def test_cdr_layout_is_the_ros2_one():
    """Offsets by hand from the CDR rules: each primitive aligned to its size, counted from the end
    of the 4-byte encapsulation header."""
    from ewbd.mcaplog.cdr import fixed_dtype
    from ewbd.mcaplog.schemas import LOOP, TELEMETRY, topic_schema
    tel = fixed_dtype(topic_schema(TELEMETRY))
    # ... int8 alive counter at body 32, uint8 driver_state 33, uint16 fault_bits at 34, float64 speed at 40
    assert [tel.fields[f][1] for f in TELEMETRY.fields] == [4, 12, 20, 28, 36, 37, 38, 44] and tel.itemsize == 52
    loop = fixed_dtype(topic_schema(LOOP))
    # tick at body 0, the two float32 at 8 and 12, overruns at 16 (already aligned to 8)
    assert [loop.fields[f][1] for f in LOOP.fields] == [4, 12, 16, 20] and loop.itemsize == 28
    body = bytes(4) + struct.pack("<qffq", 7, 1.5, 2.5, 9)
    rec = np.frombuffer(body, loop)[0]
    assert (rec["tick"], rec["lateness_us"], rec["compute_us"], rec["overruns"]) == (7, 1.5, 2.5, 9)
