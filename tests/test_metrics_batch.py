"""Batched step metrics (issue 21): ``step_metrics_batch`` over N loops, and the scalar
``step_metrics`` as that function with N = 1.

The independent reference is the scalar implementation as it was before the batch existed,
copied here verbatim (``_reference_step_metrics``). Tolerance: none. Every comparison is
bit-identical (floats compared by ``float.hex``, so -0.0 vs 0.0 would fail too): the batch does
the same IEEE operations in the same order per sample; |x| is replaced only by exact
equivalents (max |x| = max(max x, -min x); |x| >= c <=> x >= c or x <= -c); and the sums
(the steady-state error's mean, the tuning's integrals) run over C-ordered rows, which numpy
sums pairwise as it does a 1-D array (over a column-major (N, T) array it would not: last bits
differ, hence the "F" cases). The one deliberate difference: a NaN rise or settling time (from
NaN force samples) is None now (``test_nan_samples_give_none_not_nan``).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ewbd.config import load_config
from ewbd.engine import simulate
from ewbd.metrics import (StepMetrics, StepMetricsBatch, metrics_of_result, step_metrics, step_metrics_batch,
                          time_at_limit_batch, tracking_integrals_batch)
from ewbd.profiles import table_from_data
from ewbd.programmes import parse_programme

REF_THRESHOLD_FRACTION = 0.02
REF_BAND = 0.02


# ---------------------------------------------------------------------------------------------
# the reference: ewbd/metrics.py's scalar implementation before issue 21, verbatim


def _reference_find_steps(setpoint_n):
    r = np.asarray(setpoint_n, dtype=float)
    if r.size < 2:
        return []
    scale = max(float(np.max(np.abs(r))), 1.0)
    jumps = np.abs(np.diff(r)) > max(REF_THRESHOLD_FRACTION * scale, 1.0)
    return [int(i) + 1 for i in np.flatnonzero(jumps)]


def _reference_first_crossing(t, y, level):
    above = np.flatnonzero(y >= level)
    if above.size == 0:
        return None
    j = int(above[0])
    if j == 0:
        return float(t[0])
    y0, y1 = y[j - 1], y[j]
    return float(t[j - 1] + (t[j] - t[j - 1]) * (level - y0) / (y1 - y0))


def _reference_step_metrics(t_s, setpoint_n, force_n, voltage_cmd_v, current_a, motor_speed_radps, saturated=None,
                            voltage_limit_v=None):
    t = np.asarray(t_s, float)
    r = np.asarray(setpoint_n, float)
    y = np.asarray(force_n, float)
    v = np.asarray(voltage_cmd_v, float)
    cur = np.asarray(current_a, float)
    w = np.asarray(motor_speed_radps, float)
    idx = _reference_find_steps(r)
    out = []
    for n, k in enumerate(idx):
        end = idx[n + 1] if n + 1 < len(idx) else len(t)
        r0, r1 = float(r[k - 1]), float(r[k])
        size = r1 - r0
        sign = 1.0 if size > 0 else -1.0
        ts, ys = t[k - 1:end], y[k - 1:end]
        t0 = float(t[k])
        z = (ys - r0) / size
        t10, t90 = _reference_first_crossing(ts, z, 0.1), _reference_first_crossing(ts, z, 0.9)
        rise = (t90 - t10) if (t10 is not None and t90 is not None) else None
        overshoot = max(0.0, float(np.max(z[1:]) - 1.0) * 100.0) if z.size > 1 else 0.0
        outside = np.flatnonzero(np.abs(z[1:] - 1.0) > REF_BAND) + 1
        if outside.size == 0:
            settling = 0.0
        elif outside[-1] == z.size - 1:
            settling = None
        else:
            j = int(outside[-1])
            zj, zj1 = z[j] - 1.0, z[j + 1] - 1.0
            edge = REF_BAND if zj > 0 else -REF_BAND
            frac = (edge - zj) / (zj1 - zj) if zj1 != zj else 1.0
            settling = float(ts[j] + (ts[j + 1] - ts[j]) * frac - t0)
        hold = slice(k, end)
        last = max(1, int(math.ceil(0.1 * (end - k))))
        sse = float(np.mean(r[end - last:end] - y[end - last:end]))
        if saturated is not None:
            limited = bool(np.any(np.asarray(saturated)[hold]))
        else:
            limited = bool(voltage_limit_v is not None and np.any(np.abs(v[hold]) >= voltage_limit_v - 1e-9))
        out.append(StepMetrics(
            direction="apply" if sign > 0 else "release", t_step_s=t0, from_n=r0, to_n=r1,
            hold_s=float(t[end - 1] - t[k]) if end > k else 0.0,
            rise_time_s=rise, overshoot_pct=overshoot, settling_time_s=settling, steady_state_error_n=sse,
            peak_motor_speed_radps=float(np.max(np.abs(w[hold]))), peak_current_a=float(np.max(np.abs(cur[hold]))),
            peak_voltage_v=float(np.max(np.abs(v[hold]))), voltage_limit_reached=limited))
    return out


def _reference_tune_extras(res, t_step_s, size_n, dt):
    """ewbd/tools/tune.py Evaluator.evaluate's time at limit, ITAE and IAE, verbatim."""
    time_at_limit = float(np.count_nonzero(res.saturated)) * dt
    after = res.t_s >= t_step_s - 1e-12
    t = res.t_s[after] - t_step_s
    e = np.abs(res.setpoint_n[after] - res.force_n[after]) / abs(size_n)
    return time_at_limit, float(np.sum(t * e) * dt), float(np.sum(e) * dt)


