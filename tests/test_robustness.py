"""The sampled-loop analysis (ewbd/tools/robustness.py) against python-control on independently built loops.

The reference loop here is built from python-control alone: ``sample_system(ss(A, B, C, D), zoh)``
for the plant and ``sample_system`` of Ki/s and Kd s/(Tf s + 1) (Tustin, as configured) plus Kp
for the controller, in state space. Tolerances: the plant's ZOH matrices 1e-12 of their scale, its
frequency response from the same matrices 1e-9 relative;
gain margin 1e-3 relative (our crossings are interpolated on a log grid of ~1500 points,
python-control's ``stability_margins`` refines its own); phase margin 0.05 deg; crossover
frequencies 1e-3 relative; closed-loop poles 1e-7 absolute in z after matching (the screw
mode sits 1.6e-7 inside the unit circle, so matching has to be tighter than that gap only
for the stability verdict, which is asserted separately).
"""
import json
import math
import subprocess
import sys

import control
import numpy as np
import pytest
from scipy.optimize import brentq, linear_sum_assignment

from ewbd.config import load_config
from ewbd.controller import PID
from ewbd.tools.robustness import SampledPlant, margins_from_response, stability_boundaries, scenario_config
from sim_backend.model import continuous_model

# python-control says when it falls back from its polynomial method to a frequency grid: expected here
pytestmark = pytest.mark.filterwarnings("ignore:stability_margins:UserWarning")

# the reference gains, and a fast 2-DOF set of the kind `ewbd tune` finds (the feedback part is what matters)
CONTROLLERS = {
    "reference": [],
    "fast": ["controller.kp=8.3e-4", "controller.ki=1.7e-3", "controller.kd=7.4e-5", "controller.tf=0.00104"],
}


def _python_control_loop(config):
    dt = config.dt_s
    m = continuous_model(config.plant)
    plant = control.sample_system(control.ss(m.A, m.B, m.C, m.D), dt, method="zoh")
    cp = config.controller
    c = (control.tf([cp.kp], [1], dt)
         + control.sample_system(control.tf([cp.ki], [1, 0]), dt, method="tustin")
         + control.sample_system(control.tf([cp.kd, 0], [cp.tf, 1]), dt, method="tustin"))
    return control.series(control.ss(c), plant), plant


def _config(geometry, mu, controller, rate_hz=1000.0):
    config, _ = load_config(overrides=CONTROLLERS[controller] + [f"loop.rate_hz={rate_hz}"])
    return scenario_config(config, geometry, mu)


@pytest.mark.parametrize("geometry", ["optimized", "normal"])
def test_plant_frequency_response_equals_python_control(geometry):
    config = _config(geometry, 0.40, "reference")
    ours = SampledPlant(config.plant, config.dt_s)
    _, plant = _python_control_loop(config)
    # the discretization: the same ZOH matrices to 1e-12 of their scale (python-control's comes from
    # scipy.linalg.expm, ours from sim_backend.expm; tests/test_expm.py holds both to a 50-digit reference)
    assert np.max(np.abs(ours.ad - plant.A)) <= 1e-12 * np.max(np.abs(plant.A))
    assert np.max(np.abs(ours.bd - plant.B)) <= 1e-12 * np.max(np.abs(plant.B))
    # the frequency response, evaluated from the same matrices: 1e-9 (near the aliased screw mode the
    # response's condition is ~1e8, so the matrices' last bits alone move it by ~1e-6 there)
    ours.ad, ours.bd = np.asarray(plant.A), np.asarray(plant.B)
    ref = np.squeeze(plant(ours.z))
    assert np.max(np.abs(ours.evaluate(ours.z) - ref) / np.abs(ref)) < 1e-9


@pytest.mark.parametrize("controller", list(CONTROLLERS))
@pytest.mark.parametrize("geometry", ["optimized", "normal"])
@pytest.mark.parametrize("mu", [0.35, 0.45])
@pytest.mark.parametrize("rate_hz", [1000.0, 500.0])
def test_margins_equal_python_control_stability_margins(controller, geometry, mu, rate_hz):
    config = _config(geometry, mu, controller, rate_hz)
    ours = SampledPlant(config.plant, config.dt_s).margins(PID(config.controller, config.dt_s).coefficients())
    loop, _ = _python_control_loop(config)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(loop)
    assert ours.gain_margin_db == pytest.approx(20 * math.log10(gm), rel=1e-3)
    assert ours.phase_margin_deg == pytest.approx(pm, abs=0.05)
    assert ours.gain_crossover_radps == pytest.approx(wgc, rel=1e-3)
    assert ours.phase_crossover_radps == pytest.approx(wpc, rel=1e-3)
    assert ours.delay_margin_s == pytest.approx(math.radians(pm) / wgc, rel=2e-3)


