"""`ewbd tune`: the result satisfies the constraints it claims, checked independently.

The independent check is the daemon itself: `ewbd run --fast` in a subprocess with the printed
``--set`` values (its loop, MCAP log, and the report's step metrics from the log), and the
margins of the printed gains recomputed by python-control on a loop built here from scratch
(``sample_system`` of the continuous plant, zoh; the controller from its continuous terms).
Tolerances: the run's metrics equal the tuner's table to 1e-6 relative (same engine, same
cycle: anything else is a bug); margins to 1e-3 relative / 0.05 deg (grid interpolation).

The suite runs a small tuning (one mu, few generations: seconds). The full robust tuning
(mu 0.35, 0.40, 0.45, ~15 s on two loaded cores) is not rerun here: its checked-in result
(docs/tuning/robust-mu-0.35-0.45.json, from the command in the README) is verified by running
its gains through `ewbd run --fast` at each mu; EWBD_TUNE_FULL=1 reruns the tuning itself.
"""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import control
import numpy as np
import pytest
import yaml

from ewbd.config import load_config
from ewbd.controller import ControllerParams

# python-control says when it falls back from its polynomial method to a frequency grid: expected here
pytestmark = pytest.mark.filterwarnings("ignore:stability_margins:UserWarning")

ROOT = Path(__file__).resolve().parents[1]
ROBUST_RESULT = ROOT / "docs" / "tuning" / "robust-mu-0.35-0.45.json"
QUICK = ["--set", "tuning.generations=15", "--set", "tuning.population=20", "--set", "tuning.local_evaluations=40"]
FULL_STEP_N = 10217.0


