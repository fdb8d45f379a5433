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

Which screw efficiency it inverts with (``plant.screw_efficiency_by_direction``): off, the
screw has one efficiency eta_f (``plant.screw_efficiency``) and the estimate inverts the
driving relation. On, a hold reached by releasing sits in the back-driven mode: the motor
holds a3 F_m eta_b instead of a3 F_m / eta_f, so its current per force is the driving one
times eta_f eta_b (0.264 on the reference screw, at every mu: at standstill eta enters only
the motor row), and the driving relation reads mu far too high (0.428 for a true 0.35, 0.454
for 0.45: within the self-lock margin). The estimator then follows the screw's mode from the
encoder (``ScrewModeObserver``: the direction of the last motion faster than the plant's
switch speed) and low-passes the driving-equivalent current (the measured one divided by
eta_f eta_b while back-driven), so ``mu`` inverts the relation of the mode the hold is in
(``continuous_model(..., eta=1/eta_b)`` back-driven); ``eta`` and ``back_driven`` say which.
A motion too close to the switch speed to tell leaves the mode unknown, and no such estimate
is made until the mode is clear again and the filter has settled on it.

The estimate is also a safety check: the 0 V safe state relies on tan(alpha) > mu, so an
estimate within ``scheduling.self_lock_margin_mu`` of tan(alpha) latches a fault. The check
reads ``mu_driving``, the driving relation's inversion: the estimate itself with the extension
off, and with it on an upper bound on mu whatever the mode (a back-driven hold needs less
current, never more), so a mode read wrongly cannot hide an approach to self-locking; the
price is a trip in a back-driven hold from a true mu of 0.448 on at the default margin (0.002),
from 0.361 on at a margin of 0.025 (README: Gain scheduling).
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from ewbd.controller import ControllerParams

_GRID_POINTS = 200

#: the encoder speed the screw's mode is judged on, over this window: one encoder count
#: (2 pi / 4096 rad) in it reads 0.31 rad/s, well under the plant's switch speed (1 rad/s)
MODE_WINDOW_S = 0.005
#: a motion against the mode read beyond CLEAR times the switch speed has switched the screw;
#: one read between UNSURE and CLEAR times it may or may not have (the plant judges |omega| at
#: one tick, the window averages five at 1 kHz, the counts quantize it): the mode is then unknown
MODE_CLEAR_FACTOR, MODE_UNSURE_FACTOR = 1.5, 0.5


def current_per_force(plant_params, mu_grid: np.ndarray, eta: float | None = None) -> np.ndarray:
    """Static motor current per newton of clamping force [A/N] of the model at each mu; ``eta``
    as ``continuous_model`` takes it (None: the driving screw, ``1 / eta_b``: the back-driven one)."""
    from sim_backend.model import continuous_model
    out = np.empty(len(mu_grid))
    for j, mu in enumerate(mu_grid):
        m = continuous_model(plant_params, float(mu), eta=eta)
        x = -np.linalg.solve(m.A, m.B[:, 0])  # the static state at 1 V
        force = float(np.ravel(m.C @ x)[0])
        out[j] = x[4] / force
    return out


class ScrewModeObserver:
    """The lead screw's mode (driving or back-driven, sim_backend/friction.py) as the encoder
    shows it: the direction of the last motion faster than the plant's switch speed
    (``plant.screw_mode_switch_speed_radps``), the speed taken over ``MODE_WINDOW_S``.
    Applying (the angle rising) drives the screw; releasing back-drives it. ``update`` gives
    True (back-driven), False (driving) or None: unknown, after a motion against the mode
    between ``MODE_UNSURE_FACTOR`` and ``MODE_CLEAR_FACTOR`` times the switch speed, until a
    motion beyond the latter."""

    def __init__(self, switch_speed_radps: float):
        self.clear_radps = MODE_CLEAR_FACTOR * switch_speed_radps
        self.unsure_radps = MODE_UNSURE_FACTOR * switch_speed_radps
        self.reset()

    def reset(self) -> None:
        self._window: deque[tuple[float, float]] = deque()
        self.back_driven = False  # the plant starts driving
        self.known = True

    def update(self, angle_rad: float, time_s: float) -> bool | None:
        """One new sample (its time after the last one's)."""
        w = self._window
        w.append((time_s, angle_rad))
        while len(w) > 2 and time_s - w[1][0] >= MODE_WINDOW_S - 1e-9:
            w.popleft()
        t0, a0 = w[0]
        if time_s - t0 >= MODE_WINDOW_S - 1e-9:
            speed = (angle_rad - a0) / (time_s - t0)
            releasing = speed < 0.0
            if abs(speed) > self.clear_radps:
                self.back_driven, self.known = releasing, True
            elif abs(speed) > self.unsure_radps and releasing != self.back_driven:
                self.known = False
        return self.back_driven if self.known else None


