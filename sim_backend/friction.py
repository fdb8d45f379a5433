"""The plant's physical extensions to the linear model (off by default): the lead screw's
efficiency by direction of power flow, and a pad friction that moves with temperature, water
and disc speed (reference section 3 and the seed's open modelling problems).

One rule: every formula here is a plain function of floats, stated in its docstring with its
units, so the plant steps it and a test checks it by hand.
"""
from __future__ import annotations

import math
from collections.abc import Callable

#: the friction model's grid: with pad friction on (temperature, water or disc speed), the
#: plant's mu is rounded to a multiple of this for its discretization, so that a mu that moves
#: every tick costs one matrix exponential per grid point visited, not one per tick
MU_GRID = 1e-4
#: grid points discretized together, in one stacked matrix exponential (aligned blocks of the
#: grid): one call for 32 points costs about what one point alone does
MU_BLOCK = 32
#: blocks kept, and the points' stepping closures kept (least recently used dropped): a heating
#: run visits its ~1000 grid points about once each, in order
MU_BLOCK_CACHE = 8
MU_CACHE_SIZE = 64

DRIVING, BACK_DRIVEN = 0, 1
MODE_NAMES = ("driving", "back_driven")


def lead_angle_rad(lead_m: float, mean_diameter_m: float) -> float:
    """The screw's lead angle: tan(lambda) = lead / (pi d_m)."""
    return math.atan(lead_m / (math.pi * mean_diameter_m))


def back_driven_efficiency(driving_efficiency: float, lead_m: float, mean_diameter_m: float) -> float:
    """eta_b of a screw with driving efficiency eta_f: the friction angle phi from
    eta_f = tan(lambda) / tan(lambda + phi), then eta_b = tan(lambda - phi) / tan(lambda).
    Zero or negative: the screw self-locks (a load cannot turn it back)."""
    lam = lead_angle_rad(lead_m, mean_diameter_m)
    phi = math.atan(math.tan(lam) / driving_efficiency) - lam
    return math.tan(lam - phi) / math.tan(lam)


def temperature_factor(temp_c: float, ref_c: float, coeff_per_k: float, fade_c: float | None,
                       fade_per_k: float) -> float:
    """f_T = 1 + k_T (T - T_ref); beyond T_fade (fade) it falls by fade_per_k per kelvin from its
    value at T_fade. Never below 0 (a friction coefficient is not negative)."""
    if fade_c is None or temp_c <= fade_c:
        f = 1.0 + coeff_per_k * (temp_c - ref_c)
    else:
        f = 1.0 + coeff_per_k * (fade_c - ref_c) - fade_per_k * (temp_c - fade_c)
    return f if f > 0.0 else 0.0


def speed_factor(disc_speed_radps: float, omega_s_radps: float | None) -> float:
    """s(omega) = tanh(omega / omega_s), the pad's low-speed friction; None (off): 1."""
    if omega_s_radps is None:
        return 1.0
    return math.tanh(disc_speed_radps / omega_s_radps)


def friction_power_w(mu: float, clamp_force_n: float, disc_speed_radps: float, radius_m: float) -> float:
    """Heat of both pads rubbing the disc: P = 2 mu F_c omega r_eff (none off the disc, F_c <= 0)."""
    return 2.0 * mu * clamp_force_n * disc_speed_radps * radius_m if clamp_force_n > 0.0 else 0.0


class PadThermal:
    """The lumped pad: C dT/dt = s_pad P - (T - T_amb) / R, stepped exactly for P held over a
    step (T relaxes to T_amb + s_pad P R with the time constant R C)."""

    __slots__ = ("temp_c", "ambient_c", "share", "resistance_k_per_w", "decay")

    def __init__(self, capacity_j_per_k: float, resistance_k_per_w: float, share: float, ambient_c: float,
                 dt_s: float):
        self.ambient_c, self.share, self.resistance_k_per_w = ambient_c, share, resistance_k_per_w
        self.decay = math.exp(-dt_s / (resistance_k_per_w * capacity_j_per_k))
        self.temp_c = ambient_c

    def step(self, power_w: float) -> float:
        """One step with the friction power ``power_w`` held; the temperature at its end."""
        steady = self.ambient_c + self.share * power_w * self.resistance_k_per_w
        t = self.temp_c = steady + (self.temp_c - steady) * self.decay
        return t


def screw_power(p) -> Callable[[list[float]], float]:
    """The power the motor passes into the screw, as a function of the state [x_w, v_w, theta_m,
    omega_m, i_m]: F_m a3 omega_m, with the screw force F_m = K_a (a3 theta_m - x_w / a4)
    + D_a (a3 omega_m - v_w / a4). Positive: the motor drives the screw (applying); negative: the
    load drives the motor back (releasing). The plant's constants bound once (it runs every tick)."""
    a3 = p.lead_m * p.n_a / (2 * math.pi)
    a4 = math.cos(p.beta_rad)
    ka, da = p.screw_stiffness_n_per_m, p.screw_damping_n_s_per_m

    def power_w(x: list[float]) -> float:
        return (ka * (a3 * x[2] - x[0] / a4) + da * (a3 * x[3] - x[1] / a4)) * a3 * x[3]
    return power_w
