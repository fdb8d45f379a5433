"""`ewbd identify`: the motor (and, in contact, the stiffness) from a logged open-loop experiment.

Data: the applied voltage (``/ewb/control.voltage_cmd_v``, held over each period), the
measured current and encoder angle (``/ewb/telemetry``), and for ``--model full`` the
load-cell force, over the armed part of an ``ident-*`` experiment (ewbd/experiments.py),
read with the project's one log reader (``ewbd.tools.report.load``).

Model (``--model motor``): the DC motor with the wedge off the disc,

    L_m di/dt = V - R_m i - K_e w,     dw/dt = k i - d w,     dtheta/dt = w,

with k = K_t/J_m and d = D_m/J_m. This is the reference plant with the calliper off and
the screw spring rigid; the wedge mass it drops, reflected to the motor shaft
(M_w (tan^2 alpha + 1) a3^2 cos^2 beta / eta), is about 3e-6 of J_m. Without a torque
measurement only K_t/J_m and D_m/J_m are observable; K_t = K_e (an ideal motor in SI
units; the reference's 0.0156 and 0.0158 differ by 1.3 %) is the stated assumption that
gives J_m and D_m. ``--model full`` (the pad on the disc, no air gap, in contact from rest)
adds the load: the screw and calliper act on the shaft as a torsion spring k_theta, and
the force follows the angle statically, F = g theta (the screw mode, ~8 kHz, is far above
any loop rate: it is not observable, so K_a and D_a are named not identifiable). g gives
the calliper stiffness (geometry known). The pad friction mu and the screw efficiency eta act
on k_theta J_m only through (tan alpha - mu)/eta (the motor row's screw terms divided by eta,
the wedge's spring proportional to tan alpha - mu): from such a record they are confounded,
and the report gives that combination with its standard error, under K_t = K_e (with the
reference's K_t 1.3 % below K_e it comes out 1.3 % high, as J_m does), and no number for either
(``screw_friction`` reads that from the fit's information carried to (mu, eta)). With the
screw's efficiency by direction in the rig's config (``--config``), the spring is
(tan alpha - mu)/eta_f while the screw drives and (tan alpha - mu) eta_b while a release
back-drives it, eta_b a known function of eta_f (the lead and mean diameter): a record with
releases then separates mu and eta, and both are reported. Experiment:
``ident-steps:on_disc=1`` (unipolar steps, the pad on the disc from rest, no air gap).

Method: output-error least squares on the exactly discretized model (zero-order hold via
the matrix exponential, with a fitted input delay tau that covers the bus's transport and
the firmware's sampling, split into two held inputs per period), fitted with
``scipy.optimize.least_squares`` (trust-region reflective) on log-parameters (positivity,
and a scale-free Jacobian), started from the shipped reference values (never the log's own
config, which on the model is the truth). Output error rather than equation error because
the measured current and angle carry noise and quantization: equation error regresses
on them (and on their derivatives) and is biased by that noise; output error simulates
from the known input, so noise enters only the residual. Residuals of current and angle
are weighted by their own residual RMS (re-estimated once: approximately maximum
likelihood for Gaussian noise). Standard errors: the sandwich covariance at the optimum
(finite-difference Jacobian; Newey-West long-run covariance of the score, since the residuals
are correlated in time), propagated to the config keys by the delta method. A
parameter whose relative standard error exceeds ``IDENTIFIABLE_REL_STDERR`` (or that ran
to its bound) is reported in ``not_identifiable``, without a number. The fit uses the first
``FIT_FRACTION`` of the record; the variance accounted for (VAF) is computed on the rest,
simulated on from the fitted segment's state, for current and for speed (the
differentiated encoder); ``vaf_pct`` is the smaller of the two.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from ewbd.errors import EwbdError
from ewbd.tools.outputs import add_output_arguments, check_write_path, write_text
from ewbd.tools.plotting import save_figure

FIT_FRACTION = 0.7
IDENTIFIABLE_REL_STDERR = 0.25
MIN_SAMPLES = 200
MIN_ACTIVE_S = 1.0
MIN_VOLTAGE_STD_V = 0.05
MAX_FREE_FORCE_N = 200.0  # above this the load cell says the pad touched the disc

KEYS = {
    "R_m": "plant.motor_resistance_ohm", "L_m": "plant.motor_inductance_h",
    "K_e": "plant.motor_back_emf_v_s_per_rad", "K_t": "plant.motor_torque_constant_nm_per_a",
    "J_m": "plant.motor_inertia_kg_m2", "D_m": "plant.motor_friction_nm_s_per_rad",
    "K_cal": "plant.caliper_stiffness_n_per_m", "eta": "plant.screw_efficiency", "mu": "plant.mu",
    "K_a": "plant.screw_stiffness_n_per_m", "D_a": "plant.screw_damping_n_s_per_m",
}


class IdentifyError(EwbdError):
    """The log cannot support the identification (missing channels, too short, no excitation...)."""

    exit_code = 2


@dataclass
class Record:
    """The experiment on the uniform tick grid: u held per tick, measurements where a tick ran."""

    dt_s: float
    t_s: np.ndarray
    u_v: np.ndarray
    i_a: np.ndarray        # NaN where the tick was skipped
    theta_rad: np.ndarray
    force_n: np.ndarray
    profile: str
    backend: str


def _meta_config(log) -> dict:
    import yaml
    text = log.metadata.get("config", {}).get("yaml")
    try:
        return yaml.safe_load(text) if text else {}
    except yaml.YAMLError:
        return {}


def extract(log, path: str, model: str) -> Record:
    """The armed experiment of ``log`` as a Record, or IdentifyError naming what is missing."""
    kind = MODELS[model]
    need = {"/ewb/control": ["voltage_cmd_v", "loop_state"], "/ewb/telemetry": list(kind.telemetry),
            "/ewb/loop": ["tick"]}
    missing = [f"{t}.{f}" for t, fs in need.items() for f in fs
               if t not in log.topics or f not in log.topics[t].fields]
    if missing:
        raise IdentifyError(f"log {path}: missing channels {', '.join(missing)} (identify needs {kind.needs})")
    ctl, tel, lp = log["/ewb/control"], log["/ewb/telemetry"], log["/ewb/loop"]
    n = min(len(ctl), len(tel), len(lp))
    meta = log.metadata.get("config", {})
    profile, backend = meta.get("profile", "?"), meta.get("backend", "?")
    cfg = _meta_config(log)
    rate = float(cfg.get("loop", {}).get("rate_hz", 0) or 0)
    armed = np.asarray(ctl["loop_state"][:n]) == 1
    if "output_enabled" in ctl.fields:
        armed &= np.asarray(ctl["output_enabled"][:n], dtype=bool)
    terms = sum(np.abs(np.asarray(ctl[f][:n], dtype=float)) for f in ("p_term_v", "i_term_v", "d_term_v")
                if f in ctl.fields)
    if not profile.startswith("ident-") or (np.ndim(terms) and np.nanmax(np.where(armed, terms, 0.0)) > 0):
        raise IdentifyError(f"log {path}: recorded in closed loop (profile {profile}); identify needs an open-loop "
                            "experiment (ewbd run --profile ident-prbs|ident-steps|ident-ramp)")
    idx = np.flatnonzero(armed)
    if len(idx) == 0:
        raise IdentifyError(f"log {path}: the loop never armed: no experiment in it")
    # the first contiguous armed stretch (a fault ends it)
    breaks = np.flatnonzero(np.diff(idx) != 1)
    idx = idx[: breaks[0] + 1] if len(breaks) else idx
    if rate <= 0:
        raise IdentifyError(f"log {path}: no loop.rate_hz in the config metadata")
    dt = 1.0 / rate
    rec = _on_the_plant_grid(log, n, idx, dt, profile, backend)
    m = len(rec.u_v)
    n_samples = int(np.sum(~np.isnan(rec.theta_rad)))
    if n_samples < MIN_SAMPLES or m * dt < MIN_ACTIVE_S:
        raise IdentifyError(f"log {path}: too short: {n_samples} armed samples over {m * dt:.2f} s "
                            f"(need >= {MIN_SAMPLES} samples and >= {MIN_ACTIVE_S:g} s of experiment)")
    u = rec.u_v
    if np.std(u) < MIN_VOLTAGE_STD_V:
        raise IdentifyError(f"log {path}: no excitation: the voltage is constant at {np.mean(u):.3g} V "
                            f"(std {np.std(u):.2g} V < {MIN_VOLTAGE_STD_V:g} V)")
    for name, arr in (("current_a", rec.i_a), ("encoder_angle_rad", rec.theta_rad)):
        if np.all(np.isnan(arr)) or np.nanstd(arr) == 0:
            raise IdentifyError(f"log {path}: /ewb/telemetry.{name} never changes: no response to identify from")
    kind.check_contact(path, np.nanmax(np.abs(rec.force_n)) if not np.all(np.isnan(rec.force_n)) else 0.0)
    return rec


def _on_the_plant_grid(log, n: int, idx: np.ndarray, dt: float, profile: str, backend: str) -> Record:
    """The armed stretch on the grid of the plant's own periods, as the driver stepped it.

    Each distinct telemetry sample (its own time: the model's step, or the frame's kernel
    timestamp on a bus) is one step of the driver, which applies the newest command it has
    received for every period since its previous step (a firmware that missed periods catches
    up with the command it has then, as the firmware-sim and a real watchdogged driver do).
    So: period index of a sample K = floor((t - phase)/dt) with the phase of the on-time samples;
    the periods since the previous sample get the newest command sent before the sample
    (send time = tick deadline + lateness + compute in real time, the deadline on a simulated
    clock); the sample is the state after them. On
    the model backend this is exactly one period per tick with the previous tick's command.
    """
    tel = log["/ewb/telemetry"]
    # the distinct samples of the armed stretch (a tick without a new frame repeats the old one)
    t_s_all = np.asarray(tel.publish_time[:n], dtype=np.int64)
    sel = np.arange(idx[0], idx[-1] + 1)
    t_smp, first = np.unique(t_s_all[sel], return_index=True)
    rows = sel[first]
    counter = (np.asarray(tel["telemetry_alive_counter"][:n], dtype=np.int64)[rows]
               if "telemetry_alive_counter" in tel.fields else np.full(len(rows), -1))
    grid = _driver_steps(t_smp, counter, dt)
    u = _held_commands(grid, t_smp, _CommandsSent.of(log, n), dt)
    rows, k_idx = rows[grid.keep], grid.k_idx[grid.keep]
    m = len(u)

    def col(f: str) -> np.ndarray:
        out = np.full(m, np.nan)
        if f in tel.fields:
            out[k_idx] = np.asarray(tel[f][:n], dtype=float)[rows]
        return out
    return Record(dt, np.arange(m) * dt, u, col("current_a"), col("encoder_angle_rad"), col("force_n"),
                  profile, backend)


@dataclass(frozen=True)
class _CommandsSent:
    """The voltage commands of the log (0 V where the output was off) in the order they left the PC."""

    send_ns: np.ndarray
    volts: np.ndarray

    @classmethod
    def of(cls, log, n: int) -> _CommandsSent:
        ctl, lp = log["/ewb/control"], log["/ewb/loop"]
        t_cmd = np.asarray(ctl.log_time[:n], dtype=np.int64)
        late = np.nan_to_num(np.asarray(lp["lateness_us"][:n], dtype=float)) if "lateness_us" in lp.fields else 0.0
        comp = np.nan_to_num(np.asarray(lp["compute_us"][:n], dtype=float)) if "compute_us" in lp.fields else 0.0
        if log.metadata.get("config", {}).get("fast") == "True":
            send_ns = t_cmd + 1  # a simulated clock: the command leaves at its deadline (compute is wall time)
        else:
            send_ns = t_cmd + np.round((late + comp) * 1e3).astype(np.int64)
        volts = np.asarray(ctl["voltage_cmd_v"][:n], dtype=float)
        if "output_enabled" in ctl.fields:
            volts = np.where(np.asarray(ctl["output_enabled"][:n], dtype=bool), volts, 0.0)
        order = np.argsort(send_ns, kind="stable")
        return cls(send_ns[order], volts[order])

    def at(self, t_ns) -> np.ndarray:
        """The newest command sent before ``t_ns``."""
        i = np.searchsorted(self.send_ns, t_ns, side="left") - 1
        return np.where(i >= 0, self.volts[np.clip(i, 0, None)], 0.0)


@dataclass(frozen=True)
class _DriverSteps:
    """Which period each telemetry sample closes: ``d`` the deadline index of each sample, ``keep``
    the samples that are a new step, ``gap`` the frames between steps (0: no bus counter), and the
    phase of the deadline grid (``edge``) and the typical lateness of an on-time step (``lat``),
    both in periods."""

    d: np.ndarray
    keep: np.ndarray
    gap: np.ndarray
    edge: float
    lat: float

    @property
    def k_idx(self) -> np.ndarray:
        return self.d - self.d[0]


def _driver_steps(t_smp: np.ndarray, counter: np.ndarray, dt: float) -> _DriverSteps:
    """The deadline grid of the driver: its on-time steps are the early edge of the sample times' phase."""
    t_rel = (t_smp - t_smp[0]) * 1e-9 / dt
    wrapped = (t_rel + 0.5) % 1.0 - 0.5
    edge = float(np.percentile(wrapped, 1))
    lat = float(np.median(wrapped)) - edge          # typical lateness of an on-time step (periods)
    d_t = np.floor(t_rel - edge + 1e-3).astype(np.int64)  # the latest deadline at or before each sample
    d = np.empty(len(t_smp), np.int64)
    d[0] = d_t[0]
    keep = np.ones(len(t_smp), bool)
    gap = np.zeros(len(t_smp), np.int64)
    for j in range(1, len(t_smp)):
        prev = d[j - 1]
        if counter[j] >= 0 and counter[j - 1] >= 0:
            g = int((counter[j] - counter[j - 1]) % 16)
            if g == 0:                       # the same frame again
                keep[j], d[j] = False, prev
                continue
            # consecutive steps: a step serves the deadline after the previous step ended (a late
            # wake-up is caught up at the next step); frames the PC did not keep: on-time steps
            want = d_t[j - 1] + 1 if g == 1 else d_t[j]
            d[j] = min(max(want, prev + g), max(d_t[j], prev + 1))
            gap[j] = g
        else:                                # no bus (the model backend): one step per sample time
            d[j] = max(d_t[j], prev + 1)
            gap[j] = 0
        if d[j] <= prev:
            keep[j], d[j] = False, prev
    return _DriverSteps(d, keep, gap, edge, lat)


