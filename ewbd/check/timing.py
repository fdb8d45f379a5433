"""Timing checks: can this machine hold loop.rate_hz? Judged only relative to the period and to what
was measured here, in order: the wake-up latency of a bare timer loop at the loop's policy (and
cyclictest's, where installed), the real loop's tick cost on the backend, then the margin.
"""
from __future__ import annotations

import math

from ewbd.check.base import Check, Figures, Result, Status
from ewbd.check.probes import Cyclictest, CyclictestMissing, LoopProbe, LoopRunFailed, WakeupProbe, Wakeups
from ewbd.config import RealtimeParams

#: below this share of the period left after the tick and the wake-up, a busier machine overruns
MIN_HEADROOM = 0.2
#: the share of overrun ticks the arming gate allows over its window by default; a check judges
#: with the config's own, loop.arm_gate.max_overrun_share (ewbd/loop/arm_gate.py)
MAX_OVERRUN_SHARE = 0.01
#: backends whose loop may arm during the check: they drive no hardware (the model; the firmware-sim on vcan)
SIMULATED_BACKENDS = ("sim", "vcan")


def remedies(rt: RealtimeParams) -> list[str]:
    """What makes the loop's wake-ups and ticks punctual, less what the config already sets."""
    out = []
    if rt.sched_fifo_priority is None:
        out.append("SCHED_FIFO: loop.realtime.sched_fifo_priority: 80")
    if rt.cpu_affinity is None:
        out.append("a CPU of its own: loop.realtime.cpu_affinity on an isolcpus CPU")
    if rt.cpu_dma_latency_us is None:
        out.append("no deep idle states: loop.realtime.cpu_dma_latency_us: 0")
    return out or ["every real-time setting is in: find what else runs on the loop's CPU (cyclictest's line is "
                   "the machine's own figure)"]


def _us(v: float) -> str:
    """A latency for a line: beyond cyclictest's histogram it has no finite figure."""
    return f"{v:.0f} us" if math.isfinite(v) else f"> {Cyclictest.HIST_US} us"


def _judge_wakeup(w: Wakeups, period_us: float) -> Status:
    if w.p99_us > period_us:
        return Status.FAIL
    return Status.WARN if w.p99_us > period_us / 2 else Status.OK


def _wakeup_figures(w: Wakeups) -> dict:
    return {"source": w.source, "policy": w.policy, "samples": w.samples, "p50_us": w.p50_us, "p99_us": w.p99_us,
            "max_us": w.max_us, "late_share": w.late_share}


class WakeupCheck(Check):
    """Wake-up latency of a bare timer loop at the policy and priority the loop thread gets."""

    name = "timing.wakeup"

    def __init__(self, probe: WakeupProbe, rt: RealtimeParams, rate_hz: float, seconds: float, figures: Figures):
        self.probe, self.rt, self.period_us, self.seconds, self.figures = probe, rt, 1e6 / rate_hz, seconds, figures
        self.policy: str | None = None  # what the thread really ran at (for cyclictest)

    def run(self) -> Result:
        w = self.probe.measure(self.seconds)
        self.policy = w.policy
        self.figures.wakeup_us_p99 = w.p99_us
        status = _judge_wakeup(w, self.period_us)
        return Result(status, f"p50 {w.p50_us:.0f} us, p99 {w.p99_us:.0f} us, max {w.max_us:.0f} us at {w.policy} "
                      f"({w.samples} wake-ups, {w.late_share:.1%} later than a period)",
                      f"p99 <= half the period ({self.period_us / 2:g} us)",
                      "" if status is Status.OK else "; ".join(remedies(self.rt)),
                      {**_wakeup_figures(w), "settings_not_applied": list(w.warnings)})


