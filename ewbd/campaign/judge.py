"""Judging a case: every measurement against its limit, and the case's outcome.

The rule: a measurement is a step metric of one step (``ewbd.metrics.StepMetrics`` field, as
`ewbd report` computed it from the case's MCAP) or a run figure; each limited one is PASS,
MARGINAL or FAIL by OpenHTF's ``in_range`` (plan.Limit), with a one-line message naming the
step, the value and the bound. A case is ERROR (a fault, a failed run), TIMEOUT or ABORTED
when it did not run to its end, whatever its measurements; else its worst measurement.
"""
from __future__ import annotations

import math
from typing import Any

from ewbd.campaign.plan import RUN_FIELDS, STEP_FIELDS, Limit, Limits

PASS, MARGINAL, FAIL, ERROR, TIMEOUT, ABORTED, NOT_RUN = (
    "PASS", "MARGINAL", "FAIL", "ERROR", "TIMEOUT", "ABORTED", "NOT RUN")
#: every outcome, best first (the summary's columns)
OUTCOMES = (PASS, MARGINAL, FAIL, ERROR, TIMEOUT, ABORTED, NOT_RUN)
#: outcomes of a case that ran to its end and was judged (a resumed campaign keeps them)
FINISHED = (PASS, MARGINAL, FAIL, ERROR, TIMEOUT)

_UNITS = (("_pct", "%"), ("_radps", "rad/s"), ("_us_p99", "us"), ("_s", "s"), ("_n", "N"), ("_a", "A"), ("_v", "V"))
_WORDS = {"rise_time_s": "rise time", "overshoot_pct": "overshoot", "settling_time_s": "settling time",
          "steady_state_error_n": "steady-state error", "peak_motor_speed_radps": "peak motor speed",
          "peak_current_a": "peak current", "peak_voltage_v": "peak voltage",
          "voltage_limit_reached": "voltage limit reached", "lateness_us_p99": "lateness p99",
          "dropped_ticks": "dropped ticks"}
_MISSING = {"rise_time_s": "never reached 90 % of the step", "settling_time_s": "not settled within the hold"}


def unit(field: str) -> str:
    return next((u for suffix, u in _UNITS if field.endswith(suffix)), "")


def words(field: str) -> str:
    return _WORDS.get(field, field.replace("_", " "))


