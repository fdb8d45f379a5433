"""The heating run's tables and plot (README: The heating run; issue 23).

Every run is a real `ewbd run --fast` (the daemon's loop with the gain scheduler and the safety
checks) of docs/heating/heating-profile.yaml; the per-step metrics are `ewbd run`'s own (the
report's ``report_steps``, ewbd/metrics.py), the plant's mu and pad temperature the log's
``/ewb/plant``. The runs:

* ``heating``: docs/heating/heating-run.yaml (the heating schedule: the shipped sets, the first
  re-tuned over mu 0.35..0.39) and, beside it on the same pad, the shipped schedule verbatim, the
  reference gains (ewbd/defaults) and the robust fixed gains (docs/tuning/robust-mu-0.35-0.45.yaml),
  each fixed set with the estimate and its self-locking guard on;
* ``hot``: docs/heating/heating-run-hot.yaml, and the same with the guard removed (margin 1e-9:
  the estimate never comes that close), which finds when the plant's mu would reach tan(alpha);
* the same two with ``plant.screw_efficiency_by_direction`` on.

Pass criteria (``CRITERIA``): no NaN; every application that starts at a plant mu <= 0.43 with
overshoot <= 8 % and 2 % settling <= 1.0 s; the hot variant ends in ``self_locking`` and never in
``plant_self_locked``.

    .venv/bin/python docs/heating/gen_heating.py [--plot docs/heating/heating-run.png] [--jobs 2]
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[2]
HERE = REPO / "docs" / "heating"
CONFIG, HOT = HERE / "heating-run.yaml", HERE / "heating-run-hot.yaml"
PROFILE = HERE / "heating-profile.yaml"
SCHEDULE = REPO / "docs" / "tuning" / "schedule-mu-0.35-0.45.yaml"
ROBUST = REPO / "docs" / "tuning" / "robust-mu-0.35-0.45.yaml"
TAN_ALPHA = math.tan(math.radians(24.5))
NO_GUARD = ["--set", "scheduling.self_lock_margin_mu=1e-9"]
BY_DIRECTION = ["--set", "plant.screw_efficiency_by_direction=true"]


@dataclass(frozen=True)
class Criteria:
    max_overshoot_pct: float = 8.0
    max_settling_s: float = 1.0
    judged_up_to_mu: float = 0.43   # an application is judged if the plant's mu at its step is at most this


CRITERIA = Criteria()


def fixed_gains(path: Path | None) -> list[str]:
    """--set arguments for a fixed controller (None: the reference gains) with no gain sets: the
    estimate and the self-locking guard stay on."""
    out = ["--set", "scheduling.sets=[]"]
    if path is not None:
        for key, value in yaml.safe_load(path.read_text())["controller"].items():
            out += ["--set", f"controller.{key}={json.dumps(value)}"]
    return out


def shipped_schedule() -> list[str]:
    return ["--set", "scheduling.sets=" + json.dumps(yaml.safe_load(SCHEDULE.read_text())["scheduling"]["sets"])]


#: name -> (config file, extra arguments)
RUNS: dict[str, tuple[Path, list[str]]] = {
    "heating": (CONFIG, []),
    "shipped schedule": (CONFIG, shipped_schedule()),
    "reference": (CONFIG, fixed_gains(None)),
    "robust": (CONFIG, fixed_gains(ROBUST)),
    "hot": (HOT, []),
    "hot, no guard": (HOT, NO_GUARD),
    "by direction": (CONFIG, BY_DIRECTION),
    "by direction, no guard": (CONFIG, BY_DIRECTION + NO_GUARD),
}


@dataclass
class Run:
    name: str
    summary: dict
    t_s: np.ndarray
    signals: dict[str, np.ndarray]   # per tick: force, setpoint, plant mu, pad temperature, mu estimate

    @property
    def faults(self) -> list[tuple[float, str, str]]:
        """(t_s, kind, message) of each fault event."""
        return [(e["t_s"], e["message"].split(":", 1)[0], e["message"]) for e in self.summary["events"]
                if e["name"] == "fault"]

    def at(self, name: str, t_s: float) -> float:
        k = min(int(np.searchsorted(self.t_s, t_s - 1e-9)), len(self.t_s) - 1)
        return float(self.signals[name][k])

    def finite(self) -> bool:
        """No NaN (or inf) in what the loop measured, commanded and the plant did; the mu estimate
        is NaN until the first one, by design, and finite from there on."""
        s = self.signals
        est = s["mu_estimate"]
        made = np.flatnonzero(~np.isnan(est))
        ok = all(np.all(np.isfinite(s[k])) for k in s if k != "mu_estimate")
        return ok and (made.size == 0 or bool(np.all(np.isfinite(est[made[0]:]))))


def run(name: str, config: Path, extra: list[str], work: Path) -> Run:
    """`ewbd run --fast` of the heating profile; the summary and the log's signals."""
    from ewbd.mcaplog.reader import read_log
    log = work / (name.replace(" ", "_").replace(",", "") + ".mcap")
    argv = [sys.executable, "-m", "ewbd", "run", "--fast", "--json", "--overwrite", "--log", str(log),
            "--config", str(config), "--profile", str(PROFILE)] + extra
    p = subprocess.run(argv, capture_output=True, text=True, cwd=REPO, timeout=1800)
    if p.returncode not in (0, 1):  # 1: the run ended in a fault (the hot variants)
        raise RuntimeError(f"{name}: exit {p.returncode}: {p.stderr.strip()[-300:]}")
    summary = json.loads(p.stdout)
    data = read_log(log)
    tel, ctl, plant = data["/ewb/telemetry"], data["/ewb/control"], data["/ewb/plant"]
    n = len(ctl) - 1  # the exit's safe-state record ran no tick
    t = (ctl.log_time[:n] - ctl.log_time[0]) / 1e9
    signals = {"setpoint_n": ctl["setpoint_n"][:n], "force_n": tel["force_n"][:n], "current_a": tel["current_a"][:n],
               "voltage_cmd_v": ctl["voltage_cmd_v"][:n], "plant_mu": plant["plant_mu"][:n],
               "pad_temp_c": plant["pad_temp_c"][:n], "clamp_force_n": plant["clamp_force_n"][:n],
               "mu_estimate": ctl["mu_estimate"][:n]}
    log.unlink()  # 20 MB each: the arrays are what is kept
    return Run(name, summary, t, signals)


