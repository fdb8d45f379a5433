"""The measurements behind the timing checks, each one run at a time: a bare timer loop in a thread
with the loop thread's own settings, cyclictest where it is installed, and the real loop (``ewbd
run`` as a subprocess, its summary JSON). Nothing here judges; ewbd/check/timing.py does.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from ewbd.config import RealtimeParams
from ewbd.errors import NeverArmed
from ewbd.loop.clock import Deadlines, MonotonicClock
from ewbd.loop.realtime import apply_process_settings, apply_thread_settings

POLICY_NAMES = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}


@dataclass(frozen=True)
class Wakeups:
    """Wake-up lateness (wake-up minus deadline) of one timer loop, in us."""

    source: str            # what measured it
    policy: str            # the policy it ran at
    samples: int
    p50_us: float
    p99_us: float
    max_us: float
    late_share: float      # share of wake-ups later than one period (a tick that would overrun on waking alone)
    warnings: tuple[str, ...] = ()


def wakeups_of(lateness_us: np.ndarray, period_us: float, source: str, policy: str,
               warnings: tuple[str, ...] = ()) -> Wakeups:
    n = len(lateness_us)
    if n == 0:
        return Wakeups(source, policy, 0, float("nan"), float("nan"), float("nan"), float("nan"), warnings)
    return Wakeups(source, policy, n, float(np.percentile(lateness_us, 50)), float(np.percentile(lateness_us, 99)),
                   float(np.max(lateness_us)), float(np.mean(lateness_us > period_us)), warnings)


class WakeupProbe(Protocol):
    def measure(self, seconds: float) -> Wakeups: ...


class TimerLoop:
    """A bare timer loop: sleep to each absolute deadline (the loop's own clock without its spin,
    as cyclictest sleeps), in a thread given the loop thread's settings (ewbd.loop.realtime), with
    the process settings the daemon applies (restored after, where they can be)."""

    def __init__(self, rt: RealtimeParams, rate_hz: float):
        self.rt, self.period_s = rt, 1.0 / rate_hz

    def measure(self, seconds: float) -> Wakeups:
        switch = sys.getswitchinterval()
        warnings = apply_process_settings(self.rt)
        out: dict = {}
        thread = threading.Thread(target=self._body, args=(seconds, out), name="ewbd-check-timer")
        try:
            thread.start()
            thread.join()
        finally:
            sys.setswitchinterval(switch)
        return wakeups_of(out["lateness_us"], self.period_s * 1e6, "bare timer loop (ewbd.loop.clock, no spin)",
                          out["policy"], tuple(warnings + out["warnings"]))

    def _body(self, seconds: float, out: dict) -> None:
        out["warnings"] = apply_thread_settings(self.rt)
        out["policy"] = POLICY_NAMES.get(os.sched_getscheduler(0), str(os.sched_getscheduler(0)))
        clock = MonotonicClock(spin_margin_s=0.0)
        dl = Deadlines(clock.now() + self.period_s, self.period_s)
        n = max(1, int(round(seconds / self.period_s)))
        late = np.empty(n)
        for i in range(n):
            deadline = dl.deadline_s
            clock.sleep_until(deadline)
            now = clock.now()
            late[i] = (now - deadline) * 1e6
            dl.advance(now)  # a late wake-up skips the missed periods, as the loop does
        out["lateness_us"] = late


class CyclictestMissing(Exception):
    """cyclictest is not installed."""


class Cyclictest:
    """cyclictest (rt-tests) at the loop's period and policy: one thread, its 1 us histogram, its
    threads' timer slack set to 1 ns as the loop sets its own (bench/bench_loop.py does the same)."""

    HIST_US = 5000

    def __init__(self, exe: str | None):
        self.exe = exe  # None: not installed

    @classmethod
    def installed(cls) -> "Cyclictest":
        return cls(shutil.which("cyclictest"))

    def measure(self, seconds: float, period_us: int, policy: str, priority: int | None,
                cpu: int | None, default_system: bool) -> Wakeups:
        if self.exe is None:
            raise CyclictestMissing("cyclictest not installed")
        with tempfile.TemporaryDirectory(prefix="ewbd-check-") as td:
            jf = Path(td) / "cyclictest.json"
            cmd = [self.exe, f"--policy={'fifo' if policy == 'SCHED_FIFO' else 'other'}", "-t", "1",
                   "-i", str(period_us), "-l", str(max(1, int(round(seconds * 1e6 / period_us)))), "-m", "-q",
                   "-h", str(self.HIST_US), "--histfile=/dev/null", f"--json={jf}"]
            if policy == "SCHED_FIFO" and priority is not None:
                cmd[2:2] = ["-p", str(priority)]
            if cpu is not None:
                cmd += ["-a", str(cpu)]
            if default_system:
                cmd.append("--default-system")  # the loop leaves /dev/cpu_dma_latency alone: so does this
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            one_ns_timer_slack(proc)
            out, _ = proc.communicate(timeout=60 + 4 * seconds)
            if proc.returncode != 0 or not jf.exists():
                last = (out.strip().splitlines() or ["no output"])[-1]
                raise RuntimeError(f"cyclictest exit {proc.returncode}: {last}")
            th = json.loads(jf.read_text())["thread"]["0"]
        hist = {int(k): int(v) for k, v in th["histogram"].items()}
        total = int(th["cycles"])
        over = total - sum(hist.values())  # beyond the histogram: later than HIST_US
        late = sum(v for k, v in hist.items() if k > period_us) + over
        return Wakeups(f"cyclictest {' '.join(cmd[1:3])}", policy, total, hist_percentile(hist, total, 50),
                       hist_percentile(hist, total, 99), float(th["max"]), late / total if total else float("nan"))


