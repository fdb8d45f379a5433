"""Tests of ewbd.mcaplog: MCAP round trip, drop accounting, failures, crash tolerance."""
from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Message

from ewbd.errors import EwbdError
from ewbd.mcaplog import LogPathError, McapLogger, TICK_FIELDS
from ewbd.mcaplog.reader import read_log
from ewbd.mcaplog.records import TICK_STRUCT

REPO = Path(__file__).resolve().parents[1]
TOPIC_FIELDS = {
    "/ewb/telemetry": ["current_a", "encoder_counts", "encoder_angle_rad", "force_n", "telemetry_alive_counter",
                       "driver_state", "fault_bits", "motor_speed_radps"],
    "/ewb/control": ["setpoint_n", "error_n", "voltage_cmd_v", "p_term_v", "i_term_v", "d_term_v", "saturated",
                     "command_alive_counter", "loop_state", "output_enabled", "mu_estimate"],
    "/ewb/loop": ["tick", "lateness_us", "compute_us", "overruns"],
    "/ewb/plant": ["x_w_m", "v_w_mps", "theta_m_rad", "omega_m_radps", "i_m_a", "clamp_force_n", "pad_temp_c",
                   "plant_mu", "screw_back_driven"],
}
T0 = 1_700_000_000_000_000_000


def make_tick(i: int, t0: int = T0) -> tuple:
    lt = t0 + i * 1_000_000
    s = math.sin(i * 0.01)
    return (
        i, lt, lt - 7_000 - i % 13,
        1.5 + s, 100_000 + 3 * i - 2**33 * (i % 2), 0.001 * i, 1000.0 * s, 1200.0, 1200.0 - 1000.0 * s,
        12.0 * s, 1.0 / 3.0, -2.5e-7 * i, 1e300 * s,
        i % 5 == 0, 12.25 + (i % 7), 33.0, i // 100, i % 16, (i + 3) % 16, i % 3, (37 * i) % 512, 50.0 * s,
        i % 3, i % 4 != 0, 0.35 + 1e-4 * s,
        1e-4 * s, -2e-3, 0.5 + i, 10.0, 1.2 - s, 0.0 if i % 11 == 0 else -1e-310,
        25.0 + 1e-3 * i, 0.35 + 0.01 * s, i % 7 == 3,
    )


def logger(path, **kw) -> McapLogger:
    args = dict(
        metadata={"config": {"kp": "0.01", "ki": "2"}, "versions": {"ewbd": "0.1.0"}},
        attachments=[("config.yaml", "text/yaml", b"kp: 0.01\n")],
        with_plant=True,
        blocking=True,
    )
    args.update(kw)
    return McapLogger(path, **args)


def test_tick_fields_and_struct():
    assert TICK_FIELDS[:3] == ("tick", "log_time_ns", "sample_time_ns")
    assert len(TICK_FIELDS) == 34 and TICK_FIELDS[-4:] == ("clamp_force_n", "pad_temp_c", "plant_mu",
                                                           "screw_back_driven")
    t = make_tick(3)
    assert TICK_STRUCT.unpack(TICK_STRUCT.pack(*t)) == t


