"""Linear analysis of the sampled loop, and ``ewbd robustness``.

The loop analysed is the one the daemon runs: the plant discretized by zero-order hold
at the loop period (``sim_backend.model.zoh``, the same matrices the engine steps) in
series with the discrete controller whose coefficients ``ewbd.controller.PID`` computes
(so the analysis sees the configured integral/derivative discretization). The
measurement at tick k drives the command applied over [k, k+1): L(z) = C(z) P(z), with
C(z) the feedback part of the controller, Kp + I(z) + D(z) (setpoint weight and
derivative placement only add zeros from the reference; they move no pole and no
margin).

Method choices:

- Frequency response: evaluated in state space, P(e^{jwT}) = C (zI - Ad)^-1 Bd, by
  batched complex solves, never through a transfer-function polynomial (a 5th-order
  polynomial of this stiff plant is ill-conditioned). The grid is logarithmic up to
  Nyquist plus a dense patch around every lightly damped plant pole (the ~8 kHz screw
  mode aliases into the band: at 1 kHz it appears near 206 rad/s with |z| = 1 - 1.6e-7;
  its peak is narrow, so a log grid alone could step over it).
- Margins: crossings located by sign change on the grid and refined by linear
  interpolation in log w (|L| in dB, unwrapped phase); gain margin is the smallest over
  the phase crossovers, phase margin the smallest over the gain crossovers, as
  python-control's ``stability_margins`` reports them; the delay margin is PM / w_c.
  The plant's response is computed once per (geometry, mu, rate) and reused for every
  controller a tuner tries (only C(z), closed form, changes).
- Closed-loop poles: eigenvalues of the 7-state closed-loop matrix (plant + integral and
  filter states), not roots of a characteristic polynomial.
- The friction at which the loop goes unstable: a scan of mu over [0.01, tan(alpha)) with
  bisection on the spectral radius at each change of verdict (a loop may lose stability
  towards low friction as well as towards high); the wedge self-locks at mu = tan(alpha), where the
  linear model (and the 0 V safe state) stop holding, so the scan stops there.

The plant's extensions (sim_backend/friction.py: the screw's efficiency by direction, a pad
friction that moves with temperature, water and disc speed; ``rig.disc_speed_radps``) are set
like any key (``--set``, ``--config``) and hold for every scenario. Only the step metrics come
from the simulation (``ewbd.engine.simulate``, which models them; with them on, the row also
says what the plant did during the step: its mu range, the pad's temperature, the screw's mode
switches, and a ``plant_self_locked`` fault that ended the run). Margins, poles and the mu scan
are analyses of the linear model at the row's mu and the driving efficiency, which leaves the
extensions out; the report says so, and with the screw's efficiency by direction it adds the
same analyses of the back-driven linearization (eta_b in place of eta_f), the other frozen mode.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ewbd.config import EwbdConfig, TuningParams
from ewbd.controller import PID, ControllerParams
from ewbd.profiles import STEP_DEFAULT_T_S, Profile, step
from ewbd.tools.outputs import add_output_arguments
from ewbd.tools.plotting import check_plot_path, finish_figure
from sim_backend.model import continuous_model, zoh
from sim_backend.params import PlantParams

GRID_POINTS = 1500
GRID_MIN_RADPS = 1e-2
RESONANCE_POINTS = 81   # dense points around each lightly damped pole
LIGHT_DAMPING = 0.05    # poles with |z| above exp(-LIGHT_DAMPING * w_n T) get a dense patch


@dataclass(frozen=True)
class Margins:
    gain_margin_db: float            # inf: the phase never crosses -180 deg
    phase_margin_deg: float          # inf: |L| never crosses 1
    delay_margin_s: float            # PM / w_c: the extra loop delay that destabilizes
    gain_crossover_radps: float | None
    phase_crossover_radps: float | None

    def as_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


def controller_state_space(coeffs: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(Ac, Bc, Cc, Dc) of the feedback part C(z) = Kp + I(z) + D(z) from ``PID.coefficients()``.

    I(z) = (bi0 z + bi1)/(z - 1) = bi0 + (bi0 + bi1)/(z - 1) and
    D(z) = (bd0 z + bd1)/(z + ad1) = bd0 + (bd1 - bd0 ad1)/(z + ad1): one state each."""
    bi0, bi1, bd0, bd1, ad1 = (coeffs[k] for k in ("bi0", "bi1", "bd0", "bd1", "ad1"))
    ac = np.diag([1.0, -ad1])
    bc = np.ones((2, 1))
    cc = np.array([[bi0 + bi1, bd1 - bd0 * ad1]])
    dc = coeffs["kp"] + bi0 + bd0
    return ac, bc, cc, dc


