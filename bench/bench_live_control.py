"""The live view's console under a flood: loop lateness and E-stop latency of `ewbd serve`, side by
side, with no Foxglove client and with a client flooding service calls.

    .venv/bin/python bench/bench_live_control.py               # 3 rounds x 4 modes, about 3 min
    .venv/bin/python bench/bench_live_control.py --rounds 1 --seconds 4 --presses 5   # smoke run

Each mode is one `ewbd serve` on the model (sim backend) at --rate, loop.realtime.sched_fifo_priority
--priority (the rig's real-time setting; needs root), the arming gate open, the live view on with:

* ``off``: service.live_control off, no client (today's serve); the E-stops through ewbctl's
  client on the control socket (the reference path);
* ``idle``: live_control full, one Foxglove client that only presses E-stop;
* ``flood-status``: as idle, and a second Foxglove client keeps 32 ewb/status calls in flight
  (as many as foxglove-sdk runs for one client at a time) for the whole run;
* ``flood-setpoint``: the same with ewb/setpoint {"value": 1000} (each one applied by the loop
  between two ticks, and logged).

Armed at 1000 N, the loop's lateness is taken from the run's own log (/ewb/loop.lateness_us) over a
window of --seconds while nothing else happens but the flood; then --presses E-stops (each from
armed: reset and arm through ewbctl first), timed by the client that pressed it (the Foxglove
client, @foxglove/ws-protocol's FoxgloveClient: tests/js/console_client.mjs; ewbctl's own client in
``off``), with the flood still running. Modes rotate their order from round to round; reported: the
medians over the rounds of lateness p50/p99/max, the periods the loop missed in the window, the
E-stop latency p50/max, the flood's rate and the CPU (% of one core) the daemon, the live-view process
and the flooding client used over the window; the load average before and after (the machine is shared).
Needs node and tests/js/node_modules (npm ci --prefix tests/js).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from ewbd.mcaplog.reader import read_log  # noqa: E402
from ewbd.service.client import ClientError, request  # noqa: E402
from tests.test_live_control import FoxgloveConsole  # noqa: E402  (the test's Foxglove client)

MODES = ("off", "idle", "flood-status", "flood-setpoint")
FLOODS = {"flood-status": ("ewb/status", {}), "flood-setpoint": ("ewb/setpoint", {"value": 1000.0})}


def _config(tmp: Path, mode: str, rate: float, prio: int) -> Path:
    cfg = {"logging": {"directory": str(tmp / "logs")},
           "loop": {"rate_hz": rate, "realtime": {"sched_fifo_priority": prio}, "arm_gate": {"window_s": 0}},
           "service": {"backend": "sim", "socket": str(tmp / "ctl.sock"), "live_view": True, "live_port": 0,
                       "live_control": "off" if mode == "off" else "full"}}
    path = tmp / "ewbd.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _serve(cfg: Path, tmp: Path) -> tuple[subprocess.Popen, str]:
    err = open(tmp / "serve.err", "w")
    proc = subprocess.Popen([sys.executable, "-m", "ewbd", "serve", "--config", str(cfg)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=err)
    sock = str(tmp / "ctl.sock")
    end = time.monotonic() + 60
    while time.monotonic() < end:
        try:
            st = request(sock, {"cmd": "status"})
            if st.get("ok") and st["tick"] > 0:
                return proc, sock
        except ClientError:
            pass
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"ewbd serve did not start: {(tmp / 'serve.err').read_text()[-500:]}")


def _armed(sock: str) -> None:
    st = request(sock, {"cmd": "status"})
    if st["state"] == "fault":
        request(sock, {"cmd": "reset"})
    rep = request(sock, {"cmd": "arm"})
    if not rep.get("ok"):
        raise RuntimeError(f"cannot arm: {rep}")


def _press(sock: str, fox: FoxgloveConsole | None) -> float:
    """One E-stop from armed; its latency as the pressing client measured it (ms)."""
    _armed(sock)
    if fox is None:
        t0 = time.perf_counter()
        rep = request(sock, {"cmd": "estop"})
        ms = (time.perf_counter() - t0) * 1e3
    else:
        got = fox.call("ewb/estop")
        rep, ms = got.get("response", got), got["ms"]
    if rep.get("state") != "fault":
        raise RuntimeError(f"E-stop not latched: {rep}")
    return ms


def _cpu_s(pid: int | None) -> float:
    """The CPU time (user + system, s) a process has used so far, its threads included."""
    if pid is None:
        return 0.0
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _live_view_pid(serve_pid: int) -> int | None:
    """The live-view process among ewbd serve's children (``-m ewbd.live``)."""
    for child in _children(serve_pid):
        try:
            if b"ewbd.live" in Path(f"/proc/{child}/cmdline").read_bytes():
                return child
        except OSError:
            pass
    return None


def _lateness(tmp: Path, lo_ns: int, hi_ns: int, period_us: float) -> dict:
    t, late = [], []
    for log in sorted((tmp / "logs").glob("ewbd-*.mcap")):
        loop = read_log(log)["/ewb/loop"]
        t.append(loop.log_time)
        late.append(loop["lateness_us"])
    t, late = np.concatenate(t), np.concatenate(late).astype(float)
    inside = (t >= lo_ns) & (t < hi_ns)
    x = late[inside]
    expected = (hi_ns - lo_ns) / 1e3 / period_us
    return {"p50_us": float(np.percentile(x, 50)), "p99_us": float(np.percentile(x, 99)), "max_us": float(x.max()),
            "missed_periods": int(round(expected - inside.sum()))}