def _held_commands(grid: _DriverSteps, t_smp: np.ndarray, sent: _CommandsSent, dt: float) -> np.ndarray:
    """The voltage held over each period of the grid, up to the last kept sample."""
    kk, tt, gg = grid.k_idx[grid.keep], t_smp[grid.keep], grid.gap[grid.keep]
    u = np.zeros(int(kk[-1]) + 1)
    for a, b, t_j, g in zip(kk[:-1], kk[1:], tt[1:], gg[1:]):
        if g == 1:   # one step of the driver (catching up if it was late): the command it had then
            u[a:b] = sent.at(np.array([t_j]))[0]
        else:        # steps on time at their deadlines (+ the typical lateness), the last one at t_j
            q = np.arange(a + 1, b + 1)
            when = t_smp[0] + np.round((q + grid.d[0] + grid.edge + grid.lat) * dt * 1e9).astype(np.int64)
            u[a:b] = sent.at(np.minimum(when, t_j))
    return u


# ------------------------------------------------------------------ the model
def _cont(p: dict) -> tuple[np.ndarray, np.ndarray]:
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
    A, B = _cont(p)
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
        A, B = _cont({**p, "kth": kth})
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


# ------------------------------------------------------------------ fit helpers
_MOTOR_NAMES = ("R", "L", "Ke", "k", "d")


