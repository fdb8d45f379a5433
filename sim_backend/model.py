"""Continuous state-space model of the EWB, exactly as in the reference (section 2)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim_backend.params import PlantParams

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


def continuous_model(p: PlantParams, mu: float | None = None, in_contact: bool = True) -> ContinuousModel:
    """A, B, C, D of the 5-state plant. ``in_contact=False`` drops the calliper (pad off the disc)."""
    mu = p.mu if mu is None else mu
    t = math.tan(math.radians(p.alpha_deg))
    a2 = p.wedge_mass_kg * (t ** 2 + 1)
    a3 = p.lead_m * p.n_a / (2 * math.pi)
    a4 = math.cos(p.beta_rad)
    k_cal = p.caliper_stiffness_n_per_m if in_contact else 0.0
    kw = k_cal * t * (mu - t)  # misprint 1 corrected: (mu - t), restoring when t > mu
    ka, da = p.screw_stiffness_n_per_m, p.screw_damping_n_s_per_m
    jm, eta = p.motor_inertia_kg_m2, p.screw_efficiency
    A = np.array([
        [0, 1, 0, 0, 0],
        [(kw - ka / a4 ** 2) / a2, -da / (a2 * a4 ** 2), ka * a3 / (a2 * a4), da * a3 / (a2 * a4), 0],
        [0, 0, 0, 1, 0],
        [ka * a3 / (eta * jm * a4), da * a3 / (eta * jm * a4), -ka * a3 ** 2 / (eta * jm),
         -p.motor_friction_nm_s_per_rad / jm - da * a3 ** 2 / (eta * jm), p.motor_torque_constant_nm_per_a / jm],
        [0, 0, 0, -p.motor_back_emf_v_s_per_rad / p.motor_inductance_h,
         -p.motor_resistance_ohm / p.motor_inductance_h],
    ], dtype=float)
    B = np.array([[0], [0], [0], [0], [1 / p.motor_inductance_h]], dtype=float)
    C = np.array([[k_cal * t, 0, 0, 0, 0]], dtype=float)
    D = np.zeros((1, 1))
    return ContinuousModel(A, B, C, D)


def zoh(model: ContinuousModel, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization: expm of the augmented [[A, B], [0, 0]] * dt."""
    from scipy.linalg import expm

    n, m = model.B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = model.A
    aug[:n, n:] = model.B
    e = expm(aug * dt_s)
    return e[:n, :n], e[:n, n:]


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