# ---------------------------------------------------------------------------------------------
# helpers


def _bits(m: StepMetrics) -> dict:
    """Every field, floats by their exact bits (hex), types kept: equal dicts are bit-identical metrics."""
    return {k: (v.hex() if isinstance(v, float) else v, type(v).__name__) for k, v in m.as_dict().items()}


def _signals(res, saturated=True):
    return (res.t_s, res.setpoint_n, res.force_n, res.voltage_cmd_v, res.current_a, res.omega_m_radps,
            res.saturated if saturated else None)


RELEASE_TABLE = {"points": [[0, 0], [0.1, 0], [0.1, 8000], [1.2, 8000], [1.2, 3000], [2.4, 3000], [2.4, 0],
                            [3.6, 0]]}

#: real engine runs: (overrides, profile spec or table)
RUNS = {
    "default step": ([], "step:10217@0.1"),
    "small step": ([], "step:1000"),
    "programme": ([], "programme"),
    "programme, the robust gains of before ea497df at mu 0.45": (["plant.mu=0.45", "controller.kp=0.00086435", "controller.ki=0.0024529",
                                            "controller.kd=7.0934e-05", "controller.tf=0.0038843",
                                            "controller.setpoint_weight=0.64938"], "programme"),
    "releases to a lower level and to zero": ([], RELEASE_TABLE),
    "saturating, anti-windup clamping": (["controller.kp=2e-3", "controller.anti_windup=clamping"], "step:10217"),
    "saturating, no anti-windup": (["controller.kp=2e-3", "controller.ki=3e-3"], RELEASE_TABLE),
    "air gap": (["plant.air_gap_enabled=true"], RELEASE_TABLE),
    "air gap, programme": (["plant.air_gap_enabled=true"], "programme"),
    "sensor noise": (["sensors.load_cell_noise_std_n=30", "sensors.current_noise_std_a=0.05"], "programme"),
}


def _profile(spec):
    return table_from_data(spec, "release table") if isinstance(spec, dict) else parse_programme(spec)


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name, (overrides, spec) in RUNS.items():
        config, _ = load_config(None, overrides)
        out[name] = simulate(config, _profile(spec))
    return out


