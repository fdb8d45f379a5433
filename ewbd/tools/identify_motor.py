"""``--model motor`` for `ewbd identify`, and the vocabulary every model kind speaks to the fit.

Model: the DC motor with the wedge off the disc,

    L_m di/dt = V - R_m i - K_e w,     dw/dt = k i - d w,     dtheta/dt = w,

with k = K_t/J_m and d = D_m/J_m. This is the reference plant with the calliper off and
the screw spring rigid; the wedge mass it drops, reflected to the motor shaft
(M_w (tan^2 alpha + 1) a3^2 cos^2 beta / eta), is about 3e-6 of J_m. Without a torque
measurement only K_t/J_m and D_m/J_m are observable; K_t = K_e (an ideal motor in SI
units; the reference's 0.0156 and 0.0158 differ by 1.3 %) is the stated assumption that
gives J_m and D_m.

One rule: a model kind names its channels, its unknowns (ParameterVector: positive physical
parameters as logarithms, started from the shipped reference values, never the log's own config,
which on the model is the truth; then the nuisance parameters) and the config keys it gives as
products of powers of them (Quantities), with the assumptions they rest on; the fit
(ewbd.tools.identify_fit) knows nothing of motors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ewbd.tools.identify_record import IdentifyError, Record
from ewbd.tools.identify_sim import encoder_speed, simulate

MAX_FREE_FORCE_N = 200.0  # above this the load cell says the pad touched the disc

KEYS = {
    "R_m": "plant.motor_resistance_ohm", "L_m": "plant.motor_inductance_h",
    "K_e": "plant.motor_back_emf_v_s_per_rad", "K_t": "plant.motor_torque_constant_nm_per_a",
    "J_m": "plant.motor_inertia_kg_m2", "D_m": "plant.motor_friction_nm_s_per_rad",
    "K_cal": "plant.caliper_stiffness_n_per_m", "eta": "plant.screw_efficiency", "mu": "plant.mu",
    "K_a": "plant.screw_stiffness_n_per_m", "D_a": "plant.screw_damping_n_s_per_m",
}
_MOTOR_NAMES = ("R", "L", "Ke", "k", "d")


def reference_plant():
    """The shipped reference plant (the fit's start, and the default geometry)."""
    from ewbd.config import load_config
    return load_config(None)[0].plant


def _reference() -> dict:
    p = reference_plant()
    return {"R": p.motor_resistance_ohm, "L": p.motor_inductance_h, "Ke": p.motor_back_emf_v_s_per_rad,
            "k": p.motor_torque_constant_nm_per_a / p.motor_inertia_kg_m2,
            "d": p.motor_friction_nm_s_per_rad / p.motor_inertia_kg_m2}


@dataclass(frozen=True)


class Parameter:
    """One unknown of the fit, in the fit's coordinates (a logarithm for a physical parameter)."""

    name: str
    start: float
    lo: float
    hi: float


def log_parameter(name: str, value: float) -> Parameter:
    """A positive physical parameter, fitted as its logarithm, within a factor e^8 of its start."""
    x0 = math.log(value)
    return Parameter(name, x0, x0 - 8.0, x0 + 8.0)


class ParameterVector:
    """The fit's vector: the log-parameters first, then the nuisance parameters (as they are)."""

    def __init__(self, log: tuple[Parameter, ...], nuisance: tuple[Parameter, ...]):
        self.log, self.nuisance = log, nuisance
        every = log + nuisance
        self.names = [q.name for q in every]
        self.x0 = [q.start for q in every]
        self.lo, self.hi = [q.lo for q in every], [q.hi for q in every]

    def values(self, x: np.ndarray) -> dict[str, float]:
        """The model's parameters at the fit's vector ``x`` (the log-parameters exponentiated)."""
        n_log = len(self.log)
        return {n: (math.exp(v) if i < n_log else v) for i, (n, v) in enumerate(zip(self.names, x))}


@dataclass


class Quantities:
    """Config-key quantities, each a product of powers of the fitted log-parameters
    (key -> (value, {parameter: power})), with the assumptions they rest on and the keys the
    model cannot observe at all."""

    values: dict[str, tuple[float, dict[str, float]]]
    assumptions: list[str]
    not_observable: list[str]


@dataclass


class ScrewFriction:
    """What the fit says about plant.mu and plant.screw_efficiency: estimates of both, or the one
    combination the data determine (``confounded``), or neither."""

    estimates: dict[str, dict[str, float]]
    confounded: list[dict]
    not_identifiable: list[str]
    assumptions: list[str]


class MotorModel:
    """``--model motor``: the DC motor with the wedge off the disc, seen in current and speed."""

    telemetry = ("current_a", "encoder_angle_rad")
    needs = "the voltage command, current and encoder angle"
    channels = ("current", "speed")  # measured and predicted, in this order

    def check_contact(self, path: str, max_force_n: float) -> None:
        if max_force_n > MAX_FREE_FORCE_N:
            raise IdentifyError(f"log {path}: the load cell read up to {max_force_n:.0f} N: the pad was on the disc; "
                                "the motor model needs the wedge off it (plant.air_gap_enabled, ident-* motor "
                                "experiments) or use --model full")

    def parameters(self, rec: Record, theta0: float) -> ParameterVector:
        """Started from the shipped reference values (never the log's own config: on the model, the truth).
        Nuisance parameters: the input delay and the current-sensor offset."""
        ref = _reference()
        return ParameterVector(tuple(log_parameter(n, ref[n]) for n in _MOTOR_NAMES),
                               (Parameter("tau", 0.5 * rec.dt_s, 0.0, 4.0 * rec.dt_s),
                                Parameter("i_off", 0.0, -np.inf, np.inf)))

    def measured(self, rec: Record, w_meas: np.ndarray) -> list[np.ndarray]:
        return [rec.i_a, w_meas]

    def predicted(self, p: dict[str, float], states: np.ndarray, rec: Record, theta0: float,
                  measured_at: np.ndarray) -> list[np.ndarray]:
        """The channels of ``measured`` from the simulated states [i, w, theta]."""
        return [states[:, 0] + p["i_off"], encoder_speed(states[:, 2], rec.dt_s, measured_at)]

    def for_record(self, rec: Record, geometry: dict) -> MotorModel:
        """The model for this record on this rig (the screw's modes, for ``--model full``)."""
        return self

    def simulate(self, p: dict[str, float], rec: Record, theta0: float) -> np.ndarray:
        return simulate(p, rec.u_v, rec.dt_s, theta0)

    def screw_friction(self, p: dict[str, float], params: ParameterVector, cov: np.ndarray,
                       geometry: dict) -> ScrewFriction:
        """What the fit says about plant.mu and plant.screw_efficiency (nothing, off the disc)."""
        return ScrewFriction({}, [], [], [])

    def quantities(self, p: dict[str, float], geometry: dict | None) -> Quantities:
        return Quantities(
            {"R_m": (p["R"], {"R": 1}), "L_m": (p["L"], {"L": 1}), "K_e": (p["Ke"], {"Ke": 1}),
             "K_t": (p["Ke"], {"Ke": 1}),                                         # K_t = K_e (assumption)
             "J_m": (p["Ke"] / p["k"], {"Ke": 1, "k": -1}),
             "D_m": (p["d"] * p["Ke"] / p["k"], {"d": 1, "Ke": 1, "k": -1})},
            ["K_t = K_e: an ideal motor in SI units (the reference's 0.0156 vs 0.0158 differ by 1.3 %); "
             "J_m and D_m follow from K_t/J_m and D_m/J_m under it",
             "viscous friction only (no Coulomb term), linear motor, voltage held over each period (ZOH)"],
            [])