def controller_response(coeffs: dict[str, float], z: np.ndarray) -> np.ndarray:
    """C(z) on points z of the unit circle (vectorized, closed form)."""
    zi = 1.0 / z
    return (coeffs["kp"] + (coeffs["bi0"] + coeffs["bi1"] * zi) / (1.0 - zi)
            + (coeffs["bd0"] + coeffs["bd1"] * zi) / (1.0 + coeffs["ad1"] * zi))


class SampledPlant:
    """The ZOH plant at one (geometry, mu, period) with its frequency response on a fixed grid."""

    def __init__(self, params: PlantParams, dt_s: float, mu: float | None = None, eta: float | None = None):
        """``eta``: the divisor of the motor row's screw terms (``continuous_model``), default the
        driving efficiency; 1/eta_b for the back-driven screw."""
        self.mu = params.mu if mu is None else mu
        self.dt_s = dt_s
        m = continuous_model(params, mu=self.mu, eta=eta)
        self.ad, self.bd = zoh(m, dt_s)
        self.c = m.C
        self.w_radps = self._grid()
        self.z = np.exp(1j * self.w_radps * dt_s)
        self.response = self.evaluate(self.z)

    def _grid(self) -> np.ndarray:
        nyquist = math.pi / self.dt_s
        w = [np.logspace(math.log10(GRID_MIN_RADPS), math.log10(nyquist), GRID_POINTS)]
        for lam in np.linalg.eigvals(self.ad):
            if lam == 0:
                continue
            s = np.log(complex(lam)) / self.dt_s  # the pole's continuous equivalent
            wn, wp, sigma = abs(s), abs(s.imag), -s.real
            if wp <= GRID_MIN_RADPS or wp >= nyquist:
                continue
            if sigma < LIGHT_DAMPING * wn:
                # +-10 half-power widths, at least +-0.1 % in frequency; denser near the peak
                half = max(10.0 * sigma, 1e-3 * wp)
                u = np.linspace(-1.0, 1.0, RESONANCE_POINTS)
                w.append(np.clip(wp + half * np.sign(u) * u ** 2, GRID_MIN_RADPS, nyquist))
        return np.unique(np.concatenate(w))

    def evaluate(self, z: np.ndarray) -> np.ndarray:
        """P(z) = C (zI - Ad)^-1 Bd at each z (batched solve in state space)."""
        n = self.ad.shape[0]
        m = z[:, None, None] * np.eye(n)[None] - self.ad[None]
        x = np.linalg.solve(m, np.broadcast_to(self.bd.astype(complex), (len(z), n, 1)))
        return (self.c @ x)[:, 0, 0]

    def loop_response(self, coeffs: dict[str, float]) -> np.ndarray:
        return controller_response(coeffs, self.z) * self.response

    def margins(self, coeffs: dict[str, float]) -> Margins:
        return margins_from_response(self.w_radps, self.loop_response(coeffs))

    def closed_loop_matrix(self, coeffs: dict[str, float]) -> np.ndarray:
        """[[Ad - Dc Bd C, Bd Cc], [-Bc C, Ac]] (filled block by block: np.block's checks cost more than
        the arithmetic, and a tuning builds thousands)."""
        ac, bc, cc, dc = controller_state_space(coeffs)
        ad, bd, c = self.ad, self.bd, self.c
        n = ad.shape[0]
        m = np.empty((n + 2, n + 2))
        m[:n, :n] = ad - dc * bd @ c
        m[:n, n:] = bd @ cc
        m[n:, :n] = -bc @ c
        m[n:, n:] = ac
        return m

    def closed_loop_poles(self, coeffs: dict[str, float]) -> np.ndarray:
        return np.linalg.eigvals(self.closed_loop_matrix(coeffs))


