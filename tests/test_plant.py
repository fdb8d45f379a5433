"""The plant against independent implementations: python-control's ZOH and scipy's solve_ivp.

Tolerances: 1e-9 relative (to each state's peak magnitude) against python-control's own
sample_system + forced_response; 1e-6 relative against an adaptive ODE integration
(DOP853, rtol 1e-12) with the input held constant over each period.
"""
import math

import control
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ewbd.config import load_config
from sim_backend.model import continuous_model
from sim_backend.plant import Plant

RATES_HZ = [100.0, 1000.0, 10000.0]
GEOMETRIES = ["optimized", "normal"]


def _params(geometry):
    config, _ = load_config(overrides=[f"plant.geometry={geometry}"])
    return config.plant


def _inputs(kind, n, seed=7):
    if kind == "step":
        return np.ones(n)
    rng = np.random.default_rng(seed)
    return rng.uniform(-12.0, 12.0, n)


def _run_plant(params, dt, u):
    plant = Plant(params, dt)
    states = [list(plant.x)]
    for uk in u[:-1]:
        plant.step(float(uk))
        states.append(list(plant.x))
    return np.array(states)


def _assert_rel(actual, expected, rtol):
    scale = np.maximum(np.max(np.abs(expected), axis=0), 1e-300)
    err = np.max(np.abs(actual - expected), axis=0) / scale
    assert np.all(err <= rtol), f"relative error per state {err} > {rtol}"


@pytest.mark.parametrize("geometry", GEOMETRIES)
@pytest.mark.parametrize("rate_hz", RATES_HZ)
@pytest.mark.parametrize("kind", ["step", "random"])
def test_plant_equals_python_control_zoh(geometry, rate_hz, kind):
    params = _params(geometry)
    dt = 1.0 / rate_hz
    m = continuous_model(params)
    sysd = control.sample_system(control.ss(m.A, m.B, m.C, m.D), dt, method="zoh")
    n = 400
    u = _inputs(kind, n)
    # piecewise-constant: python-control's discrete forced_response holds U[k] over period k
    resp = control.forced_response(sysd, T=np.arange(n) * dt, U=u, X0=np.zeros(5), return_x=True)
    ours = _run_plant(params, dt, u)
    _assert_rel(ours, resp.states.T, 1e-9)
    force = params.caliper_stiffness_n_per_m * math.tan(math.radians(params.alpha_deg)) * ours[:, 0]
    _assert_rel(force[:, None], np.atleast_2d(resp.outputs).T, 1e-9)


@pytest.mark.parametrize("geometry", GEOMETRIES)
@pytest.mark.parametrize("rate_hz", RATES_HZ)
@pytest.mark.parametrize("kind", ["step", "random"])
def test_plant_equals_adaptive_ode(geometry, rate_hz, kind):
    params = _params(geometry)
    dt = 1.0 / rate_hz
    m = continuous_model(params)
    horizon_s = 0.02  # short: the screw mode (~8 kHz) makes a long tight integration expensive
    n = max(2, int(round(horizon_s / dt)))
    u = _inputs(kind, n + 1)
    x = np.zeros(5)
    ref = [x]
    for k in range(n):
        sol = solve_ivp(lambda t, x, uk=u[k]: m.A @ x + m.B[:, 0] * uk, (0.0, dt), x,
                        method="DOP853", rtol=1e-12, atol=1e-20)
        x = sol.y[:, -1]
        ref.append(x)
    ours = _run_plant(params, dt, u)
    _assert_rel(ours, np.array(ref), 1e-6)


