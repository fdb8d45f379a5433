"""Configuration bad input (issue 9): NaN/inf everywhere, negative gains, the rate range, duplicate YAML keys."""
from __future__ import annotations

import pytest

from ewbd.config import load_config, parse_yaml
from ewbd.controller import ControllerParams
from ewbd.engine import MAX_RUN_S, MAX_SIMULATE_TICKS, checked_ticks, simulate
from ewbd.errors import ConfigError
from ewbd.profiles import step


def _refused(overrides=(), path=None) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path, list(overrides))
    msg = str(info.value)
    assert "\n" not in msg
    return msg


@pytest.mark.parametrize("override, key", [
    ("controller.kp=.nan", "controller.kp"),
    ("controller.kp=1e999", "controller.kp"),      # YAML reads it as inf
    ("controller.ki=-.inf", "controller.ki"),
    ("controller.tf=.nan", "controller.tf"),
    ("controller.output_max_v=.inf", "controller.output_max_v"),
    ("plant.mu=.nan", "plant.mu"),                  # the plant's own schema (sim_backend) too
    ("plant.wedge_mass_kg=.inf", "plant.wedge_mass_kg"),
    ("sensors.load_cell_gain=.nan", "sensors.load_cell_gain"),
    ("safety.max_force_n=.inf", "safety.max_force_n"),
    ("safety.min_travel_rad=-.inf", "safety.min_travel_rad"),
    ("can.telemetry_timeout_s=.nan", "can.telemetry_timeout_s"),
    ("loop.status_interval_s=.inf", "loop.status_interval_s"),
    ("service.max_setpoint_n=.inf", "service.max_setpoint_n"),
    ("design.braking_force_n=.nan", "design.braking_force_n"),
    ("plant.mu_table=[[0, 0.3], [1, .nan]]", "plant.mu_table.1.1"),
])
def test_every_non_finite_float_is_refused_naming_the_key(override, key):
    msg = _refused([override])
    assert f"config key '{key}': must be a finite number" in msg


def test_every_float_field_refuses_nan():
    """Generically: each float key of the defaults set to NaN is refused, naming that key."""
    _, data = load_config()
    keys = []

    def walk(node, prefix):
        for k, v in node.items():
            if isinstance(v, dict) and k != "settable":
                walk(v, f"{prefix}{k}.")
            elif isinstance(v, float):
                keys.append(f"{prefix}{k}")
    walk(data, "")
    assert len(keys) > 40
    for key in keys:
        assert f"'{key}'" in _refused([f"{key}=.nan"]), key


@pytest.mark.parametrize("gain", ["kp", "ki", "kd"])
def test_negative_gains_are_refused(gain):
    msg = _refused([f"controller.{gain}=-1e-4"])
    assert f"'controller.{gain}'" in msg and "greater than or equal to 0" in msg


def test_controller_params_refuse_nan_when_built_directly():
    config, _ = load_config()
    good = config.controller.model_dump()
    with pytest.raises(ValueError):
        ControllerParams(**{**good, "kp": float("nan")})
    with pytest.raises(ValueError):
        ControllerParams(**{**good, "kd": -1.0})
    assert ControllerParams(**{**good, "kp": 0.0}).kp == 0.0  # zero is a valid gain (P off)