def _interp_log(w: np.ndarray, f: np.ndarray, j: int, level: float) -> float:
    """w where f crosses ``level`` between grid points j and j+1, linear in log w."""
    f0, f1 = f[j], f[j + 1]
    frac = (level - f0) / (f1 - f0) if f1 != f0 else 0.0
    lw = math.log(w[j]) + frac * (math.log(w[j + 1]) - math.log(w[j]))
    return math.exp(lw)


def margins_from_response(w: np.ndarray, loop: np.ndarray) -> Margins:
    """Gain, phase and delay margins of a loop response sampled on an increasing grid w."""
    mag_db = 20.0 * np.log10(np.abs(loop))
    phase_deg = np.degrees(np.unwrap(np.angle(loop)))
    gm, wpc = math.inf, None
    # phase crossovers: phase through -180 + k 360
    k = np.floor((phase_deg + 180.0) / 360.0)
    for j in np.flatnonzero(np.diff(k) != 0):
        level = 360.0 * max(k[j], k[j + 1]) - 180.0
        wx = _interp_log(w, phase_deg, int(j), level)
        frac = (math.log(wx) - math.log(w[j])) / (math.log(w[j + 1]) - math.log(w[j]))
        g = -(mag_db[j] + frac * (mag_db[j + 1] - mag_db[j]))
        if g < gm:
            gm, wpc = g, wx
    pm, wgc = math.inf, None
    above = mag_db > 0.0
    for j in np.flatnonzero(above[:-1] != above[1:]):
        wx = _interp_log(w, mag_db, int(j), 0.0)
        frac = (math.log(wx) - math.log(w[j])) / (math.log(w[j + 1]) - math.log(w[j]))
        ph = phase_deg[j] + frac * (phase_deg[j + 1] - phase_deg[j])
        p = (ph + 180.0 + 180.0) % 360.0 - 180.0  # 180 + phase, wrapped to [-180, 180)
        if p < pm:
            pm, wgc = p, wx
    dm = math.radians(pm) / wgc if (wgc is not None and pm > 0) else (math.inf if wgc is None else 0.0)
    return Margins(gm, pm, dm, wgc, wpc)


def spectral_radius(plant: SampledPlant, coeffs: dict[str, float]) -> float:
    return float(np.max(np.abs(plant.closed_loop_poles(coeffs))))


def stability_boundaries(params: PlantParams, controller: ControllerParams, dt_s: float, points: int = 60,
                         tol: float = 1e-4, eta: float | None = None) -> dict:
    """Where the closed loop is unstable (spectral radius >= 1) for mu in [0.01, tan(alpha)).

    A scan on ``points`` values, each change of verdict refined by bisection to ``tol``. Returns
    the unstable intervals, and the nearest boundary above and below the configured mu
    (None: stable all the way to self-locking / down to 0.01). ``eta``: as ``SampledPlant``'s."""
    coeffs = PID(controller, dt_s).coefficients()
    t = math.tan(math.radians(params.alpha_deg))
    mus = [float(m) for m in np.linspace(0.01, t * (1 - 1e-6), points)]

    def unstable(mu: float) -> bool:
        return spectral_radius(SampledPlant(params, dt_s, mu, eta), coeffs) >= 1.0

    verdict = [unstable(mu) for mu in mus]
    edges = []  # (mu at the boundary, unstable above it)
    for j in range(len(mus) - 1):
        if verdict[j] != verdict[j + 1]:
            lo, hi = mus[j], mus[j + 1]
            while hi - lo > tol:
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if unstable(mid) == verdict[j] else (lo, mid)
            edges.append((0.5 * (lo + hi), verdict[j + 1]))
    intervals, start = [], (mus[0] if verdict[0] else None)
    for mu, goes_unstable in edges:
        if goes_unstable:
            start = mu
        else:
            intervals.append([start, mu])
            start = None
    if start is not None:
        intervals.append([start, t])
    above = [lo for lo, hi in intervals if hi > params.mu and lo >= params.mu]
    below = [hi for lo, hi in intervals if hi <= params.mu]
    inside = any(lo <= params.mu < hi for lo, hi in intervals)
    return {"mu_self_locking": t, "unstable_intervals": intervals, "unstable_at_configured_mu": inside,
            "mu_unstable_above": min(above) if above else None, "mu_unstable_below": max(below) if below else None}


