"""The discretized plant with a stepping API.

Exact ZOH at the given step: exact for a voltage held over each period, and stable on
the ~8 kHz screw mode at any step. The step itself runs on Python floats (a 5x5
matrix-vector product unrolled, its 30 coefficients local names of a closure), which is
several times faster than numpy for so small a system and keeps the engine above 200x
real time.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from sim_backend import friction
from sim_backend.friction import (BACK_DRIVEN, DRIVING, MU_BLOCK, MU_BLOCK_CACHE, MU_CACHE_SIZE, MU_GRID,
                                  friction_power_w)
from sim_backend.model import PlantValues, continuous_model, zoh, zoh_stack
from sim_backend.params import PlantParams, RigParams
from sim_backend.table import piecewise_linear


class PlantState(NamedTuple):
    """The true state (the 5 states, theta_m from rest), the clamping force, and the friction
    model's and the screw's own state: the pad temperature (``ambient_temp_c`` without the
    thermal model), the plant's mu (``plant.mu`` or ``mu_table`` without the friction model) and
    whether the screw is back-driven (False without screw efficiency by direction)."""
    x_w_m: float
    v_w_mps: float
    theta_m_rad: float
    omega_m_radps: float
    i_m_a: float
    clamp_force_n: float
    pad_temp_c: float
    plant_mu: float
    screw_back_driven: bool


def _stepper(ad: tuple[float, ...], bd: tuple[float, ...]) -> Callable[[list[float], float], list[float]]:
    """x -> Ad x + Bd u for row-major ``ad`` (25) and ``bd`` (5): the coefficients bound once as the
    closure's own names (no indexing per step), each row summed left to right as Ad x + Bd u is."""
    (a00, a01, a02, a03, a04, a10, a11, a12, a13, a14, a20, a21, a22, a23, a24,
     a30, a31, a32, a33, a34, a40, a41, a42, a43, a44) = ad
    b0, b1, b2, b3, b4 = bd

    def advance(x: list[float], u: float) -> list[float]:
        x0, x1, x2, x3, x4 = x
        return [a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3 + a04 * x4 + b0 * u,
                a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3 + a14 * x4 + b1 * u,
                a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3 + a24 * x4 + b2 * u,
                a30 * x0 + a31 * x1 + a32 * x2 + a33 * x3 + a34 * x4 + b3 * u,
                a40 * x0 + a41 * x1 + a42 * x2 + a43 * x3 + a44 * x4 + b4 * u]
    return advance


_new_tuple = tuple.__new__


class PlantSelfLocked(RuntimeError):
    """The plant's friction reached tan(alpha) during a run: the wedge self-locks, 0 V no longer
    releases it, and the linear model ends there (``plant_self_locked``, apart from the gain
    scheduler's ``self_locking`` guard on its estimate)."""

    def __init__(self, time_s: float, mu: float, tan_alpha: float, pad_temp_c: float):
        super().__init__(f"plant friction mu {mu:.4f} reached tan(alpha) {tan_alpha:.4f} at t = {time_s:.3f} s "
                         f"(pad at {pad_temp_c:.1f} C): the wedge self-locks")
        self.time_s, self.mu, self.tan_alpha, self.pad_temp_c = time_s, mu, tan_alpha, pad_temp_c


class _Discrete:
    __slots__ = ("ad", "bd", "advance")

    def __init__(self, params: PlantParams, dt_s: float, mu: float, in_contact: bool, eta: float | None = None):
        ad, bd = zoh(continuous_model(params, mu=mu, in_contact=in_contact, eta=eta), dt_s)
        self._bind(ad, bd)

    @classmethod
    def of(cls, ad: np.ndarray, bd: np.ndarray) -> "_Discrete":
        """From matrices already discretized (a block of the mu grid)."""
        d = cls.__new__(cls)
        d._bind(ad, bd)
        return d

    def _bind(self, ad: np.ndarray, bd: np.ndarray) -> None:
        self.ad = tuple(float(v) for v in ad.ravel())
        self.bd = tuple(float(v) for v in bd.ravel())
        self.advance = _stepper(self.ad, self.bd)


