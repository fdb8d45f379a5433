"""`ewbd campaign --backend vcan`: per case an `ewbd firmware-sim` on vcan0 started by the campaign
with the case's plant keys, and `ewbd run --backend vcan` against it (the vcan harness: the host's
vcan, or a User-Mode-Linux guest for the whole campaign).

The rate, the CAN timeouts, the arming gate and the campaign's timeout margin are this guest's
(tests/harness/speed.py, as tests/test_vcan_e2e.py takes them), never constants. The plant keys
reach the firmware-sim: holding the same force takes clearly less motor current at μ 0.40 than
at 0.35 (the brake factor).
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from tests.harness.fixtures import vcan_env  # noqa: F401  (fixture)
from tests.harness.speed import arm_gate_settings
from tests.harness.vcan import VcanEnvironment
from tests.test_campaign import case_properties, record_of
from tests.test_vcan_e2e import e2e_timing

ROOT = Path(__file__).resolve().parents[1]


def _plan(path: Path, vcan_env: VcanEnvironment) -> Path:
    t = e2e_timing(vcan_env)
    settings = {**arm_gate_settings(t.arm_on_time_s, t.rate_hz), "can.telemetry_timeout_s": t.telemetry_timeout_s,
                "can.heartbeat_wait_s": t.heartbeat_wait_s, "can.heartbeat_timeout_s": t.heartbeat_timeout_s,
                "can.command_timeout_s": t.command_timeout_s}
    plan = {"campaign": "vcan", "metadata": {"rig": f"vcan0 ({vcan_env.kind})"},
            "timeout_margin_s": round(vcan_env.scaled(60.0), 1),
            "defaults": {"profile": "step:2000@0.3", "rate_hz": t.rate_hz, "set": settings,
                         "limits": {"apply": {"steady_state_error_n": {"minimum": -200.0, "maximum": 200.0}},
                                    "run": {"faults": {"maximum": 0}}}},
            "cases": [{"id": "pads", "matrix": {"plant.mu": [0.35, 0.40]}}]}
    path.write_text(json.dumps(plan, indent=1))  # JSON is YAML
    return path


def test_campaign_over_vcan_with_a_firmware_sim_per_case(vcan_env, tmp_path):  # noqa: F811
    plan = _plan(tmp_path / "plan.yaml", vcan_env)
    out = tmp_path / "out"
    cp = vcan_env.run([sys.executable, "-m", "ewbd", "campaign", str(plan), "--backend", "vcan", "--channel", "vcan0",
                       "--out", str(out)], timeout_s=vcan_env.scaled(300), cwd=tmp_path,
                      env={**os.environ, "PYTHONPATH": str(ROOT)})
    print(f"\n[campaign/vcan {vcan_env.kind}] {vcan_env.last_run_s:.1f} s\n{cp.stdout}\n{cp.stderr[-3000:]}")
    rec = record_of(out)
    cases = rec["cases"]
    assert [c["key"] for c in cases] == ["pads[mu=0.35]", "pads[mu=0.4]"]
    for c in cases:
        assert c["outcome"] == "PASS", (c["key"], c["outcome"], c["reason"], c.get("failures"))
        assert c["backend"] == "vcan" and c["mcap"] == f"cases/{c['slug']}/run.mcap"
        fw = (out / "cases" / c["slug"] / "firmware-sim.cmd").read_text()
        assert "firmware-sim --channel vcan0" in fw and f"plant.mu={c['config']['plant']['mu']}" in fw
    assert cp.returncode == 0, cp.stderr
    # the firmware-sim's plant had the case's mu: holding the force takes less motor current the
    # higher the friction (the brake factor; on the model 0.39 A at mu 0.35, 0.21 A at 0.40 for
    # 2000 N), a static figure that the loop's timing in a slow guest does not move
    from ewbd.mcaplog.reader import read_log
    amps_per_n = []
    for c in cases:
        tel = read_log(out / c["mcap"])["/ewb/telemetry"]
        k = max(5, len(tel) // 10)
        amps_per_n.append(float(np.mean(tel["current_a"][-k:]) / np.mean(tel["force_n"][-k:])))
    assert amps_per_n[1] < 0.75 * amps_per_n[0], amps_per_n
    from junitparser import JUnitXml
    suite = next(iter(JUnitXml.fromfile(str(out / "junit.xml"))))
    assert [case_properties(tc)["backend"] for tc in suite] == ["vcan", "vcan"]