def test_nan_gain_in_a_yaml_file_is_refused(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("controller:\n  kp: .nan\n")
    assert "'controller.kp': must be a finite number" in _refused(path=f)


@pytest.mark.parametrize("rate", ["1", "50", "99.9", "20001"])
def test_rate_outside_the_range_is_refused_with_the_range(rate):
    msg = _refused([f"loop.rate_hz={rate}"])
    assert "loop.rate_hz" in msg
    if float(rate) <= 20000:
        assert "100..20000 Hz" in msg and "can.command_timeout_s" in msg


def test_rate_range_follows_the_command_watchdog():
    lo, hi = load_config()[0].rate_range_hz
    assert (lo, hi) == (100.0, 20000.0)
    config, _ = load_config(overrides=["can.command_timeout_s=0.25", "loop.rate_hz=10"])
    assert config.rate_range_hz[0] == 8.0 and config.loop.rate_hz == 10.0
    for rate in ("100", "200", "1000", "20000"):
        assert load_config(overrides=[f"loop.rate_hz={rate}"])[0].loop.rate_hz == float(rate)


def test_duplicate_keys_are_refused_naming_key_and_lines(tmp_path):
    f = tmp_path / "dup.yaml"
    f.write_text("plant:\n  mu: 0.3\ncontroller:\n  kp: 1e-4\n  ki: 1e-4\n  kp: 2e-4\n")
    msg = _refused(path=f)
    assert msg == f"{f}: duplicate key 'controller.kp' at lines 4 and 6 (give each key once)"
    f.write_text("plant:\n  mu: 0.3\nplant:\n  mu: 0.4\n")
    assert "duplicate key 'plant' at lines 1 and 3" in _refused(path=f)


def test_parse_yaml_keeps_anchors_merges_and_flow_mappings():
    assert parse_yaml("a: &x {b: 1}\nc: *x\nd:\n  <<: *x\n  b: 2\n", "s") == {"a": {"b": 1}, "c": {"b": 1},
                                                                             "d": {"b": 2}}
    assert parse_yaml("", "s") is None
    assert parse_yaml("- {a: 1}\n- {a: 2}\n", "s") == [{"a": 1}, {"a": 2}]
    with pytest.raises(ConfigError, match=r"duplicate key '0.a' at lines 1 and 1"):
        parse_yaml("- {a: 1, a: 2}\n", "s")


def test_run_length_bounds():
    assert checked_ticks(1.0, 1000.0, "--duration 1") == 1001
    for bad in (float("inf"), float("nan"), -1.0):
        with pytest.raises(ConfigError, match="--duration x: the run length must be a finite number"):
            checked_ticks(bad, 1000.0, "--duration x")
    with pytest.raises(ConfigError, match=f"maximum run of {MAX_RUN_S:g} s"):
        checked_ticks(1e12, 1000.0, "--duration 1e12")
    assert checked_ticks(MAX_RUN_S, 1000.0, "x") == int(MAX_RUN_S * 1000) + 1  # a real-time run streams to disk
    with pytest.raises(ConfigError, match=f"at most {MAX_SIMULATE_TICKS}"):
        checked_ticks(MAX_RUN_S, 1000.0, "x", in_memory=True)


def test_simulate_refuses_a_profile_too_long_for_memory():
    config, _ = load_config()
    with pytest.raises(ConfigError, match=r"profile step:5000@1e\+09"):
        simulate(config, step(5000.0, 1e9))


@pytest.mark.parametrize("where", ["set", "file"])
def test_the_retired_arm_after_ticks_is_refused_naming_the_new_keys(tmp_path, where):
    """loop.arm_after_ticks became the arming gate (issue 19): a config that still sets it gets one
    line naming the keys that replaced it (exit 2, as every ConfigError)."""
    if where == "set":
        msg = _refused(["loop.arm_after_ticks=100"])
    else:
        cfg = tmp_path / "old.yaml"
        cfg.write_text("loop:\n  arm_after_ticks: 100\n")
        msg = _refused(path=cfg)
    assert msg.startswith("config key 'loop.arm_after_ticks': no longer a setting"), msg
    for key in ("loop.arm_gate.window_s", "loop.arm_gate.max_overrun_share", "loop.arm_gate.max_gap_periods"):
        assert key in msg, msg
    assert ConfigError.exit_code == 2


@pytest.mark.parametrize("override, fragment", [
    ("loop.arm_gate.window_s=-1", "loop.arm_gate.window_s"),
    ("loop.arm_gate.max_overrun_share=1.5", "loop.arm_gate.max_overrun_share"),
    ("loop.arm_gate.max_gap_periods=0", "loop.arm_gate.max_gap_periods"),
    ("service.arm_wait_s=2.0", "arm_wait_s 2 s must be below request_timeout_s 2 s"),
])
def test_the_arming_gate_and_the_arm_wait_are_bounded(override, fragment):
    assert fragment in _refused([override])