UNTOUCHED_TOL = 1e-6  # a closed-loop pole this close (in z) to an open-loop plant pole: a mode the loop leaves alone


def pole_summary(poles: np.ndarray, dt_s: float, plant_poles: np.ndarray | None = None) -> dict:
    """Spectral radius, the least damping ratio, and the poles as s = ln(z)/T (rad/s).

    With ``plant_poles``: also the least damping ratio over the poles the loop moves
    (``min_damping_ratio_loop``), leaving out plant modes the controller does not touch (the
    screw mode, whose closed-loop pole sits within 1e-7 of its open-loop one and would
    otherwise always be the least damped)."""
    s = np.log(poles.astype(complex)) / dt_s
    wn = np.abs(s)
    zeta = np.where(wn > 0, -s.real / np.where(wn > 0, wn, 1.0), 1.0)
    order = np.argsort(wn)
    out = {"spectral_radius": float(np.max(np.abs(poles))), "min_damping_ratio": float(np.min(zeta)),
           "poles_z": [[float(p.real), float(p.imag)] for p in poles[order]],
           "poles_s_radps": [[float(v.real), float(v.imag)] for v in s[order]]}
    if plant_poles is not None:
        untouched = np.min(np.abs(poles[:, None] - plant_poles[None, :]), axis=1) < UNTOUCHED_TOL
        out["untouched_plant_modes"] = int(np.count_nonzero(untouched))
        out["min_damping_ratio_loop"] = float(np.min(zeta[~untouched])) if np.any(~untouched) else None
    return out


# ---------------------------------------------------------------------------------------------
# ewbd robustness


def scenario_config(config: EwbdConfig, geometry: str, mu: float, extra: dict[str, Any] | None = None) -> EwbdConfig:
    """The config at one (geometry, mu) and more ``section.key`` values, validated through the one
    schema (self-locking refused there)."""
    from ewbd.config import build_config
    data = config.model_dump()
    data["plant"]["geometry"] = geometry
    data["plant"]["mu"] = float(mu)
    data["plant"]["mu_table"] = None
    for key, value in (extra or {}).items():
        section, name = key.split(".", 1)
        # a float as a Python float (a sweep's values are numpy's); an integer, a switch, a table or null
        # (the extensions' keys) as given: the schema checks each
        data[section][name] = float(value) if isinstance(value, float) else value
    return build_config(data, f"mu {mu:g} ({geometry})")


def tuning_step(tuning: TuningParams) -> Profile:
    """The full-demand step the tuning's targets apply to (``tuning.step_force_n``, held
    ``tuning.hold_s``), at the time of `ewbd run`'s default profile step:F."""
    return step(tuning.step_force_n, STEP_DEFAULT_T_S, tuning.hold_s)


def _linear(plant: SampledPlant, coeffs: dict[str, float]) -> tuple[dict, dict]:
    return plant.margins(coeffs).as_dict(), pole_summary(plant.closed_loop_poles(coeffs), plant.dt_s,
                                                         np.linalg.eigvals(plant.ad))


def analyze(config: EwbdConfig, profile: Profile) -> dict:
    """Step metrics (the simulation, with the plant's extensions), closed-loop poles and margins (the
    linear model, without them) of the configured controller at ``config``'s plant."""
    from ewbd.engine import simulate
    from ewbd.metrics import metrics_of_result
    dt = config.dt_s
    p = config.plant
    result = simulate(config, profile)
    apply = [s for s in metrics_of_result(result) if s.direction == "apply"]
    m = apply[0].as_dict() if apply else {}
    m["time_at_limit_s"] = float(np.count_nonzero(result.saturated) * dt)
    m["fault"] = result.fault
    coeffs = PID(config.controller, dt).coefficients()
    margins, poles = _linear(SampledPlant(p, dt), coeffs)
    row = {"geometry": p.geometry, "mu": p.mu, "step": m, "margins": margins, "poles": poles,
           "linear_model": {"mu": p.mu, "eta": p.screw_efficiency, "screw": "driving"}}
    if p.extensions_on:
        row["simulated_plant"] = simulated_plant(result)
    if p.screw_efficiency_by_direction:
        eta_b = p.back_driven_efficiency
        margins_b, poles_b = _linear(SampledPlant(p, dt, eta=1.0 / eta_b), coeffs)
        row["back_driven"] = {"linear_model": {"mu": p.mu, "eta_b": eta_b, "screw": "back-driven"},
                              "margins": margins_b, "poles": poles_b}
    return row