def hist_percentile(hist: dict[int, int], total: int, q: float) -> float:
    """Nearest-rank percentile of a 1 us histogram (overflows count above its end)."""
    need, c = q / 100.0 * total, 0
    for us in sorted(hist):
        c += hist[us]
        if c >= need:
            return float(us)
    return float("inf")


def one_ns_timer_slack(proc: subprocess.Popen, wait_s: float = 2.0) -> None:
    """Every thread of ``proc`` (its measuring thread once started) to 1 ns timer slack."""
    t_end = time.monotonic() + wait_s
    while time.monotonic() < t_end and proc.poll() is None:
        try:
            tids = os.listdir(f"/proc/{proc.pid}/task")
        except OSError:
            return
        if len(tids) >= 2:
            for tid in tids:
                try:
                    Path(f"/proc/{tid}/timerslack_ns").write_text("1")
                except OSError:
                    pass
            return
        time.sleep(0.001)


class LoopRunFailed(Exception):
    """`ewbd run` gave no summary; ``str()`` is its one error line."""


class LoopProbe(Protocol):
    def run(self, backend: str, seconds: float, extra_sets: tuple[str, ...] = ()) -> dict: ...


class EwbdRun:
    """The real loop: ``ewbd run --json`` as a subprocess with the checked config, logging into a
    temporary directory (removed after); returns its summary (with ``log_bytes`` and the run's
    ``stderr`` lines added)."""

    def __init__(self, config_file: str | None, overrides: tuple[str, ...], channel: str | None,
                 profile: str, heartbeat_wait_s: float, python: str = sys.executable):
        self.config_file, self.overrides, self.channel = config_file, overrides, channel
        self.profile, self.heartbeat_wait_s, self.python = profile, heartbeat_wait_s, python

    def argv(self, backend: str, seconds: float, log: Path, extra_sets: tuple[str, ...]) -> list[str]:
        argv = [self.python, "-m", "ewbd", "run", "--backend", backend, "--profile", self.profile,
                "--duration", repr(seconds), "--log", str(log), "--json"]
        if self.channel is not None and backend != "sim":
            argv += ["--channel", self.channel]
        if self.config_file is not None:
            argv += ["--config", self.config_file]
        for kv in (*self.overrides, *extra_sets):
            argv += ["--set", kv]
        return argv

    def run(self, backend: str, seconds: float, extra_sets: tuple[str, ...] = ()) -> dict:
        with tempfile.TemporaryDirectory(prefix="ewbd-check-") as td:
            argv = self.argv(backend, seconds, Path(td) / "probe.mcap", extra_sets)
            # a run may wait for the heartbeat, then twice its length (arming comes first); the
            # rest is for a slow machine's start-up
            timeout = 120 + 4 * seconds + self.heartbeat_wait_s
            p = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, stdin=subprocess.DEVNULL)
        if p.returncode not in (0, 1, NeverArmed.exit_code) or not p.stdout.strip():  # a summary, whatever the end
            errors = [ln for ln in p.stderr.splitlines() if ln.startswith("ewbd: error:")]
            why = errors[-1][len("ewbd: error: "):] if errors else (p.stderr.strip().splitlines() or ["no output"])[-1]
            raise LoopRunFailed(f"`ewbd run --backend {backend}` exit {p.returncode}: {why}")
        summary = json.loads(p.stdout)
        summary["stderr"] = p.stderr.splitlines()
        return summary
