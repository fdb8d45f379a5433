"""`ewbd design`: the published sizing step, both geometries, JSON, and the self-locking refusal."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from ewbd.cli import main


def _design_json(capsys, *args):
    assert main(["design", "--json", *args]) == 0
    return json.loads(capsys.readouterr().out)


def test_default_sizing_reproduces_the_published_step(capsys):
    d = _design_json(capsys)
    t = math.tan(math.radians(24.5))
    c_opt = 2 * 0.35 / (t - 0.35) / math.cos(math.radians(24.5))
    c_norm = 2 * 0.35 / (t - 0.35)
    assert d["brake_factor"] == pytest.approx(c_opt, rel=1e-12)
    assert d["brake_factor_optimized"] == pytest.approx(c_opt, rel=1e-12)
    assert d["brake_factor_normal"] == pytest.approx(c_norm, rel=1e-12)
    assert d["brake_factor_optimized"] / d["brake_factor_normal"] == pytest.approx(1 / math.cos(math.radians(24.5)))
    assert d["clamp_force_n"] == pytest.approx(7152 / 0.7, rel=1e-12)   # 10,217 N
    assert round(d["clamp_force_n"]) == 10217
    assert d["motor_force_n"] == pytest.approx(7152 / c_opt, rel=1e-12)
    assert d["screw_torque_nm"] == pytest.approx(d["motor_force_n"] * 1 * 0.003 / (2 * math.pi * 0.65), rel=1e-12)
    assert d["target_rpm"] == pytest.approx(60 * 0.001 / (0.003 * 0.2 * t), rel=1e-12)
    assert d["target_motor_rpm"] == pytest.approx(24 * d["target_rpm"], rel=1e-12)
    A = np.array(d["A"])
    assert A.shape == (5, 5) and np.array(d["B"]).shape == (5, 1)
    assert np.array(d["C"]).shape == (1, 5) and np.array(d["D"]).shape == (1, 1)
    eig = np.array(d["eigenvalues"])
    assert eig.shape == (5, 2) and np.all(eig[:, 0] < 0)
    assert np.sort(eig[:, 1]) == pytest.approx(np.sort(np.linalg.eigvals(A).imag), rel=1e-9)


def test_normal_geometry_and_options(capsys):
    d = _design_json(capsys, "--geometry", "normal", "--mu", "0.4", "--alpha", "30", "--braking-force", "5000")
    t = math.tan(math.radians(30))
    assert d["brake_factor"] == pytest.approx(2 * 0.4 / (t - 0.4), rel=1e-12)
    assert d["clamp_force_n"] == pytest.approx(5000 / 0.8)


def test_text_output_names_the_quantities(capsys):
    assert main(["design"]) == 0
    out = capsys.readouterr().out
    for word in ("brake factor", "clamping force", "screw torque", "eigenvalues", "DC gain"):
        assert word in out


def test_self_locking_design_exits_2_with_one_line():
    p = subprocess.run([sys.executable, "-m", "ewbd", "design", "--mu", "0.5"], capture_output=True, text=True)
    assert p.returncode == 2
    assert p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "self-locks" in lines[0] and "Traceback" not in p.stderr


def test_near_self_locking_warns_on_stderr(capsys):
    assert main(["design", "--mu", "0.45"]) == 0
    assert "brake factor" in capsys.readouterr().err


def test_simulate_command_prints_metrics(capsys):
    assert main(["simulate", "--profile", "step:1021.7", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    [s] = d["steps"]
    assert s["direction"] == "apply" and 3 < s["overshoot_pct"] < 7


def test_protocol_bus_load_command(capsys):
    assert main(["protocol", "--bus-load", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    text = json.dumps(report)
    assert "DRV_Telemetry" in text and "PC_DriverCmd" in text
    assert main(["protocol", "--bus-load"]) == 0
    out = capsys.readouterr().out
    assert "24.35%" in out  # the figure in the README: one command + one telemetry per ms + status
    assert main(["protocol", "--bus-load", "--rate", "200"]) == 0
    assert "5.95%" in capsys.readouterr().out
    assert main(["protocol", "--rate", "0"]) == 2


def test_the_screw_efficiencies_by_direction_from_the_geometry(capsys):
    """eta_b of a Tr12x3-like screw (lead 3 mm, mean diameter 10 mm) at eta_f 0.63, by hand:
    tan(lambda) = 0.003 / (pi 0.010) = 0.095493, lambda = 5.4548 deg; tan(lambda + phi) = 0.095493 / 0.63
    = 0.151576, lambda + phi = 8.6191 deg, phi = 3.1643 deg; eta_b = tan(2.2905 deg) / 0.095493 = 0.41887."""
    d = _design_json(capsys)
    assert d["screw_lead_angle_deg"] == pytest.approx(5.4548, abs=1e-4)
    assert d["screw_efficiency_driving"] == 0.63
    assert d["screw_efficiency_back_driven"] == pytest.approx(0.41887, abs=1e-5)
    assert d["screw_efficiency_by_direction"] is False
    d = _design_json(capsys, "--set", "plant.screw_efficiency=0.45")  # a self-locking screw: shown, not modelled
    assert d["screw_efficiency_back_driven"] < 0
    assert main(["design", "--set", "plant.screw_efficiency=0.45"]) == 0
    assert "the screw self-locks" in capsys.readouterr().out