def simulated_plant(result) -> dict:
    """What the plant's extensions did during a simulated step: its mu, the pad's temperature, the
    screw's mode switches, and the fault that ended the run early (None: it ran to the end)."""
    mode = result.screw_back_driven
    return {"mu_min": float(np.min(result.plant_mu)), "mu_max": float(np.max(result.plant_mu)),
            "pad_temp_max_c": float(np.max(result.pad_temp_c)),
            "screw_mode_switches": int(np.count_nonzero(mode[1:] != mode[:-1])),
            "back_driven_share": float(np.mean(mode)) if len(mode) else 0.0,
            "fault": result.fault, "ended_s": float(result.t_s[-1]) if len(result.t_s) else 0.0}


#: what each part of the report comes from (the JSON's "analyses", the text's legend)
ANALYSES = {"step": "the simulation (ewbd.engine.simulate): rise, OS, settle, sse, V pk, lim, I pk",
            "linear": "the linear sampled loop (the 5-state model at the row's mu, eta = plant.screw_efficiency "
                      "driving): GM, PM, DM, wc, max|z|, ζ loop, the poles and the mu scan"}


def robustness(config: EwbdConfig, mus: list[float], geometries: list[str]) -> dict:
    from ewbd.errors import ConfigError
    if not mus:
        raise ConfigError("robustness: the friction set is empty (give at least one --mu)")
    tun = config.tuning
    profile = tuning_step(tun)
    rows = [analyze(scenario_config(config, g, mu), profile) for g in geometries for mu in mus]
    limits = []
    p = config.plant
    for g in geometries:
        base = scenario_config(config, g, min(mus)).plant
        base = base.model_copy(update={"mu": p.mu})  # boundaries relative to the configured mu
        lim = {"geometry": g, "configured_mu": p.mu, **stability_boundaries(base, config.controller, config.dt_s)}
        if p.screw_efficiency_by_direction:
            lim["back_driven"] = stability_boundaries(base, config.controller, config.dt_s,
                                                      eta=1.0 / p.back_driven_efficiency)
        limits.append(lim)
    rep = {"rate_hz": config.loop.rate_hz, "step_force_n": tun.step_force_n, "rows": rows, "limits": limits,
           "analyses": dict(ANALYSES)}
    if p.extensions_on:
        rep["plant_extensions"] = {"on": p.extensions_on, "rig": config.rig.model_dump()}
        rep["analyses"]["linear"] += " (the plant extensions are not in it)"
        rep["analyses"]["step"] += " (the plant extensions modelled)"
    return rep


def _fmt(x, spec: str, scale: float = 1.0) -> str:
    return "-" if x is None else format(x * scale, spec)


