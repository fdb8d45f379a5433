"""``--model full`` for `ewbd identify`: the pad on the disc, the load springs, and what the fit
says about the pad friction mu and the screw efficiency eta.

Model: the motor (ewbd.tools.identify_motor) with the pad on the disc, no air gap, in contact
from rest: the screw and calliper act on the shaft as a torsion spring k_theta, and the force
follows the angle statically, F = g theta (the screw mode, ~8 kHz, is far above any loop rate:
it is not observable, so K_a and D_a are named not identifiable). g gives the calliper stiffness
(geometry known). The pad friction mu and the screw efficiency eta act on k_theta J_m only
through (tan alpha - mu)/eta (the motor row's screw terms divided by eta, the wedge's spring
proportional to tan alpha - mu): from such a record they are confounded, and the report gives
that combination with its standard error, under K_t = K_e (with the reference's K_t 1.3 % below
K_e it comes out 1.3 % high, as J_m does), and no number for either (``screw_friction`` reads
that from the fit's information carried to (mu, eta)). With the screw's efficiency by direction
in the rig's config (``--config``), the spring is (tan alpha - mu)/eta_f while the screw drives
and (tan alpha - mu) eta_b while a release back-drives it, eta_b a known function of eta_f (the
lead and mean diameter): a record with releases then separates mu and eta, and both are
reported. Experiment: ``ident-steps:on_disc=1`` (unipolar steps, the pad on the disc from rest,
no air gap).

One rule: mu and eta get a number each only when the fit's information separates them (the two
screw modes, each relative standard error within the fit's threshold); otherwise only the
combination the data determine, or neither; never a number taken from the config.
"""
from __future__ import annotations

import math

import numpy as np

from ewbd.tools.identify_fit import IDENTIFIABLE_REL_STDERR
from ewbd.tools.identify_motor import (KEYS, MAX_FREE_FORCE_N, MotorModel, Parameter, ParameterVector, Quantities,
                                       ScrewFriction, log_parameter, reference_plant)
from ewbd.tools.identify_record import IdentifyError, Record
from ewbd.tools.identify_sim import simulate


class FullModel(MotorModel):
    """``--model full``: the motor with the pad on the disc, the load spring k_theta on the shaft and
    the force following the angle statically (F = g theta), seen also in the load cell. With the
    screw's efficiency by direction on the rig (its config), the spring is ``kth`` while the screw
    drives and ``kth_b`` while it is back-driven (``identify_sim.simulate`` with its mode rule)."""

    telemetry = MotorModel.telemetry + ("force_n",)
    needs = MotorModel.needs + " and force"
    channels = MotorModel.channels + ("force",)

    def __init__(self, geometry: dict | None = None):
        self.geometry = geometry
        self.screw_rule = (geometry["switch_ticks"], geometry["switch_speed_radps"]) if geometry else None

    def for_record(self, rec: Record, geometry: dict) -> FullModel:
        return FullModel(geometry) if geometry["by_direction"] else self

    def check_contact(self, path: str, max_force_n: float) -> None:
        if max_force_n <= MAX_FREE_FORCE_N:
            raise IdentifyError(f"log {path}: the load cell never exceeded {MAX_FREE_FORCE_N:g} N: no contact, "
                                "--model full needs the pad on the disc (use --model motor)")

    def parameters(self, rec: Record, theta0: float) -> ParameterVector:
        """The motor's, then the load spring (from the reference; the back-driven one from it and the
        rig's screw) and the static gain force/angle (from a least-squares line); the load-cell offset
        as one more nuisance parameter."""
        motor = super().parameters(rec, theta0)
        ok = ~np.isnan(rec.force_n) & ~np.isnan(rec.theta_rad)
        g0 = float(np.polyfit(rec.theta_rad[ok] - theta0, rec.force_n[ok], 1)[0])
        kth = max(_reference_kth(), 1e-6)
        springs = (log_parameter("kth", kth),)
        if self.screw_rule is not None:
            eta = reference_plant().screw_efficiency
            springs += (log_parameter("kth_b", kth * eta * max(_eta_b(eta, self.geometry), 1e-3)),)
        return ParameterVector(motor.log + springs + (log_parameter("g", max(g0, 1e-6)),),
                               motor.nuisance + (Parameter("f_off", 0.0, -np.inf, np.inf),))

    def simulate(self, p: dict[str, float], rec: Record, theta0: float) -> np.ndarray:
        return simulate(p, rec.u_v, rec.dt_s, theta0, self.screw_rule)

    def measured(self, rec: Record, w_meas: np.ndarray) -> list[np.ndarray]:
        return super().measured(rec, w_meas) + [rec.force_n]

    def predicted(self, p: dict[str, float], states: np.ndarray, rec: Record, theta0: float,
                  measured_at: np.ndarray) -> list[np.ndarray]:
        return (super().predicted(p, states, rec, theta0, measured_at)
                + [p["g"] * (states[:, 2] - theta0) + p["f_off"]])

    def quantities(self, p: dict[str, float], geometry: dict | None) -> Quantities:
        q = super().quantities(p, geometry)
        geo = geometry or geometry_of(reference_plant())
        # g = K_cal t a3 a4 * s (s: the series factor of screw and wedge springs, ~0.998 at the reference)
        kcal = p["g"] / geo["g_per_kcal"]
        q.values["K_cal"] = (kcal, {"g": 1})
        q.assumptions.append(f"K_cal at mu = {geo['mu']:g} (configured; the series factor of the screw and wedge "
                             f"springs moves it by at most {geo['kcal_mu_share'] * 100:.2g} % over mu in "
                             "(0, tan(alpha))); the screw mode (~8 kHz) is above the loop rate, so K_a and D_a are "
                             "not observable; quasi-static force F = g theta")
        q.not_observable += [KEYS["K_a"], KEYS["D_a"]]
        return q

    def screw_friction(self, p: dict[str, float], params: ParameterVector, cov: np.ndarray,
                       geometry: dict) -> ScrewFriction:
        return screw_friction(p, params.names, cov, geometry)


