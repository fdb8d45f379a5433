"""Loop lateness of a 1 kHz thread while the control socket is under load.

    python bench/bench_control_socket.py [--seconds 5] [--clients 50] [--fifo 80] [--switch-interval-us 5000]

A loop thread sleeps to absolute 1 ms deadlines and measures its lateness (wake-up time
minus deadline), first without load, then while N client processes hammer a
ControlServer (request, wait for the reply, repeat; half `status`, half `setpoint` through
validate_request and a bounded queue the loop drains) and one hostile client connects,
floods requests and never reads. Clients are separate processes, like ewbctl: only the
server thread competes with the loop for the GIL. Prints p50/p99/max lateness of both
phases (median over --repeat runs), requests served, and the command line.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ewbd.service.ewbctl import ControlClient  # noqa: E402
from ewbd.service.control import ControlServer  # noqa: E402
from ewbd.service.protocol import Limits, RequestError, validate_request  # noqa: E402

PERIOD = 0.001


class Loop(threading.Thread):
    def __init__(self, fifo: int | None):
        super().__init__(name="loop", daemon=True)
        self.fifo = fifo
        self.q: queue.Queue = queue.Queue(maxsize=64)
        self.setpoint = 0.0
        self.ticks = 0
        self.lat: list[float] = []
        self.record = False
        self.done = threading.Event()
        self.fifo_error: str | None = None

    def run(self) -> None:
        if self.fifo:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.fifo))
            except OSError as exc:
                self.fifo_error = exc.strerror
        t0 = time.monotonic()
        k = 0
        while not self.done.is_set():
            k += 1
            deadline = t0 + k * PERIOD
            d = deadline - time.monotonic()
            if d > 0:
                time.sleep(d)
            late = time.monotonic() - deadline
            if self.record:
                self.lat.append(late)
            while True:
                try:
                    self.setpoint = self.q.get_nowait().value
                except queue.Empty:
                    break
            self.ticks = k
            if late > PERIOD:  # overrun: skip the missed periods, as the real loop does
                k += int(late / PERIOD)


def make_handler(loop: Loop):
    limits = Limits()

    def handler(req: dict) -> dict:
        try:
            cmd = validate_request(req, limits)
        except RequestError as exc:
            return {"ok": False, "error": str(exc)}
        if cmd.name == "status":
            return {"ok": True, "state": "disarmed", "setpoint_n": loop.setpoint, "ticks": loop.ticks}
        try:
            loop.q.put_nowait(cmd)
        except queue.Full:
            return {"ok": False, "error": "busy"}
        return {"ok": True}
    return handler


def client(path: str, go, stop, out) -> None:
    n = 0
    with ControlClient(path, timeout_s=30) as c:
        go.wait()
        while not stop.is_set():
            c.call({"cmd": "status"} if n % 2 else {"cmd": "setpoint", "value": float(n % 5000)})
            n += 1
    out.put(n)


def hostile(path: str, go, stop, out) -> None:
    s = socket.socket(socket.AF_UNIX)
    s.connect(path)
    go.wait()
    burst, drops = b'{"cmd":"status"}\n' * 256, 0
    while not stop.is_set():
        try:
            s.sendall(burst)
        except OSError:  # dropped by the server: come back
            drops += 1
            s.close()
            s = socket.socket(socket.AF_UNIX)
            try:
                s.connect(path)
            except OSError:
                time.sleep(0.01)
    out.put(drops)


def pct(v: list[float], q: float) -> float:
    v = sorted(v)
    return v[min(len(v) - 1, int(q * (len(v) - 1)))] * 1e6


def phase(loop: Loop, seconds: float) -> dict:
    loop.lat.clear()
    loop.record = True
    time.sleep(seconds)
    loop.record = False
    lat = list(loop.lat)
    return {"p50": pct(lat, 0.5), "p99": pct(lat, 0.99), "max": max(lat) * 1e6, "n": len(lat),
            "over_1ms": sum(x > PERIOD for x in lat)}


def one_run(args) -> tuple[dict, dict, int, int]:
    loop = Loop(args.fifo)
    loop.start()
    d = tempfile.mkdtemp()
    path = os.path.join(d, "control.sock")
    srv = ControlServer(path, make_handler(loop), max_reply_backlog_bytes=args.backlog)
    srv.start()
    ctx = mp.get_context("fork")
    go, stop, out = ctx.Event(), ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=client, args=(path, go, stop, out)) for _ in range(args.clients)]
    if args.hostile:
        procs.append(ctx.Process(target=hostile, args=(path, go, stop, out)))
    for p in procs:  # fork before measuring: fork() holds the GIL for a while
        p.start()
    time.sleep(0.5)
    idle = phase(loop, args.seconds)
    go.set()
    time.sleep(0.2)
    loaded = phase(loop, args.seconds)
    stop.set()
    counts = [out.get(timeout=30) for _ in procs]
    for p in procs:
        p.join(5)
    srv.stop()
    loop.done.set()
    loop.join()
    os.rmdir(d)
    if loop.fifo_error:
        print(f"  (SCHED_FIFO not applied: {loop.fifo_error})")
    served = sum(counts[: args.clients])
    return idle, loaded, served, srv.stats.dropped_backlog


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--no-hostile", dest="hostile", action="store_false")
    ap.add_argument("--fifo", type=int, default=None, metavar="PRIO", help="SCHED_FIFO for the loop thread")
    ap.add_argument("--switch-interval-us", type=float, default=None, help="sys.setswitchinterval (default 5000)")
    ap.add_argument("--backlog", type=int, default=1 << 20)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    if args.switch_interval_us:
        sys.setswitchinterval(args.switch_interval_us * 1e-6)
    print("command:", " ".join([os.path.basename(sys.executable), *sys.argv]))
    print(f"  {os.cpu_count()} CPUs, switch interval {sys.getswitchinterval() * 1e6:.0f} us, "
          f"loop SCHED_FIFO {args.fifo}, {args.clients} clients + {'1 hostile' if args.hostile else 'no hostile'}")
    runs = []
    for i in range(args.repeat):
        idle, loaded, served, dropped = one_run(args)
        runs.append((idle, loaded, served, dropped))
        print(f"  run {i + 1}: idle p50 {idle['p50']:.0f} p99 {idle['p99']:.0f} max {idle['max']:.0f} us | "
              f"loaded p50 {loaded['p50']:.0f} p99 {loaded['p99']:.0f} max {loaded['max']:.0f} us, "
              f"{loaded['over_1ms']} ticks > 1 ms of {loaded['n']}; {served / args.seconds:.0f} req/s served, "
              f"hostile dropped {dropped}x")
    med = lambda key, ph: statistics.median(r[ph][key] for r in runs)  # noqa: E731
    print(f"median lateness without load: p50 {med('p50', 0):.0f} us, p99 {med('p99', 0):.0f} us, "
          f"max {med('max', 0):.0f} us")
    print(f"median lateness with load:    p50 {med('p50', 1):.0f} us, p99 {med('p99', 1):.0f} us, "
          f"max {med('max', 1):.0f} us  (target: within one period, 1000 us)")


if __name__ == "__main__":
    main()