def format_robustness(rep: dict) -> str:
    head = (f"{'geometry':<9} {'mu':>5} {'rise ms':>8} {'OS %':>6} {'settle ms':>9} {'sse N':>7} {'V pk':>6} "
            f"{'lim ms':>6} {'I pk A':>6} {'GM dB':>6} {'PM deg':>6} {'DM ms':>6} {'wc r/s':>6} {'max|z|':>10} {'ζ loop':>6}")
    lines = [f"configured controller, {rep['step_force_n']:g} N step, {rep['rate_hz']:g} Hz"]
    ext = rep.get("plant_extensions")
    if ext:
        rig = ", ".join(f"rig.{k} {v}" for k, v in ext["rig"].items())
        lines.append(f"plant extensions on: {', '.join(ext['on'])} ({rig})")
    lines += [f"  from {rep['analyses']['step']}", f"  from {rep['analyses']['linear']}", head]
    for r in rep["rows"]:
        lines.append(f"{r['geometry']:<9} {r['mu']:>5.3f} {_step_cells(r['step'])} "
                     f"{_linear_cells(r['margins'], r['poles'])}")
    lines.append("ζ loop: least damping ratio of the poles the loop moves (the screw mode, untouched, is left out)")
    if ext:
        lines.append("the plant during the step (the simulation):")
        for r in rep["rows"]:
            sp = r["simulated_plant"]
            end = (f"; FAULT {sp['fault']}: the run ended at {sp['ended_s']:.3f} s (its metrics are of what ran)"
                   if sp["fault"] else "")
            lines.append(f"  {r['geometry']:<9} mu {r['mu']:.3f}: plant mu {sp['mu_min']:.4f} .. {sp['mu_max']:.4f}, "
                         f"pad up to {sp['pad_temp_max_c']:.1f} C, screw back-driven {sp['back_driven_share'] * 100:.0f} % "
                         f"of the time, {sp['screw_mode_switches']} mode switches{end}")
    if any("back_driven" in r for r in rep["rows"]):
        eta_b = rep["rows"][0]["back_driven"]["linear_model"]["eta_b"]
        lines.append(f"the linear model frozen back-driven (eta_b = {eta_b:.3f} in place of eta_f; the switching "
                     "between the modes is in no linear analysis):")
        lines.append(f"  {'geometry':<9} {'mu':>5} " + head.split("I pk A ", 1)[1])
        for r in rep["rows"]:
            b = r["back_driven"]
            lines.append(f"  {r['geometry']:<9} {r['mu']:>5.3f} {_linear_cells(b['margins'], b['poles'])}")
    lines.append("closed-loop poles, s = ln(z)/T in rad/s, slowest first:")
    for r in rep["rows"]:
        ps = ", ".join(f"{re:.3g}{im:+.3g}j" for re, im in r["poles"]["poles_s_radps"])
        lines.append(f"  {r['geometry']:<9} mu {r['mu']:.3f}: {ps}")
    for lim in rep["limits"]:
        lines.append(f"{lim['geometry']}: the wedge self-locks at mu = tan(alpha) = {lim['mu_self_locking']:.4f}; "
                     f"{_where_unstable(lim)}" + (f"; frozen back-driven, {_where_unstable(lim['back_driven'])}"
                                                  if "back_driven" in lim else ""))
    return "\n".join(lines)


def _where_unstable(lim: dict) -> str:
    iv = lim["unstable_intervals"]
    return ("the loop is stable for every mu in [0.01, tan(alpha))" if not iv else
            "the loop is unstable for mu in " + ", ".join(f"[{lo:.4f}, {hi:.4f})" for lo, hi in iv))


def _step_cells(s: dict) -> str:
    return (f"{_fmt(s.get('rise_time_s'), '8.1f', 1e3)} {s.get('overshoot_pct', 0):6.2f} "
            f"{_fmt(s.get('settling_time_s'), '9.1f', 1e3)} {s.get('steady_state_error_n', 0):7.2f} "
            f"{s.get('peak_voltage_v', 0):6.2f} {s['time_at_limit_s'] * 1e3:6.0f} {s.get('peak_current_a', 0):6.2f}")


def _linear_cells(mg: dict, p: dict) -> str:
    return (f"{_fmt(mg['gain_margin_db'], '6.2f')} {_fmt(mg['phase_margin_deg'], '6.1f')} "
            f"{_fmt(mg['delay_margin_s'], '6.1f', 1e3)} {_fmt(mg['gain_crossover_radps'], '6.2f')} "
            f"{p['spectral_radius']:10.8f} {_fmt(p['min_damping_ratio_loop'], '6.3f')}")


