"""ewbd.service under a real systemd (PID 1 in a User-Mode-Linux guest, tests/harness/systemd.py),
installed as README "Installing on a bench PC" says, with the firmware-sim as its own unit on can0.

ONE boot runs the whole scenario (tests/harness/systemd/scenario-service.sh, ~75 s); the tests
below each judge one part of it from the files the scenario wrote: `systemctl show` properties,
`systemctl status`, the journal, the socket's mode and owner, the force, the bus (candump of
can0 during the stop) and the MCAP files copied out of /var/log/ewbd. The guest's rate, arming
gate and CAN timeouts come from its measured speed (install.sh, tests/harness/speed.py).
"""
from __future__ import annotations

import json
import re
from datetime import datetime, timezone

import cantools
import pytest

from firmware_protocol import DBC_PATH
from tests.harness.fixtures import systemd_guest, unavailable  # noqa: F401  (fixture)
from tests.harness.systemd import GuestTimeout, SystemdHarnessError, journal_lines

FORCE_N = 2000.0
FORCE_DEL_N = 1000.0
TIMEOUT_STOP_S = 15.0  # TimeoutStopSec= of systemd/ewbd.service


@pytest.fixture(scope="module")
def run(systemd_guest, tmp_path_factory):  # noqa: F811
    try:
        result = systemd_guest.run("service", tmp_path_factory.mktemp("sd-service"))
    except GuestTimeout as exc:  # it booted: a scenario that did not end is a failure, never a skip
        pytest.fail(str(exc), pytrace=False)
    except SystemdHarnessError as exc:
        unavailable(str(exc))
    print(f"[systemd] service scenario: {result.wall_s:.1f} s wall, guest phases {result.times}")
    return result


def _newest_log(run, logs_dir: str) -> dict:
    """The newest MCAP of a copy of /var/log/ewbd as the installed ewbd's own reader saw it in the
    guest (tests/harness/systemd/last_control.py): complete?, the last /ewb/control message."""
    rows = [json.loads(line) for line in run.text(f"{logs_dir}/control.json").splitlines()]
    assert rows, run.text(f"{logs_dir}/control.err")
    newest = max(rows, key=lambda r: r["file"])  # names carry the UTC start time
    assert not newest["truncated"], newest
    return newest


def test_installed_as_the_readme_says(run):
    assert "is-system-running: running" in run.text("boot.txt")
    inside = run.text("inside.txt")
    assert "INSTALL-FAILED" not in inside, inside
    assert "Creating user 'ewbd'" in inside  # systemd-sysusers from the shipped sysusers.d file
    assert "brake factor" in run.text("design.txt")  # `ewbd design --config /etc/ewbd/ewbd.yaml`
    fw = run.props("fwsim-show")
    assert fw["ActiveState"] == "active" and fw["DynamicUser"] == "yes"


def _loop_started_ns(run, logs_dir: str) -> int:
    """The first instance's loop start (its first tick's deadline), from the oldest MCAP of a copy of
    /var/log/ewbd (tests/harness/systemd/last_control.py), ns since the epoch."""
    rows = [json.loads(line) for line in run.text(f"{logs_dir}/control.json").splitlines()]
    started = [r for r in sorted(rows, key=lambda r: r["file"]) if r.get("loop_started_ns") is not None]
    assert started, rows
    return int(started[0]["loop_started_ns"])


def test_active_only_after_ready(run):
    assert run.rc("start-time") == 0, run.text("start-time")
    states = [line.split()[1] for line in run.text("states-during-start").splitlines() if len(line.split()) == 2]
    assert "activating" in states, states            # systemctl waited while the unit was activating...
    show = run.props("show-after-start")
    assert show["ActiveState"] == "active" and show["SubState"] == "running"  # ... and returned once active
    assert show["Type"] == "notify" and show["NotifyAccess"] == "main" and show["WatchdogUSec"] == "2s"
    assert show["User"] == "ewbd" and show["Group"] == "ewbd" and show["UnitFileState"] == "enabled"
    assert show["StatusText"].startswith("disarmed"), show["StatusText"]  # sent with READY=1
    journal = run.text("journal-first")
    started = journal_lines(journal, r"systemd\[1\]: Started ewbd\.service")
    loop = journal_lines(journal, rf"ewbd\[{show['MainPID']}\]: .*loop started")
    assert started and loop, journal
    # the loop ticked before systemd said active: systemd's own record of entering "active" (to the
    # microsecond) against the loop's first tick as the MCAP holds it, both on the guest's realtime
    # clock (the journal's order of the two lines is no proof: the loop's line is printed by another
    # thread, and once came 42 ms after systemd's)
    stamp = run.props("active-enter")["ActiveEnterTimestamp"]
    active_ns = round(datetime.strptime(stamp, "%a %Y-%m-%d %H:%M:%S.%f UTC").replace(tzinfo=timezone.utc)
                      .timestamp() * 1e6) * 1000
    first_tick_ns = _loop_started_ns(run, "logs-stop")
    assert first_tick_ns <= active_ns, (first_tick_ns, stamp, (active_ns - first_tick_ns) * 1e-6)
    assert int(show["ActiveEnterTimestampMonotonic"]) > int(show["ExecMainStartTimestampMonotonic"])