# ---------------------------------------------------------------------------------------------
# the scalar function is unchanged


@pytest.mark.parametrize("name", list(RUNS))
@pytest.mark.parametrize("saturated", [True, False], ids=["saturated", "voltage-limit"])
def test_scalar_equals_the_reference_bit_for_bit_on_engine_runs(runs, name, saturated):
    res = runs[name]
    args = _signals(res, saturated)
    limit = None if saturated else 12.0
    new, ref = step_metrics(*args, voltage_limit_v=limit), _reference_step_metrics(*args, voltage_limit_v=limit)
    assert ref  # every run has steps
    assert [_bits(m) for m in new] == [_bits(m) for m in ref]


def test_the_runs_cover_the_cases(runs):
    """The runs above are not all alike: releases, limits reached and not, unsettled holds."""
    steps = [m for name in RUNS for m in _reference_step_metrics(*_signals(runs[name]))]
    assert {m.direction for m in steps} == {"apply", "release"}
    assert {m.voltage_limit_reached for m in steps} == {True, False}
    assert any(m.to_n != 0.0 and m.from_n != 0.0 for m in steps)   # 8000 -> 3000
    assert any(m.settling_time_s is None for m in steps) and any(m.settling_time_s is not None for m in steps)


def test_metrics_of_result_is_the_scalar_function(runs):
    res = runs["programme"]
    assert [_bits(m) for m in metrics_of_result(res)] == [_bits(m) for m in _reference_step_metrics(*_signals(res))]


# ---------------------------------------------------------------------------------------------
# the batch: row i is the scalar metrics of loop i


def _batch_runs(overrides_per_loop, spec):
    prof = _profile(spec)
    return [simulate(load_config(None, o)[0], prof) for o in overrides_per_loop]


def _stack(results, saturated=True, order="C"):
    """The loops' signals as (N, T) arrays; order "F": column-major, as a transposed (T, N) array is."""
    base = results[0]
    def rows(f):
        return np.asarray(np.stack([getattr(r, f) for r in results]), order=order)
    return (base.t_s, base.setpoint_n, *(rows(f) for f in ("force_n", "voltage_cmd_v", "current_a", "omega_m_radps")),
            rows("saturated") if saturated else None)


LOOPS = [[f"plant.mu={mu}", f"controller.kp={kp}"] for mu in (0.35, 0.40, 0.45) for kp in (2.0e-4, 2.89e-4, 6e-4)]
LOOPS += [["controller.kp=2e-3", "controller.ki=3e-3"], ["plant.air_gap_enabled=true"]]


@pytest.mark.parametrize("spec", ["step:10217", RELEASE_TABLE], ids=["full step", "release table"])
@pytest.mark.parametrize("saturated", [True, False], ids=["saturated", "voltage-limit"])
@pytest.mark.parametrize("order", ["C", "F"])
def test_batch_rows_equal_the_scalar_and_the_reference(spec, saturated, order):
    results = _batch_runs(LOOPS, spec)
    limit = None if saturated else 12.0
    batches = step_metrics_batch(*_stack(results, saturated, order), voltage_limit_v=limit)
    assert all(isinstance(b, StepMetricsBatch) and len(b) == len(LOOPS) for b in batches)
    for i, res in enumerate(results):
        ref = _reference_step_metrics(*_signals(res, saturated), voltage_limit_v=limit)
        assert [_bits(b.row(i)) for b in batches] == [_bits(m) for m in ref]
    # the loops differ: a batch of copies would pass the check above too
    assert len({float(x) for x in batches[0].overshoot_pct}) == len(LOOPS)


