"""Loop lateness of the real `ewbd serve` with and without control-socket load, side by side.

Starts `ewbd serve` on the model backend (1 kHz, logging), measures PHASE seconds idle,
then PHASE seconds while 50 clients send status requests as fast as they get replies and
one hostile client floods requests without ever reading; a log rotation separates the
phases, and each phase's lateness comes from its own MCAP (/ewb/loop.lateness_us).
Target: lateness within one period (1000 us).

    .venv/bin/python bench/bench_serve_load.py [--seconds 10] [--fifo 80]
"""
from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ewbd.service.ewbctl import ControlClient, request
from ewbd.mcaplog.reader import read_log


def _wait_file_change(sock, old, timeout=20):
    t = time.monotonic() + timeout
    while request(sock, {"cmd": "status"})["log_file"] == old and time.monotonic() < t:
        time.sleep(0.1)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--fifo", type=int, default=None, help="SCHED_FIFO priority of the loop thread")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="ewbd-bench-"))
    cfg = tmp / "ewbd.yaml"
    rt = f"loop:\n  realtime:\n    sched_fifo_priority: {args.fifo}\n" if args.fifo else ""
    cfg.write_text(f"logging:\n  directory: {tmp / 'logs'}\nservice:\n  socket: {tmp / 'ctl.sock'}\n" + rt)
    sock = str(tmp / "ctl.sock")
    proc = subprocess.Popen([sys.executable, "-m", "ewbd", "serve", "--config", str(cfg)],
                            stderr=subprocess.DEVNULL)
    try:
        t = time.monotonic() + 30
        while not os.path.exists(sock) and time.monotonic() < t:
            time.sleep(0.05)
        request(sock, {"cmd": "setpoint", "value": 3000.0})
        request(sock, {"cmd": "arm"})
        time.sleep(1.0)
        first = request(sock, {"cmd": "status"})["log_file"]
        request(sock, {"cmd": "log_rotate"})
        _wait_file_change(sock, first)
        idle = request(sock, {"cmd": "status"})["log_file"]
        time.sleep(args.seconds)
        # load: 50 clients + one that never reads
        stop = threading.Event()
        served = [0] * 50

        def client(i):
            with ControlClient(sock, timeout_s=30) as c:
                while not stop.is_set():
                    if c.call({"cmd": "status"})["ok"]:
                        served[i] += 1
        hostile = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        hostile.connect(sock)
        hostile.setblocking(False)

        def flood():
            line = b'{"cmd": "status"}\n' * 100
            while not stop.is_set():
                try:
                    hostile.send(line)
                except OSError:
                    time.sleep(0.005)
        request(sock, {"cmd": "log_rotate"})
        _wait_file_change(sock, idle)
        loaded = request(sock, {"cmd": "status"})["log_file"]
        threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(50)]
        threads.append(threading.Thread(target=flood, daemon=True))
        for th in threads:
            th.start()
        time.sleep(args.seconds)
        stop.set()
        request(sock, {"cmd": "log_rotate"})
        _wait_file_change(sock, loaded)
        hostile.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    print(f"ewbd serve, model backend, 1 kHz, {args.seconds:g} s per phase"
          + (f", SCHED_FIFO {args.fifo}" if args.fifo else ", SCHED_OTHER"))
    print(f"{'phase':<26}{'ticks':>7}{'p50 us':>9}{'p99 us':>9}{'max us':>10}{'>1 period':>11}")
    for name, path in (("idle", idle), ("50 clients + 1 hostile", loaded)):
        lat = read_log(path)["/ewb/loop"]["lateness_us"]
        print(f"{name:<26}{len(lat):>7}{np.percentile(lat, 50):>9.1f}{np.percentile(lat, 99):>9.1f}"
              f"{lat.max():>10.1f}{np.mean(lat > 1000) * 100:>10.2f}%")
    print(f"requests served under load: {sum(served)} ({sum(served) / args.seconds:.0f}/s)")


if __name__ == "__main__":
    main()
