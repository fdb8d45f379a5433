"""The discrete PID against python-control's discretization of the continuous terms.

Coefficients: each term equals ``sample_system`` of ``Ki/s`` and of ``Kd s/(Tf s + 1)``
by the same method, normalized to a monic denominator, to 1e-9 relative. The closed
loop (10 % step, no saturation) equals python-control's ``feedback`` of the
discretized controller and ZOH plant to 1e-6 relative.
"""
import control
import numpy as np
import pytest

from ewbd.config import load_config
from ewbd.controller import PID, derivative_coefficients, integral_coefficients
from ewbd.engine import simulate
from ewbd.profiles import REFERENCE_FULL_FORCE_N, step
from sim_backend.model import continuous_model

METHODS = {"forward_euler": "euler", "backward_euler": "backward_diff", "tustin": "tustin"}
RATES_HZ = [100.0, 1000.0, 10000.0]


def _monic(tf):
    num = np.atleast_1d(np.squeeze(tf.num[0][0])).astype(float)
    den = np.atleast_1d(np.squeeze(tf.den[0][0])).astype(float)
    return num / den[0], den / den[0]


def _close(a, b, rtol=1e-9):
    a, b = np.asarray(a, float), np.asarray(b, float)
    scale = max(np.max(np.abs(b)), 1e-300)
    return a.shape == b.shape and np.max(np.abs(a - b)) <= rtol * scale


def _pad(num, n):
    return np.concatenate([np.zeros(n - len(num)), num])


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("rate_hz", RATES_HZ)
def test_integral_term_matches_python_control(method, rate_hz):
    config, _ = load_config()
    ki, dt = config.controller.ki, 1.0 / rate_hz
    # sample the unit-gain term and scale (sampling is linear): scipy's tf->ss->tf round trip
    # otherwise leaves an absolute 1e-16 that is 3e-9 relative on a 3e-8 coefficient
    ref_num, ref_den = _monic(control.sample_system(control.tf([1.0], [1, 0]), dt, method=METHODS[method]))
    ref_num = ki * ref_num
    b0, b1 = integral_coefficients(ki, dt, method)
    # (b0 + b1 z^-1)/(1 - z^-1) = (b0 z + b1)/(z - 1)
    assert _close([1.0, -1.0], ref_den)
    assert _close([b0, b1], _pad(ref_num, 2))


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("rate_hz", RATES_HZ)
def test_filtered_derivative_matches_python_control(method, rate_hz):
    config, _ = load_config()
    kd, tf, dt = config.controller.kd, config.controller.tf, 1.0 / rate_hz
    ref_num, ref_den = _monic(control.sample_system(control.tf([1.0, 0], [tf, 1]), dt, method=METHODS[method]))
    ref_num = kd * ref_num
    b0, b1, a1 = derivative_coefficients(kd, tf, dt, method)
    assert _close([1.0, a1], ref_den)
    assert _close([b0, b1], _pad(ref_num, 2))


def _controller_tf(cp, dt, imethod, dmethod):
    kp = control.tf([cp.kp], [1], dt)
    ki = control.sample_system(control.tf([cp.ki], [1, 0]), dt, method=METHODS[imethod])
    kd = control.sample_system(control.tf([cp.kd, 0], [cp.tf, 1]), dt, method=METHODS[dmethod])
    return kp + ki + kd


@pytest.mark.parametrize("imethod", METHODS)
@pytest.mark.parametrize("dmethod", ["backward_euler", "tustin"])
def test_pid_time_response_equals_its_transfer_function(imethod, dmethod):
    config, _ = load_config(overrides=[f"controller.integral_method={imethod}",
                                       f"controller.derivative_method={dmethod}"])
    dt = config.dt_s
    pid = PID(config.controller, dt)
    e = np.random.default_rng(3).uniform(-2000, 2000, 300)
    ours = np.array([pid.update(float(ek), 0.0) for ek in e])
    assert np.max(np.abs(ours)) < 12  # not saturated: a linear comparison
    ref = control.forced_response(_controller_tf(config.controller, dt, imethod, dmethod), T=np.arange(300) * dt, U=e)
    assert _close(ours, np.squeeze(ref.outputs), 1e-9)


def test_step_from_rest_gives_the_derivative_kick():
    config, _ = load_config()
    cp = config.controller
    pid = PID(cp, config.dt_s)
    u0 = pid.update(1000.0, 0.0)
    b0, _, _ = derivative_coefficients(cp.kd, cp.tf, config.dt_s, "tustin")
    assert pid.d_term_v == pytest.approx(b0 * 1000.0, rel=1e-12)
    assert pid.d_term_v == pytest.approx(cp.kd / cp.tf * 1000.0, rel=0.02)  # the continuous kick Kd/Tf * step
    assert u0 == pytest.approx(pid.p_term_v + pid.i_term_v + pid.d_term_v)


def test_derivative_on_measurement_has_no_kick():
    config, _ = load_config(overrides=["controller.derivative_on=measurement"])
    pid = PID(config.controller, config.dt_s)
    pid.update(1000.0, 0.0)
    assert pid.d_term_v == 0.0
    pid.update(1000.0, 10.0)
    assert pid.d_term_v < 0  # acts on -y


