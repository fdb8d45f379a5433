"""The discretized plant with a stepping API.

Exact ZOH at the given step: exact for a voltage held over each period, and stable on
the ~8 kHz screw mode at any step. The step itself runs on Python floats (a 5x5
matrix-vector product unrolled), which is several times faster than numpy for so
small a system and keeps the engine above 200x real time.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from sim_backend.model import continuous_model, zoh
from sim_backend.params import PlantParams
from sim_backend.table import piecewise_linear


class PlantState(NamedTuple):
    x_w_m: float
    v_w_mps: float
    theta_m_rad: float
    omega_m_radps: float
    i_m_a: float
    clamp_force_n: float


class _Discrete:
    __slots__ = ("ad", "bd")

    def __init__(self, params: PlantParams, dt_s: float, mu: float, in_contact: bool):
        ad, bd = zoh(continuous_model(params, mu=mu, in_contact=in_contact), dt_s)
        self.ad = tuple(float(v) for v in ad.ravel())
        self.bd = tuple(float(v) for v in bd.ravel())


class Plant:
    """The 5-state EWB stepped at a fixed period ``dt_s`` with a held voltage.

    Extensions (off by default, see PlantParams): the air gap (x_w is measured from pad
    contact; the wedge starts ``air_gap_m / tan(alpha)`` short of it, and without
    contact there is no calliper force and no clamping force, which also models pad
    lift-off on a release overshoot); and a friction coefficient over time
    (``mu_table``), re-discretized whenever mu changes.
    """

    def __init__(self, params: PlantParams, dt_s: float):
        if not dt_s > 0:
            raise ValueError(f"plant step dt_s must be > 0, got {dt_s!r}")
        self.params = params
        self.dt_s = float(dt_s)
        self._tan_alpha = math.tan(math.radians(params.alpha_deg))
        self._k_force = params.caliper_stiffness_n_per_m * self._tan_alpha
        self._a3_a4 = params.lead_m * params.n_a / (2 * math.pi) * math.cos(params.beta_rad)
        self._cache: dict[tuple[float, bool], _Discrete] = {}
        self._mu_varies = params.mu_table is not None
        self._mu_table = params.mu_columns()  # once: looked up every step when mu varies
        self._mu = params.mu_at(0.0)
        self._contact = self._discrete(self._mu, True)
        self._free = self._discrete(self._mu, False) if params.air_gap_enabled else None
        self.reset()

    def _discrete(self, mu: float, in_contact: bool) -> _Discrete:
        key = (mu, in_contact)
        d = self._cache.get(key)
        if d is None:
            if len(self._cache) > 64:  # a mu table changes mu every step: keep the cache small
                self._cache.clear()
            d = self._cache[key] = _Discrete(self.params, self.dt_s, mu, in_contact)
        return d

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
        self.x = [float(v) for v in state]
        self.theta_rest_rad = self.x[2] if self.params.air_gap_enabled else 0.0
        self.steps = 0

    @property
    def time_s(self) -> float:
        return self.steps * self.dt_s

    @property
    def force_n(self) -> float:
        f = self._k_force * self.x[0]
        return max(f, 0.0) if self.params.air_gap_enabled else f

    @property
    def state(self) -> PlantState:
        """The true state; theta_m counted from rest."""
        x = self.x
        return PlantState(x[0], x[1], x[2] - self.theta_rest_rad, x[3], x[4], self.force_n)

    def step(self, voltage_v: float) -> float:
        """Apply ``voltage_v`` for one period; return the clamping force at the end of it."""
        if self._mu_varies:
            mu = piecewise_linear(*self._mu_table, self.time_s)
            if mu != self._mu:
                self._mu = mu
                self._contact = self._discrete(mu, True)
                if self._free is not None:
                    self._free = self._discrete(mu, False)
        x0, x1, x2, x3, x4 = self.x
        d = self._contact if (self._free is None or x0 >= 0.0) else self._free
        a = d.ad
        b = d.bd
        u = voltage_v
        self.x = [
            a[0] * x0 + a[1] * x1 + a[2] * x2 + a[3] * x3 + a[4] * x4 + b[0] * u,
            a[5] * x0 + a[6] * x1 + a[7] * x2 + a[8] * x3 + a[9] * x4 + b[1] * u,
            a[10] * x0 + a[11] * x1 + a[12] * x2 + a[13] * x3 + a[14] * x4 + b[2] * u,
            a[15] * x0 + a[16] * x1 + a[17] * x2 + a[18] * x3 + a[19] * x4 + b[3] * u,
            a[20] * x0 + a[21] * x1 + a[22] * x2 + a[23] * x3 + a[24] * x4 + b[4] * u,
        ]
        self.steps += 1
        return self.force_n

    def discrete_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """Ad, Bd of the contact model at the current mu (for tests and reports)."""
        return np.array(self._contact.ad).reshape(5, 5), np.array(self._contact.bd).reshape(5, 1)