def test_margins_of_a_known_loop():
    # L(s) = K / (s (s + 1)^2) has its phase crossover at w = 1 with |L| = K/2: GM = 2/K exactly
    k = 0.5
    w = np.logspace(-3, 2, 4000)
    s = 1j * w
    mg = margins_from_response(w, k / (s * (s + 1) ** 2))
    assert 10 ** (mg.gain_margin_db / 20) == pytest.approx(2 / k, rel=1e-4)
    assert mg.phase_crossover_radps == pytest.approx(1.0, rel=1e-4)
    # gain crossover: w (w^2 + 1) = k, phase there -90 - 2 atan(w)
    wc = brentq(lambda x: x * (x * x + 1) - k, 1e-3, 1.0, xtol=1e-14)
    assert mg.gain_crossover_radps == pytest.approx(wc, rel=1e-4)
    assert mg.phase_margin_deg == pytest.approx(90 - 2 * math.degrees(math.atan(wc)), abs=1e-3)


@pytest.mark.parametrize("controller", list(CONTROLLERS))
@pytest.mark.parametrize("geometry", ["optimized", "normal"])
def test_closed_loop_poles_equal_python_control_feedback(controller, geometry):
    config = _config(geometry, 0.45, controller)
    ours = SampledPlant(config.plant, config.dt_s).closed_loop_poles(PID(config.controller, config.dt_s).coefficients())
    loop, _ = _python_control_loop(config)
    ref = control.feedback(loop, 1).poles()
    assert len(ours) == len(ref) == 7
    cost = np.abs(ours[:, None] - ref[None, :])
    i, j = linear_sum_assignment(cost)
    assert np.max(cost[i, j]) < 1e-7
    assert np.max(np.abs(ours)) < 1.0 and np.max(np.abs(ref)) < 1.0


@pytest.mark.filterwarnings("ignore:Badly conditioned filter coefficients")  # python-control sampling kd = 0
def test_stability_boundary_brackets_the_python_control_verdict():
    # this PI loop (no derivative) is stable at mu 0.30 and loses stability as the friction, and with it
    # the plant's gain, rises (at about mu 0.345, below self-locking)
    config, _ = load_config(overrides=["controller.kp=3e-4", "controller.ki=2e-3", "controller.kd=0.0",
                                       "controller.tf=0.01", "plant.mu=0.30"])
    b = stability_boundaries(config.plant, config.controller, config.dt_s)
    [[lo, hi]] = b["unstable_intervals"]
    assert 0.30 < lo < 0.40 and hi == pytest.approx(math.tan(math.radians(24.5)))
    assert b["mu_unstable_above"] == lo and b["mu_unstable_below"] is None and not b["unstable_at_configured_mu"]

    def radius(mu):
        loop, _ = _python_control_loop(scenario_config(config, config.plant.geometry, mu))
        return np.max(np.abs(control.feedback(loop, 1).poles()))
    assert radius(lo - 2e-3) < 1.0 < radius(lo + 2e-3)


def test_reference_controller_stays_stable_up_to_self_locking():
    config, _ = load_config()
    b = stability_boundaries(config.plant, config.controller, config.dt_s)
    assert b["unstable_intervals"] == [] and b["mu_unstable_above"] is None
    assert b["mu_self_locking"] == pytest.approx(math.tan(math.radians(24.5)))


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "ewbd", "robustness", *args], capture_output=True, text=True,
                          timeout=120)


