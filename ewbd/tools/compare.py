"""`ewbd report A.mcap B.mcap`: two runs side by side -- each one's step metrics (the report's own,
``report.report_steps``, i.e. the one metric function), paired step by step, with B - A, and
one plot with both runs.

Pairing: the n-th apply step of A with the n-th apply step of B, and the same for releases
(two runs of one profile have the same steps in the same order); steps without a partner
are listed alone. A pair whose levels differ is flagged (the differences then compare
different demands).
"""
from __future__ import annotations

from pathlib import Path

from ewbd.metrics import StepMetrics
from ewbd.tools.report import ReportStep, load, report, report_steps, signals

#: metrics compared, (key, header, scale for the text table, format)
COMPARED = (
    ("rise_time_s", "rise ms", 1e3, "{:9.1f}"),
    ("overshoot_pct", "OS %", 1.0, "{:9.2f}"),
    ("settling_time_s", "settle ms", 1e3, "{:9.1f}"),
    ("steady_state_error_n", "sse N", 1.0, "{:9.2f}"),
    ("peak_motor_speed_radps", "ω pk rad/s", 1.0, "{:9.1f}"),
    ("peak_current_a", "I pk A", 1.0, "{:9.2f}"),
    ("peak_voltage_v", "V pk V", 1.0, "{:9.2f}"),
)


def _diff(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else b - a


def pair_steps(a: list[ReportStep], b: list[ReportStep]) -> list[tuple[ReportStep | None, ReportStep | None]]:
    """n-th apply with n-th apply, n-th release with n-th release, in the order of A (then B's extra)."""
    pairs: list[tuple[ReportStep | None, ReportStep | None]] = []
    for direction in ("apply", "release"):
        sa = [s for s in a if s.metrics.direction == direction]
        sb = [s for s in b if s.metrics.direction == direction]
        for i in range(max(len(sa), len(sb))):
            pairs.append((sa[i] if i < len(sa) else None, sb[i] if i < len(sb) else None))
    return pairs


def _same_levels(a: StepMetrics, b: StepMetrics) -> bool:
    tol = max(1.0, 1e-3 * max(abs(a.to_n), abs(b.to_n)))
    return abs(a.from_n - b.from_n) <= tol and abs(a.to_n - b.to_n) <= tol


def compare(path_a: str, path_b: str) -> dict:
    """Both reports and the paired steps with B - A (``ewbd report A B --json``)."""
    logs = [load(path_a), load(path_b)]
    steps = [report_steps(lg) for lg in logs]
    pairs = []
    for sa, sb in pair_steps(*steps):
        ma, mb = (None if s is None else s.metrics for s in (sa, sb))
        entry = {"direction": (ma or mb).direction,
                 "a": None if sa is None else sa.as_dict(), "b": None if sb is None else sb.as_dict(),
                 "same_levels": bool(ma is not None and mb is not None and _same_levels(ma, mb))}
        if ma is not None and mb is not None:
            entry["diff"] = {k: _diff(getattr(ma, k), getattr(mb, k)) for k, *_ in COMPARED}
        pairs.append(entry)
    return {"a": report(logs[0], path_a), "b": report(logs[1], path_b), "pairs": pairs}


def _cell(v: float | None, scale: float, fmt: str) -> str:
    return f"{'-':>9}" if v is None else fmt.format(v * scale)


def _note(m: dict) -> str:
    """The report's marks of a step (how the run went around it)."""
    notes = [] if m["loop_state"] == "armed" else [f"taken while {m['loop_state']}"]
    notes += ["ended by a fault"] * m["ended_by_fault"] + ["cut by the end of the file"] * m["cut"]
    return f"  ({', '.join(notes)})" if notes else ""


def format_comparison(rep: dict) -> str:
    a, b = rep["a"]["log"], rep["b"]["log"]
    lines = [f"A: {a}" + ("  (truncated)" if rep["a"]["truncated"] else ""),
             f"B: {b}" + ("  (truncated)" if rep["b"]["truncated"] else ""),
             f"faults: A {len(rep['a']['faults'])}, B {len(rep['b']['faults'])}"]
    head = f"{'step':>12} {'':>3}" + "".join(f" {h:>9}" for _k, h, *_ in COMPARED)
    for direction in ("apply", "release"):
        rows = [p for p in rep["pairs"] if p["direction"] == direction]
        if not rows:
            continue
        lines.append(f"{direction} steps:")
        lines.append(head)
        for p in rows:
            for tag in ("a", "b"):
                m = p[tag]
                if m is None:
                    lines.append(f"{'':>12} {tag.upper():>3}  (no such step)")
                    continue
                label = f"{m['from_n']:.0f}->{m['to_n']:.0f}"
                lines.append(f"{label:>12} {tag.upper():>3}"
                             + "".join(f" {_cell(m[k], sc, fmt)}" for k, _h, sc, fmt in COMPARED) + _note(m))
            if "diff" in p:
                note = "" if p["same_levels"] else "  (different levels)"
                lines.append(f"{'':>12} {'B-A':>3}"
                             + "".join(f" {_cell(p['diff'][k], sc, fmt)}" for k, _h, sc, fmt in COMPARED) + note)
    return "\n".join(lines)


def plot(path_a: str, path_b: str, path: str | Path) -> None:
    """Force and setpoint, voltage command, current and motor speed of both runs, over the time
    since each run's first step (so that two runs started at different times line up)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ewbd.tools.plotting import finish_figure
    from ewbd.metrics import find_steps
    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(10, 9), constrained_layout=True)
    for tag, p, colour in (("A", path_a, "tab:blue"), ("B", path_b, "tab:orange")):
        s = signals(load(p))
        k = find_steps(s["setpoint_n"])
        t = s["t_s"] - (s["t_s"][k[0]] if k else 0.0)
        name = f"{tag}: {Path(p).name}"
        ax[0].plot(t, s["setpoint_n"], "--", color=colour, lw=0.8, alpha=0.7)
        ax[0].plot(t, s["force_n"], color=colour, lw=1.2, label=name)
        ax[1].plot(t, s["voltage_cmd_v"], color=colour, lw=1)
        ax[2].plot(t, s["current_a"], color=colour, lw=1)
        ax[3].plot(t, s["motor_speed_radps"], color=colour, lw=1, label=s["motor_speed_source"])
    ax[0].set_ylabel("force [N]\n(dashed: setpoint)")
    ax[0].legend(loc="upper right")
    ax[1].set_ylabel("voltage cmd [V]")
    ax[2].set_ylabel("current [A]")
    ax[3].set_ylabel("motor speed [rad/s]")
    ax[3].set_xlabel("time since the first step [s]")
    finish_figure(fig, ax, path, f"ewbd: {Path(path_a).name} (A) vs {Path(path_b).name} (B)")


def cmd_compare(args) -> int:
    """`ewbd report A B [--json] [--plot FILE]` (the CLI's report with two logs)."""
    import json

    from ewbd.errors import LogPathError
    from ewbd.tools.plotting import check_plot_path
    if len(args.logs) != 2:
        raise LogPathError(f"report: one log, or two to compare (A B); got {len(args.logs)}")
    if args.plot:
        check_plot_path(args.plot)  # before reading: a bad --plot costs nothing and writes nothing
    rep = compare(*args.logs)
    if args.plot:
        plot(*args.logs, args.plot)
    print(json.dumps(rep, indent=2) if args.json else format_comparison(rep))
    return 0


__all__ = ["COMPARED", "cmd_compare", "compare", "format_comparison", "pair_steps", "plot"]
