"""The engine (profiles, durations, the reference programme) and the metric functions."""
import math

import numpy as np
import pytest

from ewbd.config import load_config
from ewbd.engine import simulate
from ewbd.errors import ProfileError
from ewbd.metrics import find_steps, metrics_of_result, step_metrics
from ewbd.profiles import REFERENCE_FULL_FORCE_N, parse_profile, programme, step


def test_step_profile_spec_and_length():
    p = parse_profile("step:5000@0.3")
    assert p.duration_s == pytest.approx(2.3)
    assert p.value(0.2999) == 0.0 and p.value(0.3) == 5000.0 and p.value(10) == 5000.0
    assert parse_profile("step:5000").value(0.1) == 5000.0  # default T_S 0.1 s


def test_programme_profile():
    p = programme()
    assert p.duration_s == pytest.approx(30.5)
    levels = [p.value(0.5 + 5 * i + 1.0) for i in range(6)]
    assert levels == pytest.approx([f * REFERENCE_FULL_FORCE_N for f in (0.1, 0.2, 0.4, 0.6, 0.8, 1.0)])
    assert all(p.value(0.5 + 5 * i + 4.0) == 0.0 for i in range(6))
    assert p.value(0.25) == 0.0


def test_yaml_table_profile(tmp_path):
    f = tmp_path / "ramp.yaml"
    f.write_text("points:\n  - [0, 0]\n  - [1, 1000]\n  - [1, 500]\n  - [2, 500]\n")
    p = parse_profile(str(f))
    assert p.value(0.5) == pytest.approx(500.0) and p.value(1.0) == 500.0 and p.duration_s == 2.0


@pytest.mark.parametrize("spec", ["step:", "step:abc", "step:100@-1", "step:100@x", "ramp:5", "nosuch.yaml"])
def test_malformed_profiles(spec):
    with pytest.raises(ProfileError):
        parse_profile(spec)


@pytest.mark.parametrize("text", ["points: 5\n", "points:\n  - [1, 0]\n  - [0, 1]\n", "points:\n  - [0]\n",
                                  "other: 1\n", "points: [unclosed\n"])
def test_malformed_tables(tmp_path, text):
    f = tmp_path / "p.yaml"
    f.write_text(text)
    with pytest.raises(ProfileError):
        parse_profile(str(f))


def test_duration_wins_over_profile_length():
    c, _ = load_config()
    assert len(simulate(c, step(1000.0)).t_s) == 2101
    r = simulate(c, step(1000.0), duration_s=0.5)
    assert r.t_s[-1] == pytest.approx(0.5) and len(r.t_s) == 501


def test_first_order_response_metrics_are_exact():
    # y = 1 - exp(-t/tau) after a unit step: rise 10-90 % = tau ln 9, settling 2 % = tau ln 50
    tau, dt = 0.05, 1e-4
    t = np.arange(0, 1.0, dt)
    r = np.where(t >= 0.1, 1000.0, 0.0)
    y = np.where(t >= 0.1, 1000.0 * (1 - np.exp(-(t - 0.1 + dt) / tau)), 0.0)
    [m] = step_metrics(t, r, y, np.zeros_like(t), np.zeros_like(t), np.zeros_like(t))
    assert m.direction == "apply"
    assert m.rise_time_s == pytest.approx(tau * math.log(9), abs=2 * dt)
    assert m.settling_time_s == pytest.approx(tau * math.log(50), abs=2 * dt)
    assert m.overshoot_pct == 0.0
    assert m.steady_state_error_n == pytest.approx(0.0, abs=1e-3)


def test_find_steps_ignores_noise_and_ramps_of_small_increments():
    r = np.concatenate([np.zeros(10), np.linspace(0, 100, 50), np.full(10, 1000.0)])
    assert find_steps(r) == [60]


def test_reference_programme_metrics_scale_with_demand():
    c, _ = load_config()
    steps = metrics_of_result(simulate(c, programme()))
    apply = [s for s in steps if s.direction == "apply"]
    release = [s for s in steps if s.direction == "release"]
    assert len(apply) == 6 and len(release) == 6
    for s in apply:
        assert 3.0 < s.overshoot_pct < 7.0           # the design goal: about 5 %
        assert 0.12 < s.rise_time_s < 0.25           # about 0.2 s
        assert s.settling_time_s is not None
    # linear plant, limit only reached at full demand: responses scale with the demand
    speeds = np.array([s.peak_motor_speed_radps / s.to_n for s in apply])
    assert np.ptp(speeds) / speeds.mean() < 1e-3
    assert [s.voltage_limit_reached for s in apply] == [False] * 5 + [True]
    assert apply[-1].peak_voltage_v == pytest.approx(12.0)