def plot_robustness(config: EwbdConfig, rep: dict, path: str) -> None:
    from ewbd.engine import simulate
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    prof = tuning_step(config.tuning)
    fig, ax = plt.subplots(2, 1, sharex=True, figsize=(10, 7), constrained_layout=True)
    for r in rep["rows"]:
        res = simulate(scenario_config(config, r["geometry"], r["mu"]), prof)
        lab = f"{r['geometry']} mu {r['mu']:g}"
        ax[0].plot(res.t_s, res.force_n, lw=1, label=lab)
        ax[1].plot(res.t_s, res.voltage_cmd_v, lw=1, label=lab)
    ax[0].plot(res.t_s, res.setpoint_n, "k--", lw=0.8, label="setpoint")
    ax[0].set_ylabel("force [N]")
    ax[1].set_ylabel("voltage cmd [V]")
    ax[1].set_xlabel("time [s]")
    ax[0].legend(fontsize=8)
    finish_figure(fig, ax, path)


def cmd_robustness(args) -> int:
    from ewbd.config import load_config
    config, _ = load_config(args.config, args.overrides)
    if args.plot:  # a bad plot path before the work, not after it
        check_plot_path(args.plot)
    if args.monte_carlo is not None:
        return cmd_monte_carlo(args, config)
    mus = config.tuning.robustness_mu if args.mu is None else args.mu
    geometries = args.geometry or ["optimized", "normal"]
    rep = robustness(config, list(mus), list(geometries))
    if args.plot:
        plot_robustness(config, rep, args.plot)
    print(json.dumps(rep, indent=2) if args.json else format_robustness(rep))
    return 0


def add_parser(subparsers) -> None:
    from ewbd.config import add_config_arguments
    p = subparsers.add_parser("robustness", help="the configured controller across friction values and geometries")
    add_config_arguments(p)
    p.add_argument("--mu", type=float, nargs="*", metavar="X", help="friction values (default: tuning.robustness_mu)")
    p.add_argument("--geometry", nargs="+", choices=("optimized", "normal"), help="default: both")
    mc = p.add_argument_group("Monte Carlo over production tolerances (README: Monte Carlo robustness)")
    mc.add_argument("--monte-carlo", type=int, metavar="N",
                    help="N samples of the tolerances (on the batched engine; one at a time on the scalar engine "
                         "when a plant extension is on)")
    mc.add_argument("--tolerance", action="append", default=[], metavar="KEY=SPEC",
                    help="e.g. plant.motor_resistance_ohm=±10%%, plant.mu=uniform:0.35,0.45, "
                         "plant.caliper_stiffness_n_per_m=normal:3%% (repeat)")
    mc.add_argument("--seed", type=int, default=1, help="sample i is drawn from the stream (seed, i) (default 1)")
    mc.add_argument("--workers", type=int, metavar="W", help="processes (default: tuning.workers, else one per CPU)")
    mc.add_argument("--dask", metavar="WHERE", help="'local' (a LocalCluster of --workers) or tcp://HOST:PORT")
    mc.add_argument("--chunk", type=int, metavar="S",
                    help="samples per task (default 1000; 25 on the scalar engine)")
    add_output_arguments(p, json=None, plot=None)
    p.set_defaults(func=cmd_robustness)


def cmd_monte_carlo(args, config: EwbdConfig) -> int:
    """``--monte-carlo N``: the tolerances checked before any sample runs."""
    import os
    import sys
    from ewbd.errors import ConfigError
    from ewbd.tools import montecarlo
    from ewbd.tools.tolerances import sweep_tolerances
    n = args.monte_carlo
    tolerances = sweep_tolerances("--monte-carlo", n, args.tolerance, config, args.mu is not None or bool(args.geometry),
                                  scalar_engine=True)
    if args.chunk is not None and args.chunk < 1:
        raise ConfigError(f"--chunk {args.chunk}: needs at least 1 sample")
    workers = args.workers or config.tuning.workers or os.cpu_count() or 1
    base = ([] if args.config is None else ["--config", args.config]) + sum((["--set", a] for a in args.overrides), [])
    rep, samples = montecarlo.monte_carlo(config, tuning_step(config.tuning), tolerances, n, args.seed,
                                          workers=workers, dask=args.dask,
                                          progress=sys.stderr.isatty() and not args.json,
                                          chunk_samples=args.chunk, base_args=tuple(base))
    if args.plot:
        montecarlo.plot_monte_carlo(rep, samples, args.plot)
    print(json.dumps(rep, indent=2) if args.json else montecarlo.format_monte_carlo(rep))
    return 0
