"""Test entry point: ``ewbd serve`` whose control loop can be made to stall, for the systemd
harness's watchdog test (tests/test_systemd_watchdog.py, started through the drop-in
tests/harness/systemd/stall-entry.conf).

It runs the production CLI unchanged; only the loop's read step (``ControlCycle.read``, the first
thing every tick does) is wrapped, here, so that a tick blocks for good:

* on SIGUSR1 (``systemctl kill -s SIGUSR1 --kill-whom=main ewbd``): the next tick stalls;
* when the file STALL_EVERY_START exists as the process starts: every instance stalls after
  STALL_AFTER_TICKS ticks by itself (for the start-limit test: each restart stalls again).

The stalled tick keeps the process and its other threads alive (the control server, the
watchdog monitor): only the tick count stops, so the WATCHDOG=1 pings stop, which is the case
the watchdog exists for. SIGSTOP of the whole process would freeze the monitor thread as well.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time

from ewbd.cli import main
from ewbd.loop.cycle import ControlCycle

STALL_EVERY_START = "/run/ewbd-test/stall-every-start"
STALL_AFTER_TICKS = 100  # 1 s at the guest's 100 Hz: well after READY (sent at the first status period)

stall_now = threading.Event()
stall_after = STALL_AFTER_TICKS if os.path.exists(STALL_EVERY_START) else None
production_read = ControlCycle.read
reads = 0


def stalling_read(self, now_s):
    global reads
    reads += 1
    if stall_after is not None and reads > stall_after:
        stall_now.set()
    if stall_now.is_set():
        print(f"entry_serve_stall: tick {reads} stalls (pid {os.getpid()} stays alive)", file=sys.stderr, flush=True)
        while True:
            time.sleep(3600)
    return production_read(self, now_s)


ControlCycle.read = stalling_read
signal.signal(signal.SIGUSR1, lambda _sig, _frame: stall_now.set())
if stall_after is not None:
    print(f"entry_serve_stall: {STALL_EVERY_START} exists: stalling after {stall_after} ticks", file=sys.stderr, flush=True)
raise SystemExit(main(["serve", *sys.argv[1:]]))
