"""Typed, validated parameters of the plant and its sensors.

Values have no defaults here: the reference build lives in one place, the shipped
config file ``ewbd/defaults/ewbd.yaml``; this module says what a valid value is.
"""
from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, conlist, model_validator

from sim_backend.table import piecewise_linear

_STRICT = ConfigDict(extra="forbid", strict=True, frozen=True)


class SelfLockingDesign(ValueError):
    """tan(alpha) <= mu: the wedge self-locks, the linear model and the safe state do not hold."""


class PlantParams(BaseModel):
    """The EWB of the reference design (section 3), SI units; the unit is in each key."""

    model_config = _STRICT

    geometry: Literal["optimized", "normal"]  # selects beta: alpha (optimized) or 0 (normal)
    mu: float = Field(gt=0, description="pad friction coefficient")
    alpha_deg: float = Field(gt=0, lt=90, description="wedge angle")
    motor_resistance_ohm: float = Field(gt=0)
    motor_inductance_h: float = Field(gt=0)
    motor_back_emf_v_s_per_rad: float = Field(gt=0)
    motor_torque_constant_nm_per_a: float = Field(gt=0)
    motor_inertia_kg_m2: float = Field(gt=0)
    motor_friction_nm_s_per_rad: float = Field(ge=0)
    gear_ratio: float = Field(gt=0, description="reduction N:1 (the reference's N_a = 1/gear_ratio)")
    lead_m: float = Field(gt=0, description="screw lead L_a")
    screw_stiffness_n_per_m: float = Field(gt=0)
    screw_damping_n_s_per_m: float = Field(ge=0)
    screw_efficiency: float = Field(gt=0, le=1)
    wedge_mass_kg: float = Field(gt=0)
    caliper_stiffness_n_per_m: float = Field(gt=0)
    brake_factor_warn_above: float = Field(gt=0, description="warn when C* exceeds this (near self-locking)")
    # Non-linear extensions, off by default.
    air_gap_enabled: bool
    air_gap_m: float = Field(ge=0, description="pad-to-disc gap at rest, normal to the disc")
    mu_table: list[conlist(float, min_length=2, max_length=2)] | None = Field(
        default=None, description="friction over time [[t_s, mu], ...], linear between points; replaces mu")

    @model_validator(mode="after")
    def _not_self_locking(self) -> "PlantParams":
        t = math.tan(math.radians(self.alpha_deg))
        mus = [self.mu] + [m for _, m in (self.mu_table or [])]
        worst = max(mus)
        if t <= worst:
            raise SelfLockingDesign(
                f"tan(alpha_deg={self.alpha_deg:g}) = {t:.4f} <= mu = {worst:g}: the wedge self-locks "
                "(the brake would not release on its own); use a larger alpha_deg or a smaller mu")
        if self.mu_table is not None:
            times = [ts for ts, _ in self.mu_table]
            if not times or any(b < a for a, b in zip(times, times[1:])) or min(mus[1:]) <= 0:
                raise ValueError("mu_table: needs [[t_s, mu], ...] with non-decreasing t_s and mu > 0")
        return self

    @property
    def beta_rad(self) -> float:
        return math.radians(self.alpha_deg) if self.geometry == "optimized" else 0.0

    @property
    def n_a(self) -> float:
        """The reference's gear factor N_a (output turns per motor turn)."""
        return 1.0 / self.gear_ratio

    def mu_columns(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The friction table as (times, mus); ((0,), (mu,)) without one."""
        if self.mu_table is None:
            return (0.0,), (self.mu,)
        return tuple(ts for ts, _ in self.mu_table), tuple(m for _, m in self.mu_table)

    def mu_at(self, t_s: float) -> float:
        return piecewise_linear(*self.mu_columns(), t_s)

    def brake_factor(self, geometry: str | None = None, mu: float | None = None) -> float:
        """Characteristic brake factor C* = 2 mu / (tan(alpha) - mu) / cos(beta)."""
        return brake_factor(self.alpha_deg, self.mu if mu is None else mu, geometry or self.geometry)

    def warnings(self) -> list[str]:
        out = []
        c = self.brake_factor()
        if c > self.brake_factor_warn_above:
            out.append(f"plant: brake factor C* = {c:.1f} exceeds brake_factor_warn_above = "
                       f"{self.brake_factor_warn_above:g}: close to self-locking, force is very sensitive to mu")
        return out


def brake_factor(alpha_deg: float, mu: float, geometry: str) -> float:
    t = math.tan(math.radians(alpha_deg))
    if t <= mu:
        raise SelfLockingDesign(f"tan(alpha_deg={alpha_deg:g}) = {t:.4f} <= mu = {mu:g}: the wedge self-locks")
    beta = math.radians(alpha_deg) if geometry == "optimized" else 0.0
    return 2.0 * mu / (t - mu) / math.cos(beta)


class SensorParams(BaseModel):
    """Sensors between plant and controller (reference section 6). Quantization always on."""

    model_config = _STRICT

    encoder_counts_per_rev: int = Field(gt=0, description="on the motor shaft, before the gear")
    load_cell_gain: float
    load_cell_offset_n: float
    load_cell_noise_std_n: float = Field(ge=0)
    current_gain: float
    current_offset_a: float
    current_noise_std_a: float = Field(ge=0)
    noise_seed: int
