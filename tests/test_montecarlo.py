"""`ewbd robustness --monte-carlo`: samples, judging, reproduction and bad input.

Independent references: the worst sample rerun by the daemon itself (`ewbd run --fast` with the
printed `--set` values: its step metrics equal the sweep's to 1e-9 relative, same engine and
cycle); each sample's metrics against the scalar engine and scalar metrics; the truncated normal
against scipy.stats.truncnorm (Kolmogorov-Smirnov distance < 0.03 at 4000 samples, p ~ 1e-3
bound 0.031); the yield interval against scipy.stats.binomtest's exact interval (1e-9).
"""
import json
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from ewbd.config import load_config
from ewbd.engine import simulate
from ewbd.metrics import metrics_of_result
from ewbd.tools import montecarlo
from ewbd.tools.robustness import tuning_step
from ewbd.tools.tolerances import draw, parse_tolerance

ROOT = Path(__file__).resolve().parents[1]
TOLERANCES = ["plant.motor_resistance_ohm=±10%", "plant.mu=uniform:0.35,0.45",
              "plant.caliper_stiffness_n_per_m=normal:5%", "sensors.load_cell_gain=±1%"]


def _ewbd(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "ewbd", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def _sweep(config, tolerances=TOLERANCES, seed=3):
    return montecarlo.Sweep(config, tuning_step(config.tuning), tuple(parse_tolerance(t, config) for t in tolerances),
                            seed)


@pytest.fixture(scope="module")
def report():
    args = ["robustness", "--monte-carlo", "64", "--seed", "5", "--json", "--chunk", "16", "--workers", "1"]
    for t in TOLERANCES:
        args += ["--tolerance", t]
    r = _ewbd(*args)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_worst_sample_is_reproduced_by_ewbd_run_fast(report):
    w = report["worst"]
    assert w["index"] in range(64) and len(w["set"]) == len(TOLERANCES)
    args = shlex.split(w["reproduce"])
    assert args[:3] == ["ewbd", "run", "--fast"]
    r = _ewbd(*args[1:], "--json")
    assert r.returncode == 0, r.stderr
    [step] = [s for s in json.loads(r.stdout)["steps"] if s["direction"] == "apply"]
    for key in ("rise_time_s", "overshoot_pct", "settling_time_s", "peak_current_a", "peak_motor_speed_radps"):
        assert step[key] == pytest.approx(w["metrics"][key], rel=1e-9), key
    assert abs(step["steady_state_error_n"]) / 10217.0 * 100 == pytest.approx(w["metrics"]["sse_pct"], rel=1e-9)


def test_the_report_counts_every_sample(report):
    assert report["samples"] == 64
    y = report["yield"]
    assert 0 <= y["passed"] <= 64 and y["share"] == y["passed"] / 64
    ci = stats.binomtest(y["passed"], 64).proportion_ci(confidence_level=0.95, method="exact")
    assert y["interval"] == pytest.approx([ci.low, ci.high], abs=1e-9)
    assert sum(1 for _ in report["metrics"]) == len(montecarlo.METRICS)
    for d in report["metrics"].values():
        assert d["measured"] == 64


def test_each_sample_is_the_scalar_engine_on_its_config():
    config, _ = load_config(None, [])
    sweep = _sweep(config)
    out = montecarlo.run_chunk(sweep, (10, 14))
    for j, i in enumerate(range(10, 14)):
        sets = [f"{t.key}={float(out[f'value:{t.key}'][j])!r}" for t in sweep.tolerances]
        one = load_config(None, sets)[0]
        [s] = [m for m in metrics_of_result(simulate(one, sweep.profile)) if m.direction == "apply"]
        assert out["overshoot_pct"][j] == pytest.approx(s.overshoot_pct, rel=1e-9)
        assert out["rise_time_s"][j] == pytest.approx(s.rise_time_s, rel=1e-9)
        assert out["peak_current_a"][j] == pytest.approx(s.peak_current_a, rel=1e-9)
        assert out["reason"][j] == ""


def test_results_do_not_depend_on_chunks_or_workers():
    config, _ = load_config(None, [])
    sweep = _sweep(config)
    whole = montecarlo.sweep_samples(sweep, 30, workers=1, dask=None, progress=False, chunk_samples=30)
    pieces = montecarlo.sweep_samples(sweep, 30, workers=2, dask=None, progress=False, chunk_samples=7)
    for k, v in whole.items():
        assert np.array_equal(v, pieces[k]), k
    # sample i is sample i whatever the sweep's length
    assert np.array_equal(draw(list(sweep.tolerances), 3, 5, 9)["plant.mu"], whole["value:plant.mu"][5:9])


def test_dask_local_cluster_gives_the_same_result_bit_for_bit():
    config, _ = load_config(None, [])
    sweep = _sweep(config)
    here = montecarlo.sweep_samples(sweep, 24, workers=1, dask=None, progress=False, chunk_samples=6)
    there = montecarlo.sweep_samples(sweep, 24, workers=2, dask="local", progress=False, chunk_samples=6)
    for k, v in here.items():
        assert np.array_equal(v, there[k]), k


def test_self_locking_and_faulted_samples_count_against_the_yield_with_their_reason():
    config, _ = load_config(None, ["safety.max_force_n=11000"])
    sweep = _sweep(config, ["plant.mu=uniform:0.40,0.47"], seed=1)
    s = montecarlo.sweep_samples(sweep, 40, workers=1, dask=None, progress=False)
    tan_alpha = np.tan(np.radians(config.plant.alpha_deg))
    locked = s["value:plant.mu"] >= tan_alpha
    assert locked.any() and (~locked).any()
    assert np.all(s["reason"][locked] == "self_locking") and np.all(np.isnan(s["overshoot_pct"][locked]))
    faulted = s["reason"] == "limit: force beyond safety.max_force_n"
    assert faulted.any()  # overshoot beyond 11000 N at high mu
    passed, excess = montecarlo.judge(config, s)
    assert not passed[locked | faulted].any() and np.all(np.isinf(excess[locked | faulted]))
    assert montecarlo.failures(config, s)["self_locking"] == int(locked.sum())


def test_uniform_and_truncated_normal_draws_follow_their_distribution():
    config, _ = load_config(None, [])
    eff = parse_tolerance("plant.screw_efficiency=normal:0.9,0.1", config)  # cut at <= 1
    assert eff.truncated_share == pytest.approx(1 - stats.norm.cdf(1.0, 0.9, 0.1) + stats.norm.cdf(0, 0.9, 0.1))
    r = parse_tolerance("plant.motor_resistance_ohm=±10%", config)
    values = draw([eff, r], 11, 0, 4000)
    ref = stats.truncnorm((0.0 - 0.9) / 0.1, (1.0 - 0.9) / 0.1, loc=0.9, scale=0.1)
    assert stats.kstest(values["plant.screw_efficiency"], ref.cdf).statistic < 0.03
    assert values["plant.screw_efficiency"].max() <= 1.0 and values["plant.screw_efficiency"].min() > 0
    nominal = config.plant.motor_resistance_ohm
    assert stats.kstest(values["plant.motor_resistance_ohm"], stats.uniform(0.9 * nominal, 0.2 * nominal).cdf
                        ).statistic < 0.03
    assert "cut off" in eff.describe()


def test_plot_has_a_histogram_per_metric(tmp_path):
    png = tmp_path / "mc.png"
    r = _ewbd("robustness", "--monte-carlo", "20", "--tolerance", "plant.mu=uniform:0.35,0.45", "--plot", str(png),
              "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert png.stat().st_size > 20_000
    assert "yield:" in r.stdout and "reproduce: ewbd run --fast" in r.stdout


@pytest.mark.parametrize("args, needle", [
    (["--tolerance", "plant.motor_resistance=±10%"], "plant.motor_resistance: unknown key"),
    (["--tolerance", "plant.mu=gauss:0.1"], "expected ±P%, uniform:LOW,HIGH"),
    (["--tolerance", "plant.mu=uniform:0.5,0.3"], "needs LOW < HIGH"),
    (["--tolerance", "plant.mu=uniform:0,0.4"], "leaves plant.mu's bounds > 0"),
    (["--tolerance", "plant.screw_efficiency=uniform:0.5,1.2"], "bounds > 0 and <= 1"),
    (["--tolerance", "plant.mu_table=±1%"], "not sampled"),
    (["--tolerance", "sensors.noise_seed=±1%"], "not a float key"),
    (["--tolerance", "plant.geometry=±1%"], "not a float key"),
    (["--tolerance", "plant.mu=normal:-1"], "sigma > 0"),
    (["--tolerance", "plant.mu"], "expected KEY=SPEC"),
    (["--tolerance", "plant.mu=±5%", "--tolerance", "plant.mu=±1%"], "given twice"),
    (["--tolerance", "plant.mu=±5%", "--mu", "0.4"], "not --mu"),
    ([], "at least one --tolerance"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle):
    r = _ewbd("robustness", "--monte-carlo", "10", *args)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stdout == ""


def test_zero_samples_and_a_mu_table_are_refused():
    r = _ewbd("robustness", "--monte-carlo", "0", "--tolerance", "plant.mu=±5%")
    assert r.returncode == 2 and "at least 1 sample" in r.stderr
    r = _ewbd("robustness", "--monte-carlo", "5", "--tolerance", "plant.motor_resistance_ohm=±5%",
              "--set", "plant.mu_table=[[0, 0.3], [1, 0.4]]")
    assert r.returncode == 2 and "mu_table" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_tune_for_yield_is_never_worse_than_the_configured_controller(tmp_path):
    """`ewbd tune --robust-monte-carlo`: the configured controller is a member of the first generation,
    so the tuned yield over the same samples is at least its yield; the snippet says what it was tuned for."""
    out = tmp_path / "yield.yaml"
    r = _ewbd("tune", "--robust-monte-carlo", "8", "--tolerance", "plant.mu=uniform:0.35,0.45", "--tolerance",
              "plant.motor_resistance_ohm=±10%", "--set", "tuning.generations=3", "--set", "tuning.population=14",
              "--set", "tuning.local_evaluations=21", "--json", "--write", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    y = res["yield"]
    assert y["samples"] + y["self_locking"] == y["drawn"] == 8
    assert y["tuned"] >= y["configured"]
    rows = [row for row in res["table"] if row["controller"] == "tuned"]
    assert len(rows) == 8 and all("plant.motor_resistance_ohm" in row for row in rows)
    # the samples are the robustness sweep's samples 0..7
    config, _ = load_config(None, [])
    drawn = draw([parse_tolerance(t, config) for t in ("plant.mu=uniform:0.35,0.45", "plant.motor_resistance_ohm=±10%")],
                 1, 0, 8)
    assert [row["mu"] for row in rows] == list(drawn["plant.mu"])
    assert "yield" in out.read_text().splitlines()[0]


@pytest.mark.parametrize("args, needle", [
    (["--robust-monte-carlo", "4"], "at least one --tolerance"),
    (["--robust-monte-carlo", "0", "--tolerance", "plant.mu=±1%"], "at least 1 sample"),
    (["--robust-monte-carlo", "4", "--tolerance", "plant.mu=±1%", "--mu", "0.4"], "not --mu"),
    (["--robust-monte-carlo", "4", "--tolerance", "plant.mu=uniform:0.46,0.5"], "every one of the 4 samples self-locks"),
    (["--robust-monte-carlo", "4", "--tolerance", "plant.muu=±1%"], "unknown key"),
])
def test_tune_for_yield_bad_input_is_one_line_and_exit_2(args, needle):
    r = _ewbd("tune", *args)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


# ------------------------------------------------------------------ the plant's extensions (issue 23)
#: a heating pad on a 50 rad/s disc, the step held 0.5 s (a short sweep)
HOT = ["plant.pad_thermal_enabled=true", "rig.disc_speed_radps=50", "tuning.hold_s=0.5"]


def _report(*args):
    r = _ewbd("robustness", "--monte-carlo", *args, "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    rep.pop("elapsed_s")
    return rep


def test_a_sweep_with_a_heating_pad_runs_on_the_scalar_engine_reproducibly():
    """8 samples of the heating pad's temperature coefficient: the scalar engine (named in the report),
    the same report on 1 worker and on 2 (chunks of 3), and the worst sample's printed --set values give
    the same metrics through `simulate` (1e-12: the same engine and metrics) and through `ewbd run --fast`."""
    args = ["8", "--tolerance", "plant.mu_temp_coeff_per_k=uniform:0.001,0.01", "--tolerance",
            "plant.motor_resistance_ohm=±10%", *sum((["--set", s] for s in HOT), []), "--chunk", "3"]
    one, two = _report(*args, "--workers", "1"), _report(*args, "--workers", "2")
    assert one == two
    assert one["engine"] == {"kind": "scalar", "extensions_on": ["pad_thermal_enabled"]}
    assert sum(d["measured"] for d in one["metrics"].values()) == 8 * len(montecarlo.METRICS)
    w = one["worst"]
    assert w["reason"] is None and len(w["set"]) == 2
    config, _ = load_config(None, HOT + w["set"])
    [s] = [m for m in metrics_of_result(simulate(config, tuning_step(config.tuning))) if m.direction == "apply"]
    for key in ("rise_time_s", "overshoot_pct", "settling_time_s", "peak_current_a", "peak_motor_speed_radps"):
        want = w["metrics"][key]  # None: not reached within the hold (the settling, on a heating pad)
        assert (getattr(s, key) is None) if want is None else getattr(s, key) == pytest.approx(want, rel=1e-12), key
    assert abs(s.steady_state_error_n) / 10217.0 * 100 == pytest.approx(w["metrics"]["sse_pct"], rel=1e-12)
    r = _ewbd(*shlex.split(w["reproduce"])[1:], "--json")
    assert r.returncode == 0, r.stderr
    [step] = [s for s in json.loads(r.stdout)["steps"] if s["direction"] == "apply"]
    assert step["overshoot_pct"] == pytest.approx(w["metrics"]["overshoot_pct"], rel=1e-9)
    text = _ewbd("robustness", "--monte-carlo", *args, "--workers", "1").stdout
    assert "engine: scalar (plant extensions on: pad_thermal_enabled" in text
    assert "engine: batched (the linear model" in _ewbd("robustness", "--monte-carlo", "2", "--tolerance",
                                                        "plant.mu=±1%", "--set", "tuning.hold_s=0.3").stdout


def test_the_scalar_path_equals_the_batched_one_where_the_extension_changes_nothing():
    """A pad that heats on a disc at rest keeps mu where it is: the scalar path (one `simulate` per
    sample) and the batched engine must then give the same samples (1e-9: mu to the grid's 3e-17)."""
    tols = ["plant.motor_resistance_ohm=±10%", "plant.caliper_stiffness_n_per_m=normal:5%"]
    cold, _ = load_config(None, ["tuning.hold_s=0.5"])
    inert, _ = load_config(None, ["tuning.hold_s=0.5", "plant.pad_thermal_enabled=true", "rig.disc_speed_radps=0"])
    a = montecarlo.run_chunk(_sweep(cold, tols), (0, 6))
    b = montecarlo.run_chunk(_sweep(inert, tols), (0, 6))
    assert _sweep(inert, tols).extensions_on and not _sweep(cold, tols).extensions_on
    for m in montecarlo.METRICS:
        np.testing.assert_allclose(b[m], a[m], rtol=1e-9, atol=1e-12, err_msg=m)
    assert list(a["reason"]) == list(b["reason"])


def test_a_plant_that_self_locks_during_its_run_counts_against_the_yield_with_that_reason():
    config, _ = load_config(None, HOT + ["plant.mu_temp_coeff_per_k=0.05"])
    sweep = _sweep(config, ["plant.mu=uniform:0.40,0.45"], seed=2)
    s = montecarlo.sweep_samples(sweep, 8, workers=1, dask=None, progress=False)
    hot = s["reason"] == "plant_self_locked"
    assert hot.any() and (~hot).any()
    assert np.all(s["value:plant.mu"] < np.tan(np.radians(config.plant.alpha_deg)))  # none locked at rest
    assert np.all(np.isnan(s["overshoot_pct"][hot])) and not np.isnan(s["overshoot_pct"][~hot]).any()
    passed, excess = montecarlo.judge(config, s)
    assert not passed[hot].any() and np.all(np.isinf(excess[hot]))
    assert montecarlo.failures(config, s)["plant_self_locked"] == int(hot.sum())
    i = int(np.flatnonzero(hot)[0])
    one = load_config(None, HOT + ["plant.mu_temp_coeff_per_k=0.05", f"plant.mu={float(s['value:plant.mu'][i])!r}"])[0]
    assert simulate(one, sweep.profile).fault == "plant_self_locked"


def test_a_screw_that_self_locks_back_driven_is_a_failure_not_a_run():
    """With the screw's efficiency by direction, eta_f below ~0.5 gives eta_b <= 0 (a self-locking screw,
    refused by the schema): those samples fail with that reason. eta_b by hand here: tan(lambda) =
    L/(pi d_m), phi = atan(tan(lambda)/eta_f) - lambda, eta_b = tan(lambda - phi)/tan(lambda)."""
    import math
    config, _ = load_config(None, ["plant.screw_efficiency_by_direction=true", "tuning.hold_s=0.3"])
    sweep = _sweep(config, ["plant.screw_efficiency=uniform:0.40,0.70"], seed=4)
    s = montecarlo.sweep_samples(sweep, 10, workers=1, dask=None, progress=False)
    lam = math.atan(config.plant.lead_m / (math.pi * config.plant.screw_mean_diameter_m))
    eta_b = [math.tan(2 * lam - math.atan(math.tan(lam) / e)) / math.tan(lam) for e in s["value:plant.screw_efficiency"]]
    locked = np.array(eta_b) <= 0
    assert locked.any() and (~locked).any()
    assert np.all(s["reason"][locked] == "screw_self_locking") and np.all(s["reason"][~locked] != "screw_self_locking")
    assert not np.isnan(s["rise_time_s"][~locked]).any()


@pytest.mark.parametrize("args, needle", [
    (["--tolerance", "plant.mu_temp_coeff_per_k=±10%"], "its plant extension is off (plant.pad_thermal_enabled)"),
    (["--tolerance", "rig.disc_speed_radps=uniform:10,20"], "plant.pad_thermal_enabled or plant.mu_low_speed_radps"),
    (["--tolerance", "plant.mu_low_speed_radps=±10%"], "configured null (off)"),
    (["--tolerance", "plant.wet_table=±1%"], "not a float key"),
    (["--tolerance", "rig.disc_speed_radps=±10%", "--set", "plant.pad_thermal_enabled=true",
      "--set", "rig.disc_speed_radps=[[0, 0], [1, 50]]"], "table over time"),
    (["--tolerance", "rig.disc_speed_radps=uniform:-5,5", "--set", "plant.pad_thermal_enabled=true"],
     "leaves rig.disc_speed_radps's bounds >= 0"),
])
def test_bad_extension_tolerances_are_one_line_and_exit_2(args, needle):
    r = _ewbd("robustness", "--monte-carlo", "4", *args)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.parametrize("args", [
    ["--tolerance", "plant.mu=±1%", "--set", "plant.pad_thermal_enabled=true"],
    ["--tolerance", "plant.screw_mean_diameter_m=±1%", "--set", "plant.screw_efficiency_by_direction=true"],
    ["--tolerance", "plant.mu_temp_coeff_per_k=±1%"],
    ["--tolerance", "rig.disc_speed_radps=uniform:0,10"],
])
def test_tune_for_yield_refuses_the_extensions_it_cannot_simulate(args):
    """`ewbd tune --robust-monte-carlo` runs on the batched engine alone (the linear model)."""
    r = _ewbd("tune", "--robust-monte-carlo", "4", *args)
    assert r.returncode == 2 and "linear model" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_every_float_extension_key_is_a_tolerance_or_says_why_not():
    """The tolerances' table of what turns each extension key on covers every float key of the extensions."""
    from typing import get_args

    from sim_backend.params import EXTENSION_KEYS, PlantParams
    from ewbd.tools.tolerances import EXTENSION_NEEDS
    floats = {f"plant.{k}" for k in EXTENSION_KEYS
              if float in (PlantParams.model_fields[k].annotation, *get_args(PlantParams.model_fields[k].annotation))}
    assert floats | {"rig.disc_speed_radps"} == set(EXTENSION_NEEDS)
