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


#: the keys of the screw-by-direction and pad-friction extensions (sim_backend/friction.py); the
#: batched engine is the linear model and leaves them out (a sample that needs one runs on ``Plant``)
EXTENSION_KEYS = frozenset({
    "screw_efficiency_by_direction", "screw_mean_diameter_m", "screw_mode_switch_ticks",
    "screw_mode_switch_speed_radps", "pad_thermal_enabled", "pad_heat_capacity_j_per_k",
    "pad_thermal_resistance_k_per_w", "pad_heat_share", "pad_effective_radius_m", "ambient_temp_c",
    "mu_ref_temp_c", "mu_temp_coeff_per_k", "mu_fade_temp_c", "mu_fade_coeff_per_k", "wet_table",
    "mu_low_speed_radps"})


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
    # The screw's efficiency by direction (sim_backend/friction.py), off by default: driving, the
    # screw terms of the motor row are divided by screw_efficiency (eta_f); back-driven, multiplied
    # by eta_b, which follows from the screw's lead and mean diameter.
    screw_efficiency_by_direction: bool
    screw_mean_diameter_m: float = Field(gt=0, description="d_m: tan(lead angle) = lead_m / (pi d_m)")
    screw_mode_switch_ticks: int = Field(ge=1, description="the power through the screw keeps the other "
                                                           "sign this many plant steps ...")
    screw_mode_switch_speed_radps: float = Field(ge=0, description="... with |omega_m| above this: the mode switches")
    # Pad friction that moves (sim_backend/friction.py), off by default:
    # mu = mu_base(t) f_T(T) f_wet(t) s(omega_disc), with the disc speed from the rig section.
    pad_thermal_enabled: bool = Field(description="lumped pad temperature; off: f_T = 1")
    pad_heat_capacity_j_per_k: float = Field(gt=0, description="C")
    pad_thermal_resistance_k_per_w: float = Field(gt=0, description="R, pad to ambient")
    pad_heat_share: float = Field(ge=0, le=1, description="s_pad: the pad's share of the friction heat")
    pad_effective_radius_m: float = Field(gt=0, description="r_eff: friction radius on the disc")
    ambient_temp_c: float = Field(gt=-273.15, description="T_amb, and the pad's temperature at rest")
    mu_ref_temp_c: float = Field(gt=-273.15, description="T_ref: f_T = 1 here")
    mu_temp_coeff_per_k: float = Field(description="k_T: f_T = 1 + k_T (T - T_ref)")
    mu_fade_temp_c: float | None = Field(default=None, gt=-273.15, description="T_fade: f_T falls beyond it; null: no fade")
    mu_fade_coeff_per_k: float = Field(ge=0, description="f_T's fall per kelvin beyond T_fade")
    wet_table: list[conlist(float, min_length=2, max_length=2)] | None = Field(
        default=None, description="f_wet over time [[t_s, factor], ...]; null: dry (1)")
    mu_low_speed_radps: float | None = Field(
        default=None, gt=0, description="omega_s of s(omega) = tanh(omega / omega_s); null: off (s = 1)")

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
        if self.wet_table is not None:
            check_table(self.wet_table, "wet_table", "f_wet", positive=True)
        if self.screw_efficiency_by_direction:
            eta_b = self.back_driven_efficiency
            if eta_b <= 0:
                raise ValueError(
                    f"screw_efficiency {self.screw_efficiency:g} with lead_m {self.lead_m:g} and "
                    f"screw_mean_diameter_m {self.screw_mean_diameter_m:g}: the back-driven efficiency is "
                    f"{eta_b:.3f} <= 0, the screw self-locks (0 V would not release the brake); use a larger "
                    "lead_m or screw_efficiency, or a smaller screw_mean_diameter_m")
        return self

    @property
    def back_driven_efficiency(self) -> float:
        """eta_b from the screw geometry (friction.back_driven_efficiency)."""
        from sim_backend.friction import back_driven_efficiency
        return back_driven_efficiency(self.screw_efficiency, self.lead_m, self.screw_mean_diameter_m)

    @property
    def friction_varies(self) -> bool:
        """Whether mu is the friction model's (temperature, water, disc speed), not mu or mu_table alone."""
        return self.pad_thermal_enabled or self.wet_table is not None or self.mu_low_speed_radps is not None

    @property
    def extensions_on(self) -> list[str]:
        """The names of this issue's extensions that are on (the batched engine refuses them)."""
        on = [k for k in ("screw_efficiency_by_direction", "pad_thermal_enabled") if getattr(self, k)]
        return on + [k for k in ("wet_table", "mu_low_speed_radps") if getattr(self, k) is not None]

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


def check_table(table: list[list[float]], key: str, what: str, positive: bool = False) -> None:
    """A table over time [[t_s, value], ...]: at least one point, t_s non-decreasing, values >= 0
    (> 0 with ``positive``). ValueError naming ``key`` otherwise."""
    times = [ts for ts, _ in table]
    values = [v for _, v in table]
    if not times or any(b < a for a, b in zip(times, times[1:])):
        raise ValueError(f"{key}: needs [[t_s, {what}], ...] with non-decreasing t_s")
    if min(values) < 0 or (positive and min(values) <= 0):
        raise ValueError(f"{key}: {what} must be {'> 0' if positive else '>= 0'} (got {min(values):g})")


class RigParams(BaseModel):
    """The test rig around the brake. Config-only on the rig today (ewbd does not drive the
    dynamometer: the key records what it ran at); the model plant uses it."""

    model_config = _STRICT

    disc_speed_radps: float | list[conlist(float, min_length=2, max_length=2)] = Field(
        description="disc speed, >= 0: a constant or [[t_s, value], ...], linear between points")

    @model_validator(mode="after")
    def _check(self) -> "RigParams":
        if isinstance(self.disc_speed_radps, list):
            check_table(self.disc_speed_radps, "disc_speed_radps", "value")
        elif self.disc_speed_radps < 0:
            raise ValueError(f"disc_speed_radps must be >= 0 (got {self.disc_speed_radps:g})")
        return self

    def disc_speed_columns(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The disc speed as a table (times, values); ((0,), (value,)) for a constant."""
        v = self.disc_speed_radps
        if isinstance(v, list):
            return tuple(ts for ts, _ in v), tuple(x for _, x in v)
        return (0.0,), (float(v),)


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
