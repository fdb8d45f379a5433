"""`ewbd replay` of a log recorded over a real vcan0 with the firmware-sim (the SocketCAN
backend: telemetry decoded from the bus, kernel timestamps, overruns in the guest): the
recomputed commands equal the recorded ones bit for bit; changed gains differ. The rate and
timeouts are this guest's (tests/test_vcan_e2e.py's ``e2e_timing``)."""
from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import textwrap

from tests.harness.fixtures import vcan_env  # noqa: F401  (fixture)
from tests.test_vcan_e2e import ROOT, e2e_timing

PY = sys.executable


def test_replay_of_a_vcan_log_is_bit_exact(vcan_env, tmp_path):  # noqa: F811
    timing = e2e_timing(vcan_env)
    rate = timing.rate_hz
    script = textwrap.dedent(f"""\
        cd {shlex.quote(str(tmp_path))}
        {PY} -m ewbd firmware-sim --channel vcan0 {timing.firmware_args()} 2> fw.err & FW=$!
        {PY} -m ewbd run --backend vcan {timing.daemon_args()} \\
            --profile step:3000@0.3 --duration 2 --log run.mcap --json > summary.json 2> daemon.err
        RC=$?
        kill -TERM $FW; wait $FW
        echo "daemon=$RC"
    """)
    cp = vcan_env.run_script(script, timeout_s=vcan_env.scaled(90), cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert "daemon=0" in cp.stdout, (cp.stdout, (tmp_path / "daemon.err").read_text())
    log = tmp_path / "run.mcap"
    out = subprocess.run([PY, "-m", "ewbd", "replay", str(log), "--json"], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    print(f"\n[replay/{vcan_env.kind}] at {rate:g} Hz: {s['ticks']} ticks, {s['samples_armed']} armed compared, "
          f"seeds {s['seeds']}, gaps {s['gaps']}")
    assert s["samples_armed"] > 0.5 * rate and s["max_abs_diff_v"] == 0.0 and s["bit_exact"], s
    from ewbd.mcaplog.reader import read_log
    assert read_log(log).metadata["config"]["backend"] == "vcan"
    changed = subprocess.run([PY, "-m", "ewbd", "replay", str(log), "--json", "--set", "controller.ki=1e-3"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert changed.returncode == 0 and json.loads(changed.stdout)["max_abs_diff_v"] > 0
