"""Live view (`ewbd run --live`) with Foxglove's own client library: @foxglove/ws-protocol's
FoxgloveClient over a `ws` socket (tests/js/live_client.mjs) subscribes to /ewb/telemetry and
/ewb/control, decodes each message with the advertised schema, and receives every tick the loop
ran at the loop rate (within 5 % over 3 s); a second client that subscribes and then stops
reading changes nothing for the loop: nothing dropped in the log, the first client still at rate.

Judged against what the loop itself did (its log), which holds on a loaded host too: the rate the
client received is the rate the loop's log shows over the same window (a period the loop did not
tick is one it logged as skipped), and a tick the live view did not publish is one the writer
could not hand it and counted (ewbd/mcaplog/live_forward.py: a full buffer drops, never waits)."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from ewbd.mcaplog.live_forward import MAX_DATAGRAM
from ewbd.mcaplog.reader import read_log
from ewbd.mcaplog.records import TICK_SIZE
from tests.harness.speed import arm_gate_settings, nested
from tests.test_mcaplog_foxglove import JS, _node

ROOT = Path(__file__).resolve().parents[1]
RATE = 1000.0
#: a live-view datagram holds at most this many ticks (LiveForward.ticks)
TICKS_PER_DATAGRAM = MAX_DATAGRAM // TICK_SIZE


def _unpublished(logged: int, published: int, dropped: int) -> int:
    """The ticks the live view did not publish, checked against the datagrams the writer says it could
    not hand over (the live process behind, e.g. on a loaded host): nothing lost uncounted."""
    unpublished = logged - published
    assert 0 <= unpublished <= dropped * TICKS_PER_DATAGRAM, (logged, published, dropped)
    return unpublished


#: The daemon (its log writer and live-view processes) and the clients at nice -10 where we may (root):
#: with the host loaded (other suites and stress-ng beside) a reading client once got 44 of 3,000 ticks
#: fewer than the live view published -- foxglove-sdk drops the oldest messages of a client that falls
#: more than its backlog behind (CLIENT_BACKLOG_MESSAGES: 0.5 s of these two topics), by design and
#: uncounted. The loop thread itself runs SCHED_FIFO here, as on the rig.
NICE = ["nice", "-n", "-10"] if os.geteuid() == 0 else []


def _start_run(log: Path, duration_s: float, *extra: str) -> tuple[subprocess.Popen, str]:
    """`ewbd run --live --live-port 0` in real time; the URL it prints once the server listens."""
    proc = subprocess.Popen([*NICE, sys.executable, "-m", "ewbd", "run", "--duration", str(duration_s), "--profile",
                             "step:3000@0.5", "--log", str(log), "--json", "--live", "--live-port", "0", *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if "live view on " in line:
            return proc, line.split("live view on ", 1)[1].strip()
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"no live view URL: {proc.stderr.read()}")


def _client(node: str, url: str, seconds: float, *topics: str, stall: bool = False) -> subprocess.Popen:
    return subprocess.Popen([*NICE, node, str(JS / "live_client.mjs"), *(["--stall"] if stall else []), url, str(seconds),
                             *topics], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(p: subprocess.Popen) -> dict:
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, out + err
    return json.loads(out)


def test_foxglove_client_at_the_loop_rate_and_a_stalled_client(tmp_path):
    node = _node()
    log = tmp_path / "live.mcap"
    proc, url = _start_run(log, 8.0, "--set", "loop.realtime.sched_fifo_priority=80")  # as on the rig
    assert url.startswith("ws://127.0.0.1:")
    time.sleep(0.5)
    stalled = _client(node, url, 6.0, "/ewb/telemetry", "/ewb/control", "/ewb/loop", "/ewb/plant", stall=True)
    time.sleep(0.5)
    live = _client(node, url, 3.0, "/ewb/telemetry", "/ewb/control")
    got = _result(live)
    stall = _result(stalled)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    summary = json.loads(out)

    # decoded with the advertised schemas: the fields of the log's own messages
    tel, ctl = got["topics"]["/ewb/telemetry"], got["topics"]["/ewb/control"]
    assert tel["schemaName"] == "ewb_msgs/msg/Telemetry" and "force_n" in tel["fields"]
    assert ctl["schemaName"] == "ewb_msgs/msg/Control" and "voltage_cmd_v" in ctl["fields"]
    # every tick the loop ran in the window reached the client (but those the live view counted as not
    # handed to it) ...
    data = read_log(log)
    t, k = data["/ewb/loop"].log_time, data["/ewb/loop"]["tick"]
    lo, hi = int(got["window_start_ns"]), int(got["window_end_ns"])
    inside = (t >= lo) & (t < hi)
    ran = int(np.count_nonzero(inside))
    lg, live = summary["logger"], summary["live"]
    unpublished = _unpublished(lg["ticks_logged"], live["ticks_published"], live["dropped"])
    print(f"\n[live] window 3 s: loop ran {ran} ticks ({ran / 3.0:.0f}/s of {RATE:g} Hz), client got telemetry "
          f"{tel['count']}, control {ctl['count']}; live view did not publish {unpublished} of the run's "
          f"{lg['ticks_logged']} ticks; loop overruns {summary['loop']['overruns']}, live {live}, logger {lg}")
    for n in (tel["count"], ctl["count"]):
        assert ran - unpublished - 0.01 * ran <= n <= ran + 0.01 * ran, (n, ran, unpublished)
    # ... at the loop rate within 5 % over the 3 s: the rate the loop's own log shows, where every period
    # of the window is a tick or one the loop logged as skipped (its deadlines, k * period, never drift)
    assert abs(tel["count"] / 3.0 - ran / 3.0) <= 0.05 * ran / 3.0 + unpublished / 3.0, (tel["count"], ran)
    ticks = k[inside]
    assert abs((ticks[-1] - ticks[0] + 1) - 3.0 * RATE) <= 1, (ticks[0], ticks[-1])
    # the stalled client subscribed and stopped reading; the log lost nothing ...
    assert stall["stalled"] and set(stall["topics"]) == {"/ewb/telemetry", "/ewb/control", "/ewb/loop", "/ewb/plant"}
    assert lg["ticks_dropped"] == 0 and lg["batches_dropped"] == 0 and lg["writer_error"] is None
    # ... and the live view kept publishing: what it missed is what a loaded host kept it from reading
    # (a few datagrams), far from what a live view blocked by that client would lose (it stalls for 6 of
    # the run's 8 s: most of the run)
    assert unpublished <= 0.25 * lg["ticks_logged"], (unpublished, lg["ticks_logged"])
    assert live["subscriptions"] >= 6


def test_bad_live_options(tmp_path):
    for args, needle in ((["--live", "--log", "none"], "--live needs a log"),
                         (["--live", "--live-port", "70000"], "not a TCP port"),
                         (["--live-port", "9000"], "need --live")):
        cp = subprocess.run([sys.executable, "-m", "ewbd", "run", "--fast", "--duration", "0.1", *args,
                             *([] if "none" in args else ["--log", str(tmp_path / "x.mcap")])],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert cp.returncode == 2 and needle in cp.stderr and len(cp.stderr.strip().splitlines()) == 1, cp.stderr
        assert not (tmp_path / "x.mcap").exists()


def test_port_in_use_is_one_line(tmp_path):
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    port = s.getsockname()[1]
    try:
        cp = subprocess.run([sys.executable, "-m", "ewbd", "run", "--fast", "--duration", "0.1", "--live",
                             "--live-port", str(port), "--log", str(tmp_path / "x.mcap")],
                            cwd=ROOT, capture_output=True, text=True, timeout=60)
    finally:
        s.close()
    assert cp.returncode == 2 and f"live view on 127.0.0.1:{port}" in cp.stderr, cp.stderr
    assert len(cp.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.mcap").exists()


def test_serve_live_view_survives_rotation(tmp_path):
    """`ewbd serve` with service.live_view: one server for every log file; a client subscribed across
    two rotations receives every tick the loop ran, and the port never moves."""
    from tests.test_serve import _start, _stop, arm, call
    node = _node()
    # the arming gate open (tests/harness/speed.py's one place for it): the test arms over the socket at
    # once and judges the live view, not the loop's punctuality
    loop = {**nested(arm_gate_settings(None))["loop"], "realtime": {"sched_fifo_priority": 80}}
    proc, listener, sock = _start(tmp_path, "  live_view: true\n  live_port: 0\n" + yaml.safe_dump({"loop": loop}))
    try:
        url = call(sock, cmd="status")["live_view"]
        assert url and url.startswith("ws://127.0.0.1:")
        assert arm(sock)["ok"] and call(sock, cmd="setpoint", value=2000.0)["ok"]
        client = _client(node, url, 3.0, "/ewb/telemetry", "/ewb/control")
        for _ in range(2):
            time.sleep(1.2)
            assert call(sock, cmd="log_rotate")["ok"]
        got = _result(client)
        assert call(sock, cmd="status")["live_view"] == url
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    # the live view's account (ewbd serve's last line): every tick of the three files published, but
    # those in the datagrams it says the writers could not hand over (a loaded host: the live process
    # behind; counted, never waited for). 0 is no guarantee there: a full buffer drops by design.
    m = re.search(r"(\d+) ticks published, (\d+) batches dropped", err)
    assert m, err
    files = sorted((tmp_path / "logs").glob("ewbd-*.mcap"))
    assert len(files) == 3, files
    t = np.concatenate([read_log(f)["/ewb/control"].log_time for f in files])
    unpublished = _unpublished(len(t), int(m.group(1)), int(m.group(2)))
    lo, hi = int(got["window_start_ns"]), int(got["window_end_ns"])
    ran = int(np.count_nonzero((t >= lo) & (t < hi)))
    tel = got["topics"]["/ewb/telemetry"]["count"]
    print(f"\n[live/serve] window 3 s across 2 rotations: loop ran {ran} ticks, client got {tel}; the live view "
          f"published {m.group(1)} of the files' {len(t)} ticks ({m.group(2)} datagrams dropped)")
    assert ran > 2000 and ran - unpublished - 0.01 * ran <= tel <= ran + 0.01 * ran, (tel, ran, unpublished)
