"""`ewbd motor-curve`: the model's steady-state characteristic against python-control, the
shipped IG-420024X datasheet's error table, and bad input."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ewbd.config import load_config
from ewbd.tools.motor_curve import (RAD_S_PER_RPM, curve, default_datasheet_path, load_datasheet, operating_point,
                              stall_torque_motor_nm)
from tests.test_identify import ewbd


def test_operating_points_match_python_control_dc_gains():
    """Speed and current at a load torque: the closed form against the DC gains of the motor's
    two-input state-space model [i, w] (inputs V and the load torque) in python-control."""
    import control
    p = load_config(None)[0].plant
    R, L, Ke, Kt, J, D = (p.motor_resistance_ohm, p.motor_inductance_h, p.motor_back_emf_v_s_per_rad,
                          p.motor_torque_constant_nm_per_a, p.motor_inertia_kg_m2, p.motor_friction_nm_s_per_rad)
    sys_c = control.ss([[-R / L, -Ke / L], [Kt / J, -D / J]], [[1 / L, 0], [0, -1 / J]], np.eye(2), np.zeros((2, 2)))
    g = control.dcgain(sys_c)  # rows: i, w; columns: V, T
    V = 12.0
    T = np.array([0.0, 0.01, 0.0408, 0.2, stall_torque_motor_nm(p, V)])
    op = operating_point(p, V, T)
    np.testing.assert_allclose(op["current_a"], g[0, 0] * V + g[0, 1] * T, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(op["speed_motor_radps"], g[1, 0] * V + g[1, 1] * T, rtol=1e-9, atol=1e-9)
    assert op["speed_motor_radps"][-1] == pytest.approx(0.0, abs=1e-9)  # stall: no speed
    assert op["current_a"][-1] == pytest.approx(V / R)                   # ... all the voltage across R


def test_the_shipped_datasheet_error_table():
    config = load_config(None)[0]
    ds = load_datasheet(default_datasheet_path())
    c = curve(config.plant, ds.voltage_v, ds)
    rated = next(r for r in c["datasheet"]["points"] if r["label"] == "rated")["quantities"]
    op = operating_point(config.plant, 12.0, 0.98 / 24)
    assert rated["speed_rpm"]["model"] == pytest.approx(float(op["speed_rpm"]))
    assert rated["speed_rpm"]["error_pct"] == pytest.approx(100 * (float(op["speed_rpm"]) / 248.0 - 1))
    assert rated["input_power_w"]["error_pct"] == pytest.approx(100 * (12 * float(op["current_a"]) / 41.3 - 1))
    # the derived datasheet figures: output power T w, efficiency P_out / P_in
    assert rated["output_power_w"]["datasheet"] == pytest.approx(0.98 * 248 * RAD_S_PER_RPM)
    assert rated["efficiency_pct"]["datasheet"] == pytest.approx(100 * 0.98 * 248 * RAD_S_PER_RPM / 41.3)
    # the model's no-load speed is the reference's "about 733 rad/s"
    assert c["no_load"]["speed_motor_radps"] == pytest.approx(733, rel=0.01) and c["no_load"]["source"] == "model"
    for r in c["datasheet"]["points"]:
        for q, e in r["quantities"].items():
            if e["datasheet"]:
                assert abs(e["error_pct"]) < 10, (r["label"], q, e)


def test_cli_plot_and_json(tmp_path):
    png = tmp_path / "curve.png"
    rc, out, err = ewbd("motor-curve", "--datasheet", str(default_datasheet_path()), "--plot", str(png), "--json")
    assert rc == 0, err
    c = json.loads(out)
    assert c["voltage_v"] == 12.0 and {r["label"] for r in c["datasheet"]["points"]} == {"rated", "no-load"}
    assert png.stat().st_size > 20_000
    rc, out, _ = ewbd("motor-curve", "--voltage", "6")
    assert rc == 0 and "at 6 V" in out and "stall (model)" in out


@pytest.mark.parametrize("text, extra, words", [
    ("name: x\nvoltage_v: 12\ngear_ratio: 24\npoints: [{label: a, torque_nm: 1, speed: 3}]\n", [], "speed"),
    ("name: x\nvoltage_v: 12\ngear_ratio: 10\npoints: [{label: a, torque_nm: 1}]\n", [], "gear_ratio"),
    ("name: x\nvoltage_v: 12\ngear_ratio: 24\npoints: []\n", [], "points"),
    ("name: x\nvoltage_v: 12\ngear_ratio: 24\npoints: [{label: a, torque_nm: 1}]\n", ["--voltage", "-1"], "--voltage"),
    ("[unclosed\n", [], "YAML"),
])
def test_bad_datasheets(tmp_path, text, extra, words):
    f = tmp_path / "ds.yaml"
    f.write_text(text)
    png = tmp_path / "x.png"
    rc, out, err = ewbd("motor-curve", "--datasheet", str(f), "--plot", str(png), *extra)
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1 and not out, err
    assert not png.exists()