def run_all(names: list[str], jobs: int = 2) -> dict[str, Run]:
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(jobs) as ex:
        done = ex.map(lambda n: run(n, *RUNS[n], Path(tmp)), names)
        return {r.name: r for r in done}


def applications(r: Run, criteria: Criteria = CRITERIA) -> list[dict]:
    """Per application (an apply step of the run's metrics): its time, the plant's mu at its step
    and at the end of its hold, the pad's temperature there, overshoot, settling, and whether it is
    judged (mu at its step <= criteria.judged_up_to_mu and the loop armed) and passes."""
    out = []
    for s in r.summary["steps"]:
        if s["direction"] != "apply":
            continue
        t0, t1 = s["t_step_s"], s["t_step_s"] + s["hold_s"]
        armed = s["loop_state"] == "armed"
        mu0 = r.at("plant_mu", t0)
        settle = s["settling_time_s"]
        ok = (armed and s["overshoot_pct"] <= criteria.max_overshoot_pct and settle is not None
              and settle <= criteria.max_settling_s)
        out.append({"t_s": t0, "mu_step": mu0, "mu_end": r.at("plant_mu", t1 - 1e-3),
                    "pad_temp_end_c": r.at("pad_temp_c", t1 - 1e-3), "overshoot_pct": s["overshoot_pct"],
                    "settling_s": settle, "armed": armed and not s["ended_by_fault"],
                    "judged": armed and mu0 <= criteria.judged_up_to_mu, "passes": ok})
    return out