class CyclictestCheck(Check):
    """The kernel's own figure at the same period and policy (cyclictest, rt-tests), where installed."""

    name = "timing.cyclictest"

    def __init__(self, cyclictest: Cyclictest, wakeup: WakeupCheck, rt: RealtimeParams, rate_hz: float,
                 seconds: float):
        self.ct, self.wakeup, self.rt = cyclictest, wakeup, rt
        self.period_us, self.seconds = 1e6 / rate_hz, seconds

    def run(self) -> Result:
        policy = self.wakeup.policy or ("SCHED_FIFO" if self.rt.sched_fifo_priority else "SCHED_OTHER")
        cpu = self.rt.cpu_affinity[0] if self.rt.cpu_affinity else None
        try:
            w = self.ct.measure(self.seconds, int(round(self.period_us)), policy, self.rt.sched_fifo_priority, cpu,
                                default_system=self.rt.cpu_dma_latency_us is None)
        except CyclictestMissing:
            return Result(Status.OK, "cyclictest not installed: no kernel figure to compare with",
                          "-", figures={"installed": False})
        except (RuntimeError, OSError) as exc:
            return Result(Status.WARN, f"cyclictest did not run: {exc}", "-",
                          "run `cyclictest -m -p 80 -i 1000` by hand to see why", {"installed": True})
        status = _judge_wakeup(w, self.period_us)
        return Result(status, f"p50 {_us(w.p50_us)}, p99 {_us(w.p99_us)}, max {_us(w.max_us)} at {policy} "
                      f"({w.late_share:.1%} later than a period)",
                      f"p99 <= half the period ({self.period_us / 2:g} us)",
                      "" if status is Status.OK else "; ".join(remedies(self.rt)),
                      {"installed": True, **_wakeup_figures(w)})


def _armed_at_s(summary: dict) -> float | None:
    return next((e["t_s"] for e in summary["events"] if e["name"] == "state" and e["message"] == "armed"), None)


def overrun_share(summary: dict, rate_hz: float) -> float:
    """Overrun ticks per tick of the run from the time it armed (the start-up before arming is not
    the rate being held); from its start where it did not arm or its event list is cut short."""
    lp = summary["loop"]
    t0 = _armed_at_s(summary) or 0.0
    events_cut = len(summary["events"]) >= 200  # the summary keeps the newest 200 events only
    before = 0 if events_cut else sum(1 for e in summary["events"] if e["name"] == "overrun" and e["t_s"] < t0)
    ticks = lp["ticks"] - (0 if events_cut else int(t0 * rate_hz))
    return (lp["overruns"] - before) / ticks if ticks > 0 else float("nan")


class TickCostCheck(Check):
    """The loop's own tick on the backend: `ewbd run` for ``seconds`` (the real LoopRunner; its
    compute per tick and lateness from the summary). On a backend that drives hardware the loop
    runs disarmed (the check never moves the brake) and the armed update's cost (safety + PID) is
    taken from the same loop on the model backend."""

    name = "timing.tick"

    def __init__(self, probe: LoopProbe, backend: str, rt: RealtimeParams, rate_hz: float, seconds: float,
                 figures: Figures, needs: tuple[str, ...] = ()):
        self.probe, self.backend, self.rt, self.rate_hz = probe, backend, rt, rate_hz
        self.seconds, self.figures = seconds, figures
        self.needs = needs

    def _measure(self) -> tuple[dict, float, str]:
        """(the backend's summary, tick p99 in us, how it was measured)."""
        if self.backend in SIMULATED_BACKENDS:  # armed as `ewbd run` arms (whatever the service's config says)
            s = self.probe.run(self.backend, self.seconds, ("loop.auto_arm=true",))
            return s, s["loop"]["compute_us_p99"], "armed"
        s = self.probe.run(self.backend, self.seconds, ("loop.auto_arm=false",))
        model = self.probe.run("sim", self.seconds, ("loop.auto_arm=true",))
        upd = model["loop"]["update_us_p99"]
        return s, s["loop"]["compute_us_p99"] + upd, f"disarmed on the bus + the model's armed update p99 {upd:.0f} us"

    def run(self) -> Result:
        period_us = 1e6 / self.rate_hz
        try:
            s, tick_p99, how = self._measure()
        except LoopRunFailed as exc:
            return Result(Status.FAIL, f"the loop did not run: {exc}", f"compute p99 < the period ({period_us:g} us)",
                          "fix what the error names, then run ewbd check again")
        lp, lg = s["loop"], s.get("logger", {})
        share = overrun_share(s, self.rate_hz)
        armed_at = _armed_at_s(s)
        run_s = lg.get("ticks_logged", 0) / self.rate_hz
        self.figures.tick_us_p99, self.figures.overrun_share = tick_p99, share
        self.figures.log_bytes_per_s = lg["bytes_written"] / run_s if lg.get("bytes_written") and run_s > 0 else None
        figures = {"tick_us_p99": tick_p99, "measured": how, "armed_at_s": armed_at, "overrun_share": share,
                   "log_bytes_per_s": self.figures.log_bytes_per_s, "warnings": s.get("warnings", []),
                   **{k: lp[k] for k in ("ticks", "ticks_executed", "overruns", "compute_us_p50", "compute_us_p99",
                                         "read_us_p99", "update_us_p99", "write_us_p99", "lateness_us_p50",
                                         "lateness_us_p99", "final_state", "fault_cause")}}
        value = (f"compute p50 {lp['compute_us_p50']:.0f} us, p99 {tick_p99:.0f} us ({how}; read p99 "
                 f"{lp['read_us_p99']:.0f}, update {lp['update_us_p99']:.0f}, write {lp['write_us_p99']:.0f} us); "
                 f"lateness p99 {lp['lateness_us_p99']:.0f} us over {lp['ticks']} ticks")
        limit = f"compute p99 < the period ({period_us:g} us)"
        if lp["final_state"] == "fault":
            return Result(Status.FAIL, f"{value}; the loop faulted: {lp['fault_cause']}", limit,
                          "the fault names the cause: fix it (README: Safety)", figures)
        if tick_p99 >= period_us:
            return Result(Status.FAIL, value, limit, f"a lower loop.rate_hz (the tick takes {tick_p99:.0f} us); "
                          + "; ".join(remedies(self.rt)), figures)
        # final_state is the state before the exit's disarm: "disarmed" means the run never armed
        if self.backend in SIMULATED_BACKENDS and lp["final_state"] == "disarmed":
            return Result(Status.WARN, f"{value}; never armed in {self.seconds:g} s: the loop was not on time "
                          "long enough for the arming gate, so these are disarmed ticks", limit,
                          "; ".join(remedies(self.rt)), figures)
        return Result(Status.OK, value, limit, figures=figures)


