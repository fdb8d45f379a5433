"""Identification experiments and `ewbd identify` (issue 15).

Runs go through the daemon's own loop (`ewbd run --fast`: the control cycle, the safety
layer, the MCAP log) on the model plant with known, non-default parameters, current and
load-cell noise on and the encoder quantized; `ewbd identify` must give them back within
the issue's tolerances. The fitting model's simulation is checked against python-control.
"""
from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from ewbd.cli import main

REF = {"plant.motor_resistance_ohm": 0.4781, "plant.motor_inductance_h": 0.0230,
       "plant.motor_back_emf_v_s_per_rad": 0.0158, "plant.motor_inertia_kg_m2": 7.094e-5,
       "plant.motor_friction_nm_s_per_rad": 1.9175e-5}
#: the issue's example: R_m +15 %, J_m -20 %, K_t = K_e +8 %; and L_m +10 %
TRUE = {"plant.motor_resistance_ohm": REF["plant.motor_resistance_ohm"] * 1.15,
        "plant.motor_inductance_h": REF["plant.motor_inductance_h"] * 1.10,
        "plant.motor_back_emf_v_s_per_rad": REF["plant.motor_back_emf_v_s_per_rad"] * 1.08,
        "plant.motor_torque_constant_nm_per_a": REF["plant.motor_back_emf_v_s_per_rad"] * 1.08,
        "plant.motor_inertia_kg_m2": REF["plant.motor_inertia_kg_m2"] * 0.80,
        "plant.motor_friction_nm_s_per_rad": REF["plant.motor_friction_nm_s_per_rad"]}
NOISE = ["sensors.current_noise_std_a=0.05", "sensors.load_cell_noise_std_n=20.0"]
CHANGED = [f"{k}={v!r}" for k, v in TRUE.items()] + NOISE + ["plant.air_gap_enabled=true"]
#: the issue's tolerances (relative)
TOL = {"plant.motor_resistance_ohm": 0.05, "plant.motor_inductance_h": 0.05,
       "plant.motor_back_emf_v_s_per_rad": 0.05, "plant.motor_torque_constant_nm_per_a": 0.08,
       "plant.motor_inertia_kg_m2": 0.08, "plant.motor_friction_nm_s_per_rad": 0.08}
#: an estimate's error must also lie within this many of its own standard errors (they are honest)
MAX_ERROR_SE = 4.0