def test_robustness_cli_json():
    r = _cli("--mu", "0.35", "0.45", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert [(row["geometry"], row["mu"]) for row in rep["rows"]] == [
        ("optimized", 0.35), ("optimized", 0.45), ("normal", 0.35), ("normal", 0.45)]
    ref = {(row["geometry"], row["mu"]): row for row in rep["rows"]}[("optimized", 0.45)]
    # the figure for the reference gains at mu 0.45: about 23 % overshoot
    assert 20 < ref["step"]["overshoot_pct"] < 26
    assert len(ref["poles"]["poles_z"]) == 7 and ref["poles"]["spectral_radius"] < 1
    # the screw mode's pair is left alone by the loop; the moved poles are well damped
    assert ref["poles"]["untouched_plant_modes"] == 2
    assert ref["poles"]["min_damping_ratio"] < 1e-5 < 0.3 < ref["poles"]["min_damping_ratio_loop"]
    assert ref["margins"]["phase_margin_deg"] > 0
    for lim in rep["limits"]:
        assert lim["mu_self_locking"] == pytest.approx(math.tan(math.radians(24.5)))
        assert lim["unstable_intervals"] == [] and lim["mu_unstable_above"] is None


@pytest.mark.parametrize("args, needle", [(["--mu"], "friction set is empty"), (["--mu", "0.46"], "self-locks")])
def test_robustness_bad_input_is_one_line_exit_2(args, needle):
    r = _cli(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0]


def test_robustness_plot(tmp_path):
    out = tmp_path / "rob.png"
    r = _cli("--mu", "0.35", "--geometry", "optimized", "--plot", str(out))
    assert r.returncode == 0, r.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------ the plant's extensions (issue 23)
HOT = ["plant.pad_thermal_enabled=true", "rig.disc_speed_radps=50", "plant.mu_temp_coeff_per_k=0.01",
       "plant.screw_efficiency_by_direction=true"]


def test_scenarios_take_the_extensions_keys():
    config, _ = load_config()
    extra = {"plant.pad_thermal_enabled": True, "rig.disc_speed_radps": 50, "plant.wet_table": [[0.0, 1.0], [1.0, 0.9]],
             "plant.mu_low_speed_radps": None, "plant.screw_mode_switch_ticks": 5}
    c = scenario_config(config, "normal", 0.4, extra)
    assert c.plant.pad_thermal_enabled and c.rig.disc_speed_radps == 50.0 and c.plant.wet_table == [[0.0, 1.0], [1.0, 0.9]]
    assert c.plant.screw_mode_switch_ticks == 5 and c.plant.mu == 0.4 and c.plant.geometry == "normal"
    assert c.plant.extensions_on == ["pad_thermal_enabled", "wet_table"]


def test_robustness_with_the_extensions_says_what_is_simulated_and_what_is_linear():
    """A heating pad (k_T 0.01/K at 50 rad/s) and the screw by direction: the step metrics are the
    simulation's (which heats the pad: at mu 0.42 the plant self-locks during the step, the row says so);
    margins and poles are those of the linear model, the same as without the extensions (it leaves them
    out, and the report says so), plus the back-driven linearization, checked against python-control."""
    from ewbd.engine import simulate
    from ewbd.metrics import metrics_of_result
    from ewbd.tools.robustness import format_robustness, robustness, tuning_step
    hot, _ = load_config(overrides=HOT)
    cold, _ = load_config()
    rep = robustness(hot, [0.35, 0.42], ["optimized"])
    ref = robustness(cold, [0.35, 0.42], ["optimized"])
    assert rep["plant_extensions"] == {"on": ["screw_efficiency_by_direction", "pad_thermal_enabled"],
                                       "rig": {"disc_speed_radps": 50.0}}
    assert "not in it" in rep["analyses"]["linear"] and "modelled" in rep["analyses"]["step"]
    assert "plant_extensions" not in ref and "simulated_plant" not in ref["rows"][0]
    t = math.tan(math.radians(24.5))
    for row, cold_row in zip(rep["rows"], ref["rows"]):
        assert row["margins"] == cold_row["margins"] and row["poles"] == cold_row["poles"]
        assert row["linear_model"] == {"mu": row["mu"], "eta": 0.63, "screw": "driving"}
        res = simulate(scenario_config(hot, "optimized", row["mu"]), tuning_step(hot.tuning))
        [s] = [m for m in metrics_of_result(res) if m.direction == "apply"]
        assert row["step"]["overshoot_pct"] == s.overshoot_pct != cold_row["step"]["overshoot_pct"]
        sp = row["simulated_plant"]
        assert sp["mu_min"] == pytest.approx(row["mu"], abs=1e-4) and sp["mu_max"] > row["mu"] + 0.01
        assert sp["pad_temp_max_c"] > 30.0 and sp["screw_mode_switches"] > 0
        assert sp["fault"] == row["step"]["fault"] == res.fault
    assert [r["step"]["fault"] for r in rep["rows"]] == [None, "plant_self_locked"]
    assert rep["rows"][1]["simulated_plant"]["mu_max"] == pytest.approx(t, abs=2e-3)
    # the back-driven linearization: python-control on the model with eta = 1/eta_b
    eta_b = hot.plant.back_driven_efficiency
    assert rep["rows"][0]["back_driven"]["linear_model"]["eta_b"] == eta_b
    c = scenario_config(hot, "optimized", 0.35)
    m = continuous_model(c.plant, eta=1.0 / eta_b)
    plant = control.sample_system(control.ss(m.A, m.B, m.C, m.D), c.dt_s, method="zoh")
    cp = c.controller
    ctl = (control.tf([cp.kp], [1], c.dt_s)
           + control.sample_system(control.tf([cp.ki], [1, 0]), c.dt_s, method="tustin")
           + control.sample_system(control.tf([cp.kd, 0], [cp.tf, 1]), c.dt_s, method="tustin"))
    gm, pm, _, _, wgc, _ = control.stability_margins(control.series(control.ss(ctl), plant))
    back = rep["rows"][0]["back_driven"]["margins"]
    assert back["gain_margin_db"] == pytest.approx(20 * math.log10(gm), rel=1e-3)
    assert back["phase_margin_deg"] == pytest.approx(pm, abs=0.05) and back["phase_margin_deg"] != pytest.approx(
        rep["rows"][0]["margins"]["phase_margin_deg"], abs=1.0)
    assert rep["limits"][0]["back_driven"]["unstable_intervals"] == []
    text = format_robustness(rep)
    assert "plant extensions on: screw_efficiency_by_direction, pad_thermal_enabled" in text
    assert "the plant extensions are not in it" in text and "the plant during the step (the simulation)" in text
    assert "FAULT plant_self_locked" in text and "frozen back-driven" in text
