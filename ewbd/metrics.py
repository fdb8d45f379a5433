"""Step metrics: the one implementation, used by the engine's callers, the report and tuning.

For each step of the setpoint (a jump between two samples larger than
``STEP_THRESHOLD_FRACTION`` of the largest setpoint, and at least 1 N), over its hold
(until the next step or the end): rise time 10-90 % of the step size, overshoot in %
of the step size, 2 % settling time, steady-state error (mean over the last 10 % of
the hold), and the peaks of motor-shaft speed, current and voltage, and whether the
voltage limit was reached. Crossing times are interpolated linearly between samples.
Rising steps (apply) and falling steps (release) are reported separately.

The rule: one definition, batched. ``step_metrics_batch`` measures N closed loops that share
one setpoint (arrays (N, T)) at once; the scalar ``step_metrics`` is that function with N = 1,
so there is no second implementation. The tuning's integrals (``tracking_integrals_batch``,
``time_at_limit_batch``) live here for the same reason.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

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


#: the fields every loop of a batch shares (the setpoint is shared), scalars in StepMetricsBatch
SHARED_FIELDS = ("direction", "t_step_s", "from_n", "to_n", "hold_s")


@dataclass(frozen=True, eq=False)   # eq=False: arrays have no truth value to compare by
class StepMetricsBatch:
    """One step measured on N loops: StepMetrics' fields, the per-loop ones as read-only arrays
    of shape (N,).

    ``rise_time_s`` and ``settling_time_s`` hold NaN where StepMetrics has None. (So a NaN that
    comes from NaN samples in the force, which the scalar code before the batch returned as a
    NaN time, now reads as None: not measured.)"""

    direction: str
    t_step_s: float
    from_n: float
    to_n: float
    hold_s: float
    rise_time_s: np.ndarray
    overshoot_pct: np.ndarray
    settling_time_s: np.ndarray
    steady_state_error_n: np.ndarray
    peak_motor_speed_radps: np.ndarray
    peak_current_a: np.ndarray
    peak_voltage_v: np.ndarray
    voltage_limit_reached: np.ndarray   # bool

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name not in SHARED_FIELDS:
                getattr(self, f.name).flags.writeable = False

    def __len__(self) -> int:
        return int(self.overshoot_pct.shape[0])

    def row(self, i: int) -> StepMetrics:
        """Loop i's StepMetrics (NaN -> None for the rise and settling times)."""
        def opt(x: float) -> float | None:
            return None if math.isnan(x) else x
        per_loop = {f.name: getattr(self, f.name)[i].item() for f in fields(self) if f.name not in SHARED_FIELDS}
        per_loop["rise_time_s"] = opt(per_loop["rise_time_s"])
        per_loop["settling_time_s"] = opt(per_loop["settling_time_s"])
        return StepMetrics(**{name: getattr(self, name) for name in SHARED_FIELDS}, **per_loop)


def find_steps(setpoint_n: np.ndarray) -> list[int]:
    """Indices k where the setpoint jumps between sample k-1 and k."""
    r = np.asarray(setpoint_n, dtype=float)
    if r.size < 2:
        return []
    scale = max(float(np.max(np.abs(r))), 1.0)
    jumps = np.abs(np.diff(r)) > max(STEP_THRESHOLD_FRACTION * scale, 1.0)
    return [int(i) + 1 for i in np.flatnonzero(jumps)]


def _first_crossings(t: np.ndarray, z: np.ndarray, level: float) -> np.ndarray:
    """Per row, the first time z reaches ``level`` from below, interpolated; NaN if never
    (z normalized rising, shape (N, L); t shape (L,))."""
    rows = np.arange(z.shape[0])
    j = np.argmax(z >= level, axis=1)
    reached = z[rows, j] >= level
    jm = np.maximum(j - 1, 0)
    z0, z1 = z[rows, jm], z[rows, j]
    with np.errstate(all="ignore"):   # rows where j == 0 divide 0 by 0: replaced below
        tc = t[jm] + (t[j] - t[jm]) * (level - z0) / (z1 - z0)
    tc = np.where(j == 0, t[0], tc)
    return np.where(reached, tc, np.nan)


