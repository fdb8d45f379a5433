"""Gain scheduling over pad friction: an online estimate of mu, and bumpless switching
between gain sets tuned at several mu (``scheduling:`` config section, off by default).

Why the estimate comes from the current: the force per motor angle is geometry and barely
moves with mu (369.0 vs 369.9 N/rad from 0.35 to 0.45), but the motor current the wedge
needs per newton of clamping force falls with the brake factor: at standstill the motor's
torque balances what the self-reinforcing wedge does not carry. The relation is taken from
the plant model itself: for each mu on a grid, the static solution of the continuous model
(``sim_backend.model.continuous_model``) gives current / force, a monotonic function of mu
(0.287, 0.195, 0.103 mA/N at mu 0.30, 0.35, 0.40 on the reference build); the estimator
low-passes measured current and force and inverts that function, only while the brake
holds a force near standstill (the relation is a static one).

The estimate is also a safety check: the 0 V safe state relies on tan(alpha) > mu, so an
estimate within ``scheduling.self_lock_margin_mu`` of tan(alpha) latches a fault.
"""
from __future__ import annotations

import math

import numpy as np

from ewbd.controller import ControllerParams

_GRID_POINTS = 200


def current_per_force(plant_params, mu_grid: np.ndarray) -> np.ndarray:
    """Static motor current per newton of clamping force [A/N] of the model at each mu."""
    from sim_backend.model import continuous_model
    out = np.empty(len(mu_grid))
    for j, mu in enumerate(mu_grid):
        m = continuous_model(plant_params, float(mu))
        x = -np.linalg.solve(m.A, m.B[:, 0])  # the static state at 1 V
        force = float(np.ravel(m.C @ x)[0])
        out[j] = x[4] / force
    return out


class FrictionEstimator:
    """``update(sample)`` once per tick: the mu estimate, or NaN before one can be made."""

    def __init__(self, plant_params, dt_s: float, time_constant_s: float, min_force_n: float,
                 max_motor_speed_radps: float):
        self.tan_alpha = math.tan(math.radians(plant_params.alpha_deg))
        grid = np.linspace(0.02, self.tan_alpha - 1e-4, _GRID_POINTS)
        ratio = current_per_force(plant_params, grid)
        if not np.all(np.diff(ratio) < 0):
            raise ValueError("current per force is not monotonic in mu for this plant: mu cannot be estimated")
        # np.interp wants increasing abscissae: ratio falls with mu
        self._ratio, self._mu = ratio[::-1].copy(), grid[::-1].copy()
        self._a = dt_s / (time_constant_s + dt_s)
        self.settle_s = 5.0 * time_constant_s
        self.min_force_n, self.max_speed = min_force_n, max_motor_speed_radps
        self.reset()

    def reset(self) -> None:
        self._i = self._f = None
        self._angle = self._t = None
        self._setpoint_n: float | None = None
        self._still_since: float | None = None  # sample time since which the motor stands still
        self.speed_radps = math.nan
        self.mu = math.nan

    def update(self, sample, setpoint_n: float) -> float:
        """One tick: ``setpoint_n`` is the loop's setpoint (a change of it ends a standstill)."""
        i, f, th, t = sample.current_a, sample.force_n, sample.encoder_angle_rad, sample.time_s
        if setpoint_n != self._setpoint_n:
            self._setpoint_n, self._still_since = setpoint_n, None
        if self._t is not None and t > self._t:
            self.speed_radps = (th - self._angle) / (t - self._t)
            if abs(self.speed_radps) > self.max_speed or self._setpoint_n is None:
                self._still_since = None
            elif self._still_since is None:
                self._still_since = t
        if self._t is None or t > self._t:
            self._angle, self._t = th, t
        a = self._a
        self._i = i if self._i is None else self._i + a * (i - self._i)
        self._f = f if self._f is None else self._f + a * (f - self._f)
        # a static relation: only once the motor has stood still for five filter time constants
        # (the low-passed current and force have settled) while holding a force
        settled = self._still_since is not None and t - self._still_since >= self.settle_s
        if settled and abs(self._f) >= self.min_force_n:
            ratio = self._i / self._f
            if self._ratio[0] < ratio < self._ratio[-1]:  # inside the model's range: an estimate
                self.mu = float(np.interp(ratio, self._ratio, self._mu))
        return self.mu


class GainScheduler:
    """The gain set for a mu estimate: the set tuned nearest to it, switched only once the
    estimate is ``hysteresis_mu`` past the midpoint between two sets (no chattering)."""

    def __init__(self, base: ControllerParams, sets: list[tuple[float, dict]], hysteresis_mu: float,
                 initial_mu: float):
        self.mus = [mu for mu, _ in sets]
        self.params = [base.updated(changes) for _, changes in sets]
        self.hysteresis_mu = hysteresis_mu
        # before the first estimate: the set nearest the configured (nominal) friction
        self.initial = min(range(len(self.mus)), key=lambda j: abs(self.mus[j] - initial_mu))
        self.active: int | None = None

    def choose(self, mu: float) -> int | None:
        """The index of the set to switch to, or None to keep the active one."""
        if math.isnan(mu):
            return None
        nearest = min(range(len(self.mus)), key=lambda j: abs(self.mus[j] - mu))
        cur = self.active
        if cur is None:
            return nearest
        if nearest == cur:
            return None
        mid = 0.5 * (self.mus[cur] + self.mus[nearest])
        past = mu - mid if self.mus[nearest] > self.mus[cur] else mid - mu
        return nearest if past >= self.hysteresis_mu else None


class Scheduling:
    """What the loop calls: ``observe`` between read and update (the estimate and its safety
    check), ``switch`` for the gain set to apply (None: keep the current one)."""

    def __init__(self, config):
        sc = config.scheduling
        self.estimator = FrictionEstimator(config.plant, config.dt_s, sc.estimator_time_constant_s,
                                           sc.estimator_min_force_n, sc.estimator_max_motor_speed_radps)
        self.scheduler = GainScheduler(config.controller, [(s.mu, dict(s.controller)) for s in sc.sets],
                                       sc.switch_hysteresis_mu, config.plant.mu) if sc.sets else None
        self.self_lock_margin_mu = sc.self_lock_margin_mu

    @property
    def mu_estimate(self) -> float:
        return self.estimator.mu

    def reset(self) -> ControllerParams | None:
        """From rest (at arming): a fresh estimate; the set to arm with (the active one, or
        before any, the one nearest the configured mu)."""
        self.estimator.reset()
        if self.scheduler is None:
            return None
        if self.scheduler.active is None:
            self.scheduler.active = self.scheduler.initial
        return self.scheduler.params[self.scheduler.active]

    def observe(self, sample, setpoint_n: float) -> tuple[str, str] | None:
        """Update the estimate; a fault (kind, cause) when it is near self-locking."""
        mu = self.estimator.update(sample, setpoint_n)
        limit = self.estimator.tan_alpha - self.self_lock_margin_mu
        if mu >= limit:
            return "self_locking", (f"pad friction estimate mu {mu:.4f} within {self.self_lock_margin_mu:g} of "
                                    f"tan(alpha) {self.estimator.tan_alpha:.4f} (limit {limit:.4f}): the 0 V "
                                    "safe state would no longer release the wedge")
        return None

    def switch(self) -> tuple[int, ControllerParams] | None:
        if self.scheduler is None:
            return None
        j = self.scheduler.choose(self.estimator.mu)
        if j is None:
            return None
        self.scheduler.active = j
        return j, self.scheduler.params[j]
