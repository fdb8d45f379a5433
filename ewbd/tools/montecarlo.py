"""``ewbd robustness --monte-carlo N``: the configured controller over production tolerances.

One rule: every sample is judged, none is dropped. A sample is simulated (the full step as
tuning scores it), measured by the one step-metrics definition and held to the tuning's
targets; a sample whose wedge self-locks (mu >= tan alpha), or whose screw does
(``screw_self_locking``: a back-driven efficiency <= 0), is not simulated and fails with that
reason; one whose run leaves the safety limits or goes non-finite fails as a fault, as the
daemon would stop it; one whose plant self-locks during the run (``plant_self_locked``: a hot
pad's mu reached tan alpha) fails with that reason, unmeasured (the run ended there).

The engine: the batched one (``simulate_batch``, the linear model) while no plant extension is
on; with one on (``PlantParams.extensions_on``; a tolerance on an extension's key needs it on,
``ewbd.tools.tolerances``) the batched engine refuses (``BatchRefused``) and each sample runs on
the scalar engine (``simulate``) instead, on its config built through the one schema: same
seeding, same metrics, same report, which names the engine. The samples come from
``ewbd.tools.tolerances`` (seeded by index), in chunks that ``ewbd.tools.distribute`` runs
here, on a process pool or on Dask; results do not depend on either.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import numpy as np

from ewbd.config import EwbdConfig
from ewbd.profiles import Profile
from ewbd.tools.tolerances import Tolerance, draw

#: the per-sample metrics of the sweep, with the tuning target each is held to (None: reported only)
METRICS = {"rise_time_s": "max_rise_time_s", "overshoot_pct": "max_overshoot_pct",
           "settling_time_s": "max_settling_time_s", "sse_pct": "max_steady_state_error_pct",
           "peak_voltage_v": "max_voltage_v", "time_at_limit_s": "max_time_at_limit_s",
           "peak_current_a": None, "peak_motor_speed_radps": None}
SIGNALS = ("force_n", "current_a", "voltage_cmd_v", "omega_m_radps", "saturated", "encoder_angle_rad")
CHUNK_SAMPLES = 1000   # (T, chunk) arrays of the recorded signals: ~100 MB a chunk at 2.1 s, 1 kHz
#: the scalar engine's chunk: ~0.5 s of work each at 2.1 s per sample, enough chunks to keep every
#: worker busy and the progress bar moving (its per-chunk cost is a small share of that)
SCALAR_CHUNK_SAMPLES = 25
CONFIDENCE = 0.95


@dataclass(frozen=True)
class Sweep:
    """What every chunk needs (picklable: it travels to worker processes)."""

    config: EwbdConfig
    profile: Profile
    tolerances: tuple[Tolerance, ...]
    seed: int

    @property
    def extensions_on(self) -> list[str]:
        """The plant extensions on (then every sample runs on the scalar engine)."""
        return self.config.plant.extensions_on


def engine_of(config: EwbdConfig) -> dict:
    """Which engine the sweep runs on, and why."""
    on = config.plant.extensions_on
    return {"kind": "scalar" if on else "batched", "extensions_on": on}


def run_chunk(sweep: Sweep, chunk: tuple[int, int]) -> dict[str, np.ndarray]:
    """Samples chunk[0]..chunk[1]-1: their values, metrics (NaN: not measured) and failure reasons."""
    start, stop = chunk
    n = stop - start
    values = draw(list(sweep.tolerances), sweep.seed, start, stop)
    out = {"index": np.arange(start, stop), **{f"value:{k}": v for k, v in values.items()},
           **{m: np.full(n, np.nan) for m in METRICS}, "reason": np.full(n, "", dtype=object)}
    locked = _self_locking(sweep.config, values)
    out["reason"][locked] = "self_locking"
    screw = ~locked & _screw_self_locking(sweep.config, values)
    out["reason"][screw] = "screw_self_locking"
    run = ~locked & ~screw
    if run.any():
        with np.errstate(all="ignore"):
            if sweep.extensions_on:
                _run_scalar(sweep, values, np.flatnonzero(run), out)
            else:
                _run_batched(sweep, values, run, out)
    return out


def _run_batched(sweep: Sweep, values: dict[str, np.ndarray], run: np.ndarray, out: dict) -> None:
    """The samples ``run`` (a mask) in one ``simulate_batch``."""
    from ewbd.engine import simulate_batch
    by_section = {"plant": {}, "sensors": {}}
    for t in sweep.tolerances:
        by_section[t.section][t.name] = values[t.key][run]
    res = simulate_batch(sweep.config, sweep.profile, int(run.sum()), signals=SIGNALS, **by_section)
    _store(out, run, _measure(sweep.config, res))


def _run_scalar(sweep: Sweep, values: dict[str, np.ndarray], rows: np.ndarray, out: dict) -> None:
    """The samples ``rows`` (chunk positions) one by one on ``simulate``; the runs that reach the
    profile's end measured together, as the batched path measures its batch."""
    from ewbd.engine import BatchResult, simulate
    whole, results = [], []
    for j in rows:
        res = simulate(sample_config(sweep.config, sweep.tolerances, values, int(j)), sweep.profile)
        if res.fault is None:
            whole.append(j)
            results.append(res)
            continue
        # the run ended early: a safety limit it crossed before the end is what the daemon would
        # have stopped it for; else the plant's own fault
        partial = BatchResult(res.rate_hz, res.t_s, res.setpoint_n, {s: getattr(res, s)[None] for s in SIGNALS})
        out["reason"][j] = _faults(sweep.config, partial)[0] or res.fault
    if results:
        first = results[0]
        batch = BatchResult(first.rate_hz, first.t_s, first.setpoint_n,
                            {s: np.stack([getattr(r, s) for r in results]) for s in SIGNALS})
        _store(out, np.asarray(whole), _measure(sweep.config, batch))