def _reference_plant():
    from ewbd.config import load_config
    return load_config(None)[0].plant


def _reference() -> dict:
    p = _reference_plant()
    return {"R": p.motor_resistance_ohm, "L": p.motor_inductance_h, "Ke": p.motor_back_emf_v_s_per_rad,
            "k": p.motor_torque_constant_nm_per_a / p.motor_inertia_kg_m2,
            "d": p.motor_friction_nm_s_per_rad / p.motor_inertia_kg_m2}


def _vaf(y: np.ndarray, yhat: np.ndarray) -> float:
    ok = ~np.isnan(y) & ~np.isnan(yhat)
    if ok.sum() < 3 or np.var(y[ok]) == 0:
        return float("nan")
    return float(100.0 * (1.0 - np.var(y[ok] - yhat[ok]) / np.var(y[ok])))


def _jacobian(resid, x: np.ndarray, r0: np.ndarray, lo: list[float], hi: list[float]) -> np.ndarray:
    """Central differences at the optimum (one-sided at a bound); a parameter held at its bound
    gets a zero column, so it drops out of the covariance instead of distorting it."""
    J = np.zeros((len(r0), len(x)))
    for j in range(len(x)):
        h = 1e-5 * max(1.0, abs(x[j]))
        up, dn = x.copy(), x.copy()
        up[j] = min(x[j] + h, hi[j])
        dn[j] = max(x[j] - h, lo[j])
        if up[j] - dn[j] <= 0:
            continue
        J[:, j] = (resid(up) - resid(dn)) / (up[j] - dn[j])
    return J


