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