def _screw(plant) -> tuple[float, float, float]:
    """tan(alpha), the screw's a3 (lead x ratio per radian) and a4 = cos(beta)."""
    return (math.tan(math.radians(plant.alpha_deg)), plant.lead_m * plant.n_a / (2 * math.pi),
            math.cos(plant.beta_rad))


def geometry_of(plant) -> dict:
    """What the rig's config knows for --model full (ratio, lead, angles, mu, the screw): the factor
    from the static gain force/angle to K_cal, a3 a4 (the load spring gives (tan alpha - mu)/eta
    through it), and the screw's modes (by direction or not, its mean diameter, the mode rule)."""
    t, a3, a4 = _screw(plant)
    ka = plant.screw_stiffness_n_per_m

    def series(mu: float) -> float:  # x_w/theta = a3 a4 * series
        kw = plant.caliper_stiffness_n_per_m * t * (mu - t)
        return (ka / a4 ** 2) / (ka / a4 ** 2 - kw)
    s = series(plant.mu)
    return {"t": t, "mu": plant.mu, "a3a4": a3 * a4, "g_per_kcal": t * a3 * a4 * s,
            "kcal_mu_share": max(abs(series(0.0) / s - 1.0), abs(series(t) / s - 1.0)),
            "by_direction": plant.screw_efficiency_by_direction, "lead_m": plant.lead_m,
            "d_m": plant.screw_mean_diameter_m, "switch_ticks": plant.screw_mode_switch_ticks,
            "switch_speed_radps": plant.screw_mode_switch_speed_radps}


def _reference_kth() -> float:
    p = reference_plant()
    t, a3, a4 = _screw(p)
    return (a3 * a4) ** 2 * p.caliper_stiffness_n_per_m * t * (t - p.mu) / p.screw_efficiency / p.motor_inertia_kg_m2


# ------------------------------------------------------------------ mu and eta (--model full)
#: the least information, relative to the largest, of a direction in (log(tan alpha - mu), log eta)
#: that counts as information at all (below: the direction is a null direction of the fit)
NULL_INFORMATION = 1e-9


def _eta_b(eta_f: float, geometry: dict) -> float:
    """The back-driven efficiency of the rig's screw at driving efficiency eta_f (the plant's formula)."""
    from sim_backend.friction import back_driven_efficiency
    return back_driven_efficiency(eta_f, geometry["lead_m"], geometry["d_m"])


def _dlog_eta_b(eta_f: float, geometry: dict, h: float = 1e-6) -> float:
    """d log eta_b / d log eta_f (central difference; 0 where eta_b is not positive nearby)."""
    lo, hi = _eta_b(eta_f * math.exp(-h), geometry), _eta_b(eta_f * math.exp(h), geometry)
    return (math.log(hi) - math.log(lo)) / (2 * h) if lo > 0 else 0.0


def _separate(r: float, q: float, geometry: dict) -> tuple[float, float] | None:
    """(mu, eta) from the two springs: kth_b/kth = r = eta eta_b(eta) (increasing in eta, from 0 where
    eta_b = 0 to 1 at eta = 1) and (tan alpha - mu)/eta = q; None if no such pair exists."""
    from scipy.optimize import brentq
    lam = math.atan(geometry["lead_m"] / (math.pi * geometry["d_m"]))
    lo = math.tan(lam) / math.tan(2 * lam)  # eta_b(lo) = 0
    if not 0.0 < r < 1.0 or not lo < 1.0:
        return None
    eta = brentq(lambda e: e * _eta_b(e, geometry) - r, lo, 1.0, xtol=1e-14)
    mu = geometry["t"] - q * eta
    return (mu, eta) if 0.0 < mu < geometry["t"] else None


