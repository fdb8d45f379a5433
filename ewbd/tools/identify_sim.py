"""The discretized model `ewbd identify` fits: the motor's states [i, w, theta] (with the load
spring for --model full) simulated from rest for the held voltages of a Record's periods.

One rule: exact discretization, never numerical integration: the zero-order hold via the matrix
exponential (sim_backend.model.zoh), with a fitted input delay tau that covers the bus's transport
and the firmware's sampling, split into two held inputs per period; the measured and simulated
speeds are the same difference of the angle between samples (``encoder_speed``).
"""
from __future__ import annotations

import math

import numpy as np


def continuous_ab(p: dict) -> tuple[np.ndarray, np.ndarray]:
    """Continuous A, B of [i, w, theta] (motor; with k_th the load spring of the full model)."""
    A = np.array([[-p["R"] / p["L"], -p["Ke"] / p["L"], 0.0],
                  [p["k"], -p["d"], -p.get("kth", 0.0)],
                  [0.0, 1.0, 0.0]])
    B = np.array([[1.0 / p["L"]], [0.0], [0.0]])
    return A, B


def _zoh_parts(A: np.ndarray, B: np.ndarray, dt: float, f: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ad and the two input matrices of a ZOH with a fractional delay f*dt (0 <= f < 1):
    x+ = Ad x + G0 u[k] + G1 u[k-1]."""
    from sim_backend.model import ContinuousModel, zoh
    C0, D0 = np.zeros((1, 3)), np.zeros((1, 1))
    ad, g_late = zoh(ContinuousModel(A, B, C0, D0), (1 - f) * dt)
    ad_f, g_early = zoh(ContinuousModel(A, B, C0, D0), f * dt) if f > 0 else (np.eye(3), np.zeros((3, 1)))
    Ad = ad @ ad_f
    return Ad, g_late, ad @ g_early


def simulate(p: dict, u: np.ndarray, dt: float, theta0: float, screw_rule: tuple[int, float] | None = None) -> np.ndarray:
    """States [i, w, theta] (rows = samples) from rest for the held voltages ``u``; y[k] after u[:k].
    ``screw_rule`` (with ``p["kth_b"]``): the screw by direction, its mode rule (ticks, speed):
    ``_simulate_switched``."""
    tau = max(p.get("tau", 0.0), 0.0) / dt
    m, f = int(math.floor(tau)), tau - math.floor(tau)
    us = np.concatenate([np.zeros(m), u])[: len(u)]        # delayed by m whole periods
    us1 = np.concatenate([[0.0], us])[: len(u)]            # and one more for the early part
    if screw_rule is not None:
        return _simulate_switched(p, us, us1, dt, f, screw_rule, theta0)
    A, B = continuous_ab(p)
    Ad, G0, G1 = _zoh_parts(A, B, dt, f)
    # the exact recursion x[k+1] = Ad x[k] + G0 us[k] + G1 us1[k], per state as a transfer
    # function run by lfilter (C speed; a Python loop over the samples would dominate the fit)
    from scipy.signal import lfilter, ss2tf
    out = np.zeros((len(u), 3))
    for j in range(3):
        C = np.zeros((1, 3))
        C[0, j] = 1.0
        for G, v in ((G0, us), (G1, us1)):
            num, den = ss2tf(Ad, G, C, np.zeros((1, 1)))  # strictly proper: y[k] from v[:k]
            out[:, j] += lfilter(num[0], den, v)
    out[:, 2] += theta0
    return out


def _simulate_switched(p: dict, us: np.ndarray, us1: np.ndarray, dt: float, f: float, rule: tuple[int, float],
                       theta0: float) -> np.ndarray:
    """``simulate``'s recursion with the screw's two modes: the load spring ``kth`` while it drives,
    ``kth_b`` while it is back-driven, the mode following the plant's rule (sim_backend/plant.py,
    step 4) on the simulated state: in contact the power through the screw has the sign of
    (theta - theta0) x speed; the mode starts driving and switches once that power has kept the
    other sign ``rule[0]`` samples with |speed| above ``rule[1]``; the mode decided at sample k holds
    over period k. A loop on Python floats (a switched system has no transfer function for lfilter)."""
    ticks, speed = rule
    modes = []
    for kth in (p["kth"], p["kth_b"]):
        A, B = continuous_ab({**p, "kth": kth})
        Ad, G0, G1 = _zoh_parts(A, B, dt, f)
        modes.append(tuple(float(v) for v in (*Ad.ravel(), *G0[:, 0], *G1[:, 0])))
    out = np.empty((len(us), 3))
    x0 = x1 = x2 = 0.0
    back, against = False, 0
    for k, (v, v1) in enumerate(zip(us.tolist(), us1.tolist())):
        out[k] = (x0, x1, x2)
        power = x2 * x1
        if (power > 0.0) if back else (power < 0.0):
            against += 1
            if against >= ticks and abs(x1) > speed:
                back, against = not back, 0
        else:
            against = 0
        a00, a01, a02, a10, a11, a12, a20, a21, a22, g0, g1, g2, h0, h1, h2 = modes[back]
        x0, x1, x2 = (a00 * x0 + a01 * x1 + a02 * x2 + g0 * v + h0 * v1,
                      a10 * x0 + a11 * x1 + a12 * x2 + g1 * v + h1 * v1,
                      a20 * x0 + a21 * x1 + a22 * x2 + g2 * v + h2 * v1)
    out[:, 2] += theta0
    return out


def encoder_speed(theta: np.ndarray, dt: float, at: np.ndarray | None = None) -> np.ndarray:
    """Encoder speed between consecutive samples (``at``: the grid indices to use; default the
    measured ones), placed at the later sample."""
    w = np.full_like(theta, np.nan)
    k = np.flatnonzero(~np.isnan(theta)) if at is None else at
    w[k[1:]] = np.diff(theta[k]) / (np.diff(k) * dt)
    return w
