"""The console's E-stop (ewb/estop, live_control) when it matters: the loop stalled in a test hook
(tests/stall_hook.py) with another client's call waiting for the loop, and another client flooding
service calls. The E-stop has a connection of its own to the control socket and the control
server's urgent path: it waits behind no other call and no other request's budget.
"""
from __future__ import annotations

import statistics
import threading
import time
from pathlib import Path

import numpy as np

from ewbd.mcaplog.reader import read_log
from ewbd.mcaplog.records import LOOP_STATE_CODES
from ewbd.service.console import CALLS_BURST, CALLS_PER_S
from tests.test_live_control import FoxgloveConsole, control_events, start_console_serve
from tests.test_mcaplog_foxglove import _node
from tests.test_serve import _stop, arm, call

STALL_S = 1.5


def _until(ok, within_s: float = 15.0) -> None:
    end = time.monotonic() + within_s
    while not ok():
        assert time.monotonic() < end, f"not within {within_s} s"
        time.sleep(0.02)


def test_estop_while_the_loop_is_stalled_is_latched_at_once(tmp_path):
    """The loop stalls for 1.5 s; client A's setpoint waits for it on the live view's shared link;
    client B's E-stop is answered as the loop resumes (by the loop, not the server's timeout), applied
    before A's setpoint (so A's is refused), and latched as the first tick after the stall woke: that
    tick is already in the fault state."""
    node = _node()
    proc, listener, sock, url = start_console_serve(tmp_path, "full")
    try:
        a, b = FoxgloveConsole(node, url), FoxgloveConsole(node, url)
        assert arm(sock)["ok"] and call(sock, cmd="setpoint", value=1500.0)["ok"]
        _until(lambda: call(sock, cmd="status")["force_n"] > 1000.0)
        assert call(sock, cmd="test_stall", seconds=STALL_S)["ok"]
        t_stall = time.monotonic()
        time.sleep(0.2)
        waiting: dict = {}
        t = threading.Thread(target=lambda: waiting.update(rep=a.call("ewb/setpoint", {"value": 1200.0})))
        t.start()
        time.sleep(0.2)  # A's setpoint is on the shared link, waiting for the stalled loop
        t0 = time.monotonic()
        rep = b.call("ewb/estop")
        took_s, since_stall_s = time.monotonic() - t0, time.monotonic() - t_stall
        t.join(30)
        st = call(sock, cmd="status")
        a.close()
        b.close()
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    print(f"\n[console] E-stop during a {STALL_S:g} s stall: answered after {took_s * 1e3:.0f} ms "
          f"({since_stall_s:.2f} s after the stall began), node-side {rep.get('ms', 0):.0f} ms")
    # the loop's answer as it resumed (the server's own timeout, 2 s, would answer "did not answer")
    assert rep["ok"] and rep["response"] == {"ok": True, "state": "fault"}, rep
    assert waiting["rep"]["ok"] is False and "the loop is fault" in waiting["rep"]["error"], waiting
    assert st["state"] == "fault" and "E-stop" in st["fault"], st
    # the log: the gap of the stall, and the first tick after it already FAULT
    [log] = sorted((tmp_path / "logs").glob("ewbd-*.mcap"))
    data = read_log(log)
    ctl = data["/ewb/control"]
    t_ns, state = ctl.log_time, ctl["loop_state"]
    gaps = np.diff(t_ns)
    k = int(np.argmax(gaps))
    assert gaps[k] >= 0.8 * STALL_S * 1e9, gaps[k]  # the stall
    assert state[k] == LOOP_STATE_CODES["armed"] and state[k + 1] == LOOP_STATE_CODES["fault"], (state[k], state[k + 1])
    # ... latched as that tick woke (its urgent step, before anything else): the event's time is its wake
    loop = data["/ewb/loop"]
    [j] = np.flatnonzero(loop.log_time == t_ns[k + 1])
    woke_ns = int(t_ns[k + 1]) + float(loop["lateness_us"][j]) * 1e3
    [fault] = [e for e in data.events if e.name == "fault"]
    assert "estop" in fault.message and abs(fault.log_time_ns - woke_ns) < 2_000, (fault, woke_ns)


def _estop_presses(fox: FoxgloveConsole, sock: str, n: int) -> list[float]:
    """``n`` E-stops, each from armed: the latency the Foxglove client measured (ms); each latched."""
    out = []
    for _ in range(n):
        assert call(sock, cmd="reset")["ok"] or call(sock, cmd="status")["state"] == "disarmed"
        assert arm(sock)["ok"]
        rep = fox.call("ewb/estop")
        assert rep["ok"] and rep["response"] == {"ok": True, "state": "fault"}, rep
        out.append(rep["ms"])
        time.sleep(0.1)
    return out


def test_estop_latency_while_another_client_floods_service_calls(tmp_path):
    """Measured: the E-stop's round trip from a Foxglove client, alone and while another client keeps
    32 setpoint calls in flight (as many as foxglove-sdk runs for one client at a time). Every E-stop is
    answered and latched; the flood is held to the console's budget ("busy" beyond), which E-stops
    never take from."""
    node = _node()
    proc, listener, sock, url = start_console_serve(tmp_path, "full")
    try:
        e_client, flooder = FoxgloveConsole(node, url), FoxgloveConsole(node, url, nice=[])
        quiet = _estop_presses(e_client, sock, 8)
        result: dict = {}
        flood = threading.Thread(target=lambda: result.update(flooder.do(  # flooder: at nice 0 (any process)
            "flood", timeout_s=120, service="ewb/setpoint", request={"value": 1000.0}, seconds=6.0, in_flight=32)))
        flood.start()
        time.sleep(1.0)
        loaded = _estop_presses(e_client, sock, 8)
        flood.join(120)
        stats = call(sock, cmd="status")
        e_client.close()
        flooder.close()
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    print(f"\n[console] E-stop round trip (Foxglove client -> live view -> control socket -> loop -> back): "
          f"alone median {statistics.median(quiet):.1f} ms (max {max(quiet):.1f}), during a flood median "
          f"{statistics.median(loaded):.1f} ms (max {max(loaded):.1f}); flood: {result.get('sent')} calls sent, "
          f"{result.get('calls_per_s', 0):.0f}/s, answers {result.get('responses')}, refusals "
          f"{result.get('failures')} {result.get('failure_messages')}")
    assert result["sent"] > 0 and result["responses"] + result["failures"] == result["sent"], result
    assert any(m.startswith("setpoint: busy: the live view forwards at most") for m in result["failure_messages"])
    # every E-stop answered by the loop (its own request timeout is 2 s), during the flood too
    assert max(loaded) < 2000.0 and stats["faults"].get("estop") == 16, (loaded, stats)
    # the daemon saw no more of the flood than the console's budget lets through (each call it answered
    # is a control event naming the flooding client)
    events = control_events(tmp_path)
    by_origin: dict[str, int] = {}
    for _, m in events:
        by_origin[m.split(": ", 1)[0]] = by_origin.get(m.split(": ", 1)[0], 0) + 1
    flooded = max(by_origin.values())
    assert flooded <= CALLS_BURST + CALLS_PER_S * result["seconds"] + 1, (by_origin, result["seconds"])