def test_batch_arrays_hold_nan_where_the_scalar_says_none():
    t, r = _synthetic_step()
    y = np.stack([np.where(r > 0, 400.0, 0.0), _first_order(t, r)])   # row 0 stops at 40 %
    [b] = step_metrics_batch(t, r, y, *(np.zeros_like(y),) * 3)
    assert np.isnan(b.rise_time_s[0]) and np.isnan(b.settling_time_s[0])
    assert b.row(0).rise_time_s is None and b.row(0).settling_time_s is None
    assert np.isfinite(b.rise_time_s[1]) and b.row(1).rise_time_s == float(b.rise_time_s[1])
    assert b.rise_time_s.shape == b.voltage_limit_reached.shape == (2,) and b.voltage_limit_reached.dtype == bool


def test_batch_arrays_are_read_only():
    t, r = _synthetic_step()
    y = _first_order(t, r)[np.newaxis]
    [b] = step_metrics_batch(t, r, y, y, y, y)
    with pytest.raises(ValueError):
        b.overshoot_pct[0] = 1.0


def test_nan_samples_give_none_not_nan():
    """The one change from the reference: its NaN rise time (a NaN sample just below 90 %) is None."""
    t, r = _synthetic_step()
    y = _first_order(t, r)
    y[int(np.argmax(y >= 900.0)) - 1] = np.nan
    z = np.zeros_like(t)
    [ref], [new] = _reference_step_metrics(t, r, y, z, z, z), step_metrics(t, r, y, z, z, z)
    assert math.isnan(ref.rise_time_s) and new.rise_time_s is None
    assert _bits(replace(ref, rise_time_s=None)) == _bits(new)


# ---------------------------------------------------------------------------------------------
# edge cases, synthetic, each against the reference


def _synthetic_step(level_n=1000.0, at_s=0.1, dt=1e-3, end_s=1.0):
    t = np.arange(0.0, end_s, dt)
    return t, np.where(t >= at_s - 1e-12, level_n, 0.0)


def _first_order(t, r, tau=0.05, at_s=0.1):
    return np.where(r > 0, r * (1 - np.exp(-(t - at_s + 1e-3) / tau)), 0.0)


def _cases():
    t, r = _synthetic_step()
    z = np.zeros_like(t)
    fo = _first_order(t, r)
    ringing = np.where(r > 0, 1000.0 + 100.0 * (-1.0) ** np.arange(t.size), 0.0)   # +-10 % to the end
    fall = 1000.0 - _first_order(t, r)                                               # a falling step
    v = np.where(r > 0, 12.0 * np.exp(-(t - 0.1) / 0.01), 0.0)
    return {
        "never reaches 90 %": (t, r, np.where(r > 0, 0.6 * fo, 0.0), z, z, z, None, None),
        "never settles": (t, r, ringing, z, z, z, None, None),
        "settled at once (0.0)": (t, r, r.copy(), z, z, z, None, None),
        "above 10 % before the step (j == 0)": (t, r, np.where(r > 0, fo, 150.0), z, z, z, None, None),
        "falling step": (t, 1000.0 - r, fall, -v, -fo / 100, -fo, None, 12.0),
        "voltage limit without saturated": (t, r, fo, v, fo / 100, fo, None, 12.0),
        "voltage just below the limit": (t, r, fo, v * (1 - 1e-6), fo / 100, fo, None, 12.0),
        "saturated given, limit not looked at": (t, r, fo, v, z, z, np.zeros(t.size, bool), 1.0),
        "saturated given and set": (t, r, fo, v, z, z, v >= 11.0, None),
        "no limit given": (t, r, fo, v, z, z, None, None),
        "two steps": (t, np.where(t >= 0.5, 0.0, r), np.where(t >= 0.5, 0.0, fo), z, z, z, None, None),
        "signed zeros in the peaks": (t, r, fo, -0.0 * v, z, -0.0 * z, None, None),   # |x| is never -0.0
    }


@pytest.mark.parametrize("case", list(_cases()))
def test_edge_cases_equal_the_reference(case):
    *sig, limit = _cases()[case]
    ref = _reference_step_metrics(*sig, voltage_limit_v=limit)
    assert [_bits(m) for m in step_metrics(*sig, voltage_limit_v=limit)] == [_bits(m) for m in ref]


