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
from pathlib import Path

from tests.harness.fixtures import vcan_env  # noqa: F401  (fixture)
from tests.harness.speed import GuestTiming
from tests.test_vcan_e2e import ROOT, e2e_timing

PY = sys.executable
#: A run the guest's scheduler disturbed into a fault (the loop overran, then a safety check tripped:
#: the firmware-sim catches up a stall in one step, with the command it has then -- a motor speed of
#: 1305 rad/s between two frames, or the release after an overshoot held through a stall and swung
#: past the travel, -21.92 rad -- a simulator artefact, reported to its owner) is recorded again, at
#: the guest's speed of then (``remeasure``); a run that faulted without an overrun is not the guest's
#: doing and fails at once.
ATTEMPTS = 3


def _record(vcan_env, d: Path) -> tuple[str, dict | None, GuestTiming]:  # noqa: F811
    timing = e2e_timing(vcan_env)
    script = textwrap.dedent(f"""\
        cd {shlex.quote(str(d))}
        {PY} -m ewbd firmware-sim --channel vcan0 {timing.firmware_args()} 2> fw.err & FW=$!
        {PY} -m ewbd run --backend vcan {timing.daemon_args()} \\
            --profile step:3000@0.3 --duration 2 --log run.mcap --json > summary.json 2> daemon.err
        RC=$?
        kill -TERM $FW; wait $FW
        echo "daemon=$RC"
    """)
    cp = vcan_env.run_script(script, timeout_s=vcan_env.scaled(90), cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    text = (d / "summary.json").read_text() if (d / "summary.json").exists() else ""
    return cp.stdout, json.loads(text) if text.strip() else None, timing


def test_replay_of_a_vcan_log_is_bit_exact(vcan_env, tmp_path):  # noqa: F811
    notes = []
    for attempt in range(ATTEMPTS):
        d = tmp_path / f"attempt{attempt}"
        d.mkdir()
        if attempt:
            vcan_env.remeasure()
        out, summary, timing = _record(vcan_env, d)
        loop = (summary or {}).get("loop", {})
        notes.append(f"at {timing.rate_hz:g} Hz: {out.strip()}; {loop.get('fault_cause')}; overruns "
                     f"{loop.get('overruns')}; {vcan_env.speed.describe()}")
        print(f"\n[replay/{vcan_env.kind}] attempt {attempt + 1}: {notes[-1]}")
        if "daemon=0" in out or not (loop.get("final_state") == "fault" and loop.get("overruns")):
            break
    tmp_path, rate = d, timing.rate_hz
    assert "daemon=0" in out, (notes, (d / "daemon.err").read_text())
    log = tmp_path / "run.mcap"
    # the run's board watchdog, which `ewbd replay` does not take from the log (only its controller and
    # loop sections) but checks the rate against: a guest's rate below 100 Hz is refused without it
    watchdog = ["--set", f"can.command_timeout_s={timing.command_timeout_s}"]
    out = subprocess.run([PY, "-m", "ewbd", "replay", str(log), "--json", *watchdog], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    print(f"\n[replay/{vcan_env.kind}] at {rate:g} Hz: {s['ticks']} ticks, {s['samples_armed']} armed compared, "
          f"seeds {s['seeds']}, gaps {s['gaps']}")
    assert s["samples_armed"] > 0.5 * rate and s["max_abs_diff_v"] == 0.0 and s["bit_exact"], s
    from ewbd.mcaplog.reader import read_log
    assert read_log(log).metadata["config"]["backend"] == "vcan"
    changed = subprocess.run([PY, "-m", "ewbd", "replay", str(log), "--json", *watchdog, "--set", "controller.ki=1e-3"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert changed.returncode == 0 and json.loads(changed.stdout)["max_abs_diff_v"] > 0
