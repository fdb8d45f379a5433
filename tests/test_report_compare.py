"""`ewbd report A.mcap B.mcap`: two runs side by side with the report's own step metrics, B - A
per paired step, one plot with both; bad input is one line, exit 2, nothing written."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def ewbd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ewbd", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, Path, Path]:
    d = tmp_path_factory.mktemp("compare")
    prof = d / "prof.yaml"
    prof.write_text("points: [[0, 0], [0.1, 0], [0.1, 3000], [1.2, 3000], [1.2, 0], [2.2, 0]]\n")
    a, b, c = d / "a.mcap", d / "b.mcap", d / "c.mcap"
    for log, extra in ((a, []), (b, ["--set", "controller.kp=3.5e-4"])):
        cp = ewbd("run", "--fast", "--profile", str(prof), "--log", str(log), "--json", *extra)
        assert cp.returncode == 0, cp.stderr
    assert ewbd("run", "--fast", "--profile", "step:5000@0.1", "--log", str(c), "--json").returncode == 0
    return a, b, c


def test_side_by_side_with_differences(runs, tmp_path):
    a, b, _ = runs
    png = tmp_path / "both.png"
    cp = ewbd("report", str(a), str(b), "--json", "--plot", str(png))
    assert cp.returncode == 0, cp.stderr
    rep = json.loads(cp.stdout)
    single = [json.loads(ewbd("report", str(p), "--json").stdout)["steps"] for p in (a, b)]
    # the same metrics as each run's own report, paired apply-with-apply, release-with-release
    assert [p["a"] for p in rep["pairs"]] == single[0] and [p["b"] for p in rep["pairs"]] == single[1]
    assert [p["direction"] for p in rep["pairs"]] == ["apply", "release"]
    for p in rep["pairs"]:
        assert p["same_levels"]
        for k, v in p["diff"].items():
            assert v == pytest.approx(p["b"][k] - p["a"][k])
    # a higher kp rises faster and overshoots more
    apply = rep["pairs"][0]
    assert apply["diff"]["rise_time_s"] < 0 and apply["diff"]["overshoot_pct"] > 0
    assert png.stat().st_size > 20_000
    text = ewbd("report", str(a), str(b)).stdout
    assert "0->3000" in text and "B-A" in text and f"A: {a}" in text


def test_different_demands_are_flagged(runs):
    a, _, c = runs
    rep = json.loads(ewbd("report", str(a), str(c), "--json").stdout)
    assert not rep["pairs"][0]["same_levels"]
    release = [p for p in rep["pairs"] if p["direction"] == "release"]
    assert release and release[0]["b"] is None  # c has no release step: listed alone
    assert "(different levels)" in ewbd("report", str(a), str(c)).stdout


def test_bad_input(runs, tmp_path):
    a, b, _ = runs
    png = tmp_path / "x.png"
    for args, needle in (([str(a), str(tmp_path / "missing.mcap")], "not found"),
                         ([str(a), str(b), str(b)], "one log, or two"),
                         ([str(a), str(b), "--plot", str(tmp_path / "x.nope")], "unknown extension")):
        cp = ewbd("report", *args, "--plot", str(png)) if "--plot" not in args else ewbd("report", *args)
        assert cp.returncode == 2 and cp.stdout == "", (args, cp.stderr)
        lines = cp.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], (args, cp.stderr)
        assert not png.exists()
    (tmp_path / "junk.mcap").write_text("junk")
    cp = ewbd("report", str(tmp_path / "junk.mcap"), str(a), "--plot", str(png))
    assert cp.returncode == 2 and "not an MCAP file" in cp.stderr and not png.exists()