@pytest.mark.parametrize("geometry", GEOMETRIES)
def test_screw_mode_stays_bounded_over_10s_at_1khz(geometry):
    params = _params(geometry)
    m = continuous_model(params)
    w = np.abs(np.linalg.eigvals(m.A).imag).max()
    assert 6.5e3 < w / (2 * math.pi) < 8.5e3  # ~8 kHz optimized, ~7 kHz normal
    plant = Plant(params, 1e-3)
    forces = [plant.step(1.0 if k % 2000 < 1000 else -1.0) for k in range(10_000)]
    forces = np.array(forces)
    assert np.all(np.isfinite(forces))
    # bounded by the static gain of 1 V, with room for the (damped) transient
    assert np.max(np.abs(forces)) < 3 * abs(m.dc_gain_n_per_v())
    # no growth: the last switching period is no larger than the first
    assert np.max(np.abs(forces[-2000:])) <= 1.01 * np.max(np.abs(forces[:2000]))


def test_dc_gain_matches_python_control():
    m = continuous_model(_params("optimized"))
    sys = control.ss(m.A, m.B, m.C, m.D)
    assert m.dc_gain_n_per_v() == pytest.approx(float(control.dcgain(sys)), rel=1e-9)


def test_continuous_model_matches_reference_entries():
    p = _params("optimized")
    m = continuous_model(p)
    t = math.tan(math.radians(p.alpha_deg))
    a2 = p.wedge_mass_kg * (t * t + 1)
    a4 = math.cos(math.radians(p.alpha_deg))
    kw = p.caliper_stiffness_n_per_m * t * (p.mu - t)
    assert m.A[1, 0] == pytest.approx((kw - p.screw_stiffness_n_per_m / a4 ** 2) / a2, rel=1e-15)
    assert kw < 0  # misprint 1 corrected: the calliper restores the wedge when tan(alpha) > mu
    assert m.C[0, 0] == pytest.approx(p.caliper_stiffness_n_per_m * t)
    assert m.B[4, 0] == pytest.approx(1 / p.motor_inductance_h)
    # the open loop is stable (the published sign gave a pole near +1.8 rad/s)
    assert np.all(np.linalg.eigvals(m.A).real < 0)


def test_air_gap_no_force_before_contact_and_lift_off():
    config, _ = load_config(overrides=["plant.air_gap_enabled=true"])
    p = config.plant
    plant = Plant(p, 1e-3)
    gap_along = p.air_gap_m / math.tan(math.radians(p.alpha_deg))
    assert plant.x[0] == pytest.approx(-gap_along)
    assert plant.state.theta_m_rad == 0.0  # counted from rest, where the screw is unloaded
    forces = [plant.step(6.0) for _ in range(1000)]
    first_contact = next(i for i, f in enumerate(forces) if f > 0)
    # the wedge travels ~1.1 mm (~61 rad at the motor) before the pad touches
    theta_contact = gap_along / (p.lead_m / p.gear_ratio / (2 * math.pi) * math.cos(math.radians(p.alpha_deg)))
    assert 50 < theta_contact < 70
    assert first_contact > 100
    assert all(f == 0.0 for f in forces[:first_contact])
    forces = [plant.step(-12.0) for _ in range(300)]
    assert min(forces) == 0.0  # pad lifts off: never a negative clamping force
    assert plant.x[0] < 0


def test_linear_model_without_gap_goes_negative_on_release():
    config, _ = load_config()
    plant = Plant(config.plant, 1e-3)
    for _ in range(100):
        plant.step(3.0)
    assert min(plant.step(-12.0) for _ in range(300)) < 0


def test_mu_table_changes_the_plant_over_time():
    base, _ = load_config()
    varied, _ = load_config(overrides=["plant.mu_table=[[0.0, 0.35], [0.5, 0.35], [0.6, 0.43]]"])
    a, b = Plant(base.plant, 1e-3), Plant(varied.plant, 1e-3)
    fa = [a.step(1.0) for _ in range(1000)]
    fb = [b.step(1.0) for _ in range(1000)]
    assert fa[400] == pytest.approx(fb[400], rel=1e-12)  # same mu until 0.5 s
    assert fb[-1] > fa[-1] * 1.05  # higher mu: more self-reinforcement at the same voltage


def test_plant_rejects_bad_step():
    config, _ = load_config()
    with pytest.raises(ValueError):
        Plant(config.plant, 0.0)
