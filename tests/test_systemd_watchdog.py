"""The watchdog of ewbd.service under a real systemd (tests/harness/systemd.py): ONE boot
(tests/harness/systemd/scenario-watchdog.sh) runs the service through the test entry point
tests/entry_serve_stall.py (drop-in tests/harness/systemd/stall-entry.conf), armed at 1.5 kN.

* The loop stalls (SIGUSR1 to the entry point) while the process lives and answers on its socket:
  the tick count stands still, the WATCHDOG=1 pings stop, systemd kills it ("Watchdog timeout",
  SIGABRT) and restarts it (Restart=on-abnormal); the new instance is disarmed, the journal and
  the state file of the unit's ExecStopPost= say why the previous one ended.
* Then every new instance stalls 1 s after it started ticking: the start limit (5 starts in
  2 minutes) leaves the unit failed.
"""
from __future__ import annotations

import json

import pytest

from tests.harness.fixtures import systemd_guest, unavailable  # noqa: F401  (fixture)
from tests.harness.systemd import GuestTimeout, SystemdHarnessError, journal_lines

START_LIMIT_BURST = 5  # StartLimitBurst= of systemd/ewbd.service


@pytest.fixture(scope="module")
def run(systemd_guest, tmp_path_factory):  # noqa: F811
    try:
        result = systemd_guest.run("watchdog", tmp_path_factory.mktemp("sd-watchdog"), timeout_s=300)
    except GuestTimeout as exc:  # it booted: a scenario that did not end is a failure, never a skip
        pytest.fail(str(exc), pytrace=False)
    except SystemdHarnessError as exc:
        unavailable(str(exc))
    print(f"[systemd] watchdog scenario: {result.wall_s:.1f} s wall, guest phases {result.times}")
    return result


def _status(run, name: str) -> dict:
    return json.loads(run.text(name).strip().splitlines()[-1])


def test_runs_through_the_test_entry_point(run):
    assert run.rc("start") == 0, run.text("start")
    show = run.props("show-start")
    assert show["ActiveState"] == "active"
    assert "/etc/systemd/system/ewbd.service.d/stall-entry.conf" in show["DropInPaths"]
    assert "/opt/ewbd-test/entry_serve_stall.py" in show["ExecStart"]
    assert run.rc("arm") == 0 and run.rc("setpoint") == 0 and run.rc("force") == 0, run.text("force")
    assert _status(run, "force")["state"] == "armed"


def test_a_stalled_loop_stops_the_pings_while_the_process_lives(run):
    # probe_loop.py sampled the old process (alive?) and the socket (tick) every 0.1 s throughout
    t_stall = float(run.text("stall-time").split()[0])
    rows = [json.loads(line) for line in run.text("probe").splitlines()]
    before = [r for r in rows if r["t"] < t_stall and r.get("tick") is not None]
    assert len({r["tick"] for r in before}) > 1, before               # it ticked before
    # from 0.3 s after SIGUSR1 (the main thread sees a signal within 0.1 s, the next tick stalls)
    during = [r for r in rows if r["t"] > t_stall + 0.3 and r["alive"] and r.get("tick") is not None]
    assert during and during[-1]["t"] - during[0]["t"] >= 0.5, during  # alive, answering ...
    assert len({r["tick"] for r in during}) == 1, during               # ... and the tick stands still
    assert any(not r["alive"] for r in rows if r["t"] > t_stall), "the stalled process was never killed"
    journal = run.text("journal-stall")
    assert journal_lines(journal, r"entry_serve_stall: tick \d+ stalls"), journal
    timeout = journal_lines(journal, r"ewbd\.service: Watchdog timeout")
    assert timeout, journal
    assert journal_lines(journal, r"ewbd\.service: Killing process \d+ \(.*\) with signal SIGABRT")
    t_stalled = journal_lines(journal, r"entry_serve_stall: tick \d+ stalls")[0][0]
    assert 1.0 < timeout[0][0] - t_stalled < 4.0, (t_stalled, timeout[0])        # WatchdogSec=2 after the last ping


def test_systemd_restarts_it_disarmed_and_says_why(run):
    show = run.props("show-restarted")
    assert show["ActiveState"] == "active" and show["NRestarts"] == "1", show
    assert _status(run, "status-restarted")["state"] == "disarmed"
    journal = run.text("journal-stall")
    assert journal_lines(journal, r"ewbd\.service: Failed with result 'watchdog'"), journal
    assert journal_lines(journal, r"ewbd\.service: Scheduled restart job, restart counter is at 1")
    assert journal_lines(journal, r"ewbd ended: result=watchdog code=dumped status=ABRT|"
                                  r"ewbd ended: result=watchdog code=killed status=ABRT"), journal
    assert run.text("last-exit").split()[0] == "watchdog"                   # for the next instance to read
    new_pid = show["MainPID"]
    assert journal_lines(journal, rf"\[{new_pid}\]: .*state: disarmed: loop started"), journal
    # the killed instance's log: readable, armed before the stall (a killed writer: no footer required)
    logs = [json.loads(line) for line in run.text("logs-restart/control.json").splitlines()]
    assert len(logs) >= 2, logs                                             # read by the installed ewbd
    assert any(r.get("armed_messages") for r in logs), logs               # (the new instance's log may hold no chunk yet)


def test_the_start_limit_leaves_it_failed(run):
    show = run.props("show-limit")
    # systemd 252 keeps the last instance's result ("watchdog") when an automatic restart hits the
    # limit; a manual start would say "start-limit-hit"
    assert show["ActiveState"] == "failed" and show["Result"] in ("watchdog", "start-limit-hit"), show
    assert int(show["NRestarts"]) == START_LIMIT_BURST, show               # 1 start + 4 restarts + the refused one
    journal = run.text("journal-all")
    assert len(journal_lines(journal, r"ewbd\.service: Watchdog timeout")) == START_LIMIT_BURST
    assert journal_lines(journal, r"ewbd\.service: Start request repeated too quickly"), journal
