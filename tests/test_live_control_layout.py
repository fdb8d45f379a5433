"""The shipped layout's control strip (ewbd/tools/layout.py, foxglove/ewbd-layout.json): a red
E-stop button, arm, disarm and reset, a setpoint with its request to edit, the Parameters panel;
every service a panel calls is one the live view advertises (with live_control full; E-stop and
disarm with safe), and each panel's request is one the service takes."""
from __future__ import annotations

import json

import pytest

from ewbd.tools.layout import LAYOUT_FILE, _service, service_names
from tests.test_live_control import FoxgloveConsole, start_console_serve
from tests.test_mcaplog_foxglove import _node
from tests.test_serve import _stop, call


def _panels(node, kind: str) -> list[dict]:
    found = []
    if isinstance(node, dict):
        if node.get("type") == "panel" and node.get("panelType") == kind:
            found.append(node)
        for v in node.values():
            found += _panels(v, kind)
    elif isinstance(node, list):
        for v in node:
            found += _panels(v, kind)
    return found


def _calls() -> dict[str, dict]:
    layout = json.loads(LAYOUT_FILE.read_text())
    return {p["config"]["serviceName"]: p["config"] for p in _panels(layout, "ServiceCall")}


def test_the_control_strip():
    calls = _calls()
    assert set(calls) == {"ewb/estop", "ewb/arm", "ewb/disarm", "ewb/reset", "ewb/setpoint"}
    estop = calls["ewb/estop"]
    assert estop["buttonColor"] == "#c62828" and estop["buttonText"] == "E-STOP" and estop["editingMode"] is False
    for name in ("ewb/estop", "ewb/arm", "ewb/disarm", "ewb/reset"):  # one click, nothing to edit
        assert calls[name]["editingMode"] is False and json.loads(calls[name]["requestPayload"]) == {}
    assert calls["ewb/setpoint"]["editingMode"] is True
    assert json.loads(calls["ewb/setpoint"]["requestPayload"]) == {"value": 1000}
    assert len(_panels(json.loads(LAYOUT_FILE.read_text()), "Parameters")) == 1
    assert service_names(json.loads(LAYOUT_FILE.read_text())) == list(calls)
    with pytest.raises(ValueError, match="does not serve"):
        _service("ewb/launch")


def test_every_service_the_layout_calls_is_advertised_and_takes_its_request(tmp_path):
    node = _node()
    calls = _calls()
    proc, listener, sock, url = start_console_serve(tmp_path / "full", "full")
    try:
        fox = FoxgloveConsole(node, url)
        assert set(calls) <= set(fox.services), (sorted(calls), sorted(fox.services))
        # each panel's own request, in the order an operator presses them
        for name in ("ewb/arm", "ewb/setpoint", "ewb/disarm", "ewb/arm", "ewb/estop", "ewb/reset"):
            rep = fox.do("call", service=name, raw=calls[name]["requestPayload"])
            assert rep["ok"], (name, rep)
        assert call(sock, cmd="status")["state"] == "disarmed"
        fox.close()
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    proc, listener, sock, url = start_console_serve(tmp_path / "safe", "safe")
    try:
        fox = FoxgloveConsole(node, url)
        assert {"ewb/estop", "ewb/disarm"} <= set(fox.services)
        assert fox.do("call", service="ewb/estop", raw=calls["ewb/estop"]["requestPayload"])["ok"]
        fox.close()
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