def guard_outcome(guarded: Run, unguarded: Run) -> dict:
    """The guard's trip against the plant's self-locking: trip time, the plant's mu there, the mu
    gap, when the unguarded run's plant self-locked, the lead time, the most the plant's mu
    reached after the trip, and what ended each run."""
    def first(r: Run, kind: str) -> float | None:
        return next((t for t, k, _ in r.faults if k == kind), None)
    trip = first(guarded, "self_locking")
    locked = first(unguarded, "plant_self_locked")
    mu_trip = guarded.at("plant_mu", trip) if trip is not None else math.nan
    after = guarded.signals["plant_mu"][guarded.t_s >= trip] if trip is not None else np.array([math.nan])
    return {"trip_s": trip, "mu_at_trip": mu_trip, "mu_gap": TAN_ALPHA - mu_trip, "self_locked_s": locked,
            "lead_s": (locked - trip) if trip is not None and locked is not None else math.nan,
            "max_mu_after_trip": float(np.max(after)),
            "guarded_faults": [k for _, k, _ in guarded.faults],
            "unguarded_faults": [k for _, k, _ in unguarded.faults],
            "trip_message": next((m for _, k, m in guarded.faults if k == "self_locking"), None)}


def _cell(a: dict | None) -> str:
    if a is None:
        return "-"
    if not a["armed"]:
        return "(fault)"
    settle = "-" if a["settling_s"] is None else f"{a['settling_s'] * 1e3:.0f}"
    mark = "" if not a["judged"] or a["passes"] else " ✗"
    return f"{a['overshoot_pct']:.2f} / {settle}{mark}"


