"""`ewbd campaign` on the model (`--backend sim --fast`): the plan's schema and its refusals, the
judging (PASS, MARGINAL, FAIL, ERROR on a fault, TIMEOUT, on_fault stop|continue, repetitions),
the three outputs read back with independent readers (junitparser for junit.xml, the JSON record,
report.html rendered by headless Chromium), `--report DIR`, and regression against a baseline
(the reference gains against the robust gains of docs/tuning/, and the reverse).

Every case is a real `ewbd run --fast` in its own process: nothing here depends on how fast the
machine is (the only timeout judged is one no machine meets, 10 ms for a process start).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from ewbd.cli import main

ROOT = Path(__file__).resolve().parents[1]
ROBUST_GAINS = ROOT / "docs" / "tuning" / "robust-mu-0.35-0.45.yaml"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def campaign(*args: str, cwd: Path, timeout_s: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ewbd", "campaign", *map(str, args)], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=timeout_s, stdin=subprocess.DEVNULL)


def write_plan(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text))
    return path


def record_of(d: Path) -> dict:
    return json.loads((d / "record.json").read_text())


# ----------------------------------------------------------------------------- bad plans
GOOD = """\
campaign: t
cases:
  - id: a
    profile: step:2000@0.1
"""

BAD_PLANS = [
    # (what is wrong, the plan's text, what the one line must name)
    ("unknown top key", GOOD + "colour: red\n", "colour: unknown key"),
    ("no cases", "campaign: t\ncases: []\n", "cases:"),
    ("bad campaign name", "campaign: 'a b'\ncases: [{id: a, profile: programme}]\n", "campaign:"),
    ("unknown limit field (not a StepMetrics field)",
     GOOD + "    limits: {apply: {overshot_pct: {maximum: 5}}}\n", "cases[0].limits.apply.overshot_pct: unknown key"),
    ("limit not a number", GOOD + "    limits: {apply: {overshoot_pct: {maximum: five}}}\n",
     "cases[0].limits.apply.overshoot_pct.maximum"),
    ("marginal without its bound", GOOD + "    limits: {apply: {rise_time_s: {marginal_maximum: 0.1}}}\n",
     "cases[0].limits.apply.rise_time_s"),
    ("bounds out of order", GOOD + "    limits: {apply: {overshoot_pct: {maximum: 5, marginal_maximum: 6}}}\n",
     "minimum <= marginal_minimum <= marginal_maximum <= maximum"),
    ("unknown run limit", GOOD + "    limits: {run: {jitter: {maximum: 5}}}\n", "cases[0].limits.run.jitter: unknown key"),
    ("unknown config key", GOOD + "    set: {plant.muu: 0.4}\n", "config key 'plant.muu'"),
    ("config value out of range", GOOD + "    set: {controller.kp: -1.0}\n", "controller.kp"),
    ("self-locking matrix point", GOOD + "    matrix: {plant.mu: [0.35, 0.5]}\n", "a[mu=0.5]"),
    ("bad profile", "campaign: t\ncases: [{id: a, profile: 'step:lots'}]\n", "profile 'step:lots'"),
    ("profile beyond the service's force bounds", "campaign: t\ncases: [{id: a, profile: 'step:20000'}]\n",
     "outside"),
    ("missing gains file", GOOD + "    gains: nowhere.yaml\n", "cases[0].gains"),
    ("duplicate case id", GOOD + "  - id: a\n    profile: programme\n", "id 'a' given twice"),
    ("repeat 0", GOOD + "    repeat: 0\n", "cases[0].repeat"),
    ("unknown tolerance", GOOD + "regression: {tolerances: {wobble: {abs: 1}}}\n", "wobble"),
    ("on_fault neither stop nor continue", GOOD + "on_fault: maybe\n", "on_fault"),
    ("duplicate YAML key", "campaign: t\ncampaign: u\ncases: [{id: a, profile: programme}]\n", "duplicate key"),
    ("empty matrix", GOOD + "    matrix: {plant.mu: []}\n", "matrix"),
    ("a non-sim case in --fast", GOOD + "    backend: vcan\n", "cases[0].backend"),
]


@pytest.mark.parametrize("what,text,names", BAD_PLANS, ids=[b[0] for b in BAD_PLANS])
def test_a_bad_plan_is_one_line_naming_the_key_exit_2_nothing_run(tmp_path, capsys, what, text, names):
    plan = write_plan(tmp_path / "plan.yaml", text)
    out = tmp_path / "out"
    rc = main(["campaign", str(plan), "--backend", "sim", "--fast", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, (what, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ewbd: error: "), (what, err)
    assert names in lines[0], (what, lines[0])
    assert not out.exists(), what  # nothing run, nothing made


def test_socketcan_refuses_plant_keys_in_a_case(tmp_path, capsys):
    plan = write_plan(tmp_path / "plan.yaml", GOOD + "    set: {plant.mu: 0.4}\n")
    rc = main(["campaign", str(plan), "--backend", "socketcan", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "plant.mu: a plant key on socketcan" in err, err
    assert not (tmp_path / "out").exists()


def test_bad_options_and_directories(tmp_path, capsys):
    plan = write_plan(tmp_path / "plan.yaml", GOOD)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    for argv, names in (([str(plan), "--fast", "--backend", "vcan"], "--fast"),
                        ([str(plan), "--socket", "/nonexistent.sock", "--fast"], "--socket"),
                        ([str(plan), "--out", str(tmp_path / "full")], "not an empty directory"),
                        (["--report", str(tmp_path)], "no record.json"),
                        (["--resume", str(tmp_path), str(plan)], "--resume DIR takes no plan"),
                        ([str(plan), "--baseline", str(tmp_path)], "--baseline"),
                        ([], "give a PLAN.yaml")):
        rc = main(["campaign", *argv])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and names in err, (argv, err)


def test_the_shipped_plan_loads_and_expands_to_its_six_cases():
    from ewbd.campaign.expand import expand
    from ewbd.campaign.plan import read_plan
    plan, _ = read_plan(ROOT / "docs" / "campaigns" / "programme.yaml")
    cases = expand(plan, ROOT / "docs" / "campaigns", "sim", True)
    assert [c.key for c in cases] == [f"{g}[mu={mu}]" for g in ("reference", "robust") for mu in ("0.35", "0.4", "0.45")]
    assert all(c.profile.name == "programme" for c in cases)
    robust = cases[3]
    assert "controller.kp=0.0008754" in robust.overrides and robust.config.controller.kp == 0.0008754
    assert cases[0].config.controller.kp == 2.89e-4 and cases[2].config.plant.mu == 0.45
    lim = cases[0].limits.apply
    assert (lim.overshoot_pct.maximum, lim.overshoot_pct.marginal_maximum) == (5.5, 5.0)
    assert (lim.rise_time_s.maximum, lim.settling_time_s.maximum, lim.peak_voltage_v.maximum) == (0.2, 0.8, 12.0)


def test_limit_names_are_the_step_metrics_own():
    import dataclasses

    from ewbd.campaign.plan import STEP_FIELDS, StepLimits
    from ewbd.metrics import StepMetrics
    assert set(STEP_FIELDS) <= {f.name for f in dataclasses.fields(StepMetrics)}
    assert set(StepLimits.model_fields) == set(STEP_FIELDS)
    assert {"rise_time_s", "overshoot_pct", "settling_time_s", "steady_state_error_n", "peak_current_a",
            "peak_voltage_v", "peak_motor_speed_radps", "voltage_limit_reached"} == set(STEP_FIELDS)


def test_judging_is_openhtfs_in_range():
    from ewbd.campaign.judge import FAIL, MARGINAL, PASS, judge_value
    from ewbd.campaign.plan import Limit
    lim = Limit(minimum=5, maximum=17, marginal_minimum=9, marginal_maximum=11)  # OpenHTF's own example
    assert [judge_value(v, lim) for v in (4.9, 5, 8, 9, 10, 11, 12, 17, 17.1)] == \
        [FAIL, MARGINAL, MARGINAL, PASS, PASS, PASS, MARGINAL, MARGINAL, FAIL]
    assert judge_value(None, lim) == FAIL and judge_value(float("nan"), lim) == FAIL


# ----------------------------------------------------------------------------- a campaign on the model
JUDGED = """\
campaign: judged
description: every outcome once
metadata: {rig: model, operator: test, dut: EWB-7, pad: pad 42, notes: free text here}
on_fault: continue
defaults:
  profile: step:2000@0.1
  limits:
    apply:
      overshoot_pct: {maximum: 5.5, marginal_maximum: 5.0}
      rise_time_s: {maximum: 0.2}
      voltage_limit_reached: false
    run:
      faults: {maximum: 0}
      overruns: {maximum: 0}
      dropped_ticks: {maximum: 0}
