"""Continuous state-space model of the EWB, exactly as in the reference (section 2)."""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim_backend.expm import expm
from sim_backend.params import EXTENSION_KEYS, PlantParams

STATE_NAMES = ("x_w_m", "v_w_mps", "theta_m_rad", "omega_m_radps", "i_m_a")


@dataclass(frozen=True)
class ContinuousModel:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    def eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.A)

    def dc_gain_n_per_v(self) -> float:
        """Steady-state clamping force per volt: -C A^-1 B + D."""
        return float((-self.C @ np.linalg.solve(self.A, self.B) + self.D)[0, 0])


def continuous_model(p: PlantParams | PlantValues, mu: float | np.ndarray | None = None,
                     in_contact: bool = True, eta: float | None = None) -> ContinuousModel:
    """A, B, C, D of the 5-state plant. ``in_contact=False`` drops the calliper (pad off the disc).
    ``eta`` replaces ``screw_efficiency`` as the divisor of the motor row's screw terms: the
    back-driven screw (sim_backend/friction.py) is ``eta = 1 / eta_b`` (its terms multiplied by eta_b).

    With ``PlantValues`` (each key an array over N samples) the matrices are stacked, (N, 5, 5) ...:
    the one definition of the model for the scalar plant and the batched engine (each entry is the
    same IEEE expression on a float or on an array, so a sample's matrices equal the scalar ones)."""
    mu = p.mu if mu is None else mu
    t = _elementwise(math.tan, _elementwise(math.radians, p.alpha_deg))
    a2 = p.wedge_mass_kg * (t ** 2 + 1)
    a3 = p.lead_m * p.n_a / (2 * math.pi)
    a4 = _elementwise(math.cos, p.beta_rad)
    k_cal = p.caliper_stiffness_n_per_m if in_contact else 0.0 * p.caliper_stiffness_n_per_m
    kw = k_cal * t * (mu - t)  # misprint 1 corrected: (mu - t), restoring when t > mu
    ka, da = p.screw_stiffness_n_per_m, p.screw_damping_n_s_per_m
    jm = p.motor_inertia_kg_m2
    eta = p.screw_efficiency if eta is None else eta
    shape = np.shape(kw)
    A = np.zeros(shape + (5, 5))
    A[..., 0, 1] = 1
    A[..., 1, 0] = (kw - ka / a4 ** 2) / a2
    A[..., 1, 1] = -da / (a2 * a4 ** 2)
    A[..., 1, 2] = ka * a3 / (a2 * a4)
    A[..., 1, 3] = da * a3 / (a2 * a4)
    A[..., 2, 3] = 1
    A[..., 3, 0] = ka * a3 / (eta * jm * a4)
    A[..., 3, 1] = da * a3 / (eta * jm * a4)
    A[..., 3, 2] = -ka * a3 ** 2 / (eta * jm)
    A[..., 3, 3] = -p.motor_friction_nm_s_per_rad / jm - da * a3 ** 2 / (eta * jm)
    A[..., 3, 4] = p.motor_torque_constant_nm_per_a / jm
    A[..., 4, 3] = -p.motor_back_emf_v_s_per_rad / p.motor_inductance_h
    A[..., 4, 4] = -p.motor_resistance_ohm / p.motor_inductance_h
    B = np.zeros(shape + (5, 1))
    B[..., 4, 0] = 1 / p.motor_inductance_h
    C = np.zeros(shape + (1, 5))
    C[..., 0, 0] = k_cal * t
    return ContinuousModel(A, B, C, np.zeros(shape + (1, 1)))


def _elementwise(f, x):
    """``f`` (a ``math`` function) of a float, or of each element of an array: the same libm result
    either way (numpy's own tan and cos may differ from libm's in the last bit)."""
    if np.ndim(x) == 0:
        return f(x)
    values, inverse = np.unique(x, return_inverse=True)
    return np.array([f(float(v)) for v in values])[inverse].reshape(np.shape(x))


class BatchRefused(ValueError):
    """A configuration the batched engine does not model (an extension that moves the matrices per tick)."""


class PlantValues:
    """The plant's keys as arrays over N samples (the batched engine's ``PlantParams``).

    Every numeric key of the base parameters, overridden per sample where ``overrides`` gives an
    array of N values; ``geometry`` may be an array of names. ``mu_table`` is not batched (the
    sweeps vary ``mu``): a base with one is refused."""

    def __init__(self, base: PlantParams, overrides: Mapping[str, Any], n: int):
        if base.mu_table is not None:
            raise ValueError("plant.mu_table is not batched (a sweep varies plant.mu): unset the table")
        on = base.extensions_on + [k for k in overrides if k in EXTENSION_KEYS]
        if on:
            raise BatchRefused(f"plant.{on[0]} is not batched (the batched engine is the linear model: its matrices "
                               "are fixed per sample); the scalar engine runs it")
        names = set(type(base).model_fields) - {"mu_table"} - EXTENSION_KEYS
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise KeyError(f"plant has no key {unknown[0]!r}")
        self.n = n
        for name in sorted(names):
            v = overrides.get(name, getattr(base, name))
            kind = object if name == "geometry" else bool if name == "air_gap_enabled" else float
            arr = np.broadcast_to(np.asarray(v, dtype=kind), (n,))
            setattr(self, name, arr)
        if np.any(self.air_gap_enabled != self.air_gap_enabled[0]):
            raise ValueError("plant.air_gap_enabled must be the same for every sample of a batch")

    @property
    def beta_rad(self) -> np.ndarray:
        return np.where(self.geometry == "optimized", _elementwise(math.radians, self.alpha_deg), 0.0)

    @property
    def n_a(self) -> np.ndarray:
        return 1.0 / self.gear_ratio


def zoh(model: ContinuousModel, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization: expm of the augmented [[A, B], [0, 0]] * dt."""
    return zoh_stack(model.A, model.B, dt_s)


def zoh_stack(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``zoh`` of stacked continuous matrices, (..., n, n) and (..., n, m): one discretization for
    the scalar plant and the batched engine (each matrix of a stack discretized as it is alone)."""
    n, m = b.shape[-2:]
    aug = np.zeros(a.shape[:-2] + (n + m, n + m))
    aug[..., :n, :n] = a
    aug[..., :n, n:] = b
    e = expm(aug * dt_s)
    return e[..., :n, :n], e[..., :n, n:]


def static_force_per_motor_rad(p: PlantParams, mu: float | None = None) -> float:
    """Clamping force per radian of motor angle at equilibrium, in contact (N/rad).

    From the wedge row of A with v = omega = 0: x_w / theta_m = -A[1,2] / A[1,0]. The screw
    mode is near 8 kHz, so within the loop's bandwidth force and encoder angle keep this
    ratio; the plausibility check compares them through it.
    """
    m = continuous_model(p, mu=mu)
    return float(m.C[0, 0] * (-m.A[1, 2] / m.A[1, 0]))


def contact_motor_angle_rad(p: PlantParams) -> float:
    """Motor angle at which the pad touches the disc (0 without the air-gap extension)."""
    if not p.air_gap_enabled:
        return 0.0
    t = math.tan(math.radians(p.alpha_deg))
    a3 = p.lead_m * p.n_a / (2 * math.pi)
    return (p.air_gap_m / t) / (a3 * math.cos(p.beta_rad))  # free travel: x_w = a3 cos(beta) theta