def test_status_line_in_systemctl_status(run):
    rate_hz = run.speed_edit()["loop"]["rate_hz"]  # this guest's (tests/harness/speed.py)
    assert re.search(rf'Status: "disarmed; {rate_hz:g} Hz; tick \d+; overruns \d+; setpoint 0 N; log ewbd-\S+\.mcap"',
                     run.text("status-after-start")), run.text("status-after-start")
    assert re.search(rf'Status: "armed; {rate_hz:g} Hz; tick \d+; overruns \d+; setpoint 2000 N; log ewbd-\S+\.mcap"',
                     run.text("status-armed")), run.text("status-armed")


def test_realtime_settings_apply_in_the_sandbox(run):
    # the example config: the loop thread SCHED_FIFO 80 (on the guest's CPU 0), mlockall
    rows = [ln.split() for ln in run.text("threads").splitlines() if ln.strip()]
    fifo = [r for r in rows if r[1] == "FF"]
    assert len(fifo) == 1 and fifo[0][2] == "80" and fifo[0][3] == "0", rows  # the loop thread only
    locked_kb = int(run.text("vmlck").split()[1])
    assert locked_kb > 10_000, run.text("vmlck")
    assert not journal_lines(run.text("journal-first"), r"realtime: .* not "), "a real-time setting was refused"


def test_socket_mode_owner_and_operators(run):
    assert run.text("sock").strip() == "srw-rw---- ewbd ewbd"
    assert run.rc("ewbctl-alice") == 0, run.text("ewbctl-alice")           # alice is in group ewbd
    assert re.search(r"state\s+disarmed", run.text("ewbctl-alice"))
    assert run.rc("ewbctl-bob") == 2, run.text("ewbctl-bob")               # bob is not
    assert "Permission denied" in run.text("ewbctl-bob")


def test_arm_then_setpoint_reach_the_force_over_can0(run):
    assert run.rc("arm") == 0, run.text("arm")
    assert re.search(r"state\s+armed", run.text("arm")) and re.search(r"setpoint_n\s+0\b", run.text("arm"))
    assert run.rc("setpoint") == 0, run.text("setpoint")
    assert run.rc("force") == 0, run.text("force")
    st = json.loads(run.text("force").strip().splitlines()[-1])
    assert st["backend"] == "socketcan" and st["state"] == "armed" and st["faults"] == {}
    assert abs(st["force_n"] - FORCE_N) <= 0.02 * FORCE_N, st
    # the commands went over can0: candump of can0 holds PC_DriverCmd frames with the output on
    cmds = _driver_commands(run)
    assert any(c["Cmd_OutputEnable"] == 1 and c["Cmd_Voltage"] != 0 for c in cmds[:-1]), cmds[:5]


def _driver_commands(run) -> list[dict]:
    db = cantools.database.load_file(str(DBC_PATH))
    msg = db.get_message_by_name("PC_DriverCmd")
    out = []
    for line in run.text("stop-bus.log").splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[2].startswith(f"{msg.frame_id:03X}#"):
            out.append(msg.decode(bytes.fromhex(parts[2].split("#")[1]), decode_choices=False))
    assert out, "no PC_DriverCmd on can0 during the stop"
    return out


def test_stop_ends_in_the_safe_state_within_timeout_stop_sec(run):
    t0, t1, rc = run.text("stop-time").split()
    assert rc == "rc=0"
    stop_s = float(t1) - float(t0)
    assert stop_s < TIMEOUT_STOP_S, stop_s
    assert run.props("show-after-start")["TimeoutStopUSec"] == "15s"
    show = run.props("show-after-stop")
    assert (show["ActiveState"], show["Result"], show["ExecMainStatus"]) == ("inactive", "success", "0"), show
    assert run.text("last-exit").split() == ["success", "exited", "0"]     # ExecStopPost= of the unit
    journal = run.text("journal-first")
    assert journal_lines(journal, r"stopped by SIGTERM; safe state commanded"), journal
    assert journal_lines(journal, r"ewbd serve: stopped \(SIGTERM\)")
    # on the bus: the last command is 0 V with the output disabled
    last = _driver_commands(run)[-1]
    assert last["Cmd_Voltage"] == 0 and last["Cmd_OutputEnable"] == 0, last
    # in the log: complete (footer), armed at 2 kN before, and the last command is the safe state
    final = _newest_log(run, "logs-stop")
    assert final["armed_messages"] > 0 and final["max_setpoint_n"] == FORCE_N, final
    assert final["last"]["voltage_cmd_v"] == 0 and final["last"]["output_enabled"] is False, final