def _store(out: dict, where: np.ndarray, measured: dict[str, np.ndarray]) -> None:
    for m, v in measured.items():
        if m == "reason":
            out["reason"][where] = v
        else:
            out[m][where] = v


def sample_config(config: EwbdConfig, tolerances: tuple[Tolerance, ...], values: dict[str, np.ndarray],
                  j: int) -> EwbdConfig:
    """The config of the chunk's sample j: the tolerances' keys set to its values, validated by the
    one schema (as ``--set`` with those values would be)."""
    from ewbd.config import build_config
    data = config.model_dump()
    for t in tolerances:
        data[t.section][t.name] = float(values[t.key][j])
    return build_config(data, "Monte Carlo sample")


def _self_locking(config: EwbdConfig, values: dict[str, np.ndarray]) -> np.ndarray:
    n = len(next(iter(values.values()))) if values else 0
    mu = values.get("plant.mu", np.full(n, config.plant.mu))
    alpha = values.get("plant.alpha_deg", np.full(n, config.plant.alpha_deg))
    return mu >= np.tan(np.radians(alpha))


def _screw_self_locking(config: EwbdConfig, values: dict[str, np.ndarray]) -> np.ndarray:
    """With the screw's efficiency by direction: the samples whose back-driven efficiency is <= 0
    (the schema refuses such a screw: 0 V would not release the brake)."""
    from sim_backend.friction import back_driven_efficiency
    n = len(next(iter(values.values()))) if values else 0
    p = config.plant
    if not p.screw_efficiency_by_direction:
        return np.zeros(n, bool)

    def key(name: str) -> np.ndarray:
        return values.get(f"plant.{name}", np.full(n, getattr(p, name)))
    eff, lead, diameter = key("screw_efficiency"), key("lead_m"), key("screw_mean_diameter_m")
    return np.array([back_driven_efficiency(float(e), float(a), float(d)) <= 0
                     for e, a, d in zip(eff, lead, diameter)], bool)


