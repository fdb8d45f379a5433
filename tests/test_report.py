"""`ewbd report` (issue 9): not-an-MCAP files, a truncated log's cut step, steps taken while disarmed
or ended by a fault, events and faults in text and JSON, the plot's state marks, the --plot check."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ewbd.errors import EwbdError
from ewbd.mcaplog import McapLogger, TICK_FIELDS
from ewbd.mcaplog.records import INT_FIELDS
from ewbd.mcaplog.reader import read_log
from ewbd.tools.report import _encoder_speed, _state_marks, load, report, report_steps, signals

EWBD = [sys.executable, "-m", "ewbd"]
T0 = 1_700_000_000_000_000_000
PERIOD_NS = 1_000_000
STATE = {"disarmed": 0, "armed": 1, "fault": 2}


def _run(args, cwd=None):
    return subprocess.run(EWBD + args, capture_output=True, text=True, timeout=180, cwd=cwd)


def _tick(i: int, setpoint_n: float, force_n: float, state: str, *, lateness_us: float = 5.0) -> tuple:
    lt = T0 + i * PERIOD_NS
    armed = state == "armed"
    row = {f: 0 if f in INT_FIELDS else 0.0 for f in TICK_FIELDS}
    row.update(tick=i, log_time_ns=lt, sample_time_ns=lt, encoder_counts=i, telemetry_alive_counter=i % 16,
               command_alive_counter=i % 16, loop_state=STATE[state], output_enabled=armed, saturated=False,
               setpoint_n=setpoint_n, force_n=force_n, error_n=setpoint_n - force_n, lateness_us=lateness_us,
               voltage_cmd_v=1e-3 * (setpoint_n - force_n) if armed else 0.0, overruns=0,
               encoder_angle_rad=force_n / 100.0, omega_m_radps=1.0)
    return tuple(row[f] for f in TICK_FIELDS)


def _write(path: Path, ticks: list[tuple], events: list[tuple[int, int, str, str]] = (), **kw) -> Path:
    log = McapLogger(path, metadata={"config": {"backend": "sim", "profile": "test"}}, attachments=[],
                     with_plant=True, blocking=True, **kw)
    log.start()
    for k, level, name, message in events:
        log.log_event(T0 + k * PERIOD_NS, level, name, message)
    for t in ticks:
        log.log_tick(t)
    log.close()
    return path


def _response(n: int, k_step: int, to_n: float) -> np.ndarray:
    k = np.arange(n)
    return np.where(k < k_step, 0.0, to_n * (1 - np.exp(-(k - k_step) / 50.0)))


@pytest.fixture
def fault_log(tmp_path) -> Path:
    """Armed, a 2 kN step at 0.1 s, a fault at 0.4 s (setpoint to 0 N in the fault's tick), the exit record."""
    n, force = 1000, _response(1000, 100, 2000.0)
    ticks = [_tick(i, 2000.0 if 100 <= i < 400 else 0.0, force[i],
                   "armed" if i < 400 else "fault") for i in range(n)]
    ticks.append(_tick(n, 0.0, force[-1], "fault", lateness_us=float("nan")))  # the exit's safe-state record
    return _write(tmp_path / "fault.mcap", ticks, [(0, 2, "state", "disarmed: loop started"), (0, 2, "state", "armed"),
                                                   (400, 4, "fault", "limit: force 2509 N beyond 2500 N")])


def test_steps_ended_by_a_fault_and_taken_in_fault(fault_log):
    rep = report(load(fault_log), str(fault_log))
    apply_, release = rep["steps"]
    assert (apply_["direction"], apply_["loop_state"], apply_["ended_by_fault"]) == ("apply", "armed", True)
    assert (release["direction"], release["loop_state"], release["ended_by_fault"]) == ("release", "fault", False)
    assert not apply_["cut"] and not release["cut"] and rep["cut_step"] is None and not rep["truncated"]
    assert rep["faults"] == [{"t_s": 0.4, "level": "error", "name": "fault",
                              "message": "limit: force 2509 N beyond 2500 N"}]
    assert [e["message"] for e in rep["events"]] == ["disarmed: loop started", "armed",
                                                     "limit: force 2509 N beyond 2500 N"]
    assert rep["exit_safe_state_logged"] is True and rep["loop_state_source"] == "log"


def test_exit_record_is_not_a_control_tick(fault_log):
    log = load(fault_log)
    s = signals(log)
    assert len(s["t_s"]) == 1000 and len(log["/ewb/control"]) == 1001  # the exit record is in the log ...
    assert len(report_steps(log)) == 2                                  # ... but no step of its own


def test_text_report_marks_the_steps_and_lists_events(fault_log):
    p = _run(["report", str(fault_log)])
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert any("0.100s" in ln and ln.endswith("ended by a fault") for ln in lines)
    assert any("0.400s" in ln and ln.endswith("taken in fault (safe state)") for ln in lines)
    assert "faults: 1" in lines and "events: 3" in lines
    assert any("0.400 s" in ln and "fault: limit: force 2509 N" in ln for ln in lines)
    p = _run(["report", str(fault_log), "--json"])
    assert json.loads(p.stdout)["faults"][0]["message"].startswith("limit: force")


def test_step_taken_while_disarmed(tmp_path):
    n = 800
    ticks = [_tick(i, 1000.0 if i >= 200 else 0.0, 0.0, "disarmed" if i < 500 else "armed") for i in range(n)]
    log = _write(tmp_path / "disarmed.mcap", ticks, [(500, 2, "state", "armed")])
    [step] = report(load(log), str(log))["steps"]
    assert step["loop_state"] == "disarmed" and not step["ended_by_fault"]
    assert "taken while disarmed" in _run(["report", str(log)]).stdout


def test_loop_state_from_the_events_when_the_log_has_no_loop_state(fault_log):
    log = load(fault_log)
    from_field = signals(log)["loop_state"].copy()
    del log["/ewb/control"].fields["loop_state"]  # as in a log written before the field existed
    s = signals(log)
    assert s["loop_state_source"] == "events"
    np.testing.assert_array_equal(s["loop_state"], from_field)
    assert [(st.loop_state, st.ended_by_fault) for st in report_steps(log)] == [("armed", True), ("fault", False)]


def test_truncated_log_marks_the_cut_step(tmp_path):
    n = 3000  # a 2 kN step at 0.1 s, then 0 N at 2.0 s; the file is cut during the second hold
    force = _response(n, 100, 2000.0)
    ticks = [_tick(i, 2000.0 if 100 <= i < 2000 else 0.0, force[i] if i < 2000 else 0.0, "armed") for i in range(n)]
    full = _write(tmp_path / "full.mcap", ticks, chunk_size=16 * 1024)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    log = load(cut)
    assert log.truncated and 2000 < len(log["/ewb/control"]) < n
    rep = report(log, str(cut))
    assert rep["truncated"] and rep["cut_step"] == 1
    assert [s["cut"] for s in rep["steps"]] == [False, True]
    p = _run(["report", str(cut)])
    assert p.returncode == 0, p.stderr
    assert p.stdout.splitlines()[0] == (f"note: {cut} is truncated (read up to the last complete chunk); "
                                        "step 2 (2.000 s) is cut")
    assert any("2.000s" in ln and ln.endswith("cut by the end of the file") for ln in p.stdout.splitlines())
    assert json.loads(_run(["report", str(cut), "--json"]).stdout)["steps"][1]["cut"] is True
    assert report(load(full), str(full))["cut_step"] is None


@pytest.mark.parametrize("content, reason", [
    (b"", "not an MCAP file (empty)"),
    (b"# ewbd\n\nThe electronic wedge brake rig controller.\n", "not an MCAP file (it does not start with the MCAP magic)"),
    (bytes(range(20)), "not an MCAP file (it does not start with the MCAP magic)"),
])
def test_not_an_mcap_file(tmp_path, content, reason):
    f = tmp_path / "x.mcap"
    f.write_bytes(content)
    p = _run(["report", str(f)])
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip().splitlines() == [f"ewbd: error: log file {f}: {reason}"]


def test_mcap_cut_before_the_first_tick(tmp_path, fault_log):
    f = tmp_path / "head.mcap"
    f.write_bytes(fault_log.read_bytes()[:20])
    p = _run(["report", str(f)])
    assert p.returncode == 2
    assert p.stderr.strip() == f"ewbd: error: log file {f}: truncated before the first tick (no /ewb/telemetry messages)"


def test_plot_with_a_bad_extension_writes_nothing(tmp_path, fault_log):
    for name in ("x.txt", "noext"):
        p = _run(["report", str(fault_log), "--plot", str(tmp_path / name)])
        assert p.returncode == 2 and p.stdout == ""
        [line] = p.stderr.strip().splitlines()
        assert f"plot file {tmp_path / name}: unknown extension" in line and ".png" in line and ".svg" in line
        assert not (tmp_path / name).exists()
    p = _run(["report", str(tmp_path / "missing.mcap"), "--plot", str(tmp_path / "no" / "x.png")])
    assert p.returncode == 2 and "directory" in p.stderr and not (tmp_path / "no").exists()


def test_plot_marks_arm_disarm_and_faults(tmp_path, fault_log):
    log = load(fault_log)
    assert _state_marks(log, signals(log)) == [(0.0, "arm", "green"), (0.4, "fault: limit", "red")]
    png = tmp_path / "run.png"
    p = _run(["report", str(fault_log), "--plot", str(png)])
    assert p.returncode == 0 and png.stat().st_size > 10_000


def test_encoder_speed_tolerates_a_repeated_sample_time():
    t = np.array([0.0, 0.001, 0.002, 0.002, 0.003])
    angle = np.array([0.0, 0.01, 0.02, 0.02, 0.03])
    w = _encoder_speed(angle, t)
    assert np.all(np.isfinite(w)) and w == pytest.approx([10.0] * 5)


@pytest.fixture(scope="module")
def fast_fault_run(tmp_path_factory):
    log = tmp_path_factory.mktemp("fault") / "f.mcap"
    p = _run(["--fast", "--profile", "step:3000", "--set", "safety.max_force_n=2500", "--log", str(log), "--json"])
    assert p.returncode == 1, p.stderr
    return log, json.loads(p.stdout)


def test_report_of_a_real_fault_run(fast_fault_run):
    log, summary = fast_fault_run
    rep = json.loads(_run(["report", str(log), "--json"]).stdout)
    assert rep["steps"] == summary["steps"]  # one report function for `run` and `report`
    assert rep["steps"][0]["ended_by_fault"] and rep["steps"][0]["loop_state"] == "armed"
    assert len(rep["faults"]) == 1 and "force" in rep["faults"][0]["message"]
    data = read_log(log)
    ctl = data["/ewb/control"]
    assert "loop_state" in ctl.fields and ctl["loop_state"][-1] == 2 and not ctl["output_enabled"][-1]
    assert ctl["voltage_cmd_v"][-1] == 0.0  # the log's last command is the safe state


def test_report_of_a_missing_file_or_a_directory(tmp_path):
    for target, reason in ((tmp_path / "none.mcap", "not found"), (tmp_path, "not a file")):
        with pytest.raises(EwbdError, match=reason):
            load(target)
        p = _run(["report", str(target)])
        assert p.returncode == 2 and p.stderr.strip() == f"ewbd: error: log file {target}: {reason}"


def test_overrun_warnings_are_one_line_in_text_and_each_in_json(tmp_path):
    ticks = [_tick(i, 0.0, 0.0, "armed") for i in range(500)]
    events = [(0, 2, "state", "armed")] + [(k, 3, "overrun", f"tick {k} overran: skipped 1 period(s)")
                                           for k in range(10, 410, 2)]
    log = _write(tmp_path / "late.mcap", ticks, events)
    p = _run(["report", str(log)])
    assert p.returncode == 0, p.stderr
    assert "overran" not in p.stdout
    assert "  200 overrun warnings from 0.010 s to 0.408 s (--json lists each)" in p.stdout.splitlines()
    rep = json.loads(_run(["report", str(log), "--json"]).stdout)
    assert sum(e["name"] == "overrun" for e in rep["events"]) == 200 and rep["faults"] == []