def _settling_times(t: np.ndarray, z: np.ndarray, t0: float) -> np.ndarray:
    """Per row, when z (normalized, shape (N, L), z[:, 0] the sample before the step) enters the
    2 % band for good, from t0: 0.0 if never outside it after the step, NaN if still outside at
    the last sample. Overwrites z[:, 1:] (with z - 1) to spare an (N, L) temporary."""
    d = z[:, 1:]
    d -= 1.0
    outside = (d > SETTLING_BAND) | (d < -SETTLING_BAND)   # |d| > band, without a float temporary
    rows, m = np.arange(z.shape[0]), d.shape[1]
    last = m - 1 - np.argmax(outside[:, ::-1], axis=1)     # index in d of the last sample outside
    ever = outside[rows, last]
    dj, dj1 = d[rows, last], d[rows, np.minimum(last + 1, m - 1)]
    edge = np.where(dj > 0, SETTLING_BAND, -SETTLING_BAND)
    with np.errstate(all="ignore"):   # equal neighbours: frac 1.0, as below
        frac = np.where(dj1 != dj, (edge - dj) / (dj1 - dj), 1.0)
    tj, tj1 = t[last + 1], t[np.minimum(last + 2, m)]      # t is z's time base: z index = d index + 1
    settling = tj + (tj1 - tj) * frac - t0
    settling = np.where(last == m - 1, np.nan, settling)
    return np.where(ever, settling, 0.0)


def _abs_peak(x: np.ndarray) -> np.ndarray:
    """max |x| per row, exactly, without an |x| temporary (+ 0.0 turns a -0.0 into 0.0 as abs would)."""
    return np.maximum(np.max(x, axis=1), -np.min(x, axis=1)) + 0.0


def _limit_reached(v: np.ndarray, saturated: np.ndarray | None, voltage_limit_v: float | None) -> np.ndarray:
    """Per row: any sample saturated or, without ``saturated``, |V| >= limit (v, saturated: the hold)."""
    if saturated is not None:
        return np.any(saturated, axis=1)
    if voltage_limit_v is None:
        return np.zeros(v.shape[0], dtype=bool)
    lim = voltage_limit_v - 1e-9
    return np.any(v >= lim, axis=1) | np.any(v <= -lim, axis=1)   # |v| >= lim, exactly


