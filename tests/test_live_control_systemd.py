"""The console's E-stop under a real systemd (PID 1 in a User-Mode-Linux guest, tests/harness/systemd.py):
ewbd.service installed as README "Installing on a bench PC" says, with the live-view drop-in
(systemd/ewbd-live-view.conf) and service.live_control safe. ONE boot runs the scenario
(tests/harness/systemd/scenario-live-control.sh): armed at 1.5 kN over can0 by an operator of the
socket's group; then a user outside the group, whom the control socket refuses, presses E-stop in
Foxglove (@foxglove/ws-protocol's FoxgloveClient, tests/js/console_client.mjs): the brake stops --
PC_EStop on can0, the output off, the force to 0 N, the fault latched -- and the journal names the
Foxglove client. (The console has no authentication: what ewbd check warns of.)
"""
from __future__ import annotations

import json

import cantools
import pytest

from firmware_protocol import DBC_PATH
from tests.harness.fixtures import systemd_guest, unavailable  # noqa: F401  (fixture)
from tests.harness.systemd import GuestTimeout, SystemdHarnessError, journal_lines

FORCE_N = 1500.0


@pytest.fixture(scope="module")
def run(systemd_guest, tmp_path_factory):  # noqa: F811
    try:
        result = systemd_guest.run("live-control", tmp_path_factory.mktemp("sd-live-control"))
    except GuestTimeout as exc:  # it booted: a scenario that did not end is a failure, never a skip
        pytest.fail(str(exc), pytrace=False)
    except SystemdHarnessError as exc:
        unavailable(str(exc))
    print(f"[systemd] live-control scenario: {result.wall_s:.1f} s wall, guest phases {result.times}")
    return result


def _frames(run, name: str) -> list[dict]:
    db = cantools.database.load_file(str(DBC_PATH))
    msg = db.get_message_by_name(name)
    out = []
    for line in run.text("estop-bus.log").splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[2].startswith(f"{msg.frame_id:03X}#"):
            out.append(msg.decode(bytes.fromhex(parts[2].split("#")[1]), decode_choices=False))
    return out


def test_the_foxglove_estop_stops_the_brake_through_the_unit(run):
    assert run.rc("start") == 0, run.text("start")
    show = run.props("show-start")
    assert show["ActiveState"] == "active", show
    assert "/etc/systemd/system/ewbd.service.d/live-view.conf" in show["DropInPaths"], show
    assert run.rc("arm") == 0 and run.rc("setpoint") == 0 and run.rc("force") == 0, run.text("force")
    armed = json.loads(run.text("force").strip().splitlines()[-1])
    assert armed["state"] == "armed" and abs(armed["force_n"] - FORCE_N) <= 0.03 * FORCE_N, armed
    # bob is not in the socket's group: ewbctl cannot reach the daemon for him ...
    assert run.rc("ewbctl-bob") == 2 and "are you in the socket's group?" in run.text("ewbctl-bob")
    # ... the live view's E-stop can (no authentication): answered, latched
    lines = [json.loads(ln) for ln in run.text("foxglove-estop").splitlines() if ln.startswith("{")]
    ready, answer = lines[0], lines[1]
    assert ready["ready"] and {s["name"] for s in ready["services"]} == {"ewb/estop", "ewb/disarm", "ewb/status"}
    assert answer["ok"] and answer["response"] == {"ok": True, "state": "fault"}, answer
    assert run.rc("stopped") == 0, run.text("stopped")
    st = json.loads(run.text("stopped").strip().splitlines()[-1])
    assert st["state"] == "fault" and "E-stop" in st["fault"] and st["force_n"] < 100.0, st
    # on can0: PC_EStop active, and the driver commands after it with the output off
    estops = _frames(run, "PC_EStop")
    assert any(f["PcEStop_Active"] == 1 for f in estops), estops
    cmds = _frames(run, "PC_DriverCmd")
    assert cmds and cmds[-1]["Cmd_OutputEnable"] == 0 and cmds[-1]["Cmd_Voltage"] == 0, cmds[-3:]
    # the journal: the warning at start, the fault, and the call naming the Foxglove client
    journal = run.text("journal")
    assert journal_lines(journal, r"live_control safe: any process that reaches 127\.0\.0\.1:8765 can E-stop"), journal
    assert journal_lines(journal, r"fault: estop: E-stop requested by an operator"), journal
    assert journal_lines(journal, r"control: foxglove client \d+: estop: ok"), journal
    assert run.rc("stop") == 0, run.text("stop")
