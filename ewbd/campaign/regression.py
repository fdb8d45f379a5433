"""Regression against a baseline campaign: each measurement against the same measurement of the
same case (key) in an earlier campaign's record.

The rule: a difference within the plan's tolerance (``regression.tolerances`` per measurement
field, else ``regression.default``: ``abs`` in the field's unit and/or ``pct`` of the baseline,
the larger wins) is no change; beyond it, worse is a regression and better an improvement. Worse
is larger for every measurement but the steady-state error (larger magnitude) and the peaks,
which have no better side (a change beyond tolerance is reported as changed, neither). The
baseline's values are copied into the record, so the reports need only the record.
"""
from __future__ import annotations

from pathlib import Path

from ewbd.campaign.plan import Regression

REGRESSION, IMPROVEMENT, CHANGED, SAME = "regression", "improvement", "changed", "same"
#: fields whose change has no better side
NEUTRAL = ("peak_motor_speed_radps", "peak_current_a", "peak_voltage_v")


def baseline_of(record: dict, directory: str | Path) -> dict:
    """What a campaign keeps of its baseline: where it came from and each case's values."""
    values = {c["key"]: {m["name"]: m["value"] for m in c.get("measurements", [])
                         if isinstance(m.get("value"), (int, float)) and not isinstance(m.get("value"), bool)}
              for c in record["cases"] if c.get("measurements")}
    return {"dir": str(Path(directory).resolve()), "campaign": record.get("campaign"),
            "started_utc": record.get("started_utc"), "values": values}


def _verdict(field: str, base: float, new: float, tol: float) -> str:
    if abs(new - base) <= tol + 1e-12:
        return SAME
    if field in NEUTRAL:
        return CHANGED
    worse = abs(new) > abs(base) if field == "steady_state_error_n" else new > base
    return REGRESSION if worse else IMPROVEMENT


def compare(entry: dict, baseline: dict | None, rules: Regression) -> dict | None:
    """Each measurement of ``entry`` against the baseline's; marks the measurements and returns
    the case's regression summary (None: no baseline, or the case is not in it)."""
    if baseline is None:
        return None
    base = baseline["values"].get(entry["key"])
    if base is None:
        return {"in_baseline": False, "regressions": [], "improvements": [], "changed": []}
    out = {"in_baseline": True, "regressions": [], "improvements": [], "changed": []}
    for m in entry.get("measurements", []):
        b, v = base.get(m["name"]), m.get("value")
        if b is None or not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        t = rules.tolerances.get(m["field"], rules.default)
        tol = max(t.abs or 0.0, (t.pct or 0.0) / 100.0 * abs(b))
        verdict = _verdict(m["field"], float(b), float(v), tol)
        m["baseline"], m["delta"], m["regression"] = b, v - b, verdict
        if verdict != SAME:
            text = f"{m['group']}: {m['field']} {b:.4g} -> {v:.4g} ({v - b:+.4g}, tolerance {tol:.3g})"
            out[{REGRESSION: "regressions", IMPROVEMENT: "improvements", CHANGED: "changed"}[verdict]].append(text)
    return out
