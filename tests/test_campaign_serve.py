"""`ewbd campaign --socket PATH` through a running `ewbd serve` (started as tests/test_serve.py
starts one): per case the case's gains, a log file of its own, arm, the profile, disarm; keys the
service cannot change refused before anything runs; each case's file copied once the service
closed it, although the service's retention (here: keep ~nothing) deletes its own copy at once;
SIGINT while the service runs a case: disarmed, the case ABORTED, its file copied, exit 130.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from ewbd.mcaplog.reader import read_log
from ewbd.service.ewbctl import request
from tests.test_campaign import ENV, ROBUST_GAINS, campaign, record_of, write_plan
from tests.test_serve import _start, _stop

#: the service keeps (almost) no closed log: a campaign must copy each case's file before that
RETENTION = "  log_keep_gb: 1.0e-9\n"


def _service_files(tmp_path: Path) -> list[str]:
    return sorted(p.name for p in (tmp_path / "logs").glob("ewbd-*.mcap"))


def test_campaign_through_the_service(tmp_path):
    proc, listener, sock = _start(tmp_path, extra_cfg=RETENTION)
    cfg = tmp_path / "ewbd.yaml"
    try:
        refused = write_plan(tmp_path / "plant.yaml", """\
            campaign: refused
            cases:
              - {id: a, profile: "step:3000@0.1"}
              - {id: b, profile: "step:3000@0.1", set: {plant.mu: 0.4}}
            """)
        files = _service_files(tmp_path)
        for plan, names in ((refused, "cases[1] (b) with --socket: plant.mu: the service cannot change it"),):
            cp = campaign(plan, "--socket", sock, "--service-config", cfg, "--out", tmp_path / "no", cwd=tmp_path)
            assert cp.returncode == 2 and names in cp.stderr and len(cp.stderr.strip().splitlines()) == 1, cp.stderr
        out_of_bounds = write_plan(tmp_path / "kp.yaml", """\
            campaign: refused
            cases: [{id: a, profile: "step:3000@0.1", set: {controller.kp: 0.5}}]
            """)
        cp = campaign(out_of_bounds, "--socket", sock, "--service-config", cfg, "--out", tmp_path / "no", cwd=tmp_path)
        assert cp.returncode == 2 and "gains kp 0.5: outside" in cp.stderr, cp.stderr
        assert not (tmp_path / "no").exists() and _service_files(tmp_path) == files  # nothing ran, no rotation
        assert request(sock, {"cmd": "status"})["state"] == "disarmed"

        plan = write_plan(tmp_path / "plan.yaml", f"""\
            campaign: served
            metadata: {{rig: ewbd serve (sim backend)}}
            timeout_margin_s: 300  # a loaded machine's loop may take long to be on time for arming
            defaults:
              profile: "step:3000@0.1"
              limits:
                # loose: a real-time loop on a loaded machine skips periods; judged here is the mechanics
                apply: {{steady_state_error_n: {{minimum: -1500.0, maximum: 1500.0}}}}
                run: {{faults: {{maximum: 0}}}}
            cases:
              - id: reference
              - id: robust
                gains: {ROBUST_GAINS}
              - id: reference-again
            """)
        cp = campaign(plan, "--socket", sock, "--service-config", cfg, "--out", tmp_path / "out", cwd=tmp_path)
        print(cp.stderr[-3000:])
        assert cp.returncode == 0, cp.stderr + cp.stdout
        st = request(sock, {"cmd": "status"})
        assert st["state"] == "disarmed"  # the safe state after the last case

        # SIGINT while the service runs a case's profile: disarmed, ABORTED, its file still copied
        long = write_plan(tmp_path / "long.yaml", """\
            campaign: stopped
            timeout_margin_s: 300
            cases: [{id: long, profile: "step:2000@30"}]
            """)
        proc_c = subprocess.Popen([sys.executable, "-m", "ewbd", "campaign", str(long), "--socket", sock,
                                   "--service-config", str(cfg), "--out", str(tmp_path / "stopped")], env=ENV,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + 600
        while not str(request(sock, {"cmd": "status"}).get("source", "")).startswith("profile "):
            assert proc_c.poll() is None and time.monotonic() < deadline, proc_c.communicate()
            time.sleep(0.1)
        proc_c.send_signal(signal.SIGINT)
        _, err_c = proc_c.communicate(timeout=600)
        assert proc_c.returncode == 130, err_c
        assert request(sock, {"cmd": "status"})["state"] == "disarmed"
        stopped = record_of(tmp_path / "stopped")["cases"][0]
        assert stopped["outcome"] == "ABORTED" and "disarmed" in stopped["reason"], stopped["reason"]
        assert not read_log(tmp_path / "stopped" / stopped["mcap"]).truncated
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    rec = record_of(tmp_path / "out")
    assert rec["options"]["mode"] == f"socket {Path(sock).resolve()}"
    assert [c["outcome"] for c in rec["cases"]] == ["PASS", "PASS", "PASS"], [c.get("reason") for c in rec["cases"]]
    robust_kp = 0.0008754
    kps = []
    for c in rec["cases"]:
        service_file = Path(c["details"]["service_log"])
        assert not service_file.exists()  # the service's retention took its own copy ...
        log = read_log(tmp_path / "out" / c["mcap"])  # ... the campaign's is complete
        assert not log.truncated and max(log["/ewb/control"]["setpoint_n"]) == 3000.0
        first = next(e for e in log.events if e.name == "controller")  # the gains in force in this file
        kps.append(json.loads(first.message)["kp"])
        assert [m for m in c["measurements"] if m["name"] == "apply.1.steady_state_error_n"][0]["outcome"] == "PASS"
        assert c["figures"]["faults"] == 0 and isinstance(c["figures"]["dropped_ticks"], int)
        assert c["figures"]["lateness_us_p99"] is not None and c["figures"]["overruns"] >= 0
    # each case with its own gains: the robust case's, then the service's own again
    assert kps[1] == robust_kp and kps[0] == kps[2] == 2.89e-4, kps
