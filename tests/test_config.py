"""Configuration: the reference defaults, overrides, and every kind of bad input."""
import math

import pytest

from ewbd.config import load_config
from ewbd.errors import ConfigError, SelfLockingError


def test_defaults_are_the_reference_build():
    c, _ = load_config()
    p = c.plant
    assert p.geometry == "optimized" and p.mu == 0.35 and p.alpha_deg == 24.5
    assert p.motor_inertia_kg_m2 == 7.094e-5  # misprint 2 corrected
    assert p.beta_rad == pytest.approx(math.radians(24.5))
    assert (c.controller.kp, c.controller.ki, c.controller.kd, c.controller.tf) == (2.89e-4, 6.06e-4, 2.97e-5, 0.0325)
    assert c.loop.rate_hz == 1000.0
    assert c.sensors.encoder_counts_per_rev == 4096
    assert c.controller.anti_windup == "none"
    assert not p.air_gap_enabled and p.mu_table is None


def test_fixed_key_names_exist():
    for key in ("plant.mu=0.4", "plant.geometry=normal", "controller.kp=1e-4", "controller.ki=1e-4",
                "controller.kd=1e-5", "controller.tf=0.01", "loop.rate_hz=500"):
        load_config(overrides=[key])


def test_normal_geometry_sets_beta_zero():
    c, _ = load_config(overrides=["plant.geometry=normal"])
    assert c.plant.beta_rad == 0.0


def test_config_file_merges_over_defaults(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("plant:\n  mu: 0.4\ncontroller:\n  kp: 1e-4\n")
    c, data = load_config(f)
    assert c.plant.mu == 0.4 and c.controller.kp == 1e-4 and c.plant.alpha_deg == 24.5
    assert data["plant"]["mu"] == 0.4


@pytest.mark.parametrize("override, fragment", [
    ("plant.nosuch=1", "'plant.nosuch': unknown key"),
    ("nosuch.x=1", "unknown key 'nosuch'"),
    ("plant.mu=abc", "'plant.mu'"),
    ("plant.mu=true", "'plant.mu'"),
    ("loop.rate_hz=0", "'loop.rate_hz'"),
    ("loop.rate_hz=-5", "'loop.rate_hz'"),
    ("plant.wedge_mass_kg=0", "'plant.wedge_mass_kg'"),
    ("plant.screw_stiffness_n_per_m=-1", "'plant.screw_stiffness_n_per_m'"),
    ("plant.motor_resistance_ohm=0", "'plant.motor_resistance_ohm'"),
    ("plant.geometry=diagonal", "'plant.geometry'"),
    ("sensors.encoder_counts_per_rev=4096.5", "'sensors.encoder_counts_per_rev'"),
    ("controller.anti_windup=magic", "'controller.anti_windup'"),
    ("plant.mu", "expected KEY=VALUE"),
])
def test_bad_values_name_the_key(override, fragment):
    with pytest.raises(ConfigError) as info:
        load_config(overrides=[override])
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("override", ["plant.mu=0.46", "plant.alpha_deg=19",
                                      "plant.mu_table=[[0, 0.35], [1, 0.5]]"])
def test_self_locking_is_refused_and_says_so(override):
    with pytest.raises(SelfLockingError) as info:
        load_config(overrides=[override])
    assert "self-locks" in str(info.value)
    assert info.value.exit_code == 2


def test_near_self_locking_warns():
    c, _ = load_config(overrides=["plant.mu=0.45"])
    w = c.plant.warnings()
    assert w and "brake factor" in w[0] and "172.7" in w[0]
    c, _ = load_config()
    assert c.plant.warnings() == []


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("plant: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    notmap = tmp_path / "list.yaml"
    notmap.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(notmap)
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("plant:\n  alpha_deg: '24.5'\n")
    with pytest.raises(ConfigError, match="plant.alpha_deg"):
        load_config(wrong)


def test_config_is_frozen():
    c, _ = load_config()
    with pytest.raises(Exception):
        c.plant.mu = 0.4
