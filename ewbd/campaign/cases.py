"""A case run and its result: the runner seam, the stop request, and the result entry.

The rule: a runner (run_mode.py, socket_mode.py) only runs a case and hands back how it ended,
its run figures and its MCAP; what the case measured is read from that MCAP by `ewbd report`'s
own functions (ewbd/tools/report.py: the step metrics, events and faults), so every mode is
judged by the same code. The result entry holds everything the reports need (plan keys, config,
measurements, events, a decimated trace): `ewbd campaign --report DIR` reads nothing else.
"""
from __future__ import annotations

import math
import signal
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ewbd.campaign.judge import ABORTED, ERROR, TIMEOUT, judge_run, judge_steps, outcome_of
from ewbd.campaign.expand import CaseRun, profile_steps

#: at most this many points of each case's trace go into the record (min/max per bucket: peaks kept)
TRACE_POINTS = 2400
#: events listed per case in the record (overrun warnings are counted, not listed)
EVENTS_MAX = 200


class Interrupt:
    """A stop asked for by SIGINT or SIGTERM: the runner brings its case to the safe state and
    ends it ABORTED; the campaign then writes its reports."""

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self.event = threading.Event()

    def request(self, signum: int) -> None:
        self.signal_name = signal.Signals(signum).name
        self.event.set()

    @property
    def requested(self) -> bool:
        return self.event.is_set()


class Progress(ABC):
    """What a runner tells about the case it runs (the progress bar or plain lines)."""

    @abstractmethod
    def step(self, text: str) -> None: ...


@dataclass
class CaseOutput:
    """How a case's run ended, as its runner saw it."""

    ended: str                  # "end" (ran to its end), "fault", "failed", "timeout", "aborted"
    reason: str | None          # the fault's cause, the error line, the signal
    mcap: Path | None           # the case's log (inside its directory), if there is one
    figures: dict = field(default_factory=dict)   # faults, overruns, lateness_us_p99, dropped_ticks
    command: list[str] = field(default_factory=list)
    details: dict = field(default_factory=dict)   # the run's summary or the service's status


class CaseRunner(ABC):
    """Runs one case into its directory; never raises for what the case did (that is its output)."""

    #: what the record says about the mode ("sim --fast", "vcan on vcan0", "socket /run/ewbd/control.sock")
    mode: str

    def prepare(self, cases: list[CaseRun]) -> None:
        """Checks made before anything runs (ConfigError: one line, exit 2); default: none."""

    @abstractmethod
    def run(self, case: CaseRun, case_dir: Path, interrupt: Interrupt, progress: Progress) -> CaseOutput: ...

    def close(self) -> None:
        """After the last case (the safe state is each case's own end)."""


def wait_step(case: CaseRun, started_s: float, progress: Progress) -> None:
    """The progress line's current step of a real-time case, from its profile's jump times."""
    jumps = profile_steps(case.profile)
    t = time.monotonic() - started_s
    n = sum(1 for j in jumps if j <= t)
    progress.step(f"step {n}/{len(jumps)}" if jumps else f"{t:.0f} s")


def decimate(t: np.ndarray, *ys: np.ndarray, points: int = TRACE_POINTS) -> np.ndarray:
    """Indices that keep each bucket's first, min and max of every ``ys`` and every jump of the first."""
    n = len(t)
    if n <= points:
        return np.arange(n)
    k = max(1, n // (points // 4))
    keep = [np.arange(0, n, k), [n - 1]]
    for y in ys:
        m = (n // k) * k
        blocks = y[:m].reshape(-1, k)
        base = np.arange(0, m, k)
        keep += [base + np.argmin(blocks, axis=1), base + np.argmax(blocks, axis=1)]
    jumps = np.flatnonzero(np.diff(ys[0]) != 0)
    keep += [jumps, jumps + 1]
    return np.unique(np.concatenate([np.asarray(a, dtype=np.int64) for a in keep]))


def _finite(x):
    return None if isinstance(x, float) and not math.isfinite(x) else x


def read_case_log(mcap: Path, rel: str) -> dict:
    """What the reports need of a case's MCAP, by `ewbd report`'s own functions."""
    from ewbd.tools.report import load, report, signals
    log = load(mcap)
    rep = report(log, rel)
    s = signals(log)
    idx = decimate(s["t_s"], np.asarray(s["setpoint_n"], float), np.asarray(s["force_n"], float))
    overruns = [e for e in rep["events"] if e["name"] == "overrun"]
    listed = [e for e in rep["events"] if e["name"] != "overrun"]
    versions = log.metadata.get("versions", {})
    return {"steps": rep["steps"], "faults": rep["faults"], "events": listed[:EVENTS_MAX],
            "events_total": len(rep["events"]), "overrun_events": len(overruns), "truncated": rep["truncated"],
            "versions": dict(versions) if isinstance(versions, dict) else {},
            "trace": {"t_s": [round(float(x), 4) for x in s["t_s"][idx]],
                      "setpoint_n": [round(float(x), 2) for x in np.asarray(s["setpoint_n"])[idx]],
                      "force_n": [round(float(x), 2) for x in np.asarray(s["force_n"])[idx]]}}


def _judged_steps(steps: list[dict]) -> tuple[list[dict], list[dict]]:
    """(the steps the loop controlled, those taken while not armed before it ever armed). A step
    after the last armed one, taken disarmed, is the case's own end (the disarm through the
    service), not a step of the profile: left out."""
    armed = [i for i, s in enumerate(steps) if s.get("loop_state") == "armed"]
    if not armed:
        return [], steps
    return [s for s in steps[:armed[-1] + 1] if s.get("loop_state") == "armed"], \
        [s for s in steps[:armed[-1]] if s.get("loop_state") != "armed"]


def result_entry(case: CaseRun, out: CaseOutput, campaign_dir: Path) -> dict:
    """The record's entry for a case that ran: measurements judged, outcome, and why."""
    entry = {"ended": out.ended, "reason": out.reason, "command": out.command, "mcap": None,
             "figures": {k: _finite(v) for k, v in out.figures.items()}, "details": out.details}
    log: dict = {"steps": [], "faults": [], "events": [], "trace": None}
    if out.mcap is not None and out.mcap.exists():
        rel = str(out.mcap.relative_to(campaign_dir))
        entry["mcap"] = rel
        try:
            log = read_case_log(out.mcap, rel)
        except Exception as exc:  # noqa: BLE001  an unreadable log is the case's error, not the campaign's
            entry["log_error"] = str(exc)
    entry.update(log)
    steps, not_armed = _judged_steps(log["steps"])
    measurements = judge_steps(steps, case.limits) + judge_run(entry["figures"], case.limits)
    entry["measurements"] = measurements
    outcome, reason = outcome_of(measurements), out.reason
    if out.ended == "timeout":
        outcome = TIMEOUT
    elif out.ended == "aborted":
        outcome = ABORTED
    elif out.ended in ("fault", "failed"):
        outcome = ERROR
    elif "log_error" in entry or out.mcap is None:
        outcome, reason = ERROR, f"no readable log: {entry.get('log_error', 'none written')}"
    elif not_armed:
        outcome, reason = ERROR, f"step at {not_armed[0]['t_step_s']:.3f} s taken while {not_armed[0]['loop_state']}"
    entry["outcome"], entry["reason"] = outcome, reason
    entry["failures"] = [m["message"] for m in measurements if m["outcome"] not in (None, "PASS", "MARGINAL")]
    entry["marginals"] = [m["message"] for m in measurements if m["outcome"] == "MARGINAL"]
    return entry
