"""`ewbd campaign` unattended: SIGINT or SIGTERM mid-case (the case's loop to its safe state, the
case ABORTED, the reports written for what was done, exit 130 / 143), `--resume DIR` (only what is
missing runs; what finished is neither lost nor recomputed), and the progress: a tqdm bar on a
terminal (a pty here), plain lines otherwise.

The signal is sent once the case's own `ewbd run` says it armed (its stderr), not after a sleep,
so a slow machine only makes the test longer.
"""
from __future__ import annotations

import fcntl
import json
import os
import pty
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from pathlib import Path

import numpy as np

from tests.harness.speed import arm_gate_settings
from tests.test_campaign import ENV, campaign, case_properties, record_of, write_plan

#: real-time cases on a machine other tests load: the arming gate open (tests/harness/speed.py
#: names its keys), so that a busy moment makes no case "never armed"; judged here is the stop
PLAN = json.dumps({"campaign": "interrupted",
                   "defaults": {"profile": "step:1000@2", "set": arm_gate_settings(None, 1000.0)},
                   "cases": [{"id": "first"}, {"id": "second"}, {"id": "third"}]})


def _start(plan: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ewbd", "campaign", str(plan), "--out", str(out)], env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)


def _wait_armed(proc: subprocess.Popen, stderr: Path, within_s: float = 600) -> None:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if stderr.exists() and "state: armed" in stderr.read_text():
            return
        time.sleep(0.05)
    raise AssertionError(f"{stderr} never said armed")


def _interrupt(tmp_path: Path, sig: int) -> tuple[Path, subprocess.CompletedProcess]:
    plan = write_plan(tmp_path / "plan.yaml", PLAN)
    out = tmp_path / "out"
    proc = _start(plan, out)
    _wait_armed(proc, out / "cases" / "second" / "run.stderr")
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=600)
    return out, subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)


def test_sigint_mid_case_aborts_it_safely_then_resume_runs_only_what_is_missing(tmp_path):
    out, cp = _interrupt(tmp_path, signal.SIGINT)
    assert cp.returncode == 130, cp.stderr
    rec = record_of(out)
    assert [c["outcome"] for c in rec["cases"]] == ["PASS", "ABORTED", "NOT RUN"], cp.stderr
    assert rec["sessions"][0]["stopped_by"] == "SIGINT" and rec["summary"]["exit_status"] == 130
    # the aborted case's loop went to its safe state and its log is complete
    from ewbd.mcaplog.reader import read_log
    log = read_log(out / "cases" / "second" / "run.mcap")
    assert not log.truncated
    ctl = log["/ewb/control"]
    assert ctl["voltage_cmd_v"][-1] == 0 and not ctl["output_enabled"][-1]
    assert any(e.name == "state" and "SIGTERM" in e.message for e in log.events)
    # the reports are written for what was done
    from junitparser import Error, JUnitXml, Skipped
    suite = next(iter(JUnitXml.fromfile(str(out / "junit.xml"))))
    results = {tc.name: tc.result for tc in suite}
    assert results["first"] == [] and isinstance(results["second"][0], Error)
    assert results["second"][0].type == "ABORTED" and isinstance(results["third"][0], Skipped)
    assert "ABORTED" in (out / "report.html").read_text()
    first_before = rec["cases"][0]
    first_mcap = (out / "cases" / "first" / "run.mcap").stat()

    cp = campaign("--resume", out, cwd=tmp_path)
    assert cp.returncode == 0, cp.stderr
    assert "case 1/3" not in cp.stderr and "case 2/3 second" in cp.stderr and "case 3/3 third" in cp.stderr
    rec = record_of(out)
    assert [c["outcome"] for c in rec["cases"]] == ["PASS", "PASS", "PASS"]
    assert rec["cases"][0] == first_before  # not recomputed
    st = (out / "cases" / "first" / "run.mcap").stat()
    assert (st.st_mtime_ns, st.st_size) == (first_mcap.st_mtime_ns, first_mcap.st_size)  # not rerun
    assert [s["stopped_by"] for s in rec["sessions"]] == ["SIGINT", None]
    assert rec["summary"]["exit_status"] == 0
    suite = next(iter(JUnitXml.fromfile(str(out / "junit.xml"))))
    assert [tc.name for tc in suite] == ["first", "second", "third"] and all(tc.is_passed for tc in suite)
    assert all(case_properties(tc)["outcome"] == "PASS" for tc in suite)
    # as if uninterrupted: the rerun case has its whole run
    log = read_log(out / "cases" / "second" / "run.mcap")
    assert np.max(log["/ewb/control"]["setpoint_n"]) == 1000.0
    assert not any("SIGTERM" in e.message for e in log.events)


def test_sigterm_mid_case_exits_143(tmp_path):
    out, cp = _interrupt(tmp_path, signal.SIGTERM)
    assert cp.returncode == 143, cp.stderr
    rec = record_of(out)
    assert [c["outcome"] for c in rec["cases"]] == ["PASS", "ABORTED", "NOT RUN"]
    assert (out / "report.html").exists() and (out / "junit.xml").exists()


def test_progress_bar_on_a_terminal_plain_lines_otherwise(tmp_path):
    plan = write_plan(tmp_path / "plan.yaml", "campaign: bar\ncases: [{id: only, profile: 'step:1000@0.1'}]\n")
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 120, 0, 0))  # a terminal's size
    chunks: list[bytes] = []

    def read():
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:
                return
            if not data:
                return
            chunks.append(data)
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    proc = subprocess.Popen([sys.executable, "-m", "ewbd", "campaign", str(plan), "--fast", "--out",
                             str(tmp_path / "tty")], env=ENV, stdout=subprocess.DEVNULL, stderr=slave,
                            stdin=subprocess.DEVNULL)
    os.close(slave)
    assert proc.wait(timeout=600) == 0
    reader.join(timeout=10)
    os.close(master)
    text = b"".join(chunks).decode(errors="replace")
    assert "case 1/1 only" in text and "100%" in text and "|" in text, text  # tqdm's bar
    assert "campaign: case 1/1" not in text  # not the plain lines
    cp = campaign(plan, "--fast", "--out", tmp_path / "plain", cwd=tmp_path)
    assert cp.returncode == 0
    assert "campaign: case 1/1 only (step:1000@0.1) ..." in cp.stderr and "campaign: case 1/1 only: PASS" in cp.stderr
    assert "\r" not in cp.stderr and "%|" not in cp.stderr
    assert json.loads((tmp_path / "plain" / "record.json").read_text())["cases"][0]["outcome"] == "PASS"