def fmt(value: Any, field: str) -> str:
    """A value as the reports print it, with its unit."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    u = unit(field)
    text = f"{value:.2f}" if u == "%" else f"{value:.4g}" if u == "s" else f"{value:.1f}" if u in ("N", "us") \
        else f"{value:.3g}" if u else f"{value:g}"
    return f"{text} {u}".rstrip()


def judge_value(value: float | None, limit: Limit) -> str:
    if value is None or not math.isfinite(value):
        return FAIL
    if (limit.minimum is not None and value < limit.minimum) or (limit.maximum is not None and value > limit.maximum):
        return FAIL
    if (limit.marginal_minimum is not None and value < limit.marginal_minimum) or \
            (limit.marginal_maximum is not None and value > limit.marginal_maximum):
        return MARGINAL
    return PASS


def _message(label: str, field: str, value: float | None, limit: Limit, outcome: str) -> str:
    name = words(field)
    if value is None:
        return f"{label}: {name}: {_MISSING.get(field, 'not measured')}"
    v = fmt(value, field)
    if outcome == FAIL:
        bound, op = (limit.maximum, ">") if limit.maximum is not None and value > limit.maximum else (limit.minimum, "<")
        return f"{label}: {name} {v} {op} {fmt(bound, field)}"
    high = limit.marginal_maximum is not None and value > limit.marginal_maximum
    edge, hard = (limit.marginal_maximum, limit.maximum) if high else (limit.marginal_minimum, limit.minimum)
    return f"{label}: {name} {v} marginal ({'>' if high else '<'} {fmt(edge, field)}, limit {fmt(hard, field)})"


def limit_dict(limit: Limit | bool | None) -> dict | None:
    if limit is None:
        return None
    if isinstance(limit, bool):
        return {"expected": limit}
    return limit.model_dump(exclude_none=True)


def limit_text(limit: dict | None, field: str) -> str:
    """A limit as the reports print it: ``<= 5.5 % (marginal > 5.0 %)``."""
    if not limit:
        return ""
    if "expected" in limit:
        return f"= {fmt(limit['expected'], field)}"
    parts = []
    if "minimum" in limit and "maximum" in limit:
        parts.append(f"{fmt(limit['minimum'], field)} .. {fmt(limit['maximum'], field)}")
    elif "maximum" in limit:
        parts.append(f"<= {fmt(limit['maximum'], field)}")
    else:
        parts.append(f">= {fmt(limit['minimum'], field)}")
    marg = [f"> {fmt(limit['marginal_maximum'], field)}"] if "marginal_maximum" in limit else []
    marg += [f"< {fmt(limit['marginal_minimum'], field)}"] if "marginal_minimum" in limit else []
    return parts[0] + (f" (marginal {', '.join(marg)})" if marg else "")


def step_label(step: dict, index: int) -> str:
    """``apply step 3 (0→4087 N)``: the n-th step of its direction, its levels."""
    return f"{step['direction']} step {index} ({step['from_n']:.0f}→{step['to_n']:.0f} N)"


def measurement(group: str, name: str, field: str, value: Any, limit: Limit | bool | None) -> dict:
    if limit is None:
        outcome, message = None, None
    elif isinstance(limit, bool):
        outcome = PASS if value is limit or value == limit else FAIL
        message = None if outcome == PASS else f"{group}: {words(field)}: {fmt(value, field)}, expected {fmt(limit, field)}"
    else:
        outcome = judge_value(value, limit)
        message = None if outcome == PASS else _message(group, field, value, limit, outcome)
    return {"name": name, "group": group, "field": field, "value": value, "unit": unit(field),
            "limit": limit_dict(limit), "outcome": outcome, "message": message}


def judge_steps(steps: list[dict], limits: Limits) -> list[dict]:
    """Every step metric of every step (limited or not), numbered per direction."""
    out = []
    count = {"apply": 0, "release": 0}
    for st in steps:
        count[st["direction"]] += 1
        n = count[st["direction"]]
        label = step_label(st, n)
        lim = getattr(limits, st["direction"])
        for field in STEP_FIELDS:
            out.append(measurement(label, f"{st['direction']}.{n}.{field}", field, st[field],
                                   getattr(lim, field) if lim is not None else None))
    for direction in ("apply", "release"):
        lim = getattr(limits, direction)
        if lim is not None and count[direction] == 0 and any(getattr(lim, f) is not None for f in STEP_FIELDS):
            out.append({"name": f"{direction}.steps", "group": f"{direction} steps", "field": "steps", "value": 0,
                        "unit": "", "limit": None, "outcome": FAIL,
                        "message": f"{direction} limits given, but the run has no {direction} step"})
    return out


def judge_run(figures: dict, limits: Limits) -> list[dict]:
    """The run figures (faults, overruns, lateness p99, dropped ticks)."""
    lim = limits.run
    return [measurement("run", f"run.{f}", f, figures.get(f), getattr(lim, f) if lim is not None else None)
            for f in RUN_FIELDS]


def outcome_of(measurements: list[dict]) -> str:
    """The worst of the limited measurements (PASS when none is limited)."""
    seen = {m["outcome"] for m in measurements}
    return FAIL if FAIL in seen else MARGINAL if MARGINAL in seen else PASS


def passed(outcome: str, strict: bool) -> bool:
    """Whether a case's outcome passes the campaign: PASS, and MARGINAL unless --strict."""
    return outcome == PASS or (outcome == MARGINAL and not strict)