def test_edge_cases_say_what_they_are_named():
    c = _cases()

    def one(name):   # the first step
        *sig, limit = c[name]
        return _reference_step_metrics(*sig, voltage_limit_v=limit)[0]
    assert one("never reaches 90 %").rise_time_s is None
    assert one("never settles").settling_time_s is None and one("never settles").rise_time_s is not None
    assert one("settled at once (0.0)").settling_time_s == 0.0
    assert one("falling step").direction == "release"
    assert one("voltage limit without saturated").voltage_limit_reached
    assert not one("voltage just below the limit").voltage_limit_reached
    assert not one("saturated given, limit not looked at").voltage_limit_reached
    assert one("saturated given and set").voltage_limit_reached
    assert one("signed zeros in the peaks").peak_current_a == 0.0
    assert not one("no limit given").voltage_limit_reached


def test_edge_cases_batched_together_equal_each_alone():
    """Rows of different shapes of response in one batch (one shared setpoint, one limit)."""
    c = _cases()
    t, r = _synthetic_step()
    names = ["never reaches 90 %", "never settles", "settled at once (0.0)", "above 10 % before the step (j == 0)",
             "voltage limit without saturated", "voltage just below the limit", "signed zeros in the peaks"]
    rows = [c[n] for n in names]
    batch = step_metrics_batch(t, r, *(np.stack([np.asarray(s[i], float) for s in rows]) for i in (2, 3, 4, 5)),
                               voltage_limit_v=12.0)
    for i, s in enumerate(rows):
        ref = _reference_step_metrics(*s[:6], voltage_limit_v=12.0)
        assert [_bits(b.row(i)) for b in batch] == [_bits(m) for m in ref], names[i]


def test_no_steps():
    t = np.arange(0.0, 1.0, 1e-3)
    flat = np.full_like(t, 500.0)
    y = np.stack([flat, flat + 1.0])
    assert step_metrics_batch(t, flat, y, y, y, y) == []
    assert step_metrics(t, flat, flat, flat, flat, flat) == [] == _reference_step_metrics(t, flat, flat, flat, flat,
                                                                                          flat)
    assert step_metrics([0.0], [0.0], [0.0], [0.0], [0.0], [0.0]) == []


def test_shapes_that_do_not_match_are_refused_naming_the_signal():
    t, r = _synthetic_step()
    y = np.zeros((3, t.size))
    with pytest.raises(ValueError, match="current_a"):
        step_metrics_batch(t, r, y, y, y[:2], y)
    with pytest.raises(ValueError, match="force_n"):
        step_metrics_batch(t, r, y[0], y, y, y)
    with pytest.raises(ValueError, match="saturated"):
        step_metrics_batch(t, r, y, y, y, y, saturated=np.zeros((3, t.size - 1), bool))


# ---------------------------------------------------------------------------------------------
# the tuning's extras: the same numbers as tune.py's Evaluator computes today


@pytest.mark.parametrize("order", ["C", "F"])
def test_tracking_integrals_and_time_at_limit_equal_the_tuning_formulas(order):
    results = _batch_runs(LOOPS, "step:10217")
    dt = results[0].t_s[1] - results[0].t_s[0]
    [s] = [m for m in metrics_of_result(results[0]) if m.direction == "apply"]
    size = s.to_n - s.from_n
    t, r, y, *_rest, sat = _stack(results, order=order)
    itae, iae = tracking_integrals_batch(t, r, y, s.t_step_s, size, dt)
    at_limit = time_at_limit_batch(sat, dt)
    for i, res in enumerate(results):
        ref = _reference_tune_extras(res, s.t_step_s, size, dt)
        assert (float(at_limit[i]).hex(), float(itae[i]).hex(), float(iae[i]).hex()) == tuple(x.hex() for x in ref)
    assert np.ptp(itae) > 0 and np.any(at_limit > 0) and np.any(at_limit == 0)