cases:
  - id: pass
    set: {plant.mu: 0.35, controller.kp: 2.5e-4}
  - id: marginal
    repeat: 2
  - id: fail
    set: {plant.mu: 0.40}
  - id: fault
    set: {safety.max_force_n: 1500.0}
  - id: timeout
    timeout_s: 0.01
  - id: release
    profile: updown.yaml
    limits: {apply: null, release: {overshoot_pct: {maximum: 50.0}, settling_time_s: {maximum: 1.5}}}
"""


@pytest.fixture(scope="module")
def judged(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    d = tmp_path_factory.mktemp("judged")
    plan = write_plan(d / "plan.yaml", JUDGED)
    (d / "updown.yaml").write_text("points: [[0, 0], [0.1, 0], [0.1, 2000], [1.5, 2000], [1.5, 0], [3.0, 0]]\n")
    cp = campaign(plan, "--backend", "sim", "--fast", "--out", d / "out", cwd=d)
    return d / "out", cp


def test_every_outcome_and_its_reason(judged):
    out, cp = judged
    assert cp.returncode == 1, cp.stderr  # a FAIL, an ERROR and a TIMEOUT: not all passed
    rec = record_of(out)
    by = {c["key"]: c for c in rec["cases"]}
    assert list(by) == ["pass", "marginal#1", "marginal#2", "fail", "fault", "timeout", "release"]
    outcomes = {k: c["outcome"] for k, c in by.items()}
    assert outcomes == {"pass": "PASS", "marginal#1": "MARGINAL", "marginal#2": "MARGINAL", "fail": "FAIL",
                        "fault": "ERROR", "timeout": "TIMEOUT", "release": "PASS"}, outcomes
    assert by["fail"]["failures"][0].startswith("apply step 1 (0→2000 N): overshoot ")
    assert "> 5.50 %" in by["fail"]["failures"][0]
    assert "marginal (> 5.00 %, limit 5.50 %)" in by["marginal#1"]["marginals"][0]
    assert by["fault"]["reason"].startswith("fault: ") and "force" in by["fault"]["reason"], by["fault"]["reason"]
    assert by["fault"]["faults"] and by["fault"]["mcap"] == "cases/fault/run.mcap"
    assert "timeout of 0.01 s" in by["timeout"]["reason"]
    # on_fault continue: the cases after the fault ran; release limits judge the release step only
    assert by["release"]["outcome"] == "PASS"
    judged_release = [m for m in by["release"]["measurements"] if m["outcome"]]
    assert {m["name"] for m in judged_release} == {"release.1.overshoot_pct", "release.1.settling_time_s",
                                                     "run.faults", "run.overruns", "run.dropped_ticks"}
    # every measured value is there, with its limit where there is one
    ms = {m["name"]: m for m in by["pass"]["measurements"]}
    assert ms["apply.1.overshoot_pct"]["limit"] == {"maximum": 5.5, "marginal_maximum": 5.0}
    assert ms["apply.1.peak_current_a"]["limit"] is None and ms["apply.1.peak_current_a"]["value"] > 0
    assert ms["run.faults"]["value"] == 0 and ms["run.overruns"]["outcome"] == "PASS"
    assert ms["apply.1.voltage_limit_reached"]["outcome"] == "PASS"
    # the record: plan, options, versions, config per case, timings, metadata
    assert rec["plan"]["campaign"] == "judged" and rec["options"]["fast"] is True
    assert rec["metadata"]["dut"] == "EWB-7" and rec["versions"]["ewbd"]
    assert by["pass"]["config"]["controller"]["kp"] == 2.5e-4 and by["fail"]["config"]["plant"]["mu"] == 0.40
    assert all(c["wall_s"] > 0 and c["started_utc"] for c in rec["cases"])
    assert rec["summary"]["counts"]["MARGINAL"] == 2 and rec["summary"]["exit_status"] == 1
    # the step metrics are `ewbd report`'s of the case's MCAP
    rep = subprocess.run([sys.executable, "-m", "ewbd", "report", str(out / by["pass"]["mcap"]), "--json"],
                         capture_output=True, text=True, env=ENV, check=True)
    assert json.loads(rep.stdout)["steps"] == by["pass"]["steps"]


def case_properties(tc) -> dict[str, str]:
    """A testcase's properties (junitparser reads a suite's with properties(); a case's are its child)."""
    from junitparser import Properties
    return {p.name: p.value for props in tc.iterchildren(Properties) for p in props}


