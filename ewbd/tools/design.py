"""The sizing calculator of reference section 4, and the configured plant's model."""
from __future__ import annotations

import math

import numpy as np

from ewbd.config import EwbdConfig
from sim_backend.model import continuous_model
from sim_backend.friction import back_driven_efficiency, lead_angle_rad
from sim_backend.params import brake_factor


def sizing(config: EwbdConfig, braking_force_n: float | None = None) -> dict:
    """Brake factors, forces, torque and speeds of the sizing step; the plant's A, B, C, D."""
    p, d = config.plant, config.design
    fb = d.braking_force_n if braking_force_n is None else braking_force_n
    t = math.tan(math.radians(p.alpha_deg))
    c_normal = brake_factor(p.alpha_deg, p.mu, "normal")
    c_opt = brake_factor(p.alpha_deg, p.mu, "optimized")
    c = c_opt if p.geometry == "optimized" else c_normal
    motor_force = fb / c
    torque = motor_force * (1.0 / d.sizing_gear_ratio) * p.lead_m / (2 * math.pi * d.sizing_efficiency)
    rpm_screw = 60.0 * d.travel_m / (p.lead_m * d.apply_time_s * t)
    eta_b = back_driven_efficiency(p.screw_efficiency, p.lead_m, p.screw_mean_diameter_m)
    m = continuous_model(p)
    eig = m.eigenvalues()
    eig = eig[np.lexsort((eig.imag, eig.real))]
    return {
        "geometry": p.geometry,
        "mu": p.mu,
        "alpha_deg": p.alpha_deg,
        "beta_deg": math.degrees(p.beta_rad),
        "braking_force_n": fb,
        "brake_factor": c,
        "brake_factor_normal": c_normal,
        "brake_factor_optimized": c_opt,
        "gain_optimized_over_normal": c_opt / c_normal,
        "clamp_force_n": fb / (2.0 * p.mu),
        "motor_force_n": motor_force,
        "screw_torque_nm": torque,
        "sizing_efficiency": d.sizing_efficiency,
        "sizing_gear_ratio": d.sizing_gear_ratio,
        "target_rpm": rpm_screw,
        "target_motor_rpm": rpm_screw * p.gear_ratio,
        # the screw by direction (sim_backend/friction.py): from its geometry whether or not the plant uses it
        "screw_lead_angle_deg": math.degrees(lead_angle_rad(p.lead_m, p.screw_mean_diameter_m)),
        "screw_efficiency_driving": p.screw_efficiency,
        "screw_efficiency_back_driven": eta_b,
        "screw_efficiency_by_direction": p.screw_efficiency_by_direction,
        "A": m.A.tolist(),
        "B": m.B.tolist(),
        "C": m.C.tolist(),
        "D": m.D.tolist(),
        "eigenvalues": [[float(e.real), float(e.imag)] for e in eig],
        "dc_gain_n_per_v": m.dc_gain_n_per_v(),
        "warnings": p.warnings(),
    }


def _matrix(name: str, rows: list[list[float]]) -> str:
    body = "\n".join("    [" + ", ".join(f"{v: .5e}" for v in row) + "]" for row in rows)
    return f"  {name} =\n{body}"


def format_sizing(s: dict) -> str:
    eig = "\n".join(f"    {re: .5e} {'+' if im >= 0 else '-'} {abs(im):.5e}j" for re, im in s["eigenvalues"])
    return "\n".join([
        f"EWB sizing ({s['geometry']} geometry, mu = {s['mu']:g}, alpha = {s['alpha_deg']:g} deg, beta = {s['beta_deg']:g} deg)",
        f"  braking force F_b            {s['braking_force_n']:12.1f} N",
        f"  brake factor C* (configured) {s['brake_factor']:12.4f}",
        f"  brake factor C* normal       {s['brake_factor_normal']:12.4f}",
        f"  brake factor C* optimized    {s['brake_factor_optimized']:12.4f}",
        f"  gain optimized / normal      {s['gain_optimized_over_normal']:12.4f}  (= 1/cos(alpha))",
        f"  clamping force F_c           {s['clamp_force_n']:12.1f} N   (F_b / (2 mu))",
        f"  motor (screw) force F_m      {s['motor_force_n']:12.1f} N   (F_b / C*)",
        f"  screw torque T               {s['screw_torque_nm']:12.4f} N m (eta = {s['sizing_efficiency']:g}, N_a = 1/{s['sizing_gear_ratio']:g})",
        f"  target speed at the screw    {s['target_rpm']:12.1f} rpm",
        f"  target speed at the motor    {s['target_motor_rpm']:12.1f} rpm",
        f"  screw lead angle             {s['screw_lead_angle_deg']:12.3f} deg (lead / (pi d_m))",
        f"  screw efficiency driving     {s['screw_efficiency_driving']:12.4f}",
        f"  screw efficiency back-driven {s['screw_efficiency_back_driven']:12.4f}  "
        + ("(<= 0: the screw self-locks, 0 V would not release)" if s["screw_efficiency_back_driven"] <= 0
           else "(the plant uses it: plant.screw_efficiency_by_direction)" if s["screw_efficiency_by_direction"]
           else "(from the geometry; the plant uses eta_f both ways)"),
        "continuous plant model (x = [x_w, v_w, theta_m, omega_m, i_m], u = V_m, y = F_c):",
        _matrix("A", s["A"]), _matrix("B", s["B"]), _matrix("C", s["C"]), _matrix("D", s["D"]),
        "  eigenvalues (rad/s):", eig,
        f"  DC gain                      {s['dc_gain_n_per_v']:12.1f} N/V",
    ])