def test_log_rotation_and_retention_in_the_sandbox(run):
    before, after = run.text("logs-before-rotate"), run.text("logs-after-rotate")
    assert "ewbd-20200101T000000.000000Z.mcap" in before
    assert "ewbd-20200101T000000.000000Z.mcap" not in after                # older than log_keep_days: deleted
    new = [ln for ln in after.splitlines() if re.search(r"ewbd-2\d{7}T\d{6}\.\d{6}Z\.mcap$", ln)]
    assert len(new) >= 2, after                                            # the rotated-away file and the new one
    assert all(ln.startswith("-rw-r----- 1 ewbd ewbd") for ln in new), new  # UMask=0027, User=ewbd
    assert journal_lines(run.text("journal-first"), r"log: rotated to ewbd-")


def _exposure(text: str) -> tuple[str, set[str]]:
    m = re.search(r"Overall exposure level for ewbd\.service: (\d+\.\d+) (\w+)", text)
    assert m, text
    rows = {re.sub(r"\s+", " ", ln.strip()) for ln in text.splitlines() if ln.strip()[:1] in ("✓", "✗")}
    return f"{m.group(1)} {m.group(2)}", rows


def test_security_of_the_running_unit_equals_the_offline_check(run):
    online, offline = _exposure(run.text("security-online")), _exposure(run.text("security-offline"))
    assert online[0] == offline[0], (online[0], offline[0])
    assert online[1] == offline[1], online[1] ^ offline[1]
    assert float(online[0].split()[0]) <= 2.5


def test_networkd_creates_vcan0_from_the_shipped_files(run):
    st = run.text("networkctl-vcan0")
    assert "Network File: /etc/systemd/network/80-vcan0.network" in st, st
    assert re.search(r"State: carrier \(configured\)", st) and re.search(r"Kind: vcan", st)
    assert "vcan0: netdev ready" in st                      # created by networkd from 80-vcan0.netdev
    link = run.text("iplink-vcan0")
    assert re.search(r"vcan0: <[^>]*\bUP\b", link) and "\n    vcan " in link, link


def test_can0_files_applied_where_no_bitrate_can_be_set(run):
    st = run.text("networkctl-can0")
    assert "Link File: /etc/systemd/network/80-can0.link" in st, st
    assert "Network File: /etc/systemd/network/80-can0.network" in st
    assert re.search(r"State: carrier \(configured\)", st)  # the [CAN] section does not apply to a vcan
    assert re.search(r"can0: <[^>]*\bUP\b.* qlen 64\b", run.text("iplink-can0"))  # TransmitQueueLength=64
    assert run.rc("verify") == 0 and run.text("verify").strip() == "", run.text("verify")


def test_can0_removed_stops_the_service_in_the_safe_state(run):
    assert run.rc("arm-for-del") == 0 and run.rc("force-for-del") == 0, run.text("force-for-del")
    show = run.props("show-after-del")
    # stopped either way the race goes: BindsTo= stops it, or the loop sees ENODEV first and exits
    assert show["ActiveState"] in ("inactive", "failed") and show["SubState"] in ("dead", "failed"), show
    assert run.props("fwsim-after-del")["ActiveState"] == "inactive"  # BindsTo= stopped the firmware-sim too
    journal = run.text("journal-del")
    assert journal_lines(journal, r"Stopp(ing|ed) ewbd(-firmware-sim)?\.service"), journal
    assert not journal_lines(journal, r"ewbd\.service: Scheduled restart job"), journal  # no restart without can0
    final = _newest_log(run, "logs-del")
    assert final["armed_messages"] > 0 and final["max_setpoint_n"] == FORCE_DEL_N, final
    assert final["last"]["voltage_cmd_v"] == 0 and final["last"]["output_enabled"] is False, final


def test_can0_back_and_starting_again_works(run):
    assert run.rc("start-after-readd") == 0, run.text("start-after-readd")
    assert run.rc("arm-after-readd") == 0, run.text("arm-after-readd")
    show = run.props("show-after-readd")
    assert show["ActiveState"] == "active" and show["NRestarts"] == "0", show
    st = json.loads(run.text("status-after-readd"))
    assert st["state"] == "armed" and st["setpoint_n"] == 0