def _hac_covariance(J: np.ndarray, r: np.ndarray, masks: list[np.ndarray], m: int) -> np.ndarray:
    """Parameter covariance robust to residuals correlated in time (Newey-West, Bartlett weights).

    Residuals are rarely white here: an input the log reconstructs only approximately (a bus
    stall), quantization, unmodelled effects all leave bursts that last a time constant. The
    Gauss-Newton covariance (J^T J)^-1 s^2 would then claim far too much; the sandwich
    B S B with B = (J^T J)^-1 and S the long-run covariance of the score g_t = sum over
    channels of J_t r_t (per sample time, so the channels' common bursts count once) does
    not. Bandwidth: three integrated autocorrelation times of the worst channel, >= 10."""
    p = J.shape[1]
    g = np.zeros((m, p))
    a = 0
    for mask in masks:  # the stacked residuals, channel by channel, back onto the time grid
        k = np.flatnonzero(mask)
        g[k] += J[a:a + len(k)] * r[a:a + len(k), None]
        a += len(k)
    taus = [_integrated_autocorrelation(r[lo:hi]) for lo, hi in _spans(masks)]
    lag = int(min(max(10, 3 * max(taus)), m // 10))
    S = g.T @ g
    for l in range(1, lag + 1):
        w = 1.0 - l / (lag + 1.0)
        G = g[l:].T @ g[:-l]
        S += w * (G + G.T)
    B = np.linalg.pinv(J.T @ J)
    dof = max(len(r) - p, 1)
    return B @ S @ B * (len(r) / dof)


def _spans(masks: list[np.ndarray]) -> list[tuple[int, int]]:
    """Index spans of each channel's residuals in the stacked residual vector."""
    out, a = [], 0
    for m in masks:
        out.append((a, a + int(m.sum())))
        a += int(m.sum())
    return out


def _integrated_autocorrelation(e: np.ndarray, max_lag: int = 500) -> float:
    """1 + 2 sum of the residual autocorrelation up to its first drop below 0.05 (>= 1)."""
    e = e - e.mean()
    v = float(e @ e)
    if len(e) < 10 or v == 0:
        return 1.0
    n = len(e)
    f = np.fft.rfft(e, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[: min(max_lag, n - 1) + 1] / v
    tau = 1.0
    for rho in acf[1:]:
        if rho < 0.05:
            break
        tau += 2.0 * rho
    return tau


def _speed(theta: np.ndarray, dt: float, at: np.ndarray | None = None) -> np.ndarray:
    """Encoder speed between consecutive samples (``at``: the grid indices to use; default the
    measured ones), placed at the later sample."""
    w = np.full_like(theta, np.nan)
    k = np.flatnonzero(~np.isnan(theta)) if at is None else at
    w[k[1:]] = np.diff(theta[k]) / (np.diff(k) * dt)
    return w


# ------------------------------------------------------------------ the model kinds (--model)
@dataclass(frozen=True)
class Parameter:
    """One unknown of the fit, in the fit's coordinates (a logarithm for a physical parameter)."""

    name: str
    start: float
    lo: float
    hi: float


def _log_parameter(name: str, value: float) -> Parameter:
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
        return ParameterVector(tuple(_log_parameter(n, ref[n]) for n in _MOTOR_NAMES),
                               (Parameter("tau", 0.5 * rec.dt_s, 0.0, 4.0 * rec.dt_s),
                                Parameter("i_off", 0.0, -np.inf, np.inf)))

    def measured(self, rec: Record, w_meas: np.ndarray) -> list[np.ndarray]:
        return [rec.i_a, w_meas]

    def predicted(self, p: dict[str, float], states: np.ndarray, rec: Record, theta0: float,
                  measured_at: np.ndarray) -> list[np.ndarray]:
        """The channels of ``measured`` from the simulated states [i, w, theta]."""
        return [states[:, 0] + p["i_off"], _speed(states[:, 2], rec.dt_s, measured_at)]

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


class FullModel(MotorModel):
    """``--model full``: the motor with the pad on the disc, the load spring k_theta on the shaft and
    the force following the angle statically (F = g theta), seen also in the load cell. With the
    screw's efficiency by direction on the rig (its config), the spring is ``kth`` while the screw
    drives and ``kth_b`` while it is back-driven (``_simulate_switched``)."""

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
        springs = (_log_parameter("kth", kth),)
        if self.screw_rule is not None:
            eta = _reference_plant().screw_efficiency
            springs += (_log_parameter("kth_b", kth * eta * max(_eta_b(eta, self.geometry), 1e-3)),)
        return ParameterVector(motor.log + springs + (_log_parameter("g", max(g0, 1e-6)),),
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
        geo = geometry or geometry_of(_reference_plant())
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


MODELS: dict[str, MotorModel] = {"motor": MotorModel(), "full": FullModel()}


# ------------------------------------------------------------------ mu and eta (--model full)
#: the least information, relative to the largest, of a direction in (log(tan alpha - mu), log eta)
#: that counts as information at all (below: the direction is a null direction of the fit)
NULL_INFORMATION = 1e-9


@dataclass
class ScrewFriction:
    """What the fit says about plant.mu and plant.screw_efficiency: estimates of both, or the one
    combination the data determine (``confounded``), or neither."""

    estimates: dict[str, dict[str, float]]
    confounded: list[dict]
    not_identifiable: list[str]
    assumptions: list[str]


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


# ------------------------------------------------------------------ the fit
class OutputError:
    """The weighted output-error residual of one model on the fit segment of one record.

    Channels: current and encoder speed (between consecutive samples, measured and simulated
    alike; for --model full also the force). The speed, not the angle, because an input the log
    cannot reconstruct exactly (a bus stall) leaves a transient error in the speed but a
    permanent offset in its integral. Each channel is divided by ``scale``: its spread at first,
    then its own residual RMS (``reweight``)."""

    def __init__(self, kind: MotorModel, rec: Record, params: ParameterVector, theta0: float, n_fit: int):
        self.kind, self.rec, self.params, self.theta0 = kind, rec, params, theta0
        fit_mask = np.zeros(len(rec.u_v), bool)
        fit_mask[:n_fit] = True
        self.measured_at = np.flatnonzero(~np.isnan(rec.theta_rad))
        self.w_meas = _speed(rec.theta_rad, rec.dt_s)
        self.data = kind.measured(rec, self.w_meas)
        self.valid = [fit_mask & ~np.isnan(y) for y in self.data]
        self.scale = [float(np.nanstd(y[v])) or 1.0 for y, v in zip(self.data, self.valid)]

    def predict(self, x: np.ndarray) -> list[np.ndarray]:
        """The measured channels as the model simulates them over the whole record."""
        p = self.params.values(x)
        states = self.kind.simulate(p, self.rec, self.theta0)
        return self.kind.predicted(p, states, self.rec, self.theta0, self.measured_at)

    def residual(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([(y[v] - yh[v]) / sc
                               for y, yh, v, sc in zip(self.data, self.predict(x), self.valid, self.scale)])

    def reweight(self, x: np.ndarray) -> None:
        """Each channel by its own residual RMS at ``x`` (approximately maximum likelihood)."""
        self.scale = [float(np.sqrt(np.mean((y[v] - yh[v]) ** 2))) or 1.0
                      for y, yh, v in zip(self.data, self.predict(x), self.valid)]

    def solve(self) -> tuple[np.ndarray, np.ndarray]:
        """The optimum and its residual: two weighted solves, each followed by a re-weighting, then the last."""
        from scipy.optimize import least_squares
        bounds = (self.params.lo, self.params.hi)
        x = np.array(self.params.x0, float)
        for _ in range(2):
            x = least_squares(self.residual, x, bounds=bounds, x_scale="jac", method="trf", max_nfev=400).x
            self.reweight(x)
        sol = least_squares(self.residual, x, bounds=bounds, x_scale="jac", method="trf", max_nfev=400)
        return sol.x, sol.fun

    def covariance(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Sandwich covariance of the fit's vector at the optimum (inf where it cannot be formed)."""
        J = _jacobian(self.residual, x, r, self.params.lo, self.params.hi)
        try:
            return _hac_covariance(J, r, self.valid, len(self.rec.u_v))
        except np.linalg.LinAlgError:
            return np.full((len(x), len(x)), np.inf)


def _fit_samples(rec: Record) -> int:
    """The length of the fit segment (the first FIT_FRACTION); both segments must be excited."""
    n_fit = int(len(rec.u_v) * FIT_FRACTION)
    for seg, part in (("fit", rec.u_v[:n_fit]), ("validation", rec.u_v[n_fit:])):
        if np.std(part) < MIN_VOLTAGE_STD_V:
            raise IdentifyError(f"the {seg} segment ({'first' if seg == 'fit' else 'last'} "
                                f"{100 * (FIT_FRACTION if seg == 'fit' else 1 - FIT_FRACTION):.0f} % of the "
                                f"experiment) has no excitation (voltage std {np.std(part):.2g} V): use an "
                                "experiment that excites the whole record")
    return n_fit


def _estimates(q: Quantities, params: ParameterVector, x: np.ndarray,
               cov: np.ndarray) -> tuple[dict[str, dict[str, float]], list[str]]:
    """Each quantity with its standard error (delta method on the log-parameters), or its key in
    the not-identifiable list (after the keys the model cannot observe)."""
    lo, hi, n_log = params.lo, params.hi, len(params.log)
    at_bound = [i < n_log and (abs(x[i] - lo[i]) < 1e-3 or abs(x[i] - hi[i]) < 1e-3) for i in range(len(x))]
    ix = {n: i for i, n in enumerate(params.names)}
    not_ident = list(q.not_observable)
    estimates: dict[str, dict[str, float]] = {}
    for name, (value, combo) in q.values.items():
        c = np.zeros(len(x))
        for n, w in combo.items():
            c[ix[n]] = w
        se_rel = float(math.sqrt(max(c @ cov @ c, 0.0)))  # stderr of sum(c * log p)
        if any(at_bound[ix[n]] for n in combo) or not math.isfinite(se_rel) or se_rel > IDENTIFIABLE_REL_STDERR:
            not_ident.append(KEYS[name])
        else:
            estimates[KEYS[name]] = {"value": float(value), "stderr": float(value * se_rel)}
    return estimates, not_ident


def fit(rec: Record, model: str = "motor", geometry: dict | None = None) -> dict:
    """Estimates (config keys), standard errors, identifiability, VAF on the held-out segment."""
    geometry = geometry or geometry_of(_reference_plant())
    kind = MODELS[model].for_record(rec, geometry)
    theta0 = float(rec.theta_rad[~np.isnan(rec.theta_rad)][0])
    params = kind.parameters(rec, theta0)
    n_fit = _fit_samples(rec)
    problem = OutputError(kind, rec, params, theta0, n_fit)
    x, r = problem.solve()
    p = params.values(x)
    q = kind.quantities(p, geometry)
    cov = problem.covariance(x, r)
    estimates, not_ident = _estimates(q, params, x, cov)
    friction = kind.screw_friction(p, params, cov, geometry)
    estimates.update(friction.estimates)
    not_ident += friction.not_identifiable
    q.assumptions += friction.assumptions
    # validation: simulate the whole record, score the part the fit did not use
    preds = problem.predict(x)
    val = np.zeros(len(rec.u_v), bool)
    val[n_fit:] = True
    vafs = {name: _vaf(np.where(val, y, np.nan), np.where(val, yh, np.nan))
            for name, y, yh in zip(kind.channels, problem.data, preds)}
    return {"model": model, "profile": rec.profile, "backend": rec.backend, "rate_hz": 1.0 / rec.dt_s,
            "samples": int(len(rec.u_v)), "fit_samples": n_fit, "validation_samples": int(len(rec.u_v) - n_fit),
            "estimates": estimates, "not_identifiable": not_ident, "confounded": friction.confounded,
            "assumptions": q.assumptions,
            # JSON has no NaN: a channel without a VAF (no variance in the validation segment) is null
            "vaf_pct": min((v for v in vafs.values() if math.isfinite(v)), default=None),
            "vaf_pct_by_channel": {k: (v if math.isfinite(v) else None) for k, v in vafs.items()},
            "delay_s": float(p["tau"]), "current_offset_a": float(p["i_off"]),
            "_signals": {"t_s": rec.t_s, "i_meas": rec.i_a, "i_sim": preds[0], "w_meas": problem.w_meas,
                         "w_sim": preds[1], "u_v": rec.u_v, "split_s": n_fit * rec.dt_s}}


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
    p = _reference_plant()
    t, a3, a4 = _screw(p)
    return (a3 * a4) ** 2 * p.caliper_stiffness_n_per_m * t * (t - p.mu) / p.screw_efficiency / p.motor_inertia_kg_m2


# ------------------------------------------------------------------ output
def format_result(res: dict) -> str:
    lines = [f"identify ({res['model']} model) from {res['profile']} on {res['backend']}, {res['rate_hz']:g} Hz, "
             f"{res['samples']} samples ({res['fit_samples']} fit, {res['validation_samples']} validation)"]
    for key, e in res["estimates"].items():
        rel = 100 * e["stderr"] / e["value"] if e["value"] else float("nan")
        lines.append(f"  {key:<40} {e['value']:12.5g}  +- {e['stderr']:.3g}  ({rel:.2f} %)")
    for key in res["not_identifiable"]:
        lines.append(f"  {key:<40} {'not identifiable':>12}  (the data cannot determine it)")
    for c in res.get("confounded", []):
        lines.append(f"  {' and '.join(c['keys'])}: confounded, only {c['combination']} = {c['value']:.5g} "
                     f"+- {c['stderr']:.3g} ({100 * c['stderr'] / c['value']:.2f} %) is determined "
                     f"(tan(alpha) = {c['tan_alpha']:.4f}; the fit's best-determined direction has eta to the power "
                     f"{c['exponent_of_eta']:.4f})")
        given = c["if_mu_as_configured"]
        lines.append(f"    {c['why']}; with plant.mu = {given['plant.mu']:g} as configured, plant.screw_efficiency "
                     f"would be {given['plant.screw_efficiency']:.4g} (an assumption, not an estimate)")
    by = ", ".join(f"{k} {v:.2f} %" if v is not None else f"{k} -" for k, v in res["vaf_pct_by_channel"].items())
    vaf = f"{res['vaf_pct']:.2f} %" if res["vaf_pct"] is not None else "-"
    lines.append(f"  VAF on the validation segment: {vaf} ({by}); input delay "
                 f"{res['delay_s'] * 1e3:.2f} ms, current offset {res['current_offset_a'] * 1e3:.1f} mA")
    lines += [f"  assumption: {a}" for a in res["assumptions"]]
    return "\n".join(lines)


def snippet(res: dict) -> str:
    """A config snippet with the identified values (merge it with --config)."""
    vaf = f"{res['vaf_pct']:.2f} %" if res["vaf_pct"] is not None else "-"
    lines = [f"# ewbd identify ({res['model']} model) from {res['profile']}: VAF {vaf}",
             "# not identifiable (kept from the base config): " + (", ".join(res["not_identifiable"]) or "none")]
    for c in res.get("confounded", []):
        lines.append(f"# confounded (kept from the base config): {', '.join(c['keys'])}; only "
                     f"{c['combination']} = {c['value']:.6g} +- {c['stderr']:.2g} is determined")
    lines.append("plant:")
    for key, e in res["estimates"].items():
        lines.append(f"  {key.split('.', 1)[1]}: {e['value']:.6g}   # +- {e['stderr']:.2g}")
    return "\n".join(lines) + "\n"


def plot(res: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    s = res["_signals"]
    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    ax[0].plot(s["t_s"], s["u_v"], color="k", lw=0.8)
    ax[0].set_ylabel("voltage V")
    ax[1].plot(s["t_s"], s["i_meas"], lw=0.6, label="measured")
    ax[1].plot(s["t_s"], s["i_sim"], lw=0.9, label="simulated (identified)")
    ax[1].set_ylabel("current A")
    ax[2].plot(s["t_s"], s["w_meas"], lw=0.6, label="measured (encoder)")
    ax[2].plot(s["t_s"], s["w_sim"], lw=0.9, label="simulated (identified)")
    ax[2].set_ylabel("speed rad/s")
    ax[2].set_xlabel("time since arming s")
    for a in ax:
        a.axvline(s["split_s"], color="grey", ls="--", lw=0.8)
        a.grid(alpha=0.3)
    ax[1].legend(loc="upper right")
    ax[0].set_title(f"ewbd identify: fit | validation (VAF {res['vaf_pct'] or float('nan'):.1f} %)")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def identify_log(path: str, model: str = "motor", config_plant=None) -> dict:
    """Read and identify; ``config_plant`` gives the known geometry for --model full (default: reference)."""
    from ewbd.tools.report import load
    log = load(path)
    return fit(extract(log, path, model), model, geometry_of(config_plant or _reference_plant()))


def cmd_identify(args) -> int:
    from ewbd.tools.plotting import check_plot_path
    if args.plot:
        check_plot_path(args.plot)
    if args.write:
        check_write_path(args.write, args.force)
    plant = None
    if args.config:
        from ewbd.config import load_config
        plant = load_config(args.config)[0].plant
    res = identify_log(args.log, args.model, plant)
    if args.plot:
        plot(res, args.plot)
    if args.write:
        write_text(args.write, snippet(res), args.force)
    out = {k: v for k, v in res.items() if not k.startswith("_")}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(format_result(out))
    return 0


def add_parsers(sub) -> None:
    """`ewbd identify` and `ewbd motor-curve`."""
    p = sub.add_parser("identify", help="motor (and stiffness) parameters from a logged ident-* experiment")
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--model", choices=("motor", "full"), default="motor",
                   help="motor: R, L, K_e, K_t, J, D (wedge off the disc); full: also the stiffness in contact")
    p.add_argument("--config", metavar="FILE", help="the rig's config (its geometry, for --model full)")
    add_output_arguments(p, json="one JSON object: estimates, not_identifiable, ...",
                         plot="measured vs simulated current and speed",
                         write="a config snippet with the identified values")
    p.set_defaults(func=cmd_identify)
    from ewbd.tools import motor_curve
    motor_curve.add_parser(sub)