def test_junit_xml_read_back_with_junitparser(judged):
    from junitparser import Error, Failure, JUnitXml, Skipped
    out, _ = judged
    xml = JUnitXml.fromfile(str(out / "junit.xml"))
    suite = next(iter(xml))
    cases = {c.name: c for c in suite}
    assert list(cases) == ["pass", "marginal#1", "marginal#2", "fail", "fault", "timeout", "release"]
    assert suite.tests == 7 and suite.failures == 1 and suite.errors == 2
    assert cases["pass"].is_passed and cases["marginal#1"].is_passed and cases["release"].is_passed
    props = case_properties(cases["marginal#1"])
    assert props["outcome"] == "MARGINAL"
    assert float(props["apply.1.overshoot_pct"]) > 5.0 and props["apply.1.overshoot_pct.limit"].startswith("<= 5.50 %")
    assert "MARGINAL: apply step 1 (0→2000 N): overshoot" in cases["marginal#1"].system_out
    [fail] = cases["fail"].result
    assert isinstance(fail, Failure) and fail.message.startswith("apply step 1 (0→2000 N): overshoot ")
    [err] = cases["fault"].result
    assert isinstance(err, Error) and err.type == "ERROR" and err.message.startswith("fault: ")
    [tmo] = cases["timeout"].result
    assert isinstance(tmo, Error) and tmo.type == "TIMEOUT"
    assert not any(isinstance(r, Skipped) for c in cases.values() for r in c.result)
    assert {p.name: p.value for p in suite.properties()}["metadata.pad"] == "pad 42"


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium missing (.ci/apt-packages.txt installs it)")
        pytest.skip("chromium not installed (apt-get install chromium)")
    return exe


CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def chromium(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    profile = tmp_path / "chromium-profile"
    return subprocess.run([_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args], capture_output=True,
                          text=True, timeout=300, stdin=subprocess.DEVNULL)


def test_report_html_renders_in_headless_chromium(judged, tmp_path):
    out, _ = judged
    page = (out / "report.html").read_text()
    assert "http://" not in page and "https://" not in page and "<script" not in page  # self-contained
    url = (out / "report.html").resolve().as_uri()
    dom = chromium(["--dump-dom", url], tmp_path)
    assert dom.returncode == 0, dom.stderr[-2000:]
    text = dom.stdout
    for needle in ("ewbd campaign judged", "EWB-7", "pad 42", "MARGINAL", "FAIL", "ERROR", "TIMEOUT",
                   "apply step 1 (0→2000 N): overshoot", "cases/pass/run.mcap", "fault: "):
        assert needle in text, needle
    assert text.count('src="data:image/png;base64,') >= 6  # a plot per case that logged
    shot = tmp_path / "shot.png"
    cp = chromium([f"--screenshot={shot}", "--window-size=1200,2000", url], tmp_path)
    assert cp.returncode == 0 and shot.exists(), cp.stderr[-2000:]
    from matplotlib.image import imread
    img = imread(str(shot))
    assert img.shape[0] == 2000 and img.shape[1] == 1200
    rgb = img[..., :3]
    assert rgb.std() > 0.05  # not blank: text, tables, a plot
    assert (rgb.min(axis=2) < 0.3).mean() > 0.01  # dark pixels: text and lines
    red = (rgb[..., 0] > 0.6) & (rgb[..., 1] < 0.3) & (rgb[..., 2] < 0.3)
    assert red.sum() > 50  # the FAIL badges' colour is on the page


def test_report_dir_rebuilds_both_reports_from_the_record_alone(judged, tmp_path):
    out, _ = judged
    copy = tmp_path / "copy"
    copy.mkdir()
    shutil.copy(out / "record.json", copy / "record.json")  # the record alone: no MCAPs, no reports
    cp = campaign("--report", copy, cwd=tmp_path)
    assert cp.returncode == 1, cp.stderr  # the same verdict
    assert (copy / "junit.xml").read_text() == (out / "junit.xml").read_text()
    assert (copy / "report.html").read_text() == (out / "report.html").read_text()


def test_on_fault_stop_leaves_the_rest_not_run(tmp_path):
    plan = write_plan(tmp_path / "plan.yaml", """\
        campaign: stops
        defaults: {profile: step:2000@0.1}
        cases:
          - {id: ok}
          - {id: fault, set: {safety.max_force_n: 1500.0}}
          - {id: after}
        """)
    cp = campaign(plan, "--fast", "--out", tmp_path / "out", cwd=tmp_path)
    assert cp.returncode == 1, cp.stderr
    rec = record_of(tmp_path / "out")
    assert [c["outcome"] for c in rec["cases"]] == ["PASS", "ERROR", "NOT RUN"]
    assert "on_fault stop after the fault in fault" in rec["cases"][2]["reason"]
    assert not (tmp_path / "out" / "cases" / "after").exists()
    from junitparser import JUnitXml, Skipped
    suite = next(iter(JUnitXml.fromfile(str(tmp_path / "out" / "junit.xml"))))
    assert isinstance({c.name: c for c in suite}["after"].result[0], Skipped)


def test_strict_fails_marginal(tmp_path):
    plan = write_plan(tmp_path / "plan.yaml", """\
        campaign: strict
        cases:
          - id: m
            profile: step:2000@0.1
            limits: {apply: {overshoot_pct: {maximum: 5.5, marginal_maximum: 5.0}}}
        """)
    assert campaign(plan, "--fast", "--out", tmp_path / "a", cwd=tmp_path).returncode == 0
    cp = campaign(plan, "--fast", "--strict", "--out", tmp_path / "b", cwd=tmp_path)
    assert cp.returncode == 1 and record_of(tmp_path / "b")["cases"][0]["outcome"] == "MARGINAL"


# ----------------------------------------------------------------------------- regression
def _gains_plan(path: Path, gains: bool) -> Path:
    return write_plan(path, f"""\
        campaign: gains
        defaults:
          profile: step:10217@0.1
          {"gains: " + str(ROBUST_GAINS) if gains else ""}
          limits: {{apply: {{peak_voltage_v: {{maximum: 12.0}}}}}}
        regression:
          default: {{pct: 5}}
          tolerances: {{overshoot_pct: {{abs: 0.5}}, rise_time_s: {{pct: 10}}}}  # robust trades ~5 % of rise time
        cases:
          - id: full-step
            matrix: {{plant.mu: [0.40, 0.45]}}
        """)


def test_regression_reference_against_robust_gains_and_the_reverse(tmp_path):
    reference = _gains_plan(tmp_path / "reference.yaml", gains=False)
    robust = _gains_plan(tmp_path / "robust.yaml", gains=True)
    cp = campaign(reference, "--fast", "--out", tmp_path / "ref", cwd=tmp_path)
    assert cp.returncode == 0, cp.stderr
    # the robust gains against the reference's baseline: better overshoot and settling, no regression
    cp = campaign(robust, "--fast", "--out", tmp_path / "rob", "--baseline", tmp_path / "ref", cwd=tmp_path)
    assert cp.returncode == 0, cp.stderr + cp.stdout
    rec = record_of(tmp_path / "rob")
    assert rec["baseline"]["campaign"] == "gains" and rec["summary"]["regressions"] == 0
    assert rec["summary"]["improvements"] >= 4, rec["summary"]
    c = rec["cases"][1]  # mu 0.45: the reference gains overshoot ~23 %, the robust ones ~5 %
    os_ = {m["name"]: m for m in c["measurements"]}["apply.1.overshoot_pct"]
    assert os_["regression"] == "improvement" and os_["baseline"] > 15 and os_["value"] < 6, os_
    assert any("overshoot_pct" in i for i in c["regression"]["improvements"])
    assert "improvements" in (tmp_path / "rob" / "report.html").read_text()
    # the reverse: the reference gains against the robust baseline regress; exit non-zero
    cp = campaign(reference, "--fast", "--out", tmp_path / "back", "--baseline", tmp_path / "rob", cwd=tmp_path)
    assert cp.returncode == 1, cp.stderr + cp.stdout
    rec = record_of(tmp_path / "back")
    assert all(c["outcome"] == "PASS" for c in rec["cases"])  # within its limits: only the regression fails it
    assert rec["summary"]["regressions"] >= 4 and rec["summary"]["exit_status"] == 1
    assert "regression" in cp.stdout
    from junitparser import Failure, JUnitXml
    suite = next(iter(JUnitXml.fromfile(str(tmp_path / "back" / "junit.xml"))))
    for tc in suite:
        [f] = tc.result
        assert isinstance(f, Failure) and f.type == "regression" and "overshoot_pct" in f.text
        assert any(name.endswith(".regression") for name in case_properties(tc))
    page = (tmp_path / "back" / "report.html").read_text()
    assert "▲ regression" in page
    # --report DIR keeps the regression verdict (the baseline's values are in the record)
    shutil.rmtree(tmp_path / "rob")
    assert campaign("--report", tmp_path / "back", cwd=tmp_path).returncode == 1