def run_mode(mode: str, a, tmp: Path, node: str) -> dict:
    tmp.mkdir(parents=True)
    proc, sock = _serve(_config(tmp, mode, a.rate, a.priority), tmp)
    clients: list[FoxgloveConsole] = []
    flood_result: dict = {}
    try:
        url = request(sock, {"cmd": "status"})["live_view"]
        presser = None if mode == "off" else FoxgloveConsole(node, url)
        clients += [presser] if presser else []
        _armed(sock)
        assert request(sock, {"cmd": "setpoint", "value": 1000.0})["ok"]
        flood = None
        if mode in FLOODS:
            flooder = FoxgloveConsole(node, url, nice=[])  # at the default priority, as any process on the PC
            clients.append(flooder)
            service, body = FLOODS[mode]
            length_s = a.seconds + 1.0 + a.presses * 0.6 + 3.0
            flood = threading.Thread(target=lambda: flood_result.update(flooder.do(
                "flood", timeout_s=length_s + 120, service=service, request=body, seconds=length_s, in_flight=32)))
            flood.start()
        time.sleep(1.0)  # the flood under way
        pids = {"daemon": proc.pid, "live_view": _live_view_pid(proc.pid),
                "flooder": clients[-1].proc.pid if mode in FLOODS else None}
        cpu0 = {k: _cpu_s(v) for k, v in pids.items()}
        lo = time.time_ns()
        time.sleep(a.seconds)
        hi = time.time_ns()
        cpu = {k: (_cpu_s(v) - cpu0[k]) / a.seconds * 100 for k, v in pids.items()}
        presses = []
        for _ in range(a.presses):
            presses.append(_press(sock, presser))
            time.sleep(0.3)
        if flood is not None:
            flood.join(a.seconds + a.presses + 180)
    finally:
        for c in clients:
            c.close()
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    late = _lateness(tmp, lo, hi, 1e6 / a.rate)
    return {"mode": mode, **late, "estop_p50_ms": statistics.median(presses), "estop_max_ms": max(presses),
            "cpu_daemon_pct": cpu["daemon"], "cpu_live_view_pct": cpu["live_view"],
            "cpu_flooder_pct": cpu["flooder"] if mode in FLOODS else None,
            "flood_calls_per_s": flood_result.get("calls_per_s"), "flood_answers": flood_result.get("responses"),
            "flood_refusals": flood_result.get("failures")}


ROWS = (("lateness p50 us", "p50_us", "{:14.1f}"), ("lateness p99 us", "p99_us", "{:14.1f}"),
        ("lateness max us", "max_us", "{:14.0f}"), ("missed periods", "missed_periods", "{:14.0f}"),
        ("E-stop p50 ms", "estop_p50_ms", "{:14.1f}"), ("E-stop max ms", "estop_max_ms", "{:14.1f}"),
        ("flood calls/s", "flood_calls_per_s", "{:14.0f}"), ("CPU daemon %", "cpu_daemon_pct", "{:14.0f}"),
        ("CPU live view %", "cpu_live_view_pct", "{:14.0f}"), ("CPU flooder %", "cpu_flooder_pct", "{:14.0f}"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=8.0, help="the lateness window of each run")
    ap.add_argument("--presses", type=int, default=10, help="E-stops per run")
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--priority", type=int, default=80)
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args()
    node = shutil.which("node")
    if node is None or not (ROOT / "tests" / "js" / "node_modules" / "ws").is_dir():
        print("bench_live_control: needs node and tests/js/node_modules (npm ci --prefix tests/js)", file=sys.stderr)
        return 2
    load0 = os.getloadavg()
    runs: dict[str, list[dict]] = {m: [] for m in MODES}
    with tempfile.TemporaryDirectory(prefix="bench-live-control-") as td:
        for r in range(a.rounds):
            order = MODES[r % len(MODES):] + MODES[:r % len(MODES)]
            print(f"[bench_live_control] round {r + 1}/{a.rounds}: {', '.join(order)}", file=sys.stderr, flush=True)
            for m in order:
                runs[m].append(run_mode(m, a, Path(td) / f"r{r}-{m}", node))
    load1 = os.getloadavg()

    def med(xs):
        xs = [x for x in xs if x is not None]
        return statistics.median(xs) if xs else None
    table = {m: {key: med([x[key] for x in runs[m]]) for _, key, _ in ROWS} for m in MODES}
    print(f"ewbd serve at {a.rate:g} Hz, SCHED_FIFO {a.priority}, armed at 1000 N; {a.rounds} round(s) x "
          f"{a.seconds:g} s window, {a.presses} E-stops per run; medians over the rounds")
    print(f"load average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, after {load1[0]:.2f} {load1[1]:.2f} "
          f"{load1[2]:.2f} ({os.cpu_count()} CPUs)")
    print(f"{'':<18}" + "".join(f"{m:>14}" for m in MODES))
    for label, key, fmt in ROWS:
        print(f"{label:<18}" + "".join(fmt.format(table[m][key]) if table[m][key] is not None else f"{'-':>14}"
                                       for m in MODES))
    if a.json:
        Path(a.json).write_text(json.dumps({"runs": runs, "medians": table, "load": [load0, load1]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