def _row_major(ufunc: np.ufunc, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """ufunc(a, b) into a C-ordered (N, L) array. Why: numpy sums a row pairwise only when the
    row is contiguous; so a row's sum or mean is then bit-identical to that of the 1-D signal,
    whatever the inputs' layout (y[:, mask] and transposed (T, N) arrays are column-major)."""
    out = np.empty(np.broadcast_shapes(np.shape(a), np.shape(b)))
    return ufunc(a, b, out=out)


def _step_batch(t, r, y, v, cur, w, saturated, voltage_limit_v, k: int, end: int) -> StepMetricsBatch:
    """The metrics of the step at index k, whose hold ends before index ``end``, for every row."""
    r0, r1 = float(r[k - 1]), float(r[k])
    size = r1 - r0
    t0 = float(t[k])
    ts = t[k - 1:end]                      # from the last sample before the jump
    z = y[:, k - 1:end] - r0               # normalized response: 0 at the old level, 1 at the new one
    z /= size
    rise = _first_crossings(ts, z, 0.9) - _first_crossings(ts, z, 0.1)   # NaN if either is
    excess = (np.max(z[:, 1:], axis=1) - 1.0) * 100.0
    overshoot = np.where(excess > 0.0, excess, 0.0)   # max(0, x), which also maps NaN to 0
    settling = _settling_times(ts, z, t0)
    del z
    last = max(1, int(math.ceil(0.1 * (end - k))))
    sse = np.mean(_row_major(np.subtract, r[end - last:end], y[:, end - last:end]), axis=1)
    hold = slice(k, end)
    limited = _limit_reached(v[:, hold], None if saturated is None else saturated[:, hold], voltage_limit_v)
    return StepMetricsBatch(
        direction="apply" if size > 0 else "release", t_step_s=t0, from_n=r0, to_n=r1,
        hold_s=float(t[end - 1] - t[k]) if end > k else 0.0,
        rise_time_s=rise, overshoot_pct=overshoot, settling_time_s=settling, steady_state_error_n=sse,
        peak_motor_speed_radps=_abs_peak(w[:, hold]), peak_current_a=_abs_peak(cur[:, hold]),
        peak_voltage_v=_abs_peak(v[:, hold]), voltage_limit_reached=limited)


def _batch_array(name: str, x, shape: tuple[int | None, ...], dtype=float) -> np.ndarray:
    """``x`` as an array of ``shape`` (None: any length), or ValueError naming it (a caller's bug)."""
    a = np.asarray(x, dtype)
    if a.ndim != len(shape) or any(want is not None and got != want for got, want in zip(a.shape, shape)):
        raise ValueError(f"step metrics: {name} has shape {a.shape}, expected {shape}")
    return a


def step_metrics_batch(t_s: np.ndarray, setpoint_n: np.ndarray, force_n: np.ndarray, voltage_cmd_v: np.ndarray,
                       current_a: np.ndarray, motor_speed_radps: np.ndarray, saturated: np.ndarray | None = None,
                       voltage_limit_v: float | None = None) -> list[StepMetricsBatch]:
    """Metrics of every step of the shared setpoint (T,) for N loops: force, voltage, current,
    speed and ``saturated`` are (N, T). ``saturated`` (or, failing it, |V| >= limit) tells whether
    the voltage limit was reached."""
    t = _batch_array("t_s", t_s, (None,))
    n_t = t.shape[0]
    r = _batch_array("setpoint_n", setpoint_n, (n_t,))
    y = _batch_array("force_n", force_n, (None, n_t))
    shape = y.shape
    v = _batch_array("voltage_cmd_v", voltage_cmd_v, shape)
    cur = _batch_array("current_a", current_a, shape)
    w = _batch_array("motor_speed_radps", motor_speed_radps, shape)
    sat = None if saturated is None else _batch_array("saturated", saturated, shape, None)
    idx = find_steps(r)
    return [_step_batch(t, r, y, v, cur, w, sat, voltage_limit_v, k, idx[n + 1] if n + 1 < len(idx) else n_t)
            for n, k in enumerate(idx)]


def step_metrics(t_s: np.ndarray, setpoint_n: np.ndarray, force_n: np.ndarray, voltage_cmd_v: np.ndarray,
                 current_a: np.ndarray, motor_speed_radps: np.ndarray, saturated: np.ndarray | None = None,
                 voltage_limit_v: float | None = None) -> list[StepMetrics]:
    """Metrics of every step found in the setpoint: ``step_metrics_batch`` of one loop."""
    def one(x):
        return None if x is None else np.asarray(x)[np.newaxis]
    batches = step_metrics_batch(t_s, setpoint_n, one(force_n), one(voltage_cmd_v), one(current_a),
                                 one(motor_speed_radps), one(saturated), voltage_limit_v)
    return [b.row(0) for b in batches]


def time_at_limit_batch(saturated: np.ndarray, dt_s: float) -> np.ndarray:
    """Per loop (saturated (N, T)), the time spent saturated: the count of saturated samples * dt."""
    return np.count_nonzero(np.asarray(saturated), axis=1).astype(float) * dt_s


def tracking_integrals_batch(t_s: np.ndarray, setpoint_n: np.ndarray, force_n: np.ndarray, t_step_s: float,
                             size_n: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """ITAE (s^2) and IAE (s) per loop from the step at ``t_step_s`` to the end, the error
    |setpoint - force| normalized by the step size ``size_n``; force (N, T)."""
    t = _batch_array("t_s", t_s, (None,))
    r = _batch_array("setpoint_n", setpoint_n, (t.shape[0],))
    y = _batch_array("force_n", force_n, (None, t.shape[0]))
    after = np.flatnonzero(t >= t_step_s - 1e-12)
    if after.size and after[-1] - after[0] + 1 == after.size:   # a time base rises: a slice, no copy of y
        after = slice(int(after[0]), int(after[-1]) + 1)
    e = _row_major(np.subtract, r[after], y[:, after])
    np.abs(e, out=e)
    e /= abs(size_n)
    iae = np.sum(e, axis=1) * dt_s
    e *= t[after] - t_step_s
    return np.sum(e, axis=1) * dt_s, iae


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