def table(runs: dict[str, Run], names: list[str]) -> str:
    base = applications(runs[names[0]])
    per = {n: applications(runs[n]) for n in names}
    lines = ["| # | at s | plant μ at the step → end | pad at the end °C | "
             + " | ".join(f"{n}: OS % / settle ms" for n in names) + " |",
             "|---" * (4 + len(names)) + "|"]
    for j, a in enumerate(base):
        cells = [_cell(per[n][j] if j < len(per[n]) else None) for n in names]
        lines.append(f"| {j + 1} | {a['t_s']:.1f} | {a['mu_step']:.4f} → {a['mu_end']:.4f} | "
                     f"{a['pad_temp_end_c']:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def verdict(r: Run) -> str:
    apps = applications(r)
    judged = [a for a in apps if a["judged"]]
    failed = [j + 1 for j, a in enumerate(apps) if a["judged"] and not a["passes"]]
    worst_os = max(a["overshoot_pct"] for a in judged)
    worst_settle = max((a["settling_s"] if a["settling_s"] is not None else math.inf) for a in judged)
    return (f"{r.name}: {'passes' if not failed and r.finite() else 'fails'} ({len(judged)} of {len(apps)} "
            f"applications judged; worst {worst_os:.2f} % / {worst_settle * 1e3:.0f} ms"
            + (f"; applications {failed} miss" if failed else "") + ("" if r.finite() else "; NaN in the log")
            + f"; ended {r.summary['loop']['final_state']})")


def guard_text(name: str, g: dict) -> str:
    if g["trip_s"] is None:
        return f"{name}: the guard never tripped (faults {g['guarded_faults']})"
    return (f"{name}: guard tripped at {g['trip_s']:.3f} s (plant μ {g['mu_at_trip']:.4f}, gap to tan α "
            f"{g['mu_gap']:.4f}); the plant's μ then rose to at most {g['max_mu_after_trip']:.4f}; faults "
            f"{g['guarded_faults']}. Without the guard "
            + (f"the plant self-locked at {g['self_locked_s']:.3f} s: lead time {g['lead_s']:.2f} s"
               if g["self_locked_s"] is not None else f"it did not self-lock (faults {g['unguarded_faults']})") + ".")


def plot(runs: dict[str, Run], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ewbd.tools.plotting import check_plot_path, save_figure
    check_plot_path(path)
    heat, hot = runs["heating"], runs["hot"]
    fig, ax = plt.subplots(4, 1, figsize=(11, 11), constrained_layout=True)
    ax[0].plot(heat.t_s, heat.signals["setpoint_n"], "k--", lw=0.8, label="setpoint")
    ax[0].plot(heat.t_s, heat.signals["force_n"], lw=1.0, label="clamping force (heating schedule)")
    ax[0].set_ylabel("force [N]")
    ax[0].legend(loc="upper right", fontsize=8)
    for r, colour in ((heat, "tab:blue"), (hot, "tab:red")):
        ax[1].plot(r.t_s, r.signals["plant_mu"], color=colour, lw=1.2, label=f"plant μ ({r.name})")
        ax[1].plot(r.t_s, r.signals["mu_estimate"], color=colour, lw=1.0, ls=":", label=f"μ estimate ({r.name})")
        ax[2].plot(r.t_s, r.signals["pad_temp_c"], color=colour, lw=1.2, label=r.name)
    margin = TAN_ALPHA - yaml.safe_load(CONFIG.read_text())["scheduling"]["self_lock_margin_mu"]
    ax[1].axhline(TAN_ALPHA, color="k", lw=0.8, label="tan α")
    ax[1].axhline(margin, color="grey", lw=0.8, ls="--", label="guard limit")
    ax[1].axhline(CRITERIA.judged_up_to_mu, color="grey", lw=0.6, ls=":", label="judged up to")
    for t, kind, _ in hot.faults:
        ax[1].axvline(t, color="tab:red", lw=0.8, ls="-.")
        ax[1].annotate(kind, (t, 0.36), rotation=90, fontsize=8, color="tab:red", ha="right")
    ax[1].set_ylabel("μ")
    ax[1].set_ylim(0.34, 0.47)
    ax[1].legend(loc="upper left", fontsize=7, ncol=2)
    ax[2].set_ylabel("pad temperature [°C]")
    ax[2].legend(loc="upper left", fontsize=8)
    ax[2].set_xlabel("time since start [s]")
    names = ["heating", "shipped schedule", "reference", "robust"]
    width = 0.2
    base = applications(heat)
    x = np.arange(1, len(base) + 1)
    ax3b = ax[3].twinx()
    for j, n in enumerate(names):
        apps = applications(runs[n])
        os_ = [a["overshoot_pct"] for a in apps]
        st = [(a["settling_s"] or math.nan) * 1e3 for a in apps]
        ax[3].bar(x[:len(os_)] + (j - 1.5) * width, os_, width, label=f"{n}: OS")
        ax3b.plot(x[:len(st)] + (j - 1.5) * width, st, "o", ms=4, color=f"C{j}", mec="k", mew=0.4)
    ax[3].axhline(CRITERIA.max_overshoot_pct, color="k", lw=0.8, ls="--")
    ax3b.axhline(CRITERIA.max_settling_s * 1e3, color="k", lw=0.8, ls=":")
    ax[3].set_ylim(0, 20)
    ax3b.set_ylim(0, 2000)  # the criteria lines at 8/20 and 1000/2000 of the height: apart
    ax[3].set_xticks(x, [f"{k}\nμ {a['mu_step']:.3f}" for k, a in zip(x, base)], fontsize=8)
    ax[3].set_ylabel("overshoot [%] (bars; -- 8 %)")
    ax3b.set_ylabel("settling [ms] (dots; ··· 1000 ms)")
    ax[3].set_xlabel("application (plant μ at its step)")
    ax[3].legend(loc="upper left", fontsize=8, ncol=4)
    for a in ax[:3]:
        a.grid(True, alpha=0.3)
    fig.suptitle("ewbd heating run: 10 full applications of 3 s at 50 rad/s (docs/heating)")
    save_figure(fig, path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    runs = run_all(list(RUNS), args.jobs)
    fixed = ["heating", "shipped schedule", "reference", "robust"]
    print(table(runs, fixed))
    print()
    for n in fixed:
        print(verdict(runs[n]))
    print()
    for label, guarded, unguarded in (("hot", "hot", "hot, no guard"),
                                      ("by direction", "by direction", "by direction, no guard")):
        if label == "by direction":
            print(table(runs, [unguarded]))
            print(verdict(runs[unguarded]))
        g = guard_outcome(runs[guarded], runs[unguarded])
        print(guard_text(label, g))
        print(f"  {g['trip_message']}")
        print()
    if args.plot:
        plot(runs, args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