class FrictionEstimator:
    """``update(sample)`` once per tick: the mu estimate, or NaN before one can be made.

    ``mu`` is the estimate (of the relation of the screw's mode, with the efficiency by
    direction on), ``eta`` the screw efficiency it inverted with, ``back_driven`` its mode;
    ``mu_driving`` the driving relation's reading, which the self-locking check uses (equal to
    ``mu`` with the extension off)."""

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
        self.eta_driving = plant_params.screw_efficiency
        self.by_direction = plant_params.screw_efficiency_by_direction
        if self.by_direction:
            self.eta_back_driven = plant_params.back_driven_efficiency
            # the back-driven relation over the driving one: one factor (eta_f eta_b) at every mu,
            # so the driving-equivalent current inverts with the driving table
            back = current_per_force(plant_params, grid, eta=1.0 / self.eta_back_driven)
            share = back / ratio
            if np.ptp(share) > 1e-9 * share[0]:
                raise ValueError("back-driven current per force is not the driving one scaled: mu cannot be estimated")
            self._back_share = float(share[0])
            self._modes = ScrewModeObserver(plant_params.screw_mode_switch_speed_radps)
        self.reset()

    def reset(self) -> None:
        self._i = self._f = None
        self._angle = self._t = None
        self._setpoint_n: float | None = None
        self._still_since: float | None = None  # sample time since which the motor stands still
        self.speed_radps = math.nan
        self.mu = self.mu_driving = math.nan
        self.eta = self.eta_driving
        self.back_driven = False
        if self.by_direction:
            self._modes.reset()
            self._i_drv: float | None = None  # the driving-equivalent current, low-passed
            self._mode_since: float | None = None  # sample time since which the mode is known

    def update(self, sample, setpoint_n: float) -> float:
        """One tick: ``setpoint_n`` is the loop's setpoint (a change of it ends a standstill)."""
        i, f, th, t = sample.current_a, sample.force_n, sample.encoder_angle_rad, sample.time_s
        if setpoint_n != self._setpoint_n:
            self._setpoint_n, self._still_since = setpoint_n, None
        new = self._t is None or t > self._t
        if self._t is not None and t > self._t:
            self.speed_radps = (th - self._angle) / (t - self._t)
            if abs(self.speed_radps) > self.max_speed or self._setpoint_n is None:
                self._still_since = None
            elif self._still_since is None:
                self._still_since = t
        if new:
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
                self.mu_driving = float(np.interp(ratio, self._ratio, self._mu))
        if not self.by_direction:
            self.mu = self.mu_driving
            return self.mu
        return self._update_by_mode(i, th, t, new, settled)

    def _update_by_mode(self, i: float, th: float, t: float, new: bool, settled: bool) -> float:
        """With the efficiency by direction: the estimate of the mode's relation (module docstring)."""
        back = self._modes.update(th, t) if new else (self._modes.back_driven if self._modes.known else None)
        if back is None:
            self._mode_since = None
        elif self._mode_since is None:
            self._mode_since = t
        i_drv = i / self._back_share if self._modes.back_driven else i
        self._i_drv = i_drv if self._i_drv is None else self._i_drv + self._a * (i_drv - self._i_drv)
        sure = self._mode_since is not None and t - self._mode_since >= self.settle_s
        if settled and sure and abs(self._f) >= self.min_force_n:
            ratio = self._i_drv / self._f
            if self._ratio[0] < ratio < self._ratio[-1]:
                self.mu = float(np.interp(ratio, self._ratio, self._mu))
                self.back_driven = bool(back)
                self.eta = self.eta_back_driven if back else self.eta_driving
        return self.mu

    def describe(self) -> str:
        """The estimate and, with the efficiency by direction, the relation it inverted."""
        text = f"mu estimate {self.mu:.4f}"
        if self.by_direction:
            text += (f" ({'back-driven' if self.back_driven else 'driving'} screw, eta {self.eta:.3f}; "
                     f"the driving relation reads {self.mu_driving:.4f})")
        return text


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

    @property
    def estimate_text(self) -> str:
        """The estimate for an event ("mu estimate 0.4012", and which relation it inverted)."""
        return self.estimator.describe()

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
        est = self.estimator
        est.update(sample, setpoint_n)
        mu = est.mu_driving  # the upper bound with the efficiency by direction (module docstring)
        limit = est.tan_alpha - self.self_lock_margin_mu
        if mu >= limit:
            read = (f" (the driving relation, eta {est.eta_driving:g}: an upper bound with the screw efficiency by "
                    f"direction; the mode's relation last read {est.mu:.4f})" if est.by_direction else "")
            return "self_locking", (f"pad friction estimate mu {mu:.4f}{read} within {self.self_lock_margin_mu:g} of "
                                    f"tan(alpha) {est.tan_alpha:.4f} (limit {limit:.4f}): the 0 V "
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