def _ewbd(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "ewbd", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def _run_fast(tmp_path, sets, mu, geometry="optimized"):
    """`ewbd run --fast` with the printed --set values: the step metrics of its MCAP log."""
    log = tmp_path / f"verify-{geometry}-{mu}.mcap"
    args = ["run", "--fast", "--json", "--log", str(log), "--set", f"plant.mu={mu}", "--set",
            f"plant.geometry={geometry}"]
    for s in sets:
        args += ["--set", s]
    r = _ewbd(*args)
    assert r.returncode == 0, r.stderr
    [step] = [s for s in json.loads(r.stdout)["steps"] if s["direction"] == "apply"]
    return step


def _python_control_margins(gains, mu, geometry="optimized"):
    config, _ = load_config(overrides=[f"plant.mu={mu}", f"plant.geometry={geometry}"]
                            + [f"controller.{k}={v}" for k, v in gains.items()])
    from tests.test_robustness import _python_control_loop  # the loop built by python-control alone
    loop, _plant = _python_control_loop(config)
    gm, pm, _, _, wgc, _ = control.stability_margins(loop)
    poles = control.feedback(loop, 1).poles()
    return 20 * math.log10(gm), pm, float(np.max(np.abs(poles)))


def _check_claims(result, tmp_path):
    """Every constraint the result claims, by independent runs; and the table equals those runs."""
    t = result["targets"]
    assert set(result["gains"]) <= set(ControllerParams.model_fields)
    assert result["set"] == [f"controller.{k}={v if isinstance(v, str) else repr(float(v))}"
                             for k, v in result["gains"].items()]
    for row in (r for r in result["table"] if r["controller"] == "tuned"):
        s = _run_fast(tmp_path, result["set"], row["mu"], row["geometry"])
        assert s["overshoot_pct"] <= t["max_overshoot_pct"]
        assert s["rise_time_s"] <= t["max_rise_time_s"]
        if t["max_settling_time_s"] is not None:
            assert s["settling_time_s"] is not None and s["settling_time_s"] <= t["max_settling_time_s"]
        assert abs(s["steady_state_error_n"]) <= t["max_steady_state_error_pct"] / 100 * FULL_STEP_N
        assert s["peak_voltage_v"] <= t["max_voltage_v"]
        for key in ("overshoot_pct", "rise_time_s", "settling_time_s", "peak_voltage_v", "peak_current_a"):
            assert s[key] == pytest.approx(row[key], rel=1e-6, abs=1e-9), key
        gm_db, pm, radius = _python_control_margins(result["gains"], row["mu"], row["geometry"])
        assert radius < 1.0
        assert gm_db >= t["min_gain_margin_db"] and pm >= t["min_phase_margin_deg"]
        assert row["gain_margin_db"] == pytest.approx(gm_db, rel=1e-3)
        assert row["phase_margin_deg"] == pytest.approx(pm, abs=0.05)


@pytest.fixture(scope="module")
def quick_tuning():
    """The reference design's own goals at mu 0.35 with the reference structure (PID on the error)."""
    r = _ewbd("tune", "--mu", "0.35", "--structure", "pid", "--json", *QUICK)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""  # no progress bar when not on a terminal (and with --json)
    return json.loads(r.stdout)


def test_quick_tuning_meets_its_constraints_by_independent_runs(quick_tuning, tmp_path):
    assert quick_tuning["feasible"]["tuned"]
    _check_claims(quick_tuning, tmp_path)


def test_quick_tuning_is_at_least_as_good_as_the_reference(quick_tuning):
    rows = {r["controller"]: r for r in quick_tuning["table"]}
    tuned, ref = rows["tuned"], rows["configured"]
    assert ref["overshoot_pct"] > 5.0  # the reference misses its own 5 % by a little (5.28 %)
    assert not quick_tuning["feasible"]["configured"] and quick_tuning["feasible"]["tuned"]
    # at least as good on every design goal and on the objective, on the same simulation
    assert tuned["overshoot_pct"] < ref["overshoot_pct"]
    assert tuned["rise_time_s"] <= ref["rise_time_s"]
    assert tuned["settling_time_s"] <= ref["settling_time_s"]
    assert tuned["peak_voltage_v"] <= 12.0
    assert quick_tuning["objective_value"]["tuned"] <= quick_tuning["objective_value"]["configured"]


def test_json_gains_are_controller_keys_usable_with_set(quick_tuning):
    config, _ = load_config(overrides=[f"controller.{k}={v}" for k, v in quick_tuning["gains"].items()])
    for k, v in quick_tuning["gains"].items():
        assert getattr(config.controller, k) == v


def test_checked_in_robust_tuning_meets_the_issue_targets(tmp_path):
    result = json.loads(ROBUST_RESULT.read_text())
    assert sorted({r["mu"] for r in result["table"]}) == [0.35, 0.40, 0.45]
    assert result["rate_hz"] == 1000.0 and result["step_force_n"] == FULL_STEP_N
    t = result["targets"]
    assert t["max_overshoot_pct"] <= 5.0 and t["max_rise_time_s"] <= 0.2 and t["max_settling_time_s"] <= 0.8
    assert t["max_voltage_v"] <= 12.0
    _check_claims(result, tmp_path)
    assert result["elapsed_s"] <= 180.0
    # the yaml written next to it is the same controller
    snippet = yaml.safe_load(ROBUST_RESULT.with_suffix(".yaml").read_text())
    assert snippet == {"controller": result["gains"]}


@pytest.mark.skipif(os.environ.get("EWBD_TUNE_FULL") != "1" and os.environ.get("CI") != "true",
                    reason="the full robust tuning (~20 s, run in CI): CI=true or EWBD_TUNE_FULL=1")
def test_full_robust_tuning_reproduces_the_checked_in_result(tmp_path):
    r = _ewbd("tune", "--json", timeout=600)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    assert result["gains"] == json.loads(ROBUST_RESULT.read_text())["gains"]  # seeded: deterministic
    assert result["elapsed_s"] <= 180.0
    _check_claims(result, tmp_path)


def test_write_saves_a_loadable_snippet_and_refuses_to_overwrite(tmp_path):
    out, png = tmp_path / "tuned.yaml", tmp_path / "tuned.png"
    r = _ewbd("tune", "--mu", "0.35", "--structure", "pid", "--write", str(out), "--plot", str(png), *QUICK)
    assert r.returncode == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config, _ = load_config(out)
    snippet = yaml.safe_load(out.read_text())
    assert set(snippet) == {"controller"}
    for k, v in snippet["controller"].items():
        assert getattr(config.controller, k) == v
    before = out.read_text()
    r = _ewbd("tune", "--mu", "0.35", "--write", str(out), *QUICK)
    assert r.returncode == 2 and "exists" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert out.read_text() == before


@pytest.mark.parametrize("args, needle", [
    (["--mu"], "friction set is empty"),
    (["--mu", "0.35", "0.46"], "self-locks"),
    (["--set", "tuning.mu=[]"], "tuning.mu"),
    (["--mu", "0.35", "--set", "tuning.max_rise_time_s=0.02", *QUICK], "cannot be met"),
    (["--set", "plant.pad_thermal_enabled=true"], "plant.pad_thermal_enabled is on"),
    (["--set", "plant.screw_efficiency_by_direction=true", "--robust-monte-carlo", "10"],
     "tunes on the linear model"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle):
    r = _ewbd("tune", *args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert r.stdout == ""
    if needle == "cannot be met":
        assert "best found (kp=" in lines[0] and "rise" in lines[0]


def test_progress_bar_does_not_change_the_search(capsys):
    """With the bar on (a terminal), the result is the one without it (the bar's update() returns
    True when it redraws; that must never reach differential evolution as 'stop')."""
    from ewbd.tools.tune import scenarios_of, tune
    config, _ = load_config(overrides=["tuning.generations=6", "tuning.population=12", "tuning.local_evaluations=0",
                                       "tuning.structure=pid"])
    scenarios = scenarios_of(config, [0.35], None)
    quiet = tune(config, scenarios, progress=False)
    shown = tune(config, scenarios, progress=True)
    assert "ewbd tune" in capsys.readouterr().err
    assert shown["gains"] == quiet["gains"] and shown["evaluations"] == quiet["evaluations"]


def test_feasibility_rule_ranks_feasible_first_then_by_violation():
    from ewbd.tools.tune import METRICS, PENALTY, scalar, violations
    config, _ = load_config()
    tun = config.tuning
    good = dict(overshoot_pct=4.0, rise_time_s=0.15, settling_time_s=0.6, sse_pct=0.01, peak_voltage_v=12.0,
                time_at_limit_s=0.01, peak_current_a=9.0, gain_margin_db=15.0, phase_margin_deg=40.0,
                delay_margin_s=0.04, spectral_radius=0.9999, itae=0.5, iae=0.1, gain_crossover_radps=15.0)

    def m(**change):
        return np.array([[{**good, **change}[k] for k in METRICS]])
    assert scalar(m(), tun, "itae") == 0.5                       # feasible: the objective itself
    assert sum(violations(m(), tun).values()) == 0.0
    slightly = scalar(m(overshoot_pct=5.5), tun, "itae")
    badly = scalar(m(overshoot_pct=8.0), tun, "itae")
    assert PENALTY < slightly < badly                           # infeasible: ranked by how far it misses
    assert slightly == pytest.approx(PENALTY + 0.5 / 5.0)       # violations normalized by their target
    assert scalar(m(phase_margin_deg=29.0), tun, "itae") > PENALTY
    assert violations(m(spectral_radius=1.001), tun)["stable"] > 0
    # the worst case over scenarios decides: one bad scenario makes the set infeasible
    two = np.vstack([m(), m(rise_time_s=0.25)])
    assert violations(two, tun)["rise"] == pytest.approx(0.25)


def test_tuning_schema_refuses_bad_bounds_naming_the_key():
    from ewbd.errors import ConfigError
    with pytest.raises(ConfigError, match="tuning.bounds"):
        load_config(overrides=["tuning.bounds.kp=[1e-3, 1e-4]"])
    with pytest.raises(ConfigError, match="tuning.max_overshoot_pct"):
        load_config(overrides=["tuning.max_overshoot_pct=-1"])


@pytest.mark.parametrize("args", [("tune", "--plot", "{d}/x.nope"), ("robustness", "--plot", "{d}/x.nope"),
                                  ("tune", "--write", "{d}/missing/gains.yaml")])
def test_bad_output_paths_are_refused_before_the_work(args, tmp_path):
    """A bad --plot or --write path: one line, exit 2, before the search (nothing half-written)."""
    cp = _ewbd(*(a.format(d=tmp_path) for a in args), timeout=120)
    lines = cp.stderr.strip().splitlines()
    assert cp.returncode == 2 and len(lines) == 1, cp.stderr
    assert ("unknown extension" in lines[0]) or ("does not exist" in lines[0])
    assert list(tmp_path.iterdir()) == []


SCHEDULE = ROOT / "docs" / "tuning" / "schedule-mu-0.35-0.45.yaml"


def test_nelder_mead_refinement_reproduces_the_shipped_schedule_set():
    """The schedule's sets come from the Nelder-Mead refinement (``tuning.local_method``), as its header
    says: the mu 0.425 set again, exactly (seeded, the batched engine bit for bit the scalar one)."""
    r = _ewbd("tune", "--mu", "0.425", "--json", "--set", "tuning.local_method=nelder_mead",
              "--set", "tuning.local_evaluations=150")
    assert r.returncode == 0, r.stderr
    [shipped] = [s["controller"] for s in yaml.safe_load(SCHEDULE.read_text())["scheduling"]["sets"] if s["mu"] == 0.425]
    assert json.loads(r.stdout)["gains"] == shipped