@pytest.mark.parametrize("public_api_only", [False, True])
def test_round_trip(tmp_path, monkeypatch, public_api_only):
    p = tmp_path / "run.mcap"
    n = 2345
    ticks = [make_tick(i) for i in range(n)]
    # non-finite values are logged as they are (IEEE floats in CDR)
    ticks[7] = ticks[7][:6] + (float("nan"),) + ticks[7][7:]
    ticks[8] = ticks[8][:9] + (float("inf"),) + ticks[8][10:]
    xw = TICK_FIELDS.index("x_w_m")
    ticks[9] = ticks[9][:xw] + (float("-inf"),) + ticks[9][xw + 1:]
    if public_api_only:
        lg = faulty_logger(p, monkeypatch, {"public_api_only": True}, batch_ticks=64)
    else:
        lg = logger(p, batch_ticks=64)
    lg.start()
    assert lg.fast_path is (not public_api_only)
    for i, t in enumerate(ticks):
        lg.log_tick(t)
        if i % 1000 == 0:
            lg.log_event(t[1], 2, "loop", f"tick {i} \u00e9 \"quoted\"")
    lg.log_event(ticks[-1][1], 4, "fault", "over-force")
    st = lg.close()
    assert st.writer_error is None
    assert st.ticks_logged == n and st.ticks_dropped == 0 and st.batches_dropped == 0
    assert st.events_logged == 4
    assert st.bytes_written == p.stat().st_size

    # the reference decoder (mcap-ros2-support, the ROS 2 one of the mcap project) message by message
    from mcap_ros2.decoder import DecoderFactory
    by_topic: dict[str, list] = {}
    with open(p, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = r.get_summary()
        assert summary is not None and summary.statistics.message_count == 4 * n + 4
        for ch in summary.channels.values():
            sc = summary.schemas[ch.schema_id]
            assert sc.encoding == "ros2msg" and ch.message_encoding == "cdr"
        topics = {c.topic for c in summary.channels.values()}
        assert topics == set(TOPIC_FIELDS) | {"/ewb/events"}
        assert summary.schemas[[c for c in summary.channels.values() if c.topic == "/ewb/events"][0].schema_id].name \
            == "foxglove_msgs/msg/Log"
        for sc, ch, msg, obj in r.iter_decoded_messages():
            by_topic.setdefault(ch.topic, []).append((msg, obj))
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        atts = {a.name: a.data for a in r.iter_attachments()}
    assert meta == {"config": {"kp": "0.01", "ki": "2"}, "versions": {"ewbd": "0.1.0"}}
    assert atts == {"config.yaml": b"kp: 0.01\n"}
    from ewbd.mcaplog.records import FIELD_INDEX
    from ewbd.mcaplog.schemas import FIELD_TYPES

    for topic, fields in TOPIC_FIELDS.items():
        rows = by_topic[topic]
        assert len(rows) == n
        for i, (msg, obj) in enumerate(rows):
            assert list(obj.__slots__) == fields
            t = ticks[i]
            assert msg.log_time == t[1]
            assert msg.publish_time == (t[2] if topic == "/ewb/telemetry" else t[1])
            for f in fields:
                ref = t[FIELD_INDEX[f]]
                v = getattr(obj, f)
                if isinstance(ref, bool):
                    assert v is ref
                elif isinstance(ref, int):
                    assert v == ref and isinstance(v, int)
                elif FIELD_TYPES[f] == "float32":  # the loop's timing diagnostics
                    assert v == float(np.float32(ref)) or (math.isnan(v) and math.isnan(ref))
                elif math.isnan(ref):
                    assert math.isnan(v)
                else:
                    assert v == ref  # float64: the exact value, NaN and inf included
    ev = [d for _m, d in by_topic["/ewb/events"]]
    assert ev[0].message == 'tick 0 \u00e9 "quoted"' and ev[0].level == 2
    assert (ev[0].timestamp.sec, ev[0].timestamp.nanosec) == (T0 // 10**9, T0 % 10**9)
    assert ev[-1].level == 4 and ev[-1].name == "fault"

    # our reader agrees
    data = read_log(p)
    assert not data.truncated
    assert set(data.topics) == set(TOPIC_FIELDS)
    loop = data["/ewb/loop"]
    np.testing.assert_array_equal(loop["tick"], np.arange(n))
    tel = data["/ewb/telemetry"]
    np.testing.assert_array_equal(tel.publish_time, [t[2] for t in ticks])
    np.testing.assert_array_equal(tel.log_time, loop.log_time)
    assert math.isnan(tel["force_n"][7]) and data["/ewb/control"]["voltage_cmd_v"][8] == math.inf
    assert data["/ewb/plant"]["x_w_m"][9] == -math.inf
    assert data["/ewb/control"]["saturated"].dtype == bool
    plant = data["/ewb/plant"]
    np.testing.assert_array_equal(plant["pad_temp_c"], [t[FIELD_INDEX["pad_temp_c"]] for t in ticks])
    np.testing.assert_array_equal(plant["plant_mu"], [t[FIELD_INDEX["plant_mu"]] for t in ticks])
    assert plant["screw_back_driven"].dtype == bool
    np.testing.assert_array_equal(plant["screw_back_driven"], [t[FIELD_INDEX["screw_back_driven"]] for t in ticks])
    assert len(data.events) == 4 and data.metadata["versions"]["ewbd"] == "0.1.0"


def test_without_plant(tmp_path):
    p = tmp_path / "np.mcap"
    lg = logger(p, with_plant=False)
    lg.start()
    for i in range(500):
        lg.log_tick(make_tick(i))
    assert lg.close().ticks_logged == 500
    d = read_log(p)
    assert set(d.topics) == set(TOPIC_FIELDS) - {"/ewb/plant"}


def faulty_logger(path, monkeypatch, faults: dict, **kw) -> McapLogger:
    """A logger whose writer process has ``faults`` injected (tests/writer_faults.py)."""
    from tests.writer_faults import inject
    inject(monkeypatch, faults)
    return logger(path, **kw)


def test_blocking_mode_drops_nothing_with_slow_writer(tmp_path, monkeypatch):
    p = tmp_path / "b.mcap"
    lg = faulty_logger(p, monkeypatch, {"slow_s_per_batch": 0.01}, blocking=True, batch_ticks=50,
                       max_queued_batches=2)
    lg.start()
    n = 3000
    for i in range(n):
        lg.log_tick(make_tick(i))
    assert lg.dropped_ticks == 0
    st = lg.close()
    assert st.ticks_logged == n and st.ticks_dropped == 0 and st.batches_dropped == 0
    assert len(read_log(p)["/ewb/loop"]) == n


def test_nonblocking_mode_counts_drops(tmp_path, monkeypatch):
    p = tmp_path / "nb.mcap"
    lg = faulty_logger(p, monkeypatch, {"stall_s": 1.0}, blocking=False, batch_ticks=50, max_queued_batches=3)
    lg.start()
    n = 2000
    t0 = time.perf_counter()
    for i in range(n):
        lg.log_tick(make_tick(i))
    elapsed = time.perf_counter() - t0
    assert elapsed < 0.5, "log_tick must not wait for a stalled writer"
    assert lg.dropped_ticks > 0 and lg.dropped_batches > 0
    st = lg.close()
    assert st.ticks_logged + st.ticks_dropped == n
    assert st.ticks_dropped == lg.dropped_ticks and st.batches_dropped * 50 == st.ticks_dropped
    d = read_log(p)
    assert len(d["/ewb/loop"]) == st.ticks_logged == 150  # the 3 queued batches


@pytest.mark.parametrize("kind", ["missing_dir", "is_dir"])
def test_unwritable_path_raises_before_start(tmp_path, kind):
    p = tmp_path / "nope" / "x.mcap" if kind == "missing_dir" else tmp_path
    before = set(tmp_path.rglob("*"))
    lg = logger(p)
    with pytest.raises(LogPathError) as ei:
        lg.start()
    assert isinstance(ei.value, EwbdError)
    assert set(tmp_path.rglob("*")) == before
    assert lg.dropped_ticks == 0


def test_writer_failure_is_reported(tmp_path, monkeypatch):
    p = tmp_path / "full.mcap"
    lg = faulty_logger(p, monkeypatch, {"fail_after_bytes": 200_000}, blocking=True)
    lg.start()
    assert lg.writer_error is None
    deadline = time.monotonic() + 20
    i = 0
    while lg.writer_error is None and time.monotonic() < deadline:
        lg.log_tick(make_tick(i))
        i += 1
    err = lg.writer_error
    assert err is not None and "No space" in err
    # the loop is not blocked by a failed writer, even in blocking mode
    t0 = time.perf_counter()
    for j in range(5000):
        lg.log_tick(make_tick(i + j))
    assert time.perf_counter() - t0 < 5
    st = lg.close()
    assert st.writer_error == err
    assert st.ticks_dropped > 0


CHILD = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {repo!r})
    from ewbd.mcaplog import McapLogger
    from tests.test_mcaplog import make_tick
    lg = McapLogger({path!r}, metadata={{}}, attachments=[], with_plant=True, blocking=False)
    lg.start()
    print("started", flush=True)
    i = 0
    t_next = time.monotonic()
    while True:
        now = time.time_ns()
        lg.log_tick((i, now, now - 5000) + make_tick(i)[3:])
        i += 1
        t_next += 0.001
        d = t_next - time.monotonic()
        if d > 0:
            time.sleep(d)
    """
)


def _run_child(tmp_path):
    p = tmp_path / "crash.mcap"
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(repo=str(REPO), path=str(p)))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, start_new_session=True,
                            cwd=str(REPO))
    assert proc.stdout.readline().strip() == b"started"
    return p, proc


def test_sigkill_everything_leaves_readable_prefix(tmp_path):
    p, proc = _run_child(tmp_path)
    time.sleep(2.5)
    kill_ns = time.time_ns()
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)
    time.sleep(0.2)
    ticks, last_lt = [], 0
    with open(p, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Message) and rec.channel_id == 3:  # /ewb/loop
                    ticks.append(struct.unpack_from("<q", rec.data, 4)[0])  # CDR: header, then tick
                    last_lt = max(last_lt, rec.log_time)
        except Exception:  # truncated tail
            pass
    assert ticks and ticks == list(range(len(ticks)))
    assert kill_ns - last_lt <= 1_000_000_000, (kill_ns - last_lt) / 1e9
    d = read_log(p)
    assert d.truncated
    assert len(d["/ewb/loop"]) == len(ticks)


def test_parent_death_finalizes_file(tmp_path):
    p, proc = _run_child(tmp_path)
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGKILL)  # only the parent: the writer sees EOF and finishes
    proc.wait(10)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        if p.read_bytes()[-8:] == b"\x89MCAP0\r\n" and p.stat().st_size > 1000:
            break
        time.sleep(0.1)
    d = read_log(p)
    assert not d.truncated
    with open(p, "rb") as f:
        s = make_reader(f).get_summary()
    assert s.statistics.message_count == 4 * len(d["/ewb/loop"]) > 0
    os.killpg(proc.pid, signal.SIGKILL) if _pg_alive(proc.pid) else None


def _pg_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except OSError:
        return False


def test_read_log_truncated_file(tmp_path):
    p = tmp_path / "full.mcap"
    lg = logger(p, chunk_size=20_000)
    lg.start()
    for i in range(3000):
        lg.log_tick(make_tick(i))
    lg.close()
    raw = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: len(raw) // 2])
    d = read_log(cut)
    assert d.truncated and d.truncation_error
    n = len(d["/ewb/loop"])
    assert 0 < n < 3000
    np.testing.assert_array_equal(d["/ewb/loop"]["tick"], np.arange(n))
