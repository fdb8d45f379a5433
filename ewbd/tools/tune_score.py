"""The score of a tuning candidate: its metrics at each scenario against the tuning's constraints.

One rule, Deb's feasibility rule folded into one scalar: a feasible candidate scores its
objective (small); an infeasible one PENALTY plus its normalized violations, so any feasible
candidate beats any infeasible one. Worst case (``scalar``): the constraints over the whole
scenario set at once. Yield (``yield_scalar``, scenarios that are samples of production
tolerances): the share of samples meeting every constraint first, a higher share always
winning; at equal share the smaller mean violation; every sample passing, the worst-case
objective.
"""
from __future__ import annotations

import math

import numpy as np

from ewbd.config import TuningParams

PENALTY = 1.0e3
# metric vector of one candidate at one scenario
METRICS = ("overshoot_pct", "rise_time_s", "settling_time_s", "sse_pct", "peak_voltage_v", "time_at_limit_s",
           "peak_current_a", "gain_margin_db", "phase_margin_deg", "delay_margin_s", "spectral_radius",
           "itae", "iae", "gain_crossover_radps")
METRIC_INDEX = {name: i for i, name in enumerate(METRICS)}
_M = METRIC_INDEX


def violations(m: np.ndarray, tuning: TuningParams) -> dict[str, float]:
    """Normalized violation of each constraint, worst case over the scenarios (m: scenarios x metrics)."""
    def worst(name):
        return float(np.max(m[:, _M[name]]))

    def least(name):
        return float(np.min(m[:, _M[name]]))

    def over(value, limit):
        if math.isnan(value):
            return 10.0
        return 0.0 if value <= limit else min(10.0, (value - limit) / max(abs(limit), 1e-9))

    def under(value, limit):
        if math.isnan(value):
            return 10.0
        return 0.0 if value >= limit else min(10.0, (limit - value) / max(abs(limit), 1.0))

    v = {"stable": 0.0 if worst("spectral_radius") < 1.0 else 10.0,
         "overshoot": over(worst("overshoot_pct"), tuning.max_overshoot_pct),
         "rise": over(worst("rise_time_s"), tuning.max_rise_time_s),
         "sse": over(worst("sse_pct"), tuning.max_steady_state_error_pct),
         "voltage": over(worst("peak_voltage_v"), tuning.max_voltage_v),
         "gain_margin": under(least("gain_margin_db"), tuning.min_gain_margin_db),
         "phase_margin": under(least("phase_margin_deg"), tuning.min_phase_margin_deg)}
    if tuning.max_settling_time_s is not None:
        v["settling"] = over(worst("settling_time_s"), tuning.max_settling_time_s)
    if tuning.max_time_at_limit_s is not None:
        v["time_at_limit"] = over(worst("time_at_limit_s"), tuning.max_time_at_limit_s)
    return v


def objective_value(m: np.ndarray, tuning: TuningParams, objective: str) -> float:
    col = {"itae": "itae", "iae": "iae", "settling": "settling_time_s"}[objective]
    val = float(np.max(m[:, _M[col]]))
    return val if math.isfinite(val) else PENALTY / 2


def scalar(m: np.ndarray, tuning: TuningParams, objective: str) -> float:
    total = sum(violations(m, tuning).values())
    return objective_value(m, tuning, objective) if total == 0.0 else PENALTY + total


def passing(m: np.ndarray, tuning: TuningParams) -> np.ndarray:
    """(scenarios,) whether each sample meets every constraint (m: scenarios x metrics)."""
    return np.array([sum(violations(m[i:i + 1], tuning).values()) == 0.0 for i in range(m.shape[0])])


def yield_scalar(m: np.ndarray, tuning: TuningParams, objective: str) -> float:
    """Yield first: PENALTY x the failing share plus a tie-break below one sample's step; with every
    sample passing, the worst-case objective (below PENALTY, as in the worst-case score)."""
    per_sample = np.array([sum(violations(m[i:i + 1], tuning).values()) for i in range(m.shape[0])])
    failing = np.count_nonzero(per_sample > 0.0)
    if failing == 0:
        return objective_value(m, tuning, objective)
    step = PENALTY / m.shape[0]
    return PENALTY + step * failing + 0.9 * step * float(np.mean(per_sample)) / (1.0 + float(np.mean(per_sample)))
