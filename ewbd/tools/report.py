"""`ewbd report`: step metrics of a logged run (the engine's metric function), how the run went
(loop state, events, faults, a truncated end) and plots."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ewbd.tools.plotting import check_plot_path, save_figure
from ewbd.errors import EwbdError, LogPathError
from ewbd.events import level_name
from ewbd.mcaplog.records import LOOP_STATE_CODES
from ewbd.metrics import StepMetrics, format_table, step_metrics

MCAP_MAGIC = b"\x89MCAP0\r\n"
STATE_NAMES = {code: name for name, code in LOOP_STATE_CODES.items()}  # /ewb/control.loop_state
DISARMED, ARMED, FAULT = (LOOP_STATE_CODES[k] for k in ("disarmed", "armed", "fault"))
TEXT_EVENTS_MAX = 100  # the text report lists at most this many events (--json lists all)


class LogReadError(EwbdError):
    exit_code = 2


def load(path: str | Path):
    """The log, or a one-line LogPathError/LogReadError (missing, not an MCAP file, no ticks)."""
    from ewbd.mcaplog.reader import read_log
    p = Path(path)
    if not p.exists():
        raise LogPathError(f"log file {path}: not found")
    if not p.is_file():
        raise LogPathError(f"log file {path}: not a file")
    try:
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise LogPathError(f"log file {path}: cannot read ({exc.strerror or exc})") from None
    if head != MCAP_MAGIC:
        raise LogReadError(f"log file {path}: not an MCAP file ("
                           + ("empty" if not head else "it does not start with the MCAP magic") + ")")
    try:
        log = read_log(p)
    except Exception as exc:  # any reader failure is a bad input file here
        raise LogReadError(f"log file {path}: not a readable ewbd MCAP ({exc})") from None
    return checked(log, path)


def checked(log, path: str | Path):
    """The log if it has ticks to report on (read from its file, or kept by `ewbd run`'s writer)."""
    for topic in ("/ewb/telemetry", "/ewb/control"):
        if topic not in log.topics or len(log.topics[topic]) == 0:
            if log.truncated:
                raise LogReadError(f"log file {path}: truncated before the first tick (no {topic} messages)")
            raise LogReadError(f"log file {path}: no {topic} messages (not an ewbd log?)")
    return log


def _exit_record(log, n: int) -> bool:
    """Whether the last record is the exit's safe-state command (0 V, output disabled), which the
    loop logs after its last tick: it ran no control step (no lateness measured)."""
    ctl, lp = log["/ewb/control"], log.topics.get("/ewb/loop")
    if n < 2 or "output_enabled" not in ctl.fields or lp is None or len(lp) < n:
        return False
    return bool(not ctl["output_enabled"][n - 1] and np.isnan(lp["lateness_us"][n - 1]))


def _encoder_speed(angle_rad: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """d(angle)/dt; a sample that repeats the time before it takes the speed before it."""
    n = len(t_s)
    new = np.r_[True, np.diff(t_s) > 0]
    w = np.zeros(n)
    if np.count_nonzero(new) > 1:
        w[new] = np.gradient(angle_rad[new], t_s[new])
    return w[np.maximum.accumulate(np.where(new, np.arange(n), 0))]


def _states_from_events(log, t_ns: np.ndarray) -> np.ndarray:
    """Loop state per sample for a log without /ewb/control.loop_state: from the state and fault events."""
    states = np.full(len(t_ns), DISARMED, dtype=np.int64)
    for e in log.events:
        if e.name == "fault":
            code = FAULT
        elif e.name == "state":
            code = ARMED if e.message.startswith("armed") else DISARMED
        else:
            continue
        states[np.searchsorted(t_ns, e.log_time_ns, "left"):] = code
    return states


def signals(log) -> dict[str, np.ndarray]:
    """Time-aligned arrays of the control ticks (every tick writes each topic once with the same
    log_time; the exit's safe-state record is left out: it is in ``exit_record``)."""
    tel, ctl = log["/ewb/telemetry"], log["/ewb/control"]
    n = min(len(tel), len(ctl))
    exit_record = _exit_record(log, n)
    m = n - 1 if exit_record else n
    t_ns = ctl.log_time[:m].astype(np.int64)
    t = (t_ns - t_ns[0]) / 1e9
    out = {"t0_ns": int(t_ns[0]), "t_ns": t_ns, "t_s": t, "exit_record": exit_record,
           "setpoint_n": ctl["setpoint_n"][:m], "force_n": tel["force_n"][:m],
           "voltage_cmd_v": ctl["voltage_cmd_v"][:m], "current_a": tel["current_a"][:m],
           "saturated": ctl["saturated"][:m], "encoder_angle_rad": tel["encoder_angle_rad"][:m]}
    if "loop_state" in ctl.fields:
        out["loop_state"], out["loop_state_source"] = ctl["loop_state"][:m], "log"
    else:
        out["loop_state"], out["loop_state_source"] = _states_from_events(log, t_ns), "events"
    plant = log.topics.get("/ewb/plant")
    if plant is not None and len(plant) >= m and np.all(np.isfinite(plant["omega_m_radps"][:m])):
        out["motor_speed_radps"] = plant["omega_m_radps"][:m]
        out["motor_speed_source"] = "model"
    else:  # no true state on a real driver: differentiate the encoder angle
        out["motor_speed_radps"] = _encoder_speed(out["encoder_angle_rad"], t)
        out["motor_speed_source"] = "encoder"
    return out


@dataclass(frozen=True)
class ReportStep:
    """A step's metrics and how the run went around it."""

    metrics: StepMetrics
    loop_state: str        # at the step: "armed", or "disarmed"/"fault" (the loop did not control it)
    ended_by_fault: bool   # a fault came during its hold
    cut: bool              # the file ends during its hold (truncated log): the metrics are partial

    @property
    def note(self) -> str:
        notes = []
        if self.loop_state == "disarmed":
            notes.append("taken while disarmed")
        elif self.loop_state != "armed":
            notes.append(f"taken in {self.loop_state} (safe state)")
        if self.ended_by_fault:
            notes.append("ended by a fault")
        if self.cut:
            notes.append("cut by the end of the file")
        return ", ".join(notes)

    def as_dict(self) -> dict:
        return {**self.metrics.as_dict(), "loop_state": self.loop_state, "ended_by_fault": self.ended_by_fault,
                "cut": self.cut}


def report_steps(log, s: dict | None = None) -> list[ReportStep]:
    s = signals(log) if s is None else s
    metrics = step_metrics(s["t_s"], s["setpoint_n"], s["force_n"], s["voltage_cmd_v"], s["current_a"],
                           s["motor_speed_radps"], s["saturated"])
    states, t = s["loop_state"], s["t_s"]
    starts = [int(np.searchsorted(t, m.t_step_s, "left")) for m in metrics]
    out = []
    for i, (m, k) in enumerate(zip(metrics, starts)):
        end = starts[i + 1] if i + 1 < len(starts) else len(t)
        state = int(states[k])
        # the hold and the sample that ends it: a fault sets the setpoint to 0 N in its own tick
        ended_by_fault = state != FAULT and bool(np.any(states[k:end + 1] == FAULT))
        cut = log.truncated and i == len(metrics) - 1
        out.append(ReportStep(m, STATE_NAMES.get(state, str(state)), ended_by_fault, cut))
    return out


def report_events(log, t0_ns: int) -> list[dict]:
    """Every /ewb/events entry, time since the first tick."""
    return [{"t_s": (e.log_time_ns - t0_ns) / 1e9, "level": level_name(e.level),
             "name": e.name, "message": e.message} for e in log.events]


def report(log, path: str) -> dict:
    """The whole report as one object (``ewbd report --json``)."""
    s = signals(log)
    events = report_events(log, s["t0_ns"])
    steps = report_steps(log, s)
    cut = [i for i, st in enumerate(steps) if st.cut]
    return {"log": path, "truncated": log.truncated,
            "truncation": log.truncation_error if log.truncated else None,
            "cut_step": cut[0] if cut else None,
            "loop_state_source": s["loop_state_source"],
            "exit_safe_state_logged": s["exit_record"],
            "steps": [st.as_dict() for st in steps],
            "events": events,
            "faults": [e for e in events if e["name"] == "fault"]}


def format_report(rep: dict, steps: list[ReportStep]) -> str:
    lines = []
    if rep["truncated"]:
        where = (f"; step {rep['cut_step'] + 1} ({steps[rep['cut_step']].metrics.t_step_s:.3f} s) is cut"
                 if rep["cut_step"] is not None else "")
        lines.append(f"note: {rep['log']} is truncated (read up to the last complete chunk){where}")
    lines.append(format_table([st.metrics for st in steps], notes=[st.note for st in steps]))
    faults = rep["faults"]
    lines.append(f"faults: {len(faults)}" + "".join(f"\n  {e['t_s']:9.3f} s  {e['message']}" for e in faults))
    events = rep["events"]
    # overruns can be hundreds a minute on a loaded machine: one line for them, each in --json
    overruns = [e for e in events if e["name"] == "overrun"]
    listed = [e for e in events if e["name"] != "overrun"]
    lines.append(f"events: {len(events)}")
    for e in listed[:TEXT_EVENTS_MAX]:
        lines.append(f"  {e['t_s']:9.3f} s  {e['level']:<7}  {e['name']}: {e['message']}")
    if len(listed) > TEXT_EVENTS_MAX:
        lines.append(f"  ... {len(listed) - TEXT_EVENTS_MAX} more (--json lists all)")
    if overruns:
        lines.append(f"  {len(overruns)} overrun warnings from {overruns[0]['t_s']:.3f} s to {overruns[-1]['t_s']:.3f} s "
                     "(--json lists each)")
    return "\n".join(lines)


def _state_marks(log, s: dict) -> list[tuple[float, str, str]]:
    """(t_s, label, colour) of every arm, disarm and fault."""
    marks = []
    for e in log.events:
        t = (e.log_time_ns - s["t0_ns"]) / 1e9
        if e.name == "fault":
            marks.append((t, f"fault: {e.message.split(':', 1)[0]}", "red"))
        elif e.name == "state" and e.message.startswith("armed"):
            marks.append((t, "arm", "green"))
        elif e.name == "state" and e.message.startswith("disarmed") and "loop started" not in e.message:
            marks.append((t, "disarm", "grey"))
    return marks


def plot(log, path: str | Path, title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    check_plot_path(path)
    s = signals(log)
    t = s["t_s"]
    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(10, 9), constrained_layout=True)
    ax[0].plot(t, s["setpoint_n"], "k--", lw=1, label="setpoint")
    ax[0].plot(t, s["force_n"], lw=1.2, label="clamping force (load cell)")
    ax[0].set_ylabel("force [N]")
    ax[0].legend(loc="upper right")
    ax[1].plot(t, s["voltage_cmd_v"], lw=1)
    sat = np.asarray(s["saturated"], bool)
    if sat.any():
        ax[1].plot(t[sat], s["voltage_cmd_v"][sat], "r.", ms=3, label="at the limit")
        ax[1].legend(loc="upper right")
    ax[1].set_ylabel("voltage cmd [V]")
    ax[2].plot(t, s["current_a"], lw=1)
    ax[2].set_ylabel("current [A]")
    ax[3].plot(t, s["motor_speed_radps"], lw=1)
    ax[3].set_ylabel(f"motor speed [rad/s]\n({s['motor_speed_source']})")
    ax[3].set_xlabel("time since start [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
    for tm, label, colour in _state_marks(log, s):
        for a in ax:
            a.axvline(tm, color=colour, lw=1, ls=":" if colour != "red" else "-", alpha=0.8)
        ax[0].annotate(label, (tm, 1.0), xycoords=("data", "axes fraction"), rotation=90, va="top", ha="right",
                       fontsize=8, color=colour)
    meta = log.metadata.get("config", {})
    profile = meta.get("profile") or meta.get("mode", "")
    fig.suptitle(f"ewbd: {title}" + (f" ({meta.get('backend', '?')} backend, {profile})" if meta else ""))
    save_figure(fig, path)
