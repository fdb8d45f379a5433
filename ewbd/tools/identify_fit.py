"""The output-error fit of `ewbd identify`: one model kind on one Record, its estimates with
standard errors, what it cannot identify, and its VAF on the held-out segment.

Method: output-error least squares on the exactly discretized model (ewbd.tools.identify_sim),
fitted with ``scipy.optimize.least_squares`` (trust-region reflective) on log-parameters
(positivity, and a scale-free Jacobian), started from the kind's start values. Output error
rather than equation error because the measured current and angle carry noise and quantization:
equation error regresses on them (and on their derivatives) and is biased by that noise; output
error simulates from the known input, so noise enters only the residual. Residuals of each
channel are weighted by their own residual RMS (re-estimated once: approximately maximum
likelihood for Gaussian noise). Standard errors: the sandwich covariance at the optimum
(finite-difference Jacobian; Newey-West long-run covariance of the score, since the residuals
are correlated in time), propagated to the config keys by the delta method. The fit uses the
first ``FIT_FRACTION`` of the record; the variance accounted for (VAF) is computed on the rest,
simulated on from the fitted segment's state, for current and for speed (the differentiated
encoder); ``vaf_pct`` is the smaller of the two.

One rule: a number is reported only with its standard error, and only where that error is at
most ``IDENTIFIABLE_REL_STDERR`` of it and the parameter did not run to its bound; otherwise the
key is in ``not_identifiable``, without a number.
"""
from __future__ import annotations

import math

import numpy as np

from ewbd.tools.identify_motor import KEYS, MotorModel, ParameterVector, Quantities
from ewbd.tools.identify_record import MIN_VOLTAGE_STD_V, IdentifyError, Record
from ewbd.tools.identify_sim import encoder_speed

FIT_FRACTION = 0.7
IDENTIFIABLE_REL_STDERR = 0.25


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
        self.w_meas = encoder_speed(rec.theta_rad, rec.dt_s)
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


def fit_kind(kind: MotorModel, rec: Record, geometry: dict) -> dict:
    """Estimates (config keys), standard errors, identifiability, VAF on the held-out segment
    (``ewbd.tools.identify.fit``'s result after its "model")."""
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
    return {"profile": rec.profile, "backend": rec.backend, "rate_hz": 1.0 / rec.dt_s,
            "samples": int(len(rec.u_v)), "fit_samples": n_fit, "validation_samples": int(len(rec.u_v) - n_fit),
            "estimates": estimates, "not_identifiable": not_ident, "confounded": friction.confounded,
            "assumptions": q.assumptions,
            # JSON has no NaN: a channel without a VAF (no variance in the validation segment) is null
            "vaf_pct": min((v for v in vafs.values() if math.isfinite(v)), default=None),
            "vaf_pct_by_channel": {k: (v if math.isfinite(v) else None) for k, v in vafs.items()},
            "delay_s": float(p["tau"]), "current_offset_a": float(p["i_off"]),
            "_signals": {"t_s": rec.t_s, "i_meas": rec.i_a, "i_sim": preds[0], "w_meas": problem.w_meas,
                         "w_sim": preds[1], "u_v": rec.u_v, "split_s": n_fit * rec.dt_s}}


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