class Plant:
    """The 5-state EWB stepped at a fixed period ``dt_s`` with a held voltage.

    Extensions (off by default, see PlantParams): the air gap (x_w is measured from pad
    contact; the wedge starts ``air_gap_m / tan(alpha)`` short of it, and without
    contact there is no calliper force and no clamping force, which also models pad
    lift-off on a release overshoot); a friction coefficient over time
    (``mu_table``), re-discretized whenever mu changes; and those of sim_backend/friction.py,
    stepped by ``_step_extended`` in this order each step:

    1. mu = mu_base(t) f_T(T) f_wet(t) s(omega_disc(t)) at the step's start; at or beyond
       tan(alpha) the step raises ``PlantSelfLocked`` (never a NaN);
    2. the state advances on the discretization of (mu rounded to ``MU_GRID``, contact, screw mode),
       kept in a bounded cache: no matrix exponential per tick;
    3. the pad heats with the step's friction power (mu and F_c of its start, held);
    4. the screw mode follows the power through the screw: it switches once that power has kept
       the other sign ``screw_mode_switch_ticks`` steps in a row and |omega_m| exceeds
       ``screw_mode_switch_speed_radps`` (the mode of the next step).
    """

    def __init__(self, params: PlantParams, dt_s: float, rig: RigParams | None = None):
        if not dt_s > 0:
            raise ValueError(f"plant step dt_s must be > 0, got {dt_s!r}")
        self.params = params
        self.rig = rig
        self.dt_s = float(dt_s)
        self._by_direction = params.screw_efficiency_by_direction
        self._friction_varies = params.friction_varies
        # the divisor of the motor row's screw terms per mode: eta_f driving, 1/eta_b back-driven
        self.etas = (params.screw_efficiency,
                     1.0 / params.back_driven_efficiency if self._by_direction else params.screw_efficiency)
        self._speed_table = rig.disc_speed_columns() if rig is not None else ((0.0,), (0.0,))
        self._wet_table = (tuple(t for t, _ in params.wet_table), tuple(v for _, v in params.wet_table)
                           ) if params.wet_table is not None else None
        self._screw_power = friction.screw_power(params)
        self._speed_const = self._speed_table[1][0] if len(self._speed_table[0]) == 1 else None
        self._radius_m = params.pad_effective_radius_m
        self._tan_alpha = math.tan(math.radians(params.alpha_deg))
        self._k_force = params.caliper_stiffness_n_per_m * self._tan_alpha
        self._gap = params.air_gap_enabled  # read every step
        self._a3_a4 = params.lead_m * params.n_a / (2 * math.pi) * math.cos(params.beta_rad)
        self._cache: dict[tuple[float, bool], _Discrete] = {}
        self._mu_varies = params.mu_table is not None
        self._mu_table = params.mu_columns()  # once: looked up every step when mu varies
        self._mu = params.mu_at(0.0)
        self._contact = self._discrete(self._mu, True)
        self._free = self._discrete(self._mu, False) if params.air_gap_enabled else None
        self._friction_at = self._friction_model()
        if self._by_direction or self._friction_varies:
            self.step = self._step_extended  # the linear model's step stays as it was, bit for bit
        self.reset()

    def _discrete(self, mu: float, in_contact: bool, mode: int = DRIVING) -> _Discrete:
        """The discretization at an exact mu (plant.mu or mu_table), per screw mode (driving: eta_f,
        the linear model's own)."""
        key = (mu, in_contact, mode)
        d = self._cache.get(key)
        if d is None:
            if len(self._cache) > 64:  # a mu table changes mu every step: keep the cache small
                self._cache.clear()
            d = self._cache[key] = _Discrete(self.params, self.dt_s, mu, in_contact,
                                             None if mode == DRIVING else self.etas[mode])
        return d

    def _discrete_on_grid(self, j: int, in_contact: bool, mode: int) -> _Discrete:
        """The discretization at mu = j MU_GRID: from its block of the grid (``_grid_block``), its
        closure kept in a least-recently-used cache of MU_CACHE_SIZE."""
        key = (j, in_contact, mode)
        if key == self._last_key:  # most steps: the same point as the last one
            return self._last_discrete
        cache = self._grid_cache
        d = cache.pop(key, None)
        if d is None:
            if len(cache) >= MU_CACHE_SIZE:
                del cache[next(iter(cache))]
            ad, bd = self._grid_block(j // MU_BLOCK, in_contact, mode)
            d = _Discrete.of(ad[j % MU_BLOCK], bd[j % MU_BLOCK])
        cache[key] = d  # most recently used last
        self._last_key, self._last_discrete = key, d
        return d

    def _grid_block(self, block: int, in_contact: bool, mode: int) -> tuple[np.ndarray, np.ndarray]:
        """Ad, Bd of the MU_BLOCK grid points from mu = block MU_BLOCK MU_GRID on, in one stacked
        discretization (each matrix as it is alone: continuous_model and zoh_stack), blocks kept LRU."""
        key = (block, in_contact, mode)
        blocks = self._grid_blocks
        found = blocks.pop(key, None)
        if found is None:
            if len(blocks) >= MU_BLOCK_CACHE:
                del blocks[next(iter(blocks))]
            mus = np.arange(block * MU_BLOCK, (block + 1) * MU_BLOCK) * MU_GRID
            model = continuous_model(self.params, mu=mus, in_contact=in_contact, eta=self.etas[mode])
            found = zoh_stack(model.A, model.B, self.dt_s)
        blocks[key] = found
        return found

    def friction_now(self, t_s: float) -> float:
        """The plant's mu at ``t_s`` with the current pad temperature (the friction model, step 1)."""
        return self._friction_at(t_s, self.disc_speed_radps(t_s))

    def disc_speed_radps(self, t_s: float) -> float:
        speed = self._speed_table
        return speed[1][0] if len(speed[0]) == 1 else piecewise_linear(*speed, t_s)

    def _friction_model(self) -> Callable[[float, float], float]:
        """mu(t, omega_disc) = mu_base(t) f_T(T) f_wet(t) s(omega_disc), T the pad's now: only the
        factors that are on, bound once (it runs every step)."""
        p = self.params
        mu_varies, mu_table, mu0 = self._mu_varies, self._mu_table, p.mu
        thermal, wet = p.pad_thermal_enabled, self._wet_table
        omega_s = p.mu_low_speed_radps
        temperature_factor, speed_factor = friction.temperature_factor, friction.speed_factor
        ref, k_t, fade, k_fade = p.mu_ref_temp_c, p.mu_temp_coeff_per_k, p.mu_fade_temp_c, p.mu_fade_coeff_per_k

        def mu_at(t_s: float, disc_speed_radps: float) -> float:
            mu = piecewise_linear(*mu_table, t_s) if mu_varies else mu0
            if thermal:
                mu *= temperature_factor(self.pad_temp_c, ref, k_t, fade, k_fade)
            if wet is not None:
                mu *= piecewise_linear(*wet, t_s)
            if omega_s is not None:
                mu *= speed_factor(disc_speed_radps, omega_s)
            return mu
        return mu_at

    def _step_extended(self, voltage_v: float) -> float:
        """``step`` with the extensions on (the class docstring's steps 1-4)."""
        t = self.steps * self.dt_s
        f0 = self._clamp_force_n
        speed = self._speed_const if self._speed_const is not None else self.disc_speed_radps(t)
        if self._friction_varies:
            mu = self._friction_at(t, speed)
            if mu >= self._tan_alpha:
                self.self_locked = True
                raise PlantSelfLocked(t, mu, self._tan_alpha, self.pad_temp_c)
            self.mu = mu
            x = self.x
            d = self._discrete_on_grid(round(mu / MU_GRID), self._free is None or x[0] >= 0.0, self.screw_mode)
        else:
            mu = self.mu = piecewise_linear(*self._mu_table, t) if self._mu_varies else self._mu
            x = self.x
            d = self._discrete(mu, self._free is None or x[0] >= 0.0, self.screw_mode)
        x = self.x = d.advance(x, voltage_v)
        self.steps += 1
        f = self._clamp_force_n = self._force_at(x[0])
        if self._thermal is not None:
            self.pad_temp_c = self._thermal.step(friction_power_w(mu, f0, speed, self._radius_m))
        if self._by_direction:
            self._follow_power(x)
        return f

    def _follow_power(self, x: list[float]) -> None:
        """Step 4: the screw mode for the next step, from the power through the screw now."""
        power = self._screw_power(x)
        mode = self.screw_mode
        against = (power < 0.0) if mode == DRIVING else (power > 0.0)
        if not against:
            self._against_ticks = 0
            return
        self._against_ticks += 1
        p = self.params
        if self._against_ticks >= p.screw_mode_switch_ticks and abs(x[3]) > p.screw_mode_switch_speed_radps:
            self.screw_mode = BACK_DRIVEN if mode == DRIVING else DRIVING
            self.screw_mode_switches += 1
            self._against_ticks = 0

    def reset(self, state: list[float] | None = None) -> None:
        """Back to rest (or to a given 5-state vector); time back to zero.

        With the air gap, x_w is measured from pad contact and starts at -gap/tan(alpha);
        the motor angle then starts where the screw is unloaded, -gap/(tan(alpha) a3 cos(beta)),
        and ``theta_rest_rad`` holds that angle so that sensors and the reported state
        count the motor angle from rest, as an encoder zeroed at power-up does.
        """
        if state is None:
            x_w = -self.params.air_gap_m / self._tan_alpha if self.params.air_gap_enabled else 0.0
            state = [x_w, 0.0, x_w / self._a3_a4, 0.0, 0.0]
        if len(state) != 5:
            raise ValueError("plant state has 5 entries: x_w, v_w, theta_m, omega_m, i_m")
        self.x = [float(v) for v in state]  # the plant's own: set through reset (the force follows it)
        self.theta_rest_rad = self.x[2] if self.params.air_gap_enabled else 0.0
        self.steps = 0
        self._clamp_force_n = self._force_at(self.x[0])
        p = self.params
        self._thermal = friction.PadThermal(p.pad_heat_capacity_j_per_k, p.pad_thermal_resistance_k_per_w,
                                            p.pad_heat_share, p.ambient_temp_c, self.dt_s
                                            ) if p.pad_thermal_enabled else None
        self.pad_temp_c = p.ambient_temp_c
        self.screw_mode = DRIVING
        self.screw_mode_switches = 0
        self._against_ticks = 0
        self.self_locked = False
        self._grid_cache: dict[tuple, _Discrete] = {}
        self._grid_blocks: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._last_key: tuple | None = None
        self._last_discrete: _Discrete | None = None
        self.mu = self.friction_now(0.0) if self._friction_varies else self._mu

    @property
    def time_s(self) -> float:
        return self.steps * self.dt_s

    def _force_at(self, x_w_m: float) -> float:
        """Clamping force at wedge position ``x_w_m``: none off the disc (with the air gap)."""
        f = self._k_force * x_w_m
        return max(f, 0.0) if self._gap else f

    @property
    def force_n(self) -> float:
        return self._clamp_force_n  # of the current state (reset and step keep it)

    @property
    def state(self) -> PlantState:
        """The true state; theta_m counted from rest."""
        x0, x1, x2, x3, x4 = self.x
        # tuple.__new__ as PlantState._make does: the NamedTuple's own __new__ is a Python call
        return _new_tuple(PlantState, (x0, x1, x2 - self.theta_rest_rad, x3, x4, self._clamp_force_n,
                                       self.pad_temp_c, self.mu, self.screw_mode == BACK_DRIVEN))

    def step(self, voltage_v: float) -> float:
        """Apply ``voltage_v`` for one period; return the clamping force at the end of it."""
        if self._mu_varies:
            mu = piecewise_linear(*self._mu_table, self.time_s)
            if mu != self._mu:
                self._mu = self.mu = mu
                self._contact = self._discrete(mu, True)
                if self._free is not None:
                    self._free = self._discrete(mu, False)
        x = self.x
        d = self._contact if (self._free is None or x[0] >= 0.0) else self._free
        x = self.x = d.advance(x, voltage_v)
        self.steps += 1
        f = self._clamp_force_n = self._force_at(x[0])
        return f

    def discrete_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Ad, Bd of the contact model at the current mu (for tests and reports)."""
        return np.array(self._contact.ad).reshape(5, 5), np.array(self._contact.bd).reshape(5, 1)


class BatchPlant:
    """N plants stepped together, each with its own parameters (``PlantValues``): the batched
    engine's ``Plant``. The same matrices (``continuous_model`` and ``zoh_stack`` of each
    sample), the same air gap and force rule; the state is (5, N), a row per state, and each
    row is summed in the scalar step's order (Ad x left to right, then Bd u)."""

    def __init__(self, values: PlantValues, dt_s: float):
        if not dt_s > 0:
            raise ValueError(f"plant step dt_s must be > 0, got {dt_s!r}")
        self.values = values
        self.n = values.n
        self._gap = bool(values.air_gap_enabled[0])
        t = np.array([math.tan(math.radians(a)) for a in values.alpha_deg])
        self._k_force = values.caliper_stiffness_n_per_m * t
        self._contact = self._matrices(values, dt_s, True)
        self._free = self._matrices(values, dt_s, False) if self._gap else None
        x_w = -values.air_gap_m / t if self._gap else np.zeros(self.n)
        a3_a4 = values.lead_m * values.n_a / (2 * math.pi) * np.array([math.cos(b) for b in values.beta_rad])
        self.x = np.array([x_w, np.zeros(self.n), x_w / a3_a4, np.zeros(self.n), np.zeros(self.n)])
        self.theta_rest_rad = self.x[2].copy() if self._gap else np.zeros(self.n)
        self.force_n = self._force_at(self.x[0])

    @staticmethod
    def _matrices(values: PlantValues, dt_s: float, in_contact: bool) -> tuple[np.ndarray, np.ndarray]:
        """Ad as (5, 5, N) and Bd as (5, N): the sample axis last, so a row of the step is a vector op."""
        model = continuous_model(values, in_contact=in_contact)
        ad, bd = zoh_stack(model.A, model.B, dt_s)
        return np.ascontiguousarray(ad.transpose(1, 2, 0)), np.ascontiguousarray(bd[:, :, 0].T)

    def _force_at(self, x_w_m: np.ndarray) -> np.ndarray:
        f = self._k_force * x_w_m
        return np.maximum(f, 0.0) if self._gap else f

    def step(self, voltage_v: np.ndarray) -> np.ndarray:
        """Apply each sample's voltage for one period; the clamping forces at the end of it."""
        ad, bd = self._contact
        x = self.x
        if self._free is not None:
            on = x[0] >= 0.0
            ad = np.where(on, ad, self._free[0])
            bd = np.where(on, bd, self._free[1])
        x = self.x = (ad * x).sum(axis=1) + bd * voltage_v
        f = self.force_n = self._force_at(x[0])
        return f
