"""The console's parts without a daemon (ewbd/service/console.py): the services per mode, a call's
payload as the control request's fields, the refusal foxglove-sdk shows, the rate budget, the call
log that never blocks a call, and the control link against a real ControlServer (reconnected after
the server closed it; an E-stop sent again, a setpoint not)."""
from __future__ import annotations

import threading
import time

import pytest

from ewbd.service.client import ClientError
from ewbd.service.console import (CallBudget, CallLog, ControlLink, MAX_LOG_LINES_PER_S, MAX_REQUEST_BYTES,
                                  refusal_type, request_body, services_for)
from ewbd.service.control import ControlServer
from ewbd.service.protocol import RequestError


def test_services_per_mode():
    assert services_for("off") == ()
    assert [s.name for s in services_for("safe")] == ["ewb/estop", "ewb/disarm", "ewb/status"]
    assert [s.name for s in services_for("full")] == ["ewb/estop", "ewb/disarm", "ewb/status", "ewb/arm",
                                                      "ewb/reset", "ewb/setpoint", "ewb/run"]
    with pytest.raises(ValueError, match="expected one of off, safe, full"):
        services_for("on")


@pytest.mark.parametrize("payload, encoding, error", [
    (b'{"value": NaN}', "json", "setpoint: malformed JSON: NaN is not valid JSON"),
    (b"[1, 2]", "json", "setpoint: request must be a JSON object, got list"),
    (b'{"value": 1, "origin": "me"}', "json", "setpoint: unknown keys ['origin'] (allowed: value)"),
    (b'{"id": 3}', "json", "setpoint: unknown keys ['id'] (allowed: value)"),
    (b"\xff", "json", "setpoint: malformed JSON: "),
    (b"{}", "cdr", "setpoint: request encoding 'cdr', expected json"),
    (b" " * (MAX_REQUEST_BYTES + 1), "json", f"setpoint: request of {MAX_REQUEST_BYTES + 1} bytes, longer than"),
])
def test_a_payload_that_is_not_a_request_is_refused(payload, encoding, error):
    with pytest.raises(RequestError) as exc:
        request_body("setpoint", encoding, payload)
    assert str(exc.value).startswith(error), str(exc.value)


def test_a_payload_is_the_requests_fields():
    assert request_body("estop", "json", b"") == {} and request_body("estop", "json", b"  \n") == {}
    assert request_body("setpoint", "json", b'{"value": 1000}') == {"value": 1000}
    # the protocol judges the fields (the daemon): an unknown one passes here
    assert request_body("setpoint", "json", b'{"force": 1}') == {"force": 1}


def test_a_refusal_reads_as_ewbctl_s_line():
    exc = refusal_type("arm")("cannot arm: no telemetry")
    assert type(exc).__qualname__ == "arm" and refusal_type("arm") is type(exc)  # one class per command
    assert f"{type(exc).__qualname__}: {exc}" == "arm: cannot arm: no telemetry"


def test_the_budget_refuses_beyond_its_burst_and_refills():
    b = CallBudget(rate_per_s=20.0, burst=3.0)
    assert [b.take() for _ in range(4)] == [True, True, True, False]
    time.sleep(0.2)  # at least 4 tokens' worth of time: refilled, up to the burst
    assert [b.take() for _ in range(4)] == [True, True, True, False]


def test_the_call_log_never_blocks_a_call_and_caps_its_lines():
    gate = threading.Event()
    written: list[str] = []

    def blocked(line: str) -> None:  # a stderr nobody reads
        gate.wait()
        written.append(line)
    log = CallLog(blocked)
    t0 = time.monotonic()
    for i in range(1000):
        log.call("foxglove client 1", "ewb/status", {"ok": True})
    took_s = time.monotonic() - t0
    assert took_s < 1.0 and log.calls == 1000, took_s  # never waited for the writer
    gate.set()
    deadline = time.monotonic() + 10
    while len(written) < MAX_LOG_LINES_PER_S and time.monotonic() < deadline:
        time.sleep(0.01)
    # at most the cap a second shown (the calls spanned one or two seconds), the rest counted
    assert MAX_LOG_LINES_PER_S <= len(written) <= 2 * MAX_LOG_LINES_PER_S + 1, len(written)
    assert written[0] == "ewbd live: foxglove client 1: ewb/status: ok"
    log.call("foxglove client 2", "ewb/arm", {"ok": False, "error": "cannot arm: x"}, show=False)
    assert log.refused == 1 and log.calls == 1001