def _measure(config: EwbdConfig, res) -> dict[str, np.ndarray]:
    """The sweep's metrics of the first apply step, and each sample's fault (or "")."""
    from ewbd.metrics import step_metrics_batch, time_at_limit_batch
    [step] = [s for s in step_metrics_batch(res.t_s, res.setpoint_n, res.force_n, res.voltage_cmd_v,
                                            res.current_a, res.omega_m_radps, res.saturated)
              if s.direction == "apply"][:1]
    size = step.to_n - step.from_n
    out = {"rise_time_s": np.where(np.isnan(step.rise_time_s), np.inf, step.rise_time_s),
           "overshoot_pct": np.asarray(step.overshoot_pct, float),
           "settling_time_s": np.where(np.isnan(step.settling_time_s), np.inf, step.settling_time_s),
           "sse_pct": np.abs(step.steady_state_error_n) / abs(size) * 100.0,
           "peak_voltage_v": np.asarray(step.peak_voltage_v, float),
           "time_at_limit_s": time_at_limit_batch(res.saturated, config.dt_s),
           "peak_current_a": np.asarray(step.peak_current_a, float),
           "peak_motor_speed_radps": np.asarray(step.peak_motor_speed_radps, float)}
    out["reason"] = _faults(config, res)
    return out


def _faults(config: EwbdConfig, res) -> np.ndarray:
    """The first safety limit each sample's run crosses (the daemon's ``limit`` and ``non_finite``
    detections on the signals they watch), "" for none."""
    s = config.safety
    angle = res.encoder_angle_rad
    checks = [("non_finite", ~np.isfinite(res.force_n).all(axis=1) | ~np.isfinite(res.current_a).all(axis=1)),
              ("limit: force beyond safety.max_force_n", (np.abs(res.force_n) > s.max_force_n).any(axis=1)),
              ("limit: current beyond safety.max_current_a", (np.abs(res.current_a) > s.max_current_a).any(axis=1)),
              ("limit: motor speed beyond safety.max_motor_speed_radps",
               (np.abs(res.omega_m_radps) > s.max_motor_speed_radps).any(axis=1)),
              ("limit: angle outside safety.min/max_travel_rad",
               ((angle < s.min_travel_rad) | (angle > s.max_travel_rad)).any(axis=1))]
    reason = np.full(res.force_n.shape[0], "", dtype=object)
    for name, hit in reversed(checks):  # the first in the list wins
        reason[hit] = name
    return reason