def test_setpoint_weight_scales_only_the_setpoint_in_p():
    config, _ = load_config(overrides=["controller.setpoint_weight=0.5"])
    pid = PID(config.controller, config.dt_s)
    pid.update(1000.0, 200.0)
    assert pid.p_term_v == pytest.approx(config.controller.kp * (0.5 * 1000.0 - 200.0))


def test_output_limits_and_saturation_flag():
    config, _ = load_config()
    pid = PID(config.controller, config.dt_s)
    assert pid.update(1e6, 0.0) == 12.0 and pid.saturated
    assert pid.update(-1e6, 0.0) == -12.0 and pid.saturated
    pid.reset()
    assert pid.update(10.0, 0.0) < 12.0 and not pid.saturated


def test_bumpless_initialisation_continues_the_output():
    config, _ = load_config()
    pid = PID(config.controller, config.dt_s)
    pid.initialize(setpoint_n=5000.0, measurement_n=4900.0, output_v=3.3)
    assert pid.update(5000.0, 4900.0) == pytest.approx(3.3, rel=1e-12)


def test_reset_returns_to_rest():
    config, _ = load_config()
    pid = PID(config.controller, config.dt_s)
    first = pid.update(1000.0, 0.0)
    for _ in range(10):
        pid.update(1000.0, 50.0)
    pid.reset()
    assert pid.update(1000.0, 0.0) == first


@pytest.mark.parametrize("geometry", ["optimized", "normal"])
def test_closed_loop_equals_python_control_feedback(geometry):
    config, _ = load_config(overrides=[f"plant.geometry={geometry}"])
    dt = config.dt_s
    profile = step(0.10 * REFERENCE_FULL_FORCE_N)
    result = simulate(config, profile)
    assert not result.saturated.any()
    m = continuous_model(config.plant)
    plant_d = control.sample_system(control.ss(m.A, m.B, m.C, m.D), dt, method="zoh")
    # in state space throughout: a 5th-order transfer function of this stiff plant is ill-conditioned
    controller = control.ss(_controller_tf(config.controller, dt, "tustin", "tustin"))
    loop = control.feedback(control.series(controller, plant_d), 1)
    ref = control.forced_response(loop, T=result.t_s, U=result.setpoint_n)
    assert _close(result.force_n, np.squeeze(ref.outputs), 1e-6)


def _windup_recovery_s(anti_windup):
    """Output limited to +-1 V (at most ~10.7 kN): an unreachable 15 kN demand for 2 s, then 4 kN.
    Time from the drop until the force stays within 2 % of 4 kN."""
    from ewbd.profiles import Profile
    config, _ = load_config(overrides=[f"controller.anti_windup={anti_windup}", "controller.output_max_v=1.0",
                                       "controller.output_min_v=-1.0"])
    prof = Profile("windup", (0.0, 0.0, 2.0, 2.0, 6.0), (15000.0, 15000.0, 15000.0, 4000.0, 4000.0))
    r = simulate(config, prof)
    after = r.t_s >= 2.0
    outside = np.flatnonzero(np.abs(r.force_n[after] - 4000.0) > 80.0)
    return r.t_s[after][outside[-1]] - 2.0 if outside.size else 0.0


def test_anti_windup_recovers_fast_and_none_does_not():
    none = _windup_recovery_s("none")
    clamp = _windup_recovery_s("clamping")
    back = _windup_recovery_s("back_calculation")
    assert clamp < 2.5 and back < 2.5, (clamp, back)
    # the same bound fails without anti-windup: the integral wound up during saturation
    assert none > 2.5 and none > 1.5 * max(clamp, back), (none, clamp, back)


def test_bumpless_retune_continues_the_output_and_then_follows_the_new_controller():
    """retune_bumpless rewrites the state as the new controller would have left it: the next
    output moves from the last one only by what the input's next step gives under the new
    gains (P and D gain times the ramp's 0.3 N step), where a plain retune jumps by volts."""
    config, _ = load_config()
    dt = config.dt_s
    old = PID(config.controller, dt)
    r = 3000.0
    y = [2950.0 + 0.3 * k for k in range(200)]  # a slow ramp: a steady D-filter output
    for yk in y:
        old.update(r, yk)
    new_params = config.controller.model_copy(update={"kp": 8.6e-4, "ki": 2.4e-3, "kd": 7.1e-5,
                                                       "tf": 3.9e-3, "setpoint_weight": 0.65})
    u_last = old.voltage_cmd_v
    old.retune_bumpless(new_params, r)
    u_next = old.update(r, y[-1] + 0.3)  # the ramp goes on
    # the jump is only what the ramp's next step gives under the new gains (kp + D gain, 0.3 N)
    ref = PID(new_params, dt)
    bound = (new_params.kp + ref.bd0) * 0.3 + 1e-12
    assert abs(u_next - u_last) <= bound, (u_next - u_last, bound)
    # a plain retune (memories kept, P term stepped by the new kp and b) jumps by volts
    plain = PID(config.controller, dt)
    for yk in y:
        plain.update(r, yk)
    plain.retune(new_params)
    assert abs(plain.update(r, y[-1] + 0.3) - u_last) > 100 * bound
