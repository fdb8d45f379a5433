"""Step metrics: the one implementation, used by the engine's callers, the report and tuning.

For each step of the setpoint (a jump between two samples larger than
``STEP_THRESHOLD_FRACTION`` of the largest setpoint, and at least 1 N), over its hold
(until the next step or the end): rise time 10-90 % of the step size, overshoot in %
of the step size, 2 % settling time, steady-state error (mean over the last 10 % of
the hold), and the peaks of motor-shaft speed, current and voltage, and whether the
voltage limit was reached. Crossing times are interpolated linearly between samples.
Rising steps (apply) and falling steps (release) are reported separately.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

STEP_THRESHOLD_FRACTION = 0.02
SETTLING_BAND = 0.02


@dataclass(frozen=True)
class StepMetrics:
    direction: str            # "apply" (rising) or "release" (falling)
    t_step_s: float
    from_n: float
    to_n: float
    hold_s: float
    rise_time_s: float | None        # 10-90 % (90-10 % for a release)
    overshoot_pct: float
    settling_time_s: float | None    # 2 % band; None if not settled within the hold
    steady_state_error_n: float      # setpoint - force, mean over the last 10 % of the hold
    peak_motor_speed_radps: float
    peak_current_a: float
    peak_voltage_v: float
    voltage_limit_reached: bool

    def as_dict(self) -> dict:
        return asdict(self)


def find_steps(setpoint_n: np.ndarray) -> list[int]:
    """Indices k where the setpoint jumps between sample k-1 and k."""
    r = np.asarray(setpoint_n, dtype=float)
    if r.size < 2:
        return []
    scale = max(float(np.max(np.abs(r))), 1.0)
    jumps = np.abs(np.diff(r)) > max(STEP_THRESHOLD_FRACTION * scale, 1.0)
    return [int(i) + 1 for i in np.flatnonzero(jumps)]


def _first_crossing(t: np.ndarray, y: np.ndarray, level: float) -> float | None:
    """First time y reaches ``level`` from below, interpolated (y already normalized rising)."""
    above = np.flatnonzero(y >= level)
    if above.size == 0:
        return None
    j = int(above[0])
    if j == 0:
        return float(t[0])
    y0, y1 = y[j - 1], y[j]
    return float(t[j - 1] + (t[j] - t[j - 1]) * (level - y0) / (y1 - y0))


def step_metrics(t_s: np.ndarray, setpoint_n: np.ndarray, force_n: np.ndarray, voltage_cmd_v: np.ndarray,
                 current_a: np.ndarray, motor_speed_radps: np.ndarray, saturated: np.ndarray | None = None,
                 voltage_limit_v: float | None = None) -> list[StepMetrics]:
    """Metrics of every step found in the setpoint. ``saturated`` (or, failing it, |V| >= limit)
    tells whether the voltage limit was reached."""
    t = np.asarray(t_s, float)
    r = np.asarray(setpoint_n, float)
    y = np.asarray(force_n, float)
    v = np.asarray(voltage_cmd_v, float)
    cur = np.asarray(current_a, float)
    w = np.asarray(motor_speed_radps, float)
    idx = find_steps(r)
    out = []
    for n, k in enumerate(idx):
        end = idx[n + 1] if n + 1 < len(idx) else len(t)
        r0, r1 = float(r[k - 1]), float(r[k])
        size = r1 - r0
        sign = 1.0 if size > 0 else -1.0
        ts, ys = t[k - 1:end], y[k - 1:end]   # from the last sample before the jump
        t0 = float(t[k])
        # normalized response: 0 at the old level, 1 at the new one
        z = (ys - r0) / size
        t10, t90 = _first_crossing(ts, z, 0.1), _first_crossing(ts, z, 0.9)
        rise = (t90 - t10) if (t10 is not None and t90 is not None) else None
        overshoot = max(0.0, float(np.max(z[1:]) - 1.0) * 100.0) if z.size > 1 else 0.0
        outside = np.flatnonzero(np.abs(z[1:] - 1.0) > SETTLING_BAND) + 1
        if outside.size == 0:
            settling = 0.0
        elif outside[-1] == z.size - 1:
            settling = None
        else:
            j = int(outside[-1])
            # interpolate where the response enters the band for good
            zj, zj1 = z[j] - 1.0, z[j + 1] - 1.0
            edge = SETTLING_BAND if zj > 0 else -SETTLING_BAND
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


def metrics_of_result(result) -> list[StepMetrics]:
    """Step metrics of a SimResult (measured force, true motor speed)."""
    return step_metrics(result.t_s, result.setpoint_n, result.force_n, result.voltage_cmd_v,
                        result.current_a, result.omega_m_radps, result.saturated)


_COLUMNS = [("step", "{:>9}"), ("from N", "{:>8.0f}"), ("to N", "{:>8.0f}"), ("rise ms", "{:>8}"),
            ("OS %", "{:>6.2f}"), ("settle ms", "{:>9}"), ("sse N", "{:>7.2f}"), ("ω pk rad/s", "{:>10.1f}"),
            ("I pk A", "{:>7.2f}"), ("V pk V", "{:>7.2f}"), ("limit", "{:>5}")]


def format_table(steps: list[StepMetrics], notes: list[str] | None = None) -> str:
    """The step table; ``notes`` (one per step, e.g. the report's "ended by a fault") as a last column."""
    def ms(x):
        return "-" if x is None else f"{x * 1e3:.1f}"
    notes = list(notes) if notes is not None else [""] * len(steps)
    lines = []
    for title, kind in (("apply steps", "apply"), ("release steps", "release")):
        rows = [(s, note) for s, note in zip(steps, notes) if s.direction == kind]
        if not rows:
            continue
        lines.append(f"{title}:")
        lines.append(" ".join(f"{h:>{len(f.format(0) if 'f' in f else f.format(''))}}" for h, f in _COLUMNS)
                     + ("  note" if any(notes) else ""))
        for s, note in rows:
            vals = [f"{s.t_step_s:.3f}s", s.from_n, s.to_n, ms(s.rise_time_s), s.overshoot_pct, ms(s.settling_time_s),
                    s.steady_state_error_n, s.peak_motor_speed_radps, s.peak_current_a, s.peak_voltage_v,
                    "yes" if s.voltage_limit_reached else "no"]
            lines.append((" ".join(f.format(v) for (_, f), v in zip(_COLUMNS, vals)) + (f"  {note}" if note else "")))
    return "\n".join(lines) if lines else "no steps in the setpoint"