def screw_friction(p: dict[str, float], names: list[str], cov: np.ndarray, geometry: dict) -> ScrewFriction:
    """plant.mu and plant.screw_efficiency from the fit, or why not.

    The fit's load springs are functions of the physical a = log(tan alpha - mu) and b = log eta:
    log kth = a - b + log g - log J + log(a3 a4) (the motor row's screw terms divided by eta_f), and
    with the screw by direction log kth_b = a + log eta_b(e^b) + ... (multiplied by eta_b). The fit's
    information (the inverse of its covariance) carried to (a, b) through that map, the other
    parameters profiled out (Schur complement), says what the data determine: both (an invertible
    2x2 information, each relative standard error <= IDENTIFIABLE_REL_STDERR), or only the
    combination along its best-determined eigenvector, (tan alpha - mu) eta^p (p = -1 exactly when
    only the driving spring is seen: confounded), or neither."""
    t, mu_cfg = geometry["t"], geometry["mu"]
    keys = [KEYS["mu"], KEYS["eta"]]
    q = p["kth"] * (p["Ke"] / p["k"]) / (p["g"] * geometry["a3a4"])  # (tan alpha - mu)/eta, driving
    by_direction = "kth_b" in p
    point = _separate(p["kth_b"] / p["kth"], q, geometry) if by_direction else None
    mu0, eta0 = point or (mu_cfg, (t - mu_cfg) / q)
    if not np.all(np.isfinite(cov)):
        return ScrewFriction({}, [], keys, [])
    ix = {n: i for i, n in enumerate(names)}
    springs = [ix["kth"]] + ([ix["kth_b"]] if by_direction else [])
    others = [i for i in range(len(names)) if i not in springs]
    col = {i: c for c, i in enumerate(others)}
    H = np.zeros((len(names), len(others) + 2))  # d(fit's coordinates) / d(others, a, b)
    for i in others:
        H[i, col[i]] = 1.0
    slopes = [(ix["kth"], -1.0)] + ([(ix["kth_b"], _dlog_eta_b(eta0, geometry))] if by_direction else [])
    for i, db in slopes:  # d log(spring) / d(a, b), and through g and J = Ke/k
        H[i, -2], H[i, -1] = 1.0, db
        H[i, col[ix["g"]]], H[i, col[ix["Ke"]]], H[i, col[ix["k"]]] = 1.0, -1.0, 1.0
    info = H.T @ np.linalg.pinv(cov) @ H
    o = slice(0, len(others))
    info_ab = info[-2:, -2:] - info[-2:, o] @ np.linalg.pinv(info[o, o]) @ info[o, -2:]
    info_ab = 0.5 * (info_ab + info_ab.T)
    lam, vec = np.linalg.eigh(info_ab)
    thr = IDENTIFIABLE_REL_STDERR
    if point is not None and lam[0] > NULL_INFORMATION * lam[1]:
        c = np.linalg.inv(info_ab)
        se_mu, se_eta = (t - mu0) * math.sqrt(c[0, 0]), eta0 * math.sqrt(c[1, 1])
        if se_mu <= thr * mu0 and se_eta <= thr * eta0:
            return ScrewFriction({keys[0]: {"value": float(mu0), "stderr": float(se_mu)},
                                  keys[1]: {"value": float(eta0), "stderr": float(se_eta)}}, [], [],
                                 ["plant.mu and plant.screw_efficiency separated by the two screw modes: the "
                                  "driving spring gives (tan(alpha) - mu)/eta_f, the back-driven one "
                                  "(tan(alpha) - mu) eta_b, eta_b from the rig's lead_m and screw_mean_diameter_m; "
                                  "eta from their ratio (J_m cancels), mu from the first (it inherits J_m's K_t = K_e "
                                  "assumption)"])
    e = vec[:, 1]
    if lam[1] <= 0 or abs(e[0]) < 1e-9:
        return ScrewFriction({}, [], keys, [])
    power = float(e[1] / e[0])                  # log(comb) = a + power b
    se_log = 1.0 / (abs(e[0]) * math.sqrt(lam[1]))
    if se_log > thr:
        return ScrewFriction({}, [], keys, [])
    exact = abs(power + 1.0) <= 1e-3
    name = "(tan(alpha) - mu) / eta" if exact else f"(tan(alpha) - mu) * eta^{power:.3g}"
    value = q if exact else (t - mu0) * eta0 ** power
    why = ("only the driving screw's load spring is seen, and in it mu and eta act through this one "
           "combination (the motor row's screw terms are divided by eta, the wedge's spring is tan(alpha) - mu)"
           + ("; the back-driven spring, which would separate them, is not determined by this record"
              if by_direction else ""))
    entry = {"keys": keys, "combination": name, "value": float(value), "stderr": float(value * se_log),
             "exponent_of_eta": power, "tan_alpha": t, "why": why,
             "if_mu_as_configured": {"plant.mu": mu_cfg, "plant.screw_efficiency": float((t - mu_cfg) / q)}}
    return ScrewFriction({}, [entry], [], [f"{name} is seen through the load spring k_theta J_m: it inherits "
                                           "J_m's K_t = K_e assumption"])
