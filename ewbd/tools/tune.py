"""``ewbd tune``: constrained, optimization-based controller tuning on the simulation engine.

Every candidate controller is judged as the daemon would run it: ``ewbd.engine.simulate_batch``
(the daemon's cycle on the model backend, N loops at once; equal to ``simulate`` sample by
sample, tests/test_engine_batch.py) at the configured loop rate on the
full-demand step, the step metrics of ``ewbd.metrics``, and the margins and closed-loop
poles of the sampled loop (``ewbd.tools.robustness``: ZOH plant x the discrete controller the
PID class computes). One scenario is one (geometry, mu); with several, the tuning is
robust: objective and constraints are taken in the worst case over the set.

Method choices, and why:

- Global search: scipy's differential evolution. The step metrics are piecewise-smooth
  at best (rise and settling times jump when a sample crosses a band edge, the limit
  switches on and off), so gradient methods stall; DE needs only values, is seeded
  (reproducible) and evaluates a whole generation at once: one batch of the batched engine
  (candidates x scenarios), whose cost per tick is nearly flat in its size.
  The configured controller is one member of the first generation: the result is never
  worse than what you start from (in the scalar below).
- Constraints: a feasibility rule folded into one scalar (Deb 2000): a feasible candidate
  scores its objective (small); an infeasible one scores PENALTY plus the sum of its
  normalized violations (each violation divided by its target), so any feasible candidate
  beats any infeasible one and infeasible ones are ranked by how far they miss.
- Local refinement (``tuning.local_method``): a (1+lambda) evolution strategy from the best, on the
  same scalar, a round of 20 candidates as one batch (derivative-free, for the same reason as
  above); or Nelder-Mead, one candidate at a time: several times slower on the batched engine, and
  finer on a single scenario (the shipped schedule's sets); bounded effort
  (``tuning.local_evaluations``).
- Search space: kp, ki, kd, tf in log10 (they span decades); the setpoint weight linear.
  Structure ``pid`` tunes the four gains and keeps setpoint weight, derivative placement
  and anti-windup as configured; ``2dof`` also tunes the setpoint weight b and puts the
  derivative on the measurement with conditional integration (clamping) anti-windup:
  the set-point path and the feedback path are then shaped separately (the feedback part
  sets margins and disturbance rejection, b and the absent derivative kick set the
  reference response), and the integral does not wind up during the limited first ticks.
- Zero steady-state error: the integral makes it structural for a stable loop; the
  finite horizon is checked by |sse| (metrics: mean over the last 10 % of the hold)
  within ``max_steady_state_error_pct`` of the step.
- The result is rounded to 4 significant digits (more if 4 step over a constraint it rides)
  before its final evaluation, so the table describes exactly the values printed (and
  ``--set`` on ``ewbd run`` reproduces them).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from ewbd.config import EwbdConfig, TuningParams
from ewbd.controller import PID, ControllerParams
from ewbd.errors import ConfigError, TuningInfeasible
from ewbd.tools.outputs import add_output_arguments, check_write_path, write_text
from ewbd.tools.tune_score import (METRIC_INDEX, METRICS, PENALTY, objective_value, passing, scalar, violations,
                                   yield_scalar)
from ewbd.tools.plotting import check_plot_path, finish_figure

SIGNIFICANT_DIGITS = 4
ROUNDING_DIGITS = (4, 5, 6, 8, 17)  # 17: the float itself
LOG_KEYS = ("kp", "ki", "kd", "tf")
# categorical keys: searched as integers (DE's integrality), index into the choices
CHOICES = {"derivative_on": ("measurement", "error"), "anti_windup": ("none", "clamping", "back_calculation")}
STRUCTURES = {"pid": LOG_KEYS, "2dof": LOG_KEYS + ("setpoint_weight", "derivative_on", "anti_windup")}
GAIN_KEYS = ("kp", "ki", "kd", "tf", "setpoint_weight", "derivative_on", "anti_windup")

_M = METRIC_INDEX


@dataclass(frozen=True)
class Scenario:
    geometry: str
    mu: float
    extra: tuple[tuple[str, float], ...] = ()   # more plant/sensor keys ("plant.motor_resistance_ohm", value)

    @property
    def label(self) -> str:
        return f"{self.geometry} mu {self.mu:g}" + "".join(f", {k} {v:.6g}" for k, v in self.extra)


# ---------------------------------------------------------------------------------------------
# candidates


def decode(x: np.ndarray, structure: str) -> dict[str, float | str]:
    """Search vector -> controller keys (log10 for the gains and tf, an index for a choice)."""
    out: dict[str, float | str] = {}
    for k, v in zip(STRUCTURES[structure], x):
        if k in LOG_KEYS:
            out[k] = float(10.0 ** v)
        elif k in CHOICES:
            out[k] = CHOICES[k][int(np.clip(round(float(v)), 0, len(CHOICES[k]) - 1))]
        else:
            out[k] = float(v)
    return out


def encode(params: ControllerParams, structure: str) -> np.ndarray:
    return np.array([math.log10(getattr(params, k)) if k in LOG_KEYS
                     else CHOICES[k].index(getattr(params, k)) if k in CHOICES else getattr(params, k)
                     for k in STRUCTURES[structure]], dtype=float)


def search_bounds(tuning: TuningParams, structure: str) -> list[tuple[float, float]]:
    b = tuning.bounds
    return [(math.log10(getattr(b, k)[0]), math.log10(getattr(b, k)[1])) if k in LOG_KEYS
            else (0.0, float(len(CHOICES[k]) - 1)) if k in CHOICES else tuple(getattr(b, k))
            for k in STRUCTURES[structure]]


def rounded(values: dict[str, float | str], digits: int = SIGNIFICANT_DIGITS) -> dict[str, float | str]:
    return {k: v if isinstance(v, str) else float(f"{v:.{digits}g}") for k, v in values.items()}


# ---------------------------------------------------------------------------------------------
# evaluation: one candidate at one scenario, through the engine


class Evaluator:
    """The scenarios' configs and sampled plants, built once (in each worker process); a batch of
    candidates is judged at every scenario at once: the linear analysis per candidate, the step
    responses of all that pass it in one ``simulate_batch``."""

    def __init__(self, config: EwbdConfig, scenarios: list[Scenario]):
        from ewbd.tools.robustness import SampledPlant, scenario_config, tuning_step
        self.config = config
        self.tuning = config.tuning
        self.scenarios = scenarios
        self.profile = tuning_step(config.tuning)
        self.configs = [scenario_config(config, s.geometry, s.mu, dict(s.extra)) for s in scenarios]
        self.plants = [SampledPlant(c.plant, c.dt_s) for c in self.configs]

    def evaluate(self, candidates: list[ControllerParams], gate: bool = False) -> np.ndarray:
        """(candidates, scenarios, metrics). ``gate``: skip the simulation when the margins already fail
        (the search's shortcut: such a candidate is infeasible whatever its step response; its
        time-domain entries stay NaN, which the violation function counts as missed)."""
        out = np.full((len(candidates), len(self.scenarios), len(METRICS)), np.inf)
        coeffs = [[PID(params, c.dt_s).coefficients() for c in self.configs] for params in candidates]
        # every pair's closed-loop poles in one call (LAPACK per matrix, as one call each would)
        loops = np.array([self.plants[si].closed_loop_matrix(cf[si]) for cf in coeffs
                          for si in range(len(self.scenarios))])
        radii = np.max(np.abs(np.linalg.eigvals(loops)), axis=1).reshape(len(candidates), len(self.scenarios))
        pairs = [(k, si) for k in range(len(candidates)) for si in range(len(self.scenarios))
                 if self._linear(coeffs[k][si], float(radii[k, si]), si, out[k, si], gate)]
        if pairs:
            self._responses(candidates, pairs, out)
        return out

    def _linear(self, coeffs: dict[str, float], radius: float, si: int, out: np.ndarray, gate: bool) -> bool:
        """Spectral radius and margins into ``out``; whether the step response is to be simulated."""
        plant = self.plants[si]
        out[_M["spectral_radius"]] = radius
        if not radius < 1.0:  # unstable: nothing else to measure (and the simulation would diverge)
            out[_M["gain_margin_db"]] = out[_M["phase_margin_deg"]] = out[_M["delay_margin_s"]] = -np.inf
            return False
        mg = plant.margins(coeffs)
        out[_M["gain_margin_db"]] = mg.gain_margin_db
        out[_M["phase_margin_deg"]] = mg.phase_margin_deg
        out[_M["delay_margin_s"]] = mg.delay_margin_s
        out[_M["gain_crossover_radps"]] = np.nan if mg.gain_crossover_radps is None else mg.gain_crossover_radps
        if gate and (mg.gain_margin_db < self.tuning.min_gain_margin_db
                     or mg.phase_margin_deg < self.tuning.min_phase_margin_deg):
            out[[_M[name] for name in TIME_DOMAIN]] = np.nan
            return False
        return True

    def _responses(self, candidates: list[ControllerParams], pairs: list[tuple[int, int]], out: np.ndarray) -> None:
        """The step response of each (candidate, scenario) pair, all in one batch, measured into ``out``."""
        from ewbd.engine import simulate_batch
        from ewbd.metrics import step_metrics_batch, time_at_limit_batch, tracking_integrals_batch
        cfg = self.configs[0]
        sections: dict[str, dict[str, np.ndarray]] = {
            "plant": {"mu": np.array([self.scenarios[si].mu for _, si in pairs]),
                      "geometry": np.array([self.scenarios[si].geometry for _, si in pairs], dtype=object)},
            "sensors": {}}
        for key, _ in self.scenarios[0].extra:  # the sampled keys (every sample has the same)
            section, name = key.split(".", 1)
            sections[section][name] = np.array([dict(self.scenarios[si].extra)[key] for _, si in pairs])
        controller = _varying_keys(cfg.controller, [candidates[k] for k, _ in pairs])
        with np.errstate(all="ignore"):
            res = simulate_batch(cfg, self.profile, len(pairs), controller=controller, **sections)
            steps = [s for s in step_metrics_batch(res.t_s, res.setpoint_n, res.force_n, res.voltage_cmd_v,
                                                    res.current_a, res.omega_m_radps, res.saturated)
                     if s.direction == "apply"]
        if not steps:
            return
        s, dt = steps[0], cfg.dt_s
        size = s.to_n - s.from_n
        itae, iae = tracking_integrals_batch(res.t_s, res.setpoint_n, res.force_n, s.t_step_s, size, dt)
        columns = {"overshoot_pct": s.overshoot_pct,
                   "rise_time_s": np.where(np.isnan(s.rise_time_s), np.inf, s.rise_time_s),
                   "settling_time_s": np.where(np.isnan(s.settling_time_s), np.inf, s.settling_time_s),
                   "sse_pct": np.abs(s.steady_state_error_n) / abs(size) * 100.0,
                   "peak_voltage_v": s.peak_voltage_v, "peak_current_a": s.peak_current_a,
                   "time_at_limit_s": time_at_limit_batch(res.saturated, dt), "itae": itae, "iae": iae}
        finite = np.isfinite(res.force_n).all(axis=1)
        for j, (k, si) in enumerate(pairs):
            if finite[j]:  # a response that diverged keeps its time-domain entries missed (inf)
                for name, col in columns.items():
                    out[k, si, _M[name]] = col[j]


TIME_DOMAIN = ("overshoot_pct", "rise_time_s", "settling_time_s", "sse_pct", "peak_voltage_v", "time_at_limit_s",
               "peak_current_a", "itae", "iae")


def _varying_keys(base: ControllerParams, controllers: list[ControllerParams]) -> dict[str, np.ndarray]:
    """The controller keys that differ from ``base`` in any of ``controllers``, as per-sample arrays."""
    out = {}
    for name in type(base).model_fields:
        values = [getattr(c, name) for c in controllers]
        if any(v != getattr(base, name) for v in values):
            out[name] = np.array(values, dtype=object if isinstance(values[0], str) or None in values else float)
    return out


_EVALUATOR: Evaluator | None = None


def _init_worker(config: EwbdConfig, scenarios: list[Scenario]) -> None:
    global _EVALUATOR
    _EVALUATOR = Evaluator(config, scenarios)


def _evaluate_chunk(structure: str, xs: np.ndarray, gate: bool) -> np.ndarray:
    ev = _EVALUATOR
    base = ev.config.controller
    return ev.evaluate([base.updated(decode(x, structure)) for x in xs], gate)


# ---------------------------------------------------------------------------------------------
# the search


#: a batch is split over the worker processes only when each gets at least this many simulations:
#: below it the batched engine's cost per tick is fixed overhead, which a split does not share
#: (the default tuning's generations of ~126 took 2.2x longer on 2 processes than on one)
MIN_SAMPLES_PER_WORKER = 512


class _Pool:
    """Evaluation of a batch of candidates: in this process, or split over ``workers`` processes
    (started at the first batch large enough to share, see ``MIN_SAMPLES_PER_WORKER``)."""

    def __init__(self, config: EwbdConfig, scenarios: list[Scenario], workers: int):
        self.config, self.scenarios = config, scenarios
        self.n = len(scenarios)
        self.workers = workers
        self.evaluations = 0   # candidate x scenario
        self.simulations = 0   # of those, simulated (the rest failed stability or margins first)
        self.ex: ProcessPoolExecutor | None = None
        _init_worker(config, scenarios)

    def metrics(self, structure: str, xs: np.ndarray, gate: bool = True) -> np.ndarray:
        """(candidates, scenarios, metrics) for the candidates in rows of xs: one batch, or a share of
        the candidates (at every scenario) per worker."""
        xs = np.atleast_2d(xs)
        self.evaluations += len(xs) * self.n
        if self.workers < 2 or len(xs) * self.n < MIN_SAMPLES_PER_WORKER * self.workers:
            out = _evaluate_chunk(structure, xs, gate)
        else:
            if self.ex is None:
                self.ex = ProcessPoolExecutor(max_workers=self.workers, initializer=_init_worker,
                                              initargs=(self.config, self.scenarios))
            parts = np.array_split(np.arange(len(xs)), self.workers)
            futs = [self.ex.submit(_evaluate_chunk, structure, xs[idx], gate) for idx in parts]
            out = np.concatenate([f.result() for f in futs])
        self.simulations += int(np.sum(np.isfinite(out[..., _M["overshoot_pct"]])))
        return out

    def close(self) -> None:
        if self.ex is not None:
            self.ex.shutdown(wait=True, cancel_futures=True)


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc="ewbd tune", unit="gen", file=sys.stderr, leave=False, dynamic_ncols=True)


def scenarios_of(config: EwbdConfig, mus: list[float] | None, geometries: list[str] | None) -> list[Scenario]:
    tun = config.tuning
    mus = list(tun.mu if mus is None else mus)
    if not mus:
        raise ConfigError("tune: the friction set is empty (give at least one --mu, or tuning.mu)")
    geos = list(geometries or tun.geometries or [config.plant.geometry])
    from ewbd.errors import SelfLockingError
    from ewbd.tools.robustness import scenario_config
    out = []
    for g in geos:
        for mu in mus:
            s = Scenario(g, float(mu))
            try:  # a self-locking mu is refused by the one schema, before any process starts
                scenario_config(config, s.geometry, s.mu)
            except SelfLockingError as exc:
                raise SelfLockingError(f"tune: mu {mu:g}: {exc}") from None
            if s not in out:
                out.append(s)
    return out


class _Search:
    """One tuning run: the global search, the local refinement and the rounding, on one pool of
    evaluators, keeping the best candidate any batch has scored (the explicit state of the run)."""

    def __init__(self, config: EwbdConfig, scenarios: list[Scenario], objective: str, structure: str,
                 workers: int, progress: bool, score=None):
        self.tun = config.tuning
        self.score = scalar if score is None else score  # (metrics of one candidate, tuning, objective) -> float
        self.objective, self.structure = objective, structure
        self.bounds = search_bounds(self.tun, structure)
        self.lo = np.array([b[0] for b in self.bounds])
        self.hi = np.array([b[1] for b in self.bounds])
        self.integral = np.array([k in CHOICES for k in STRUCTURES[structure]])  # the choices (DE's integrality)
        c = config.controller
        self.x0 = np.clip(encode(c, structure) if c.kp > 0 and c.ki > 0 and c.kd > 0 and c.tf > 0
                          else (self.lo + self.hi) / 2, self.lo, self.hi)
        self.pool = _Pool(config, scenarios, workers)
        self.bar = _progress(self.tun.generations + (1 if self.tun.local_evaluations else 0), progress)
        self.best_f, self.best_x = math.inf, self.x0

    def batch(self, xs: np.ndarray) -> np.ndarray:
        """The scalar of each candidate (rows of ``xs``); the best seen so far is kept."""
        m = self.pool.metrics(self.structure, xs)
        f = np.array([self.score(mi, self.tun, self.objective) for mi in m])
        j = int(np.argmin(f))
        if f[j] < self.best_f:
            self.best_f, self.best_x = float(f[j]), np.array(xs[j])
        return f

    def _generation_done(self, *_args, **_kwargs) -> None:
        if self.bar is not None:
            self.bar.update(1)  # (its return value must not reach DE: a true callback result stops the search)

    def global_search(self) -> np.ndarray:
        """Differential evolution from the configured controller (one member of the first generation)."""
        from scipy.optimize import differential_evolution
        tun = self.tun
        popsize = max(1, math.ceil(tun.population / len(self.bounds)))
        de = differential_evolution(
            lambda X: self.batch(X.T), self.bounds, vectorized=True, updating="deferred", popsize=popsize,
            maxiter=tun.generations, seed=tun.seed, polish=False, x0=self.x0, tol=0.0, atol=0.0,
            mutation=(0.5, 1.0), recombination=0.7, integrality=self.integral, callback=self._generation_done)
        return de.x if de.fun <= self.best_f else self.best_x

    def refine(self, x_best: np.ndarray) -> np.ndarray:
        """The local refinement of ``tuning.local_method`` from the best; the choices stay as the global
        search left them."""
        if self.bar is not None:
            self.bar.set_description("ewbd tune (refining)")
        x = self.evolve(x_best) if self.tun.local_method == "evolution" else self.nelder_mead(x_best)
        if self.bar is not None:
            self.bar.update(1)
        return x

    def nelder_mead(self, x_best: np.ndarray) -> np.ndarray:
        """Nelder-Mead on the continuous coordinates, one candidate at a time (``local_evaluations`` of them)."""
        from scipy.optimize import minimize
        cont = ~self.integral

        def full(xc: np.ndarray) -> np.ndarray:
            x = x_best.copy()
            x[cont] = np.clip(xc, self.lo[cont], self.hi[cont])
            return x

        def f1(xc: np.ndarray) -> float:
            return float(self.batch(full(xc)[None])[0])
        start = x_best[cont]
        loc = minimize(f1, start, method="Nelder-Mead",
                       options={"maxfev": self.tun.local_evaluations, "xatol": 1e-4, "fatol": 1e-6,
                                "initial_simplex": _simplex(start, self.lo[cont], self.hi[cont])})
        return full(loc.x) if loc.fun < f1(start) else x_best

    def evolve(self, x_best: np.ndarray) -> np.ndarray:
        """A (1+lambda) evolution strategy from the best, on the continuous coordinates (the choices stay
        as the global search left them): each round draws ``REFINE_BATCH`` candidates around x, normal
        with sigma a share of each coordinate's range, and scores them as one batch; the best
        replaces x if it improves (sigma x1.5), else sigma x0.6. Rounds, not single evaluations,
        are sequential: the batched engine scores a round in about the time of one candidate, and
        random directions follow a constraint boundary that axis moves stall on. Seeded
        (``tuning.seed``); budget ``tuning.local_evaluations`` (candidates)."""
        rng = np.random.default_rng([self.tun.seed, 1])
        cont = np.flatnonzero(~self.integral)
        lo, hi = self.lo[cont], self.hi[cont]
        sigma = REFINE_START_SIGMA
        x, f = x_best.copy(), float(self.batch(x_best[None])[0])
        for _ in range(max(0, self.tun.local_evaluations - 1) // REFINE_BATCH):
            cands = np.repeat(x[None], REFINE_BATCH, axis=0)
            cands[:, cont] = np.clip(x[cont] + sigma * (hi - lo) * rng.standard_normal((REFINE_BATCH, len(cont))),
                                     lo, hi)
            fs = self.batch(cands)
            j = int(np.argmin(fs))
            if fs[j] < f:
                x, f, sigma = cands[j], float(fs[j]), sigma * 1.5
            else:
                sigma *= 0.6
        return x

    def round_for_config(self, base: ControllerParams, x_best: np.ndarray) -> tuple[ControllerParams, np.ndarray]:
        """The controller for the config file and its metrics. The optimum sits on a constraint
        boundary, so if 4 digits step over it, keep more (the values printed are the values evaluated)."""
        for digits in ROUNDING_DIGITS:
            tuned = base.updated(rounded(decode(x_best, self.structure), digits))
            tuned_m = self.pool.metrics(self.structure, encode(tuned, self.structure)[None], gate=False)[0]
            if (sum(violations(tuned_m, self.tun).values()) == 0.0 if self.score is scalar
                    else self.score(tuned_m, self.tun, self.objective) <= self.best_f):  # yield: no worse
                break
            if digits == ROUNDING_DIGITS[0] and self.best_f >= PENALTY:  # infeasible anyway: report 4 digits
                break
        return tuned, tuned_m

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.pool.close()


def tune(config: EwbdConfig, scenarios: list[Scenario], objective: str | None = None, structure: str | None = None,
         progress: bool = False, for_yield: bool = False) -> dict:
    """Search, refine, round; then evaluate the tuned and the configured controller at every scenario.
    ``for_yield``: the scenarios are samples of production tolerances (``ewbd.tools.tune_yield``) and the
    score is the share of them that meets every constraint, then the objective."""
    tun = config.tuning
    objective = objective or tun.objective
    structure = structure or tun.structure
    workers = tun.workers or os.cpu_count() or 1
    t_start = time.perf_counter()
    search = _Search(config, scenarios, objective, structure, workers, progress, yield_scalar if for_yield else None)
    try:
        x_best = search.global_search()
        if tun.local_evaluations:
            x_best = search.refine(x_best)
        tuned, tuned_m = search.round_for_config(config.controller, x_best)
        evaluations, simulations = search.pool.evaluations, search.pool.simulations
        processes = workers if search.pool.ex is not None else 1  # the pool starts only for batches worth sharing
    finally:
        search.close()
    elapsed = time.perf_counter() - t_start
    base_m = Evaluator(config, scenarios).evaluate([config.controller])[0]
    gains = {k: getattr(tuned, k) for k in GAIN_KEYS}
    viol = violations(tuned_m, tun)
    return {
        "gains": gains,
        "set": [f"controller.{k}={_yaml_value(v)}" for k, v in gains.items()],
        "objective": objective, "structure": structure,
        "objective_value": {"tuned": objective_value(tuned_m, tun, objective),
                            "configured": objective_value(base_m, tun, objective)},
        "feasible": {"tuned": sum(viol.values()) == 0.0,
                     "configured": sum(violations(base_m, tun).values()) == 0.0},
        "violations": {k: v for k, v in viol.items() if v > 0},
        "targets": _targets(tun),
        "table": [_row(s, "tuned", tuned_m[i]) for i, s in enumerate(scenarios)]
        + [_row(s, "configured", base_m[i]) for i, s in enumerate(scenarios)],
        "worst": {"tuned": _worst(tuned_m), "configured": _worst(base_m)},
        "rate_hz": config.loop.rate_hz, "step_force_n": tun.step_force_n,
        "evaluations": evaluations, "simulations": simulations, "workers": processes, "elapsed_s": elapsed,
        **({"yield": _yields(tuned_m, base_m, tun)} if for_yield else {}),
    }


def _yields(tuned_m: np.ndarray, base_m: np.ndarray, tun: TuningParams) -> dict:
    return {"samples": int(tuned_m.shape[0]), "tuned": float(np.mean(passing(tuned_m, tun))),
            "configured": float(np.mean(passing(base_m, tun)))}


def _simplex(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """A starting simplex of 5 % of each range around x (inside the bounds)."""
    pts = [x]
    for i in range(len(x)):
        p = x.copy()
        d = 0.05 * (hi[i] - lo[i])
        p[i] = x[i] + d if x[i] + d <= hi[i] else x[i] - d
        pts.append(p)
    return np.array(pts)


REFINE_BATCH = 20          # candidates per round of the local refinement
REFINE_START_SIGMA = 0.05  # its first step, a share of each coordinate's search range


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _row(s: Scenario, which: str, m: np.ndarray) -> dict:
    return {"controller": which, "geometry": s.geometry, "mu": s.mu, **dict(s.extra),
            **{name: _finite(m[i]) for i, name in enumerate(METRICS)}}


def _worst(m: np.ndarray) -> dict:
    w = {}
    for name in METRICS:
        col = m[:, _M[name]]
        fn = np.min if name in ("gain_margin_db", "phase_margin_deg", "delay_margin_s") else np.max
        w[name] = _finite(fn(col))
    return w


def _targets(tun: TuningParams) -> dict:
    return {"max_overshoot_pct": tun.max_overshoot_pct, "max_rise_time_s": tun.max_rise_time_s,
            "max_settling_time_s": tun.max_settling_time_s, "max_steady_state_error_pct": tun.max_steady_state_error_pct,
            "max_voltage_v": tun.max_voltage_v, "max_time_at_limit_s": tun.max_time_at_limit_s,
            "min_gain_margin_db": tun.min_gain_margin_db, "min_phase_margin_deg": tun.min_phase_margin_deg}


def _yaml_value(v) -> str:
    return v if isinstance(v, str) else repr(float(v))


# ---------------------------------------------------------------------------------------------
# output


def config_snippet(result: dict) -> str:
    if "yield" in result:
        y = result["yield"]
        over = (f"yield {y['tuned'] * 100:.1f} % over {y['samples']} samples (seed {y['seed']}) of "
                + ", ".join(y["tolerances"]))
    else:
        over = "worst case over " + ", ".join(sorted({f"{r['geometry']} mu {r['mu']:g}" for r in result['table']}))
    lines = [f"# ewbd tune: {result['structure']}, objective {result['objective']}, {over}", "controller:"]
    lines += [f"  {k}: {_yaml_value(v)}" for k, v in result["gains"].items()]
    return "\n".join(lines) + "\n"


def _ms(x) -> str:
    return "-" if x is None else f"{x * 1e3:.1f}"


def _f(x, spec) -> str:
    return "-" if x is None else format(x, spec)


TABLE_HEAD = (f"{'controller':<10} {'geometry':<9} {'mu':>5} {'rise ms':>7} {'OS %':>5} {'settle ms':>9} "
              f"{'sse %':>6} {'V pk':>5} {'lim ms':>6} {'I pk A':>6} {'GM dB':>5} {'PM deg':>6} {'DM ms':>6}")


def format_row(r: dict) -> str:
    return (f"{r['controller']:<10} {r['geometry']:<9} {r['mu']:>5.3f} {_ms(r['rise_time_s']):>7} "
            f"{_f(r['overshoot_pct'], '5.2f')} {_ms(r['settling_time_s']):>9} {_f(r['sse_pct'], '6.3f')} "
            f"{_f(r['peak_voltage_v'], '5.2f')} {_f(r['time_at_limit_s'] and r['time_at_limit_s'] * 1e3, '6.0f')} "
            f"{_f(r['peak_current_a'], '6.2f')} {_f(r['gain_margin_db'], '5.1f')} {_f(r['phase_margin_deg'], '6.1f')} "
            f"{_ms(r['delay_margin_s']):>6}")


def format_result(result: dict) -> str:
    t = result["targets"]
    tgt = (f"targets: OS <= {t['max_overshoot_pct']:g} %, rise <= {t['max_rise_time_s'] * 1e3:g} ms"
           + (f", settling <= {t['max_settling_time_s'] * 1e3:g} ms" if t["max_settling_time_s"] else "")
           + f", |V| <= {t['max_voltage_v']:g} V, |sse| <= {t['max_steady_state_error_pct']:g} %, "
           f"GM >= {t['min_gain_margin_db']:g} dB, PM >= {t['min_phase_margin_deg']:g} deg")
    ov = result["objective_value"]
    lines = [config_snippet(result).rstrip(), "",
             f"step {result['step_force_n']:g} N at {result['rate_hz']:g} Hz; {tgt}", TABLE_HEAD]
    if "yield" in result:
        lines.append(f"({len(result['table']) // 2} samples per controller: rows in --json)")
    else:
        lines += [format_row(r) for r in result["table"]]
    wt, wc = result["worst"]["tuned"], result["worst"]["configured"]
    for name, w in (("worst tuned", wt), ("worst conf.", wc)):
        lines.append(format_row({"controller": name.split()[1], "geometry": "worst", "mu": float("nan"), **w})
                     .replace("  nan", "    -", 1))
    if "yield" in result:
        y = result["yield"]
        lines.append(f"yield over {y['samples']} samples ({y['drawn']} drawn, {y['self_locking']} self-lock and are left "
                     f"out): tuned {y['tuned'] * 100:.1f} %, configured {y['configured'] * 100:.1f} %")
    lines.append(f"objective {result['objective']} (worst case): tuned {ov['tuned']:.5g}, configured "
                 f"{ov['configured']:.5g}; constraints met: tuned {'yes' if result['feasible']['tuned'] else 'NO'}, "
                 f"configured {'yes' if result['feasible']['configured'] else 'no'}")
    lines.append(f"{result['evaluations']} evaluations ({result['simulations']} simulated, the rest failed "
                 f"stability or margins first) in {result['elapsed_s']:.1f} s on {result['workers']} process(es)")
    lines.append("apply: " + " ".join(f"--set {s}" for s in result["set"]))
    return "\n".join(lines)


def infeasible_message(result: dict) -> str:
    # constraint -> (worst-case column, target key, unit, scale)
    names = {"overshoot": ("overshoot_pct", "max_overshoot_pct", "%", 1),
             "rise": ("rise_time_s", "max_rise_time_s", "ms", 1e3),
             "settling": ("settling_time_s", "max_settling_time_s", "ms", 1e3),
             "sse": ("sse_pct", "max_steady_state_error_pct", "%", 1),
             "voltage": ("peak_voltage_v", "max_voltage_v", "V", 1),
             "time_at_limit": ("time_at_limit_s", "max_time_at_limit_s", "ms", 1e3),
             "gain_margin": ("gain_margin_db", "min_gain_margin_db", "dB", 1),
             "phase_margin": ("phase_margin_deg", "min_phase_margin_deg", "deg", 1),
             "stable": ("spectral_radius", None, "", 1)}
    w, targets = result["worst"]["tuned"], result["targets"]
    parts = []
    for k in result["violations"]:
        col, tkey, unit, sc = names[k]
        v = w[col]
        if tkey is None:
            parts.append(f"closed loop unstable (spectral radius {'inf' if v is None else format(v, '.6g')})")
            continue
        u = f" {unit}" if unit else ""
        value = "unbounded" if v is None else f"{v * sc:.4g}{u}"
        parts.append(f"{k} {value} (target {'>=' if tkey.startswith('min') else '<='} {targets[tkey] * sc:g}{u})")
    gains = ", ".join(f"{k}={_yaml_value(v)}" for k, v in result["gains"].items()
                      if k in STRUCTURES[result["structure"]])
    where = sorted({(r["geometry"], r["mu"]) for r in result["table"]})
    label = (", ".join(f"mu {mu:g}" for _, mu in where) if len({g for g, _ in where}) == 1
             else ", ".join(f"{g} mu {mu:g}" for g, mu in where))
    return (f"tune: the constraints cannot be met for {label}"
            f" within the bounds; best found ({gains}) misses: {'; '.join(parts)} (worst case)")


def plot_result(config: EwbdConfig, result: dict, scenarios: list[Scenario], path: str) -> None:
    from ewbd.engine import simulate
    from ewbd.tools.robustness import scenario_config, tuning_step
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    profile = tuning_step(config.tuning)
    tuned = config.controller.updated(result["gains"])
    fig, ax = plt.subplots(2, 1, sharex=True, figsize=(10, 7), constrained_layout=True)
    for i, s in enumerate(scenarios):
        for which, params, style in (("tuned", tuned, "-"), ("configured", config.controller, ":")):
            cfg = scenario_config(config, s.geometry, s.mu).model_copy(update={"controller": params})
            r = simulate(cfg, profile)
            ax[0].plot(r.t_s, r.force_n, style, color=f"C{i}", lw=1.1, label=f"{which}, {s.label}")
            ax[1].plot(r.t_s, r.voltage_cmd_v, style, color=f"C{i}", lw=1.0)
    ax[0].plot(r.t_s, r.setpoint_n, "k--", lw=0.8, label="setpoint")
    ax[0].set_ylabel("force [N]")
    ax[0].legend(fontsize=8)
    ax[1].set_ylabel("voltage cmd [V]")
    ax[1].set_xlabel("time [s]")
    finish_figure(fig, ax, path, f"ewbd tune: {result['structure']}, {result['objective']}")


def cmd_tune(args) -> int:
    from ewbd.config import load_config
    extra = []
    if args.objective:
        extra.append(f"tuning.objective={args.objective}")
    if args.structure:
        extra.append(f"tuning.structure={args.structure}")
    config, _ = load_config(args.config, list(args.overrides) + extra)
    if config.plant.extensions_on:  # the batched engine and the margins are the linear model's
        raise ConfigError(f"ewbd tune tunes on the linear model (the batched engine, the sampled loop's margins): "
                          f"plant.{config.plant.extensions_on[0]} is on; tune without it, then check the gains on "
                          "the extended plant with `ewbd robustness` or `ewbd run --fast`")
    if args.robust_monte_carlo is not None:
        return _cmd_tune_for_yield(args, config)
    scenarios = scenarios_of(config, args.mu, args.geometry)
    if args.write:  # bad output paths before the search, not after it
        check_write_path(args.write, args.force)
    if args.plot:
        check_plot_path(args.plot)
    result = tune(config, scenarios, progress=sys.stderr.isatty() and not args.json)
    if not result["feasible"]["tuned"]:
        raise TuningInfeasible(infeasible_message(result))
    if args.write:
        write_text(args.write, config_snippet(result), args.force)
    if args.plot:
        plot_result(config, result, scenarios, args.plot)
    print(json.dumps(result, indent=2) if args.json else format_result(result))
    return 0


def _cmd_tune_for_yield(args, config: EwbdConfig) -> int:
    """``--robust-monte-carlo N``: the scenarios are N samples of the tolerances; the yield is reported,
    not refused when below 100 %."""
    from ewbd.tools.tolerances import plant_samples, sweep_tolerances
    n = args.robust_monte_carlo
    tolerances = sweep_tolerances("--robust-monte-carlo", n, args.tolerance, config,
                                  args.mu is not None or bool(args.geometry))
    samples, locked = plant_samples(config, tolerances, n, args.seed)
    if not samples:
        raise ConfigError(f"--robust-monte-carlo: every one of the {n} samples self-locks (mu >= tan alpha)")
    if args.write:
        check_write_path(args.write, args.force)
    if args.plot:
        raise ConfigError("--robust-monte-carlo has no --plot: plot the tuned gains with "
                          "`ewbd robustness --monte-carlo N --plot F.png --config SNIPPET`")
    scenarios = [Scenario(config.plant.geometry, mu, extra) for mu, extra in samples]
    result = tune(config, scenarios, progress=sys.stderr.isatty() and not args.json, for_yield=True)
    result["yield"].update(drawn=n, self_locking=locked, seed=args.seed, tolerances=list(args.tolerance))
    if args.write:
        write_text(args.write, config_snippet(result), args.force)
    print(json.dumps(result, indent=2) if args.json else format_result(result))
    return 0


def add_parsers(subparsers) -> None:
    """Register ``tune`` and ``robustness`` on the ``ewbd`` command line."""
    from ewbd.tools import robustness
    from ewbd.config import add_config_arguments
    p = subparsers.add_parser("tune", help="constrained controller tuning on the simulation engine (robust over mu)")
    add_config_arguments(p, "tuning.max_overshoot_pct=3")
    p.add_argument("--mu", type=float, nargs="*", metavar="X", help="friction values (default: tuning.mu)")
    p.add_argument("--geometry", nargs="+", choices=("optimized", "normal"),
                   help="geometries in the set (default: tuning.geometries, else plant.geometry)")
    p.add_argument("--objective", choices=("itae", "iae", "settling"), help="default: tuning.objective")
    p.add_argument("--structure", choices=tuple(STRUCTURES), help="default: tuning.structure")
    y = p.add_argument_group("tuning for yield over production tolerances (README: Monte Carlo robustness)")
    y.add_argument("--robust-monte-carlo", type=int, metavar="N",
                   help="the scenarios are N samples of the --tolerance values; maximize the share meeting every constraint")
    y.add_argument("--tolerance", action="append", default=[], metavar="KEY=SPEC",
                   help="as `ewbd robustness --tolerance` (repeat)")
    y.add_argument("--seed", type=int, default=1, help="sample i from the stream (seed, i) (default 1)")
    add_output_arguments(p, write="save the controller: snippet (refuses to overwrite)",
                         plot="step responses, tuned vs configured",
                         json='one JSON object: {"gains": ..., "table": [...], ...}')
    p.set_defaults(func=cmd_tune)
    robustness.add_parser(subparsers)