def ewbd(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def record(path: Path, profile: str, sets: list[str] = CHANGED, *extra: str) -> None:
    rc, _, err = ewbd("run", "--fast", "--profile", profile, "--log", str(path),
                      *sum((["--set", s] for s in sets), []), *extra)
    assert rc == 0, err


def identify_json(path: Path, *extra: str) -> dict:
    rc, out, err = ewbd("identify", str(path), "--json", *extra)
    assert rc == 0, err
    return json.loads(out)


@pytest.fixture(scope="module")
def prbs_log(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("ident") / "prbs.mcap"
    record(p, "ident-prbs")
    return p


@pytest.mark.parametrize("profile", ["ident-prbs", "ident-steps", "ident-ramp"])
def test_changed_motor_is_identified_back(profile, prbs_log, tmp_path):
    path = prbs_log if profile == "ident-prbs" else tmp_path / "run.mcap"
    if profile != "ident-prbs":
        record(path, profile)
    res = identify_json(path)
    assert set(res) >= {"estimates", "not_identifiable", "assumptions", "vaf_pct"}
    assert any("K_t = K_e" in a for a in res["assumptions"])
    for key, tol in TOL.items():
        if key == "plant.motor_friction_nm_s_per_rad" and key in res["not_identifiable"]:
            assert key not in res["estimates"]
            continue
        e = res["estimates"][key]
        err = e["value"] / TRUE[key] - 1
        print(f"{profile:<12} {key:<40} error {100 * err:+.3f} %  stderr {100 * e['stderr'] / e['value']:.3f} %")
        assert abs(err) <= tol, (key, e, TRUE[key])
        assert abs(e["value"] - TRUE[key]) <= MAX_ERROR_SE * e["stderr"] + 1e-12 * TRUE[key], (key, e)
    assert res["vaf_pct"] > 85.0, res["vaf_pct_by_channel"]


def test_a_parameter_the_experiment_does_not_excite_is_named_not_printed(tmp_path):
    """A fast PRBS (5 ms clock, 2 V) hardly moves the motor: the viscous friction (a 3.7 s time
    constant against the speed) is not pinned down. It is listed, and no number is given for it."""
    p = tmp_path / "fast.mcap"
    record(p, "ident-prbs:clock_s=0.005,amplitude_v=2")
    res = identify_json(p)
    key = "plant.motor_friction_nm_s_per_rad"
    assert key in res["not_identifiable"] and key not in res["estimates"]
    rc, out, _ = ewbd("identify", str(p))
    assert rc == 0 and "not identifiable" in next(ln for ln in out.splitlines() if key in ln)


def test_write_and_plot(prbs_log, tmp_path):
    from ewbd.config import load_config
    snip, png = tmp_path / "motor.yaml", tmp_path / "fit.png"
    rc, out, err = ewbd("identify", str(prbs_log), "--write", str(snip), "--plot", str(png))
    assert rc == 0, err
    assert png.stat().st_size > 10_000
    config, _ = load_config(snip)  # merged over the defaults: a valid config
    res = identify_json(prbs_log)
    for key, e in res["estimates"].items():
        assert getattr(config.plant, key.split(".", 1)[1]) == pytest.approx(e["value"], rel=1e-5)
    # refuses to overwrite without --force, before reading anything
    rc, _, err = ewbd("identify", str(prbs_log), "--write", str(snip))
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "exists" in err


def test_fitting_simulation_matches_python_control():
    """identify.simulate (ZOH with a fractional input delay) against python-control: a whole-period
    delay as a shifted input through sample_system(zoh); a fractional one on a 10x finer grid."""
    import control

    from ewbd.tools import identify
    p = {"R": 0.55, "L": 0.025, "Ke": 0.017, "k": 300.0, "d": 0.3}
    A, B = identify._cont(p)
    sys_c = control.ss(A, B, np.eye(3), np.zeros((3, 1)))
    dt = 1e-3
    rng = np.random.default_rng(3)
    u = np.repeat(rng.choice([-6.0, 6.0], 100), 20)
    for m in (0, 2):
        ref = control.forced_response(control.sample_system(sys_c, dt, "zoh"), U=np.r_[np.zeros(m), u][:len(u)]).y.T
        got = identify.simulate({**p, "tau": m * dt}, u, dt, 0.0)
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    fine = control.sample_system(sys_c, dt / 10, "zoh")
    uf = np.r_[np.zeros(3), np.repeat(u, 10)][: 10 * len(u)]  # delay 0.3 dt = 3 fine steps
    ref = control.forced_response(fine, U=uf).y.T[::10]
    got = identify.simulate({**p, "tau": 0.3 * dt}, u, dt, 0.0)
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())


# ------------------------------------------------------------------ the experiments in the loop
def test_experiment_runs_open_loop_through_the_daemon(prbs_log):
    from ewbd.experiments import parse_experiment
    from ewbd.mcaplog.reader import read_log
    log = read_log(prbs_log)
    ctl = log["/ewb/control"]
    armed = np.flatnonzero(ctl["loop_state"] == 1)
    exp = parse_experiment("ident-prbs")
    t = np.arange(len(armed)) * 1e-3
    want = np.array([exp.voltage_at(x) for x in t])
    np.testing.assert_array_equal(ctl["voltage_cmd_v"][armed], want)
    assert np.all(ctl["p_term_v"] == 0) and np.all(ctl["i_term_v"] == 0) and np.all(ctl["d_term_v"] == 0)
    assert np.all(ctl["setpoint_n"] == 0)
    assert log.metadata["config"]["profile"] == "ident-prbs"
    assert abs(want.mean()) < 0.1 and want[-1] == 0.0  # zero-mean, ends on 0 V
    assert not ctl["output_enabled"][-1] and ctl["voltage_cmd_v"][-1] == 0.0
    theta = log["/ewb/telemetry"]["encoder_angle_rad"]
    assert -20 < theta.min() and theta.max() < 40  # stayed off the disc (contact at ~61 rad)


def test_experiment_past_the_travel_ends_in_the_safe_state(tmp_path):
    from ewbd.mcaplog.reader import read_log
    p = tmp_path / "travel.mcap"
    rc, out, err = ewbd("run", "--fast", "--profile", "ident-steps", "--log", str(p), "--json",
                        *sum((["--set", s] for s in CHANGED + ["safety.max_travel_rad=3.0"]), []))
    assert rc == 1, err
    summary = json.loads(out)
    assert summary["loop"]["final_state"] == "fault" and summary["faults"]["limit"] == 1
    assert "travel" in summary["loop"]["fault_cause"]
    ctl = read_log(p)["/ewb/control"]
    assert ctl["loop_state"][-1] == 2 and not ctl["output_enabled"][-1] and ctl["voltage_cmd_v"][-1] == 0.0


@pytest.mark.parametrize("sets, words", [
    ([], "plant.air_gap_enabled"),                                             # the pad rests on the disc
    (["plant.air_gap_enabled=true", "controller.output_max_v=4.0"], "output limits"),
    (["plant.air_gap_enabled=true"], "would reach the disc"),                  # ident-ramp at 2 V: ~60 rad
])
def test_experiment_the_rig_cannot_run_safely_is_refused(tmp_path, sets, words):
    p = tmp_path / "x.mcap"
    profile = "ident-ramp:amplitude_v=2" if "disc" in words else "ident-prbs"
    rc, out, err = ewbd("run", "--fast", "--profile", profile, "--log", str(p),
                        *sum((["--set", s] for s in sets), []))
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, err
    assert not p.exists()


@pytest.mark.parametrize("spec, words", [
    ("ident-prbs:amplitude_v=20", "amplitude_v"), ("ident-prbs:bogus=1", "unknown setting"),
    ("ident-steps:duration_s=0.6", "doublet"), ("ident-wobble", "unknown experiment"),
    ("ident-ramp:ramp_s=x", "KEY=VALUE"),
])
def test_bad_experiment_specs(tmp_path, spec, words):
    rc, _, err = ewbd("run", "--fast", "--profile", spec, "--log", str(tmp_path / "x.mcap"))
    assert rc == 2 and words in err and len(err.strip().splitlines()) == 1, err


# ------------------------------------------------------------------ bad logs
def _json_log(path: Path, topics: dict[str, dict[str, np.ndarray]], profile: str = "ident-prbs") -> None:
    """A log as an older (JSON) ewbd would have written it, with only the given channels."""
    import yaml
    from mcap.writer import CompressionType, Writer
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        w.add_metadata("config", {"yaml": yaml.safe_dump({"loop": {"rate_hz": 1000.0}}), "profile": profile,
                                  "backend": "sim"})
        for topic, cols in topics.items():
            sid = w.register_schema(topic, "jsonschema", json.dumps(
                {"type": "object", "properties": {k: {} for k in cols}}).encode())
            cid = w.register_channel(topic, "json", sid)
            n = len(next(iter(cols.values())))
            for i in range(n):
                w.add_message(cid, i * 1_000_000, json.dumps({k: v[i].item() for k, v in cols.items()}).encode(),
                              i * 1_000_000)
        w.finish()


def _channels(n: int, u: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    return {"/ewb/control": {"voltage_cmd_v": u, "loop_state": np.ones(n, np.int64), "p_term_v": np.zeros(n),
                             "i_term_v": np.zeros(n), "d_term_v": np.zeros(n), "setpoint_n": np.zeros(n)},
            "/ewb/telemetry": {"current_a": np.sin(np.arange(n) / 50.0), "encoder_angle_rad": np.cos(np.arange(n) / 80.0),
                               "force_n": np.zeros(n)},
            "/ewb/loop": {"tick": np.arange(n, dtype=np.int64)}}


def test_bad_logs_are_one_line_exit_2(tmp_path, prbs_log):
    n = 3000
    cases = {}
    ch = _channels(n, np.where(np.arange(n) % 40 < 20, 6.0, -6.0))
    del ch["/ewb/telemetry"]["current_a"]
    cases["missing"] = (ch, "ident-prbs", "/ewb/telemetry.current_a")
    cases["constant"] = (_channels(n, np.full(n, 2.0)), "ident-prbs", "no excitation")
    cases["short"] = (_channels(150, np.where(np.arange(150) % 40 < 20, 6.0, -6.0)), "ident-prbs", "too short")
    for name, (topics, profile, words) in cases.items():
        p = tmp_path / f"{name}.mcap"
        _json_log(p, topics, profile)
        snip = tmp_path / f"{name}.yaml"
        rc, out, err = ewbd("identify", str(p), "--write", str(snip))
        assert rc == 2 and words in err and len(err.strip().splitlines()) == 1 and not out, (name, err)
        assert not snip.exists()
    # recorded in closed loop: a force step under the PID
    p = tmp_path / "closed.mcap"
    record(p, "step:2000", ["plant.air_gap_enabled=false"])
    rc, _, err = ewbd("identify", str(p))
    assert rc == 2 and "closed loop" in err and len(err.strip().splitlines()) == 1, err
    # an experiment cut before it excited anything (--duration 0.1 s)
    p = tmp_path / "cut.mcap"
    record(p, "ident-prbs", CHANGED, "--duration", "0.1")
    rc, _, err = ewbd("identify", str(p))
    assert rc == 2 and "too short" in err, err
    # a file that is not there; a --plot path it cannot write
    rc, _, err = ewbd("identify", str(tmp_path / "absent.mcap"))
    assert rc == 2 and "not found" in err
    rc, _, err = ewbd("identify", str(prbs_log), "--plot", str(tmp_path / "x.nope"))
    assert rc == 2 and "extension" in err


# ------------------------------------------------------------------ the rig engineer's loop
def test_record_identify_tune_meets_the_targets(tmp_path):
    """Record on a changed motor -> ewbd identify --write -> ewbd tune on the written config ->
    the step response of the tuned controller on the true changed model meets the targets."""
    ident, motor, gains = tmp_path / "ident.mcap", tmp_path / "motor.yaml", tmp_path / "gains.yaml"
    record(ident, "ident-prbs")
    rc, _, err = ewbd("identify", str(ident), "--write", str(motor))
    assert rc == 0, err
    rc, out, err = ewbd("tune", "--config", str(motor), "--mu", "0.35", "--structure", "pid", "--write", str(gains),
                        "--json", "--set", "tuning.generations=6", "--set", "tuning.population=12",
                        "--set", "tuning.local_evaluations=30", "--set", "tuning.workers=1")
    assert rc == 0, err
    # the true model (the pad on the disc, no noise) with the tuned gains
    true_model = [f"{k}={v!r}" for k, v in TRUE.items()]
    rc, out, err = ewbd("simulate", "--config", str(gains), "--profile", "step:10217", "--json",
                        *sum((["--set", s] for s in true_model), []))
    assert rc == 0, err
    step = json.loads(out)["steps"][0]
    from ewbd.config import load_config
    tun = load_config(None)[0].tuning
    print("tuned on the identified model, run on the true one:", step)
    assert step["overshoot_pct"] <= tun.max_overshoot_pct
    assert step["rise_time_s"] <= tun.max_rise_time_s
    assert step["settling_time_s"] <= tun.max_settling_time_s
    assert abs(step["steady_state_error_n"]) <= tun.max_steady_state_error_pct / 100 * 10217


# ------------------------------------------------------------------ --model full (the pad on the disc)
FULL_PROFILE = "ident-steps:on_disc=1,amplitude_v=1,step_s=0.5,duration_s=6.5"
FULL_TRUE = {"plant.caliper_stiffness_n_per_m": 40.0e6, "plant.screw_efficiency": 0.70}


TAN_ALPHA = float(np.tan(np.radians(24.5)))


def test_full_model_identifies_the_stiffness_in_contact(tmp_path):
    """A new calliper (K_cal -11 %) and a worn screw (eta 0.70): unipolar voltage steps with the pad
    on the disc; the force follows the angle statically, the load spring is seen by the motor. The
    friction and the screw efficiency act on it through (tan alpha - mu)/eta alone: confounded, that
    combination given (within 3 %: K_t = K_e costs 1.3 % on the reference motor), no number for either."""
    p = tmp_path / "full.mcap"
    record(p, FULL_PROFILE, NOISE + [f"{k}={v!r}" for k, v in FULL_TRUE.items()])
    res = identify_json(p, "--model", "full")
    key = "plant.caliper_stiffness_n_per_m"
    e = res["estimates"][key]
    print(f"full {key:<36} error {100 * (e['value'] / FULL_TRUE[key] - 1):+.3f} %  stderr {100 * e['stderr'] / e['value']:.3f} %")
    assert e["value"] == pytest.approx(FULL_TRUE[key], rel=0.03)
    assert "plant.screw_efficiency" not in res["estimates"] and "plant.mu" not in res["estimates"]
    [c] = res["confounded"]
    want = (TAN_ALPHA - 0.35) / FULL_TRUE["plant.screw_efficiency"]
    print(f"full {c['combination']:<36} error {100 * (c['value'] / want - 1):+.3f} %  stderr {100 * c['stderr'] / c['value']:.3f} %")
    assert c["keys"] == ["plant.mu", "plant.screw_efficiency"] and c["combination"] == "(tan(alpha) - mu) / eta"
    assert c["value"] == pytest.approx(want, rel=0.03) and c["exponent_of_eta"] == pytest.approx(-1.0, abs=1e-6)
    rc, out, _ = ewbd("identify", str(p), "--model", "full")
    assert rc == 0 and "plant.mu and plant.screw_efficiency: confounded" in out
    # the reference motor (K_t 0.0156 != K_e 0.0158): K_e within 5 %, J_m within 8 % under K_t = K_e
    assert res["estimates"]["plant.motor_back_emf_v_s_per_rad"]["value"] == pytest.approx(0.0158, rel=0.05)
    assert res["estimates"]["plant.motor_inertia_kg_m2"]["value"] == pytest.approx(7.094e-5, rel=0.08)
    assert {"plant.screw_stiffness_n_per_m", "plant.screw_damping_n_s_per_m"} <= set(res["not_identifiable"])
    assert res["vaf_pct_by_channel"]["force"] > 99.0
    # the motor model needs the wedge off the disc: refused on this log; full needs contact
    rc, _, err = ewbd("identify", str(p))
    assert rc == 2 and "on the disc" in err and len(err.strip().splitlines()) == 1, err


def test_full_model_on_a_free_run_is_refused(prbs_log):
    rc, _, err = ewbd("identify", str(prbs_log), "--model", "full")
    assert rc == 2 and "no contact" in err and len(err.strip().splitlines()) == 1, err


def test_on_disc_steps_are_bounded_by_the_force_limit(tmp_path):
    rc, _, err = ewbd("run", "--fast", "--profile", "ident-steps:on_disc=1,amplitude_v=2", "--log",
                      str(tmp_path / "x.mcap"))
    assert rc == 2 and "safety.max_force_n" in err and not (tmp_path / "x.mcap").exists(), err


# ------------------------------------------------------------------ mu and eta (issue 23)
#: a hot pad the config does not know about (mu 0.38, configured 0.35) on the worn screw
HOT_TRUE = NOISE + ["plant.caliper_stiffness_n_per_m=40000000.0", "plant.screw_efficiency=0.7", "plant.mu=0.38"]
HOT_PROFILE = "ident-steps:on_disc=1,amplitude_v=0.6,step_s=0.5,duration_s=6.5"  # 10,000 N at the top level


def _rig(tmp_path, *lines: str) -> Path:
    """The rig's config for `ewbd identify --config` (its geometry and screw; mu as shipped, 0.35)."""
    cfg = tmp_path / "rig.yaml"
    cfg.write_text("plant:\n" + "".join(f"  {ln}\n" for ln in lines))
    return cfg


def test_the_screw_by_direction_separates_mu_and_eta(tmp_path):
    """With the screw's efficiency by direction, each release back-drives it: the motor sees the load
    spring through (tan alpha - mu)/eta_f while applying and (tan alpha - mu) eta_b while releasing,
    eta_b a known function of eta_f (the rig's lead and mean diameter). The fit then gives both: eta
    within 1 % (J_m cancels in the ratio), mu within 0.005 (it inherits J_m's K_t = K_e assumption,
    1.3 % of tan alpha - mu), though the rig's config says mu 0.35. Without the screw by direction in the
    rig's config the same log is fitted with one spring, and mu and eta are confounded."""
    p = tmp_path / "bd.mcap"
    record(p, HOT_PROFILE, HOT_TRUE + ["plant.screw_efficiency_by_direction=true"])
    res = identify_json(p, "--model", "full", "--config", str(_rig(tmp_path, "screw_efficiency_by_direction: true")))
    mu, eta = res["estimates"]["plant.mu"], res["estimates"]["plant.screw_efficiency"]
    print(f"by direction: mu {mu['value']:.4f} +- {mu['stderr']:.2g} (true 0.38), eta {eta['value']:.4f} +- "
          f"{eta['stderr']:.2g} (true 0.70), VAF {res['vaf_pct']:.2f} %")
    assert res["confounded"] == [] and eta["value"] == pytest.approx(0.70, rel=0.01)
    assert mu["value"] == pytest.approx(0.38, abs=0.005) and 0 < mu["stderr"] < 0.01 and 0 < eta["stderr"] < 0.01
    assert res["estimates"]["plant.caliper_stiffness_n_per_m"]["value"] == pytest.approx(40e6, rel=0.03)
    assert res["vaf_pct"] > 95.0
    one_spring = identify_json(p, "--model", "full")
    assert [c["keys"] for c in one_spring["confounded"]] == [["plant.mu", "plant.screw_efficiency"]]


def test_a_record_that_never_back_drives_the_screw_leaves_mu_and_eta_confounded(tmp_path):
    """The screw by direction, but a mode threshold (1000 rad/s) no release reaches: the screw drives
    throughout, the back-driven spring is not in the data, and the fit's information says so."""
    p = tmp_path / "never.mcap"
    record(p, HOT_PROFILE, HOT_TRUE + ["plant.screw_efficiency_by_direction=true",
                                       "plant.screw_mode_switch_speed_radps=1000"])
    rig = _rig(tmp_path, "screw_efficiency_by_direction: true", "screw_mode_switch_speed_radps: 1000.0")
    res = identify_json(p, "--model", "full", "--config", str(rig))
    [c] = res["confounded"]
    assert "plant.mu" not in res["estimates"] and "plant.screw_efficiency" not in res["estimates"]
    assert c["value"] == pytest.approx((TAN_ALPHA - 0.38) / 0.70, rel=0.03)
    assert c["exponent_of_eta"] == pytest.approx(-1.0, abs=1e-3) and "back-driven spring" in c["why"]
    # the value the configured mu would imply for eta is far from the truth: why no number is given for it
    assert c["if_mu_as_configured"]["plant.screw_efficiency"] > 0.9


def _fit_parameters(kth_b: bool):
    names = ["R", "L", "Ke", "k", "d", "kth"] + (["kth_b"] if kth_b else []) + ["g", "tau", "i_off", "f_off"]
    p = {"R": 0.48, "L": 0.023, "Ke": 0.0158, "k": 220.0, "d": 0.27, "kth": 12.0, "g": 350.0, "tau": 0.0,
         "i_off": 0.0, "f_off": 0.0}
    return names, p


def test_screw_friction_reads_the_information_of_the_fit():
    """``screw_friction`` against the delta method by hand, on a diagonal covariance of the fit's
    log-parameters: one spring, var(log q) = var(kth) + var(g) + var(Ke) + var(k) for
    q = (tan alpha - mu)/eta = kth J/(g a3 a4), J = Ke/k; two springs, var(log eta) =
    (var(kth) + var(kth_b)) / (1 + s)^2 with s = dlog eta_b/dlog eta (log kth_b/kth = log eta + log eta_b)."""
    from ewbd.config import load_config
    from ewbd.tools.identify import geometry_of, screw_friction
    from sim_backend.friction import back_driven_efficiency
    plant = load_config(None, ["plant.screw_efficiency_by_direction=true"])[0].plant
    geo = geometry_of(plant)
    names, p = _fit_parameters(False)
    var = np.array([1e-6, 2e-6, 3e-6, 4e-6, 5e-6, 6e-6, 7e-6, 1e-8, 1e-6, 1.0])
    res = screw_friction(p, names, np.diag(var), geo)
    [c] = res.confounded
    q = p["kth"] * p["Ke"] / p["k"] / (p["g"] * geo["a3a4"])
    assert c["value"] == pytest.approx(q, rel=1e-12) and c["exponent_of_eta"] == pytest.approx(-1.0, abs=1e-9)
    assert c["stderr"] / c["value"] == pytest.approx(np.sqrt(6e-6 + 7e-6 + 3e-6 + 4e-6), rel=1e-6)
    assert res.estimates == {} and res.not_identifiable == []
    # two springs, consistent with eta 0.7 and mu 0.38
    names, p = _fit_parameters(True)
    eta, mu = 0.7, 0.38
    eb = back_driven_efficiency(eta, plant.lead_m, plant.screw_mean_diameter_m)
    p["kth"] = (TAN_ALPHA - mu) / eta * p["g"] * geo["a3a4"] * p["k"] / p["Ke"]
    p["kth_b"] = p["kth"] * eta * eb
    var = np.array([1e-6, 2e-6, 3e-6, 4e-6, 5e-6, 6e-6, 8e-6, 7e-6, 1e-8, 1e-6, 1.0])
    res = screw_friction(p, names, np.diag(var), geo)
    assert res.estimates["plant.mu"]["value"] == pytest.approx(mu, abs=1e-9)
    assert res.estimates["plant.screw_efficiency"]["value"] == pytest.approx(eta, rel=1e-9)
    h = 1e-6
    s = (np.log(back_driven_efficiency(eta * np.exp(h), plant.lead_m, plant.screw_mean_diameter_m))
         - np.log(back_driven_efficiency(eta * np.exp(-h), plant.lead_m, plant.screw_mean_diameter_m))) / (2 * h)
    want = eta * np.sqrt(6e-6 + 8e-6) / (1 + s)
    assert res.estimates["plant.screw_efficiency"]["stderr"] == pytest.approx(want, rel=1e-5)
    # the back-driven spring undetermined (a huge variance): confounded again
    var[6] = 1e6
    res = screw_friction(p, names, np.diag(var), geo)
    assert res.estimates == {} and res.confounded[0]["exponent_of_eta"] == pytest.approx(-1.0, abs=1e-6)