class RateCheck(Check):
    """Whether loop.rate_hz can be held: the period against the tick's p99 plus the wake-up's p99,
    and the overrun share the loop itself had."""

    name = "timing.rate"

    def __init__(self, rt: RealtimeParams, rate_hz: float, rate_min_hz: float, figures: Figures,
                 max_overrun_share: float = MAX_OVERRUN_SHARE):
        self.rt, self.rate_hz, self.rate_min_hz, self.figures = rt, rate_hz, rate_min_hz, figures
        self.max_overrun_share = max_overrun_share  # loop.arm_gate.max_overrun_share

    def run(self) -> Result:
        f = self.figures
        period_us = 1e6 / self.rate_hz
        if f.tick_us_p99 is None or f.wakeup_us_p99 is None:  # a tick that failed its own limit still counts here
            return Result(Status.FAIL, "not measured", "needs the figures of timing.wakeup and timing.tick",
                          "fix what those lines name first")
        busy_us = f.tick_us_p99 + f.wakeup_us_p99
        margin_us = period_us - busy_us
        share = f.overrun_share
        holds_hz = 1e6 * (1 - MIN_HEADROOM) / busy_us if busy_us > 0 else float("inf")
        figures = {"period_us": period_us, "tick_us_p99": f.tick_us_p99, "wakeup_us_p99": f.wakeup_us_p99,
                   "margin_us": margin_us, "margin_share": margin_us / period_us, "overrun_share": share,
                   "rate_with_headroom_hz": holds_hz}
        value = (f"{self.rate_hz:g} Hz: margin {margin_us:.0f} us of {period_us:g} us ({margin_us / period_us:.0%}; "
                 f"tick p99 {f.tick_us_p99:.0f} + wake-up p99 {f.wakeup_us_p99:.0f} us); "
                 f"the loop overran {share:.2%} of its ticks")
        limit = (f"margin > 0 and overruns <= {self.max_overrun_share:.0%} (the arming gate); "
                 f"warn below {MIN_HEADROOM:.0%} headroom")
        if holds_hz >= self.rate_hz:  # the rate is not what is short: the wake-ups and overruns are
            lower = ()
        elif holds_hz >= self.rate_min_hz:
            lower = (f"loop.rate_hz <= {holds_hz:.0f} (the tick and the wake-up with {MIN_HEADROOM:.0%} headroom)",)
        else:
            lower = (f"no rate in the allowed range holds ({self.rate_min_hz:g} Hz is the least: "
                     "can.command_timeout_s)",)
        fixes = remedies(self.rt)
        remedy = "; ".join((*fixes[:1], *lower, *fixes[1:]))
        if margin_us <= 0 or share > self.max_overrun_share:
            return Result(Status.FAIL, value + ": the rate cannot be held", limit, remedy, figures)
        if margin_us < MIN_HEADROOM * period_us or share > 0:
            return Result(Status.WARN, value, limit, remedy, figures)
        return Result(Status.OK, value, limit, figures=figures)
