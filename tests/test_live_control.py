"""The operator console on the live view (service.live_control), with Foxglove's own client library:
@foxglove/ws-protocol's FoxgloveClient (tests/js/console_client.mjs) calls the services and sets the
parameters of a real `ewbd serve`; each answer is compared with what ewbctl's request gets from the
same daemon (the live view is a thin client of the control socket: the same validation, refusals
and log events, the Foxglove client named as the origin).
"""
from __future__ import annotations

import json
import re
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from ewbd.loop.runner import INFO, WARNING
from ewbd.mcaplog.reader import read_log
from ewbd.service.console import CALLS_PER_S, SERVICES
from ewbd.service.console_params import READ_ONLY
from tests.harness.speed import arm_gate_settings, nested
from tests.test_live import NICE
from tests.test_mcaplog_foxglove import JS, _node
from tests.test_serve import _start, _stop, arm, call

ROOT = Path(__file__).resolve().parents[1]
FULL = {s.name for s in SERVICES}
SAFE = {"ewb/estop", "ewb/disarm", "ewb/status"}
EWBD = [sys.executable, "-m", "ewbd"]


class FoxgloveConsole:
    """One Foxglove client (a node process running tests/js/console_client.mjs): ``do(op, ...)``
    sends one command and returns its answer."""

    def __init__(self, node: str, url: str, nice: list[str] = NICE):
        self.proc = subprocess.Popen([*nice, node, str(JS / "console_client.mjs"), url], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.ready = self._next(60)
        assert self.ready.get("ready"), self.ready
        self.services = {s["name"]: s for s in self.ready["services"]}
        self.capabilities = self.ready["serverInfo"]["capabilities"]
        self.pushes: list[dict] = []
        self.statuses: list[dict] = []
        self._next_call_s = 0.0

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(json.loads(line))
        self._lines.put({"eof": True, "stderr": self.proc.stderr.read()})

    def _next(self, timeout_s: float) -> dict:
        try:
            return self._lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"the Foxglove client did not answer within {timeout_s} s") from None

    def do(self, op: str, timeout_s: float = 60, **kw) -> dict:
        if op == "set" or (op == "call" and kw.get("service") not in ("ewb/estop", "ewb/disarm")):
            # an operator's pace: the live view forwards at most CALLS_PER_S of these ("busy" beyond)
            time.sleep(max(0.0, self._next_call_s - time.monotonic()))
            self._next_call_s = time.monotonic() + 1.0 / CALLS_PER_S
        self.proc.stdin.write(json.dumps({"op": op, **kw}) + "\n")
        self.proc.stdin.flush()
        return self._next(timeout_s)

    def events(self) -> None:
        """The pushes and status messages since the last call, kept in ``pushes`` and ``statuses``."""
        got = self.do("events")
        self.pushes += got["pushed"]
        self.statuses += got["status"]

    def call(self, service: str, request: dict | None = None, **kw) -> dict:
        return self.do("call", service=service, request=request or {}, **kw)

    def close(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


def live_config(mode: str, extra: dict | None = None) -> str:
    """The `service:` lines (after _start's own) and sections of a serve with the live view and
    ``mode``; the arming gate open (the tests judge the console, not the host's punctuality)."""
    service = f"  live_view: true\n  live_port: 0\n  live_control: {mode}\n"
    other = {"loop": {**nested(arm_gate_settings(None))["loop"]}, **(extra or {})}
    return service + yaml.safe_dump(other)


def start_console_serve(tmp_path: Path, mode: str, extra: dict | None = None, service_extra: str = ""):
    """`ewbd serve` with the live view and live_control ``mode``: (proc, listener, sock, url)."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    proc, listener, sock = _start(tmp_path, service_extra + live_config(mode, extra))
    url = call(sock, cmd="status")["live_view"]
    assert url and url.startswith("ws://127.0.0.1:"), url
    return proc, listener, sock, url


def daemon_refusal(sock: str, req: dict) -> str:
    """What ewbctl's request gets from the daemon: its one-line error (the request must be refused)."""
    rep = call(sock, **req)
    assert rep["ok"] is False, rep
    return rep["error"]


def control_events(tmp_path: Path) -> list[tuple[int, str]]:
    return [(e.level, e.message) for log in sorted((tmp_path / "logs").glob("ewbd-*.mcap"))
            for e in read_log(log).events if e.name == "control"]


# ---------------------------------------------------------------------------------------------- modes
def test_off_advertises_nothing_and_safe_only_the_fail_safe_services(tmp_path):
    node = _node()
    proc, listener, sock, url = start_console_serve(tmp_path / "off", "off")
    try:
        fox = FoxgloveConsole(node, url)
        assert fox.capabilities == [] and fox.services == {}, fox.ready  # as without live_control
        fox.close()
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    assert "live_control" not in err and "ewbd live:" not in err

    proc, listener, sock, url = start_console_serve(tmp_path / "safe", "safe")
    try:
        fox = FoxgloveConsole(node, url)
        assert fox.capabilities == ["services"] and set(fox.services) == SAFE, fox.ready
        for name, svc in fox.services.items():  # JSON both ways, a JSON Schema for each
            assert svc["request"]["encoding"] == "json" and svc["request"]["schemaEncoding"] == "jsonschema"
            assert json.loads(svc["request"]["schema"])["type"] == "object"
            assert json.loads(svc["response"]["schema"])["required"] == ["ok"], name
        st = fox.call("ewb/status")
        assert st["ok"] and st["response"]["state"] == "disarmed" and st["response"]["live_view"] == url, st
        assert fox.call("ewb/estop")["response"] == {"ok": True, "state": "fault"}
        assert call(sock, cmd="status")["state"] == "fault"
        assert fox.call("ewb/disarm")["response"] == {"ok": True, "state": "fault"}  # latched: reset first
        assert fox.call("ewb/arm") == {"ok": False, "error": "no service ewb/arm advertised", "ms": 0}
        fox.close()
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    assert "ewbd: live_control safe: any process that reaches 127.0.0.1:" in err
    assert "can E-stop and disarm the brake (foxglove-sdk's server has no authentication)" in err


def test_ewbd_run_gets_no_control(tmp_path):
    """`ewbd run` has no control socket: its live view advertises nothing, whatever service.live_control says."""
    from tests.test_live import _start_run
    node = _node()
    gate = [a for k, v in arm_gate_settings(None).items() for a in ("--set", f"{k}={v}")]
    proc, url = _start_run(tmp_path / "run.mcap", 4.0, "--set", "service.live_view=true",
                           "--set", "service.live_control=full", *gate)
    try:
        fox = FoxgloveConsole(node, url)
        assert fox.capabilities == [] and fox.services == {}, fox.ready
        fox.close()
    finally:
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err


def test_control_binds_to_loopback_only_unless_allowed(tmp_path):
    cfg = tmp_path / "ewbd.yaml"
    cfg.write_text(f"logging:\n  directory: {tmp_path / 'logs'}\nservice:\n  socket: {tmp_path / 'ctl.sock'}\n"
                   "  live_view: true\n  live_host: 0.0.0.0\n  live_control: full\n")
    cp = subprocess.run([*EWBD, "serve", "--config", str(cfg)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert cp.returncode == 2 and len(cp.stderr.strip().splitlines()) == 1, cp.stderr
    assert "live_host 0.0.0.0: the live view binds to loopback only" in cp.stderr, cp.stderr
    assert "live_control_remote: true" in cp.stderr and "SSH port forwarding" in cp.stderr
    assert not (tmp_path / "logs").exists() and not (tmp_path / "ctl.sock").exists()
    from ewbd.config import load_config
    ok = load_config(cfg, ["service.live_control_remote=true"])[0].service
    assert ok.live_host == "0.0.0.0" and ok.live_control == "full"
    for host in ("127.0.0.1", "127.3.2.1", "::1", "localhost"):
        assert load_config(cfg, [f"service.live_host={host}"])[0].service.live_host == host
    cp = subprocess.run([*EWBD, "serve", "--config", str(cfg), "--set", "service.live_view=false",
                         "--set", "service.live_host=127.0.0.1"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert cp.returncode == 2 and "live_control full needs live_view: true" in cp.stderr, cp.stderr



# ---------------------------------------------------------------------------------------------- services
def _origin(events: list[tuple[int, str]]) -> str:
    """The origin the live view gave (the Foxglove client's id; foxglove-sdk gives no address)."""
    origins = {m.split(": ", 1)[0] for _, m in events}
    assert len(origins) == 1 and re.fullmatch(r"foxglove client \d+", next(iter(origins))), origins
    return origins.pop()


def _refused_as_ewbctl(fox: FoxgloveConsole, sock: str, service: str, body: dict) -> str:
    """The call is refused with the daemon's own one-line reason for the same request from ewbctl
    (foxglove-sdk shows it as "COMMAND: reason", ewbctl as "ewbctl: COMMAND: reason")."""
    cmd = service.split("/", 1)[1]
    expected = daemon_refusal(sock, {"cmd": cmd, **body})
    got = fox.call(service, body)
    assert got["ok"] is False and got["error"] == f"{cmd}: {expected}", (got, expected)
    return expected


def _refusals(fox: FoxgloveConsole, sock: str) -> None:
    """Refused while disarmed, each with ewbctl's reason; the call's payload checked; nothing changes."""
    _refused_as_ewbctl(fox, sock, "ewb/setpoint", {"value": 1000.0})
    _refused_as_ewbctl(fox, sock, "ewb/run", {"profile": "step:3000@0.5"})
    _refused_as_ewbctl(fox, sock, "ewb/reset", {})
    for service in ("ewb/estop", "ewb/disarm", "ewb/status", "ewb/arm"):  # the protocol's own checks
        _refused_as_ewbctl(fox, sock, service, {"value": 1})
    # what only the live view sees: the call's payload (the protocol's field names, no other)
    bad = fox.do("call", service="ewb/setpoint", raw="{nope")
    assert bad["ok"] is False and bad["error"].startswith("setpoint: setpoint: malformed JSON: "), bad
    assert fox.call("ewb/setpoint", {"cmd": "arm"})["error"] == \
        "setpoint: setpoint: unknown keys ['cmd'] (allowed: value)"
    assert fox.do("call", service="ewb/arm", raw="[1]")["error"] == \
        "arm: arm: request must be a JSON object, got list"
    big = json.dumps({"profile": {"points": [[i * 1e-3, 1000.0] for i in range(8000)]}})
    assert fox.do("call", service="ewb/run", raw=big)["error"] == \
        f"run: run: request of {len(big)} bytes, longer than 65536 bytes"
    assert call(sock, cmd="status")["state"] == "disarmed"


def _successes(fox: FoxgloveConsole, sock: str) -> None:
    """Each service as an operator uses it, each answer the daemon's reply."""
    assert fox.call("ewb/arm")["response"] == {"ok": True, "state": "armed", "setpoint_n": 0.0}
    assert fox.call("ewb/arm")["response"] == {"ok": True, "state": "armed", "message": "already armed"}
    assert fox.call("ewb/setpoint", {"value": 1500})["response"] == {"ok": True, "setpoint_n": 1500.0}
    assert call(sock, cmd="status")["setpoint_n"] == 1500.0
    _refused_as_ewbctl(fox, sock, "ewb/setpoint", {"value": 20000.0})  # beyond service.max_setpoint_n
    rep = fox.call("ewb/run", {"profile": "step:2000@0.2"})["response"]
    assert rep == {"ok": True, "profile": "step:2000@0.2", "duration_s": rep["duration_s"]}, rep
    table = {"points": [[0.0, 0.0], [0.5, 1200.0]], "name": "ramp.yaml"}
    assert fox.call("ewb/run", {"profile": table})["response"]["profile"] == "ramp.yaml"
    _refused_as_ewbctl(fox, sock, "ewb/run", {"profile": "/etc/passwd"})  # never a path on the daemon's side
    st = fox.call("ewb/status")["response"]
    assert st["state"] == "armed" and set(st) == set(call(sock, cmd="status")), st
    assert fox.call("ewb/disarm")["response"] == {"ok": True, "state": "disarmed"}
    assert fox.call("ewb/arm")["ok"]
    assert fox.call("ewb/estop")["response"] == {"ok": True, "state": "fault"}
    st = call(sock, cmd="status")
    assert st["state"] == "fault" and "E-stop" in st["fault"] and st["setpoint_n"] == 0.0, st
    _refused_as_ewbctl(fox, sock, "ewb/arm", {})  # latched until reset
    assert fox.call("ewb/reset")["response"] == {"ok": True, "state": "disarmed"}


def test_every_service_succeeds_and_is_refused(tmp_path):
    node = _node()
    proc, listener, sock, url = start_console_serve(tmp_path, "full")
    try:
        fox = FoxgloveConsole(node, url)
        assert set(fox.services) == FULL and fox.capabilities == ["services", "parameters", "parametersSubscribe"]
        _refusals(fox, sock)
        _successes(fox, sock)
        fox.close()
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    # every call that changes something is in the log, naming the client, with its answer; reads are not
    events = control_events(tmp_path)
    origin = _origin(events)
    text = [m for _, m in events]
    for line in (f"{origin}: arm: ok", f'{origin}: setpoint {{"value":1500}}: ok', f"{origin}: estop: ok",
                 f"{origin}: disarm: ok", f"{origin}: reset: ok", f'{origin}: run {{"profile":"step:2000@0.2"}}: ok',
                 f'{origin}: setpoint {{"value":1000}}: refused: setpoint refused: the loop is disarmed; arm first '
                 "(after arm the setpoint is 0 N until one is sent)"):
        assert line in text, (line, text)
    assert all(level == (INFO if m.endswith(": ok") else WARNING) for level, m in events), events
    assert not any(m.startswith(f"{origin}: status") for m in text)
    # the journal: the daemon's event line for each of those; the live view's own line for the reads
    # and for the calls that never reached the daemon
    for line in (f"control: {origin}: estop: ok", f"ewbd live: {origin}: ewb/status: ok",
                 f"ewbd live: {origin}: ewb/arm: refused: arm: request must be a JSON object, got list"):
        assert line in err, (line, err)
    assert f"ewbd live: {origin}: ewb/estop" not in err


# ---------------------------------------------------------------------------------------------- parameters
def _values(params: list[dict]) -> dict:
    return {p["name"]: p["value"] for p in params}


def _pushed(fox: FoxgloveConsole, name: str, value, within_s: float = 10.0) -> float:
    """When (time.time()) ``fox`` was first pushed ``name`` = ``value`` (from now on), waiting for
    it up to ``within_s``."""
    seen = len(fox.pushes)
    end = time.monotonic() + within_s
    while time.monotonic() < end:
        fox.events()
        for push in fox.pushes[seen:]:
            if _values(push["parameters"]).get(name) == value:
                return push["at_ms"] / 1000.0
        time.sleep(0.02)
    raise AssertionError(f"{name} = {value!r} was not pushed within {within_s} s: {fox.pushes[seen:]}")


def _warned(fox: FoxgloveConsole, text: str, within_s: float = 10.0) -> dict:
    """The status message (any so far) with ``text``, waiting for it up to ``within_s``."""
    end = time.monotonic() + within_s
    while time.monotonic() < end:
        fox.events()
        hits = [s for s in fox.statuses if text in s["message"]]
        if hits:
            return hits[0]
        time.sleep(0.02)
    raise AssertionError(f"no status message with {text!r}: {fox.statuses}")


def _until(ok, within_s: float = 10.0) -> None:
    end = time.monotonic() + within_s
    while not ok():
        assert time.monotonic() < end, f"not within {within_s} s"
        time.sleep(0.01)


def _daemon_kp(sock: str) -> float:
    return call(sock, cmd="parameters")["controller"]["kp"]


def _get_all(fox: FoxgloveConsole, sock: str) -> dict:
    """The parameters a client gets: every settable key with a value (a null one, the default
    tracking_time_s, has none to show) at the daemon's value, and the read-only ones."""
    daemon = call(sock, cmd="parameters")
    got = _values(fox.do("get", names=[])["parameters"])
    valued = {k for k in daemon["settable"] if daemon["controller"][k.split(".", 1)[1]] is not None}
    assert set(got) == valued | set(READ_ONLY) and len(valued) >= 7, got
    assert all(got[k] == daemon["controller"][k.split(".", 1)[1]] for k in valued), (got, daemon)
    assert (got["state"], got["fault"], got["backend"], got["loop.rate_hz"]) == ("disarmed", "none", "sim", 1000)
    assert _values(fox.do("get", names=["controller.kd"])["parameters"]) == {"controller.kd": got["controller.kd"]}
    return daemon["settable"]


def _set_in_and_out_of_range(fox: FoxgloveConsole, other: FoxgloveConsole, sock: str, settable: dict):
    """In range: the new value, applied exactly, pushed to the other client. Out of range, not a
    number, read-only or unknown: the unchanged value and the reason as a warning. (kp, bad value, reason)"""
    kp = 4.123456789012345e-4
    rep = fox.do("set", parameters=[{"name": "controller.kp", "value": kp}])
    assert rep["parameters"] == [{"name": "controller.kp", "type": "float64", "value": kp}], rep
    _pushed(other, "controller.kp", kp)
    _until(lambda: _daemon_kp(sock) == kp)  # the answer is the daemon's validation's; the apply follows
    bad = settable["controller.kp"][1] * 10
    reason = daemon_refusal(sock, {"cmd": "set", "key": "controller.kp", "value": bad})
    rep = fox.do("set", parameters=[{"name": "controller.kp", "value": bad}])
    assert _values(rep["parameters"]) == {"controller.kp": kp}, rep
    warning = _warned(fox, reason)
    assert warning["level"] == 1 and f"controller.kp unchanged at {kp!r}" in warning["message"], warning
    for value, why in (("fast", "set controller.kp: expected a number, got str"),
                       (True, "set controller.kp: expected a number, got bool")):
        rep = fox.do("set", parameters=[{"name": "controller.kp", "value": value}])
        assert _values(rep["parameters"]) == {"controller.kp": kp}, rep
        _warned(fox, why)
    rep = fox.do("set", parameters=[{"name": "state", "value": "disarmed"}, {"name": "nope", "value": 1.0}])
    assert _values(rep["parameters"]) == {"state": "armed"}, rep
    _warned(fox, "set state: read-only; state unchanged at 'armed'")
    _warned(fox, "set nope: not a parameter of ewbd")
    assert _daemon_kp(sock) == kp and call(sock, cmd="status")["state"] == "armed"
    return kp, bad, reason


def _changes_pushed(other: FoxgloveConsole, sock: str, tmp_path: Path) -> None:
    """A change by ewbctl set or ewbctl gains reaches the subscribed client within 0.5 s (two polls);
    the read-only state follows the loop."""
    from ewbd.service.ewbctl import main as ewbctl_main
    ki = 2.34567e-3
    t0 = time.time()
    assert call(sock, cmd="set", key="controller.ki", value=ki)["ok"]
    after_set_s = _pushed(other, "controller.ki", ki) - t0
    gains = tmp_path / "gains.yaml"
    gains.write_text(yaml.safe_dump({"controller": {"kd": 1.5e-5}}))
    t0 = time.time()
    assert ewbctl_main(["--socket", sock, "gains", str(gains)]) == 0
    after_gains_s = _pushed(other, "controller.kd", 1.5e-5) - t0
    print(f"\n[console] pushed after ewbctl set {after_set_s * 1e3:.0f} ms, after ewbctl gains "
          f"{after_gains_s * 1e3:.0f} ms")
    assert after_set_s <= 0.5 and after_gains_s <= 0.5, (after_set_s, after_gains_s)
    assert call(sock, cmd="disarm")["ok"]
    _pushed(other, "state", "disarmed")


def _rotated(sock: str) -> tuple[str, str]:
    old = call(sock, cmd="status")["log_file"]
    assert call(sock, cmd="log_rotate")["ok"]
    _until(lambda: call(sock, cmd="status")["log_file"] != old)
    return old, call(sock, cmd="status")["log_file"]


def test_parameters_set_in_range_and_out_of_range_and_pushed(tmp_path):
    node = _node()
    proc, listener, sock, url = start_console_serve(tmp_path, "full")
    try:
        fox, other = FoxgloveConsole(node, url), FoxgloveConsole(node, url)
        settable = _get_all(fox, sock)
        other.do("subscribe", names=["controller.kp", "controller.ki", "controller.kd", "state"])
        assert arm(sock)["ok"] and call(sock, cmd="setpoint", value=1500.0)["ok"]
        kp, bad, reason = _set_in_and_out_of_range(fox, other, sock, settable)
        _changes_pushed(other, sock, tmp_path)
        old, new = _rotated(sock)
        fox.close()
        other.close()
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    # `ewbctl set`'s event, exact; the call with its origin; the next file's metadata
    assert any(e.name == "set" and e.message == f"controller.kp = {kp!r}" for e in read_log(old).events)
    events = control_events(tmp_path)
    origin = _origin(events)
    text = [m for _, m in events]
    assert f'{origin}: set {{"key":"controller.kp","value":{kp!r}}}: ok' in text, text
    assert f'{origin}: set {{"key":"controller.kp","value":{bad!r}}}: refused: {reason}' in text, text
    assert yaml.safe_load(read_log(new).metadata["config"]["yaml"])["controller"]["kp"] == kp


# ---------------------------------------------------------------------------------------------- ewbd check
def test_ewbd_check_warns_of_an_unauthenticated_console(tmp_path):
    from ewbd.check.base import Figures, Status
    from ewbd.check.command import build_checks
    from ewbd.check.service import LiveControlCheck
    from ewbd.config import load_config

    def names(sets: list[str]) -> list[str]:
        cfg = load_config(None, sets)[0]
        return [c.name for c in build_checks(cfg, backend="sim", channel=None, seconds=1.0, config_source="test",
                                             overrides=(), figures=Figures(), loop_probe=None)]
    assert "service.live_control" not in names([])  # off: `ewbd check` as before
    assert "service.live_control" not in names(["service.live_view=true"])
    assert names(["service.live_view=true", "service.live_control=safe"])[-1] == "service.live_control"
    full = LiveControlCheck("full", "127.0.0.1", 8765).run()
    assert full.status is Status.WARN and "no authentication" in full.value and "operate the brake" in full.value
    assert "whatever service.socket_group allows" in full.value and "every process on this PC" in full.value
    assert "ssh -L 8765:127.0.0.1:8765" in full.remedy and full.figures["loopback"] is True
    safe = LiveControlCheck("safe", "127.0.0.1", 8765).run()
    assert "can E-stop and disarm the brake" in safe.value
    remote = LiveControlCheck("full", "0.0.0.0", 8765).run()
    assert "every machine that reaches it" in remote.value and remote.figures["loopback"] is False
    # end to end: the line `ewbd check` prints
    cp = subprocess.run([*EWBD, "check", "--seconds", "0.3", "--json", "--set", "service.live_view=true",
                         "--set", "service.live_control=full", "--set", f"logging.directory={tmp_path / 'logs'}"],
                        cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert cp.returncode in (0, 1), cp.stderr
    [rec] = [r for r in json.loads(cp.stdout) if r["name"] == "service.live_control"]
    assert rec["status"] == "warn" and "no authentication" in rec["value"], rec


def test_a_gain_scheduling_switch_is_pushed_within_half_a_second(tmp_path):
    """Gain scheduling (the shipped sets, docs/tuning/schedule-mu-0.35-0.45.yaml) armed with the set
    for the configured mu 0.35 on pads at 0.45 (plant.mu_table): holding 5 kN, the estimate finds
    0.45; the switch to its set (the loop's `gains` event) reaches a subscribed Foxglove client
    within 0.5 s."""
    sched = yaml.safe_load((ROOT / "docs" / "tuning" / "schedule-mu-0.35-0.45.yaml").read_text())["scheduling"]
    last = sched["sets"][-1]["controller"]
    node = _node()
    mu = {"mu": 0.35, "mu_table": [[0.0, 0.45]]}  # the sets start at 0.35 (plant.mu); the pads are at 0.45
    proc, listener, sock, url = start_console_serve(tmp_path, "full", {"scheduling": sched, "plant": mu})
    try:
        fox = FoxgloveConsole(node, url)
        fox.do("subscribe", names=["controller.kp", "controller.ki"])
        assert arm(sock)["ok"] and call(sock, cmd="setpoint", value=5000.0)["ok"]
        pushed_at = _pushed(fox, "controller.kp", last["kp"], within_s=30.0)
        assert call(sock, cmd="parameters")["controller"]["kp"] == last["kp"]
        fox.close()
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    [log] = sorted((tmp_path / "logs").glob("ewbd-*.mcap"))
    switches = [e for e in read_log(log).events if e.name == "gains" and "scheduled set" in e.message]
    to_last = [e for e in switches if f"controller.kp = {last['kp']!r}" in e.message]
    assert to_last, [e.message for e in switches]
    latency_s = pushed_at - to_last[0].log_time_ns / 1e9
    print(f"\n[console] scheduled switch to the mu {sched['sets'][-1]['mu']} set pushed after {latency_s * 1e3:.0f} ms "
          f"({len(switches)} switches)")
    assert -0.01 <= latency_s <= 0.5, latency_s  # (the two clocks: the loop's epoch offset, node's Date.now)