def sweep_samples(sweep: Sweep, samples: int, *, workers: int, dask: str | None, progress: bool,
                  chunk_samples: int | None = None) -> dict[str, np.ndarray]:
    """All samples, in index order (chunks on ``ewbd.tools.distribute``; ``chunk_samples`` None: the
    engine's default)."""
    from ewbd.tools.distribute import map_chunks, sample_chunks
    if chunk_samples is None:
        chunk_samples = SCALAR_CHUNK_SAMPLES if sweep.extensions_on else CHUNK_SAMPLES
    parts = map_chunks(partial(run_chunk, sweep), sample_chunks(samples, chunk_samples), workers=workers,
                       dask=dask, progress=progress, desc="ewbd robustness")
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def judge(config: EwbdConfig, samples: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(pass (N,), normalized excess (N,)): a sample passes when it has no failure reason and meets every
    target; the excess is its largest value/limit - 1 over the targets (inf for a failure reason)."""
    tun = config.tuning
    excess = np.full(len(samples["index"]), -np.inf)
    for m, target in METRICS.items():
        limit = None if target is None else getattr(tun, target)
        if limit is None:
            continue
        v = samples[m]
        with np.errstate(invalid="ignore", divide="ignore"):
            e = np.where(np.isnan(v), -np.inf, v / limit - 1.0) if limit > 0 else np.where(v > limit, np.inf, -np.inf)
        excess = np.maximum(excess, e)
    excess[samples["reason"] != ""] = np.inf
    return excess <= 0.0, excess


def failures(config: EwbdConfig, samples: dict[str, np.ndarray]) -> dict[str, int]:
    """How many samples miss each target, and how many fail for each reason (a sample may miss several)."""
    tun, out = config.tuning, {}
    for m, target in METRICS.items():
        limit = None if target is None else getattr(tun, target)
        if limit is not None:
            k = int(np.count_nonzero(samples[m] > limit))
            if k:
                out[m] = k
    for reason in sorted(set(samples["reason"]) - {""}):
        out[reason] = int(np.count_nonzero(samples["reason"] == reason))
    return out


def yield_interval(passed: int, total: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Clopper-Pearson interval of a binomial share (exact, so it holds near 0 and 1)."""
    from scipy.stats import beta
    a = (1.0 - confidence) / 2.0
    lo = 0.0 if passed == 0 else float(beta.ppf(a, passed, total - passed + 1))
    hi = 1.0 if passed == total else float(beta.ppf(1.0 - a, passed + 1, total - passed))
    return lo, hi


def distribution(values: np.ndarray) -> dict[str, float | None]:
    """p5, p50, p95 and max of the measured samples (inf: not reached / not settled)."""
    v = values[~np.isnan(values)]
    if v.size == 0:
        return {"p5": None, "p50": None, "p95": None, "max": None, "measured": 0}
    # linear between samples; with unreached or unsettled samples (inf) the nearest sample instead
    q = np.percentile(v, [5, 50, 95], method="linear" if np.isfinite(v).all() else "inverted_cdf")
    fin = [float(x) if math.isfinite(x) else None for x in (*q, float(np.max(v)))]
    return {"p5": fin[0], "p50": fin[1], "p95": fin[2], "max": fin[3], "measured": int(v.size)}


def monte_carlo(config: EwbdConfig, profile: Profile, tolerances: list[Tolerance], samples: int, seed: int, *,
                workers: int = 1, dask: str | None = None, progress: bool = False,
                chunk_samples: int | None = None, base_args: tuple[str, ...] = ()) -> tuple[dict, dict[str, np.ndarray]]:
    """The sweep's report (distributions, yield with its interval, failures, the worst sample and the
    engine) and the per-sample values and metrics it was made from. ``profile``: the tuning's step;
    ``base_args``: the command line's own ``--config``/``--set``, put in front of the worst sample's
    ``--set`` values in its reproduction."""
    import time
    t0 = time.perf_counter()
    sweep = Sweep(config, profile, tuple(tolerances), seed)
    s = sweep_samples(sweep, samples, workers=workers, dask=dask, progress=progress, chunk_samples=chunk_samples)
    passed, excess = judge(config, s)
    k = int(np.count_nonzero(passed))
    worst = int(np.argmax(excess))
    tun = config.tuning
    return {
        "samples": samples, "seed": seed, "rate_hz": config.loop.rate_hz, "step_force_n": tun.step_force_n,
        "engine": engine_of(config),
        "tolerances": [{"key": t.key, "spec": t.spec, "distribution": t.describe(),
                        "truncated_share": t.truncated_share} for t in tolerances],
        "metrics": {m: {**distribution(s[m]), "limit": None if tgt is None else getattr(tun, tgt)}
                    for m, tgt in METRICS.items()},
        "yield": {"passed": k, "share": k / samples, "confidence": CONFIDENCE,
                  "interval": list(yield_interval(k, samples))},
        "failures": failures(config, s),
        "worst": _worst(profile, tolerances, s, worst, float(excess[worst]), base_args),
        "elapsed_s": time.perf_counter() - t0,
    }, s


def _worst(profile: Profile, tolerances: list[Tolerance], s: dict, i: int, excess: float,
           base_args: tuple[str, ...] = ()) -> dict:
    """Sample i as ``--set`` arguments (the exact floats) and the ``ewbd run --fast`` that reproduces
    it (after the sweep's own ``base_args``)."""
    import shlex
    sets = [f"{t.key}={float(s[f'value:{t.key}'][i])!r}" for t in tolerances]
    args = ["ewbd", "run", "--fast", "--profile", profile.name, "--duration", f"{profile.duration_s:g}",
            *base_args]
    for a in sets:
        args += ["--set", a]
    return {"index": int(s["index"][i]), "reason": s["reason"][i] or None,
            "excess": excess if math.isfinite(excess) else None,
            "metrics": {m: (None if not math.isfinite(s[m][i]) else float(s[m][i])) for m in METRICS},
            "set": sets, "reproduce": shlex.join(args)}


def _cell(x: float | None, scale: float) -> str:
    return "-" if x is None else f"{x * scale:.4g}"


_UNITS = {"rise_time_s": ("rise", "ms", 1e3), "overshoot_pct": ("overshoot", "%", 1.0),
          "settling_time_s": ("settling", "ms", 1e3), "sse_pct": ("|sse|", "%", 1.0),
          "peak_voltage_v": ("peak voltage", "V", 1.0), "time_at_limit_s": ("at the limit", "ms", 1e3),
          "peak_current_a": ("peak current", "A", 1.0), "peak_motor_speed_radps": ("peak speed", "rad/s", 1.0)}


def format_monte_carlo(rep: dict) -> str:
    y = rep["yield"]
    lines = [f"Monte Carlo: {rep['samples']} samples (seed {rep['seed']}) of the {rep['step_force_n']:g} N step "
             f"at {rep['rate_hz']:g} Hz, configured controller"]
    e = rep["engine"]
    lines.append("engine: scalar (plant extensions on: " + ", ".join(e["extensions_on"]) + "; one sample at a time)"
                 if e["kind"] == "scalar" else "engine: batched (the linear model: no plant extension on)")
    lines += [f"  {t['key']:<34} {t['distribution']}" for t in rep["tolerances"]]
    lines.append(f"{'metric':<20} {'p5':>9} {'p50':>9} {'p95':>9} {'max':>9} {'limit':>9}")
    for m, d in rep["metrics"].items():
        label, unit, sc = _UNITS[m]
        lines.append(f"{label + ' ' + unit:<20} " + " ".join(f"{_cell(d[q], sc):>9}" for q in ("p5", "p50", "p95", "max"))
                     + f" {_cell(d['limit'], sc):>9}")
    lo, hi = y["interval"]
    lines.append(f"yield: {y['share'] * 100:.2f} % ({y['passed']} of {rep['samples']}) meet every limit; "
                 f"{y['confidence'] * 100:g} % interval [{lo * 100:.2f}, {hi * 100:.2f}] % (Clopper-Pearson)")
    if rep["failures"]:
        lines.append("missed: " + ", ".join(f"{k} {v}" for k, v in rep["failures"].items()))
    w = rep["worst"]
    why = w["reason"] or (f"{w['excess'] * 100:+.1f} % against its tightest limit" if w["excess"] is not None
                          else "a time target never reached: not risen or not settled")
    lines.append(f"worst sample #{w['index']} ({why}): " + " ".join(f"--set {a}" for a in w["set"]))
    lines.append(f"reproduce: {w['reproduce']}")
    lines.append(f"{rep['elapsed_s']:.1f} s")
    return "\n".join(lines)


def plot_monte_carlo(rep: dict, samples: dict[str, np.ndarray], path: str) -> None:
    """A histogram per metric of the measured samples, its limit drawn where it has one."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from ewbd.tools.plotting import finish_figure
    names = list(METRICS)
    fig, axes = plt.subplots(2, (len(names) + 1) // 2, figsize=(14, 6.5), constrained_layout=True)
    for ax, m in zip(axes.ravel(), names):
        label, unit, sc = _UNITS[m]
        v = samples[m][np.isfinite(samples[m])] * sc
        ax.hist(v, bins=60, color="C0", alpha=0.85)
        limit = rep["metrics"][m]["limit"]
        if limit is not None:
            ax.axvline(limit * sc, color="C3", ls="--", lw=1.2, label="limit")
            ax.legend(fontsize=8)
        unmeasured = int(np.count_nonzero(~np.isfinite(samples[m])))
        ax.set_xlabel(f"{label} [{unit}]" + (f" ({unmeasured} not reached)" if unmeasured else ""))
    axes.ravel()[0].set_ylabel("samples")
    y = rep["yield"]
    finish_figure(fig, axes.ravel(), path, f"ewbd robustness --monte-carlo {rep['samples']}: yield {y['share'] * 100:.2f} % "
                  f"[{y['interval'][0] * 100:.2f}, {y['interval'][1] * 100:.2f}]")