def test_the_link_reconnects_after_the_server_closed_it(tmp_path):
    seen: list[dict] = []

    def handler(req: dict) -> dict:
        seen.append(req)
        return {"ok": True, "cmd": req["cmd"]}
    path = str(tmp_path / "ctl.sock")
    with ControlServer(path, handler, client_timeout_s=0.3):
        link = ControlLink(path, timeout_s=5.0, keepalive_s=0.1)
        assert link.call({"cmd": "status"}, retry=True)["ok"]
        time.sleep(0.8)  # idle past client_timeout_s: the server has closed it
        assert link.call({"cmd": "estop"}, retry=True) == {"ok": True, "cmd": "estop"}  # sent again
        time.sleep(0.8)
        with pytest.raises(ClientError):  # not sent again: it may have been applied
            link.call({"cmd": "setpoint", "value": 1.0}, retry=False)
        assert link.call({"cmd": "setpoint", "value": 1.0}, retry=False)["ok"]  # a fresh connection
        # the keepalive: a status whenever the link has been quiet for keepalive_s
        n0 = len(seen)
        for _ in range(8):
            time.sleep(0.1)
            link.keepalive()
        n = len(seen)
        assert n - n0 >= 1 and all(r["cmd"] == "status" for r in seen[n0:n]), seen[n0:n]
        assert link.call({"cmd": "disarm"}, retry=False)["ok"] and len(seen) == n + 1
        link.close()
    assert [r["cmd"] for r in seen[:3]] == ["status", "estop", "setpoint"]


def test_estop_and_disarm_never_wait_for_the_budget_a_flood_exhausts(tmp_path):
    """The control server's urgent path: E-stop and disarm take from a budget of their own, so a
    client that has spent the shared one (here 10 requests/s, bursts of 1) delays neither."""
    import socket as socketlib

    from ewbd.service.client import ControlClient
    from ewbd.service.protocol import URGENT
    seen: list[str] = []

    def handler(req: dict) -> dict:
        seen.append(req["cmd"])
        return {"ok": True}
    path = str(tmp_path / "ctl.sock")
    with ControlServer(path, handler, max_requests_per_s=10.0, max_requests_per_round=1, urgent=URGENT):
        flood = socketlib.socket(socketlib.AF_UNIX, socketlib.SOCK_STREAM)
        flood.connect(path)
        flood.sendall(b'{"cmd": "status"}\n' * 20)  # two seconds' worth of the shared budget
        time.sleep(0.3)
        with ControlClient(path) as c:
            assert c.call({"cmd": "estop"}) == {"ok": True} and c.call({"cmd": "disarm"}) == {"ok": True}
        flood.close()
    # both handled while most of the flood still waited for the budget
    assert seen.index("estop") < 8 and seen.index("disarm") < 8, seen


def test_the_daemon_logs_a_call_with_an_origin_and_refuses_a_bad_one():
    """Service.handle's audit: a malformed request naming an origin is still refused by the protocol
    (not an internal error), and an origin must be printable text of at most 64 characters."""
    from ewbd.service.protocol import Limits, validate_request
    assert validate_request({"cmd": "arm", "origin": "foxglove client 7"}, Limits()).origin == "foxglove client 7"
    assert validate_request({"cmd": "arm"}, Limits()).origin is None
    for bad in ("", "x" * 65, "tab\there", 3):
        with pytest.raises(RequestError, match="origin: expected printable text of 1..64 characters"):
            validate_request({"cmd": "arm", "origin": bad}, Limits())
    with pytest.raises(RequestError, match="cmd: expected a string"):
        validate_request({"cmd": [1], "origin": "foxglove client 7"}, Limits())
