"""Bad input (issue 9): each refused with one line naming the problem, exit 2, and nothing created or lost.

Every case runs the real command line in a temporary directory and checks the exit status, the one
line on stderr and the directory's content afterwards."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ewbd.service import ewbctl
from ewbd.service.control import ControlServer

EWBD = [sys.executable, "-m", "ewbd"]
EWBCTL = [sys.executable, "-m", "ewbd.service.ewbctl"]


def _run(cmd, cwd, env=None, timeout=120):
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env=None if env is None else {**os.environ, **env})


def _files(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


def _refused(cmd, cwd: Path, fragment: str, status: int = 2) -> str:
    """Run ``cmd``; it must exit ``status`` with one line on stderr containing ``fragment`` and leave
    the directory as it was."""
    before = _files(cwd)
    p = _run(cmd, cwd)
    assert p.returncode == status, (p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert fragment in lines[0] and "Traceback" not in p.stderr, lines[0]
    assert p.stdout == ""
    assert _files(cwd) == before, "files created"
    return lines[0]


# ---------------------------------------------------------------- configuration values
@pytest.mark.parametrize("args, fragment", [
    (["simulate", "--set", "controller.kp=.nan"], "config key 'controller.kp': must be a finite number (got nan)"),
    (["run", "--fast", "--set", "controller.kp=1e999", "--log", "x.mcap"],
     "config key 'controller.kp': must be a finite number (got inf)"),
    (["run", "--set", "controller.kd=-1e-5", "--log", "x.mcap"], "'controller.kd': Input should be greater than"),
    (["design", "--set", "controller.ki=-.inf"], "'controller.ki': must be a finite number"),
    (["simulate", "--set", "safety.max_force_n=.nan"], "'safety.max_force_n': must be a finite number"),
    (["run", "--fast", "--set", "plant.mu=.inf", "--log", "x.mcap"], "'plant.mu': must be a finite number"),
])
def test_non_finite_and_negative_values(tmp_path, args, fragment):
    _refused(EWBD + args, tmp_path, fragment)


@pytest.mark.parametrize("command", [["design"], ["simulate"], ["run", "--fast", "--log", "x.mcap"]])
def test_a_nan_gain_in_a_config_file_is_refused_by_every_command(tmp_path, command):
    (tmp_path / "nan.yaml").write_text("controller:\n  kp: .nan\n")
    _refused(EWBD + command + ["--config", "nan.yaml"], tmp_path, "'controller.kp': must be a finite number")


def test_duplicate_keys_in_a_config_and_a_profile(tmp_path):
    (tmp_path / "dup.yaml").write_text("controller:\n  kp: 1e-4\n  ki: 1e-4\n  kp: 2e-4\n")
    _refused(EWBD + ["design", "--config", "dup.yaml"], tmp_path,
             "dup.yaml: duplicate key 'controller.kp' at lines 2 and 4")
    (tmp_path / "prof.yaml").write_text("points: [[0, 0], [1, 500]]\npoints: [[0, 0]]\n")
    _refused(EWBD + ["simulate", "--profile", "prof.yaml"], tmp_path,
             "prof.yaml: duplicate key 'points' at lines 1 and 2")


# ---------------------------------------------------------------- run length and rate
@pytest.mark.parametrize("args, fragment", [
    (["run", "--duration", "inf", "--log", "x.mcap"], "--duration inf: the run length must be a finite number"),
    (["run", "--fast", "--duration", "nan", "--log", "x.mcap"], "--duration nan: the run length must be"),
    (["run", "--fast", "--duration", "1e12", "--log", "x.mcap"], "longer than the maximum run of 86400 s"),
    (["run", "--fast", "--profile", "step:5000@1e9", "--log", "x.mcap"],
     "profile step:5000@1e+09: 1e+09 s is longer than the maximum run of 86400 s"),
    (["simulate", "--duration", "1e12"], "--duration 1e+12: 1e+12 s is longer than the maximum run"),
    (["simulate", "--profile", "step:5000@1e9"], "profile step:5000@1e+09"),
    (["simulate", "--duration", "600"], "simulate keeps each in memory, at most 500000"),
    (["run", "--rate", "1", "--log", "x.mcap"], "loop.rate_hz 1: outside the allowed range 100..20000 Hz"),
    (["simulate", "--rate", "50"], "outside the allowed range 100..20000 Hz"),
    (["run", "--rate", "30000", "--log", "x.mcap"], "'loop.rate_hz'"),
])
def test_run_length_and_rate_are_bounded(tmp_path, args, fragment):
    _refused(EWBD + args, tmp_path, fragment)


def test_usage_errors_are_one_line(tmp_path):
    _refused(EWBD + ["run", "--rate", "abc"], tmp_path, "argument --rate: invalid float value: 'abc'")
    _refused(EWBD + ["report"], tmp_path, "the following arguments are required: LOG.mcap")


# ---------------------------------------------------------------- files: nothing created, nothing lost
def test_missing_can_interface_leaves_no_log_directory(tmp_path):
    _refused(EWBD + ["--backend", "vcan", "--channel", "ewbdnosuch0", "--duration", "1"], tmp_path,
             "CAN interface ewbdnosuch0 does not exist")
    _refused(EWBD + ["--fast", "--backend", "vcan", "--duration", "1"], tmp_path, "--fast needs a backend")
    _refused(EWBD + ["--backend", "nosuch", "--duration", "1"], tmp_path, "--backend nosuch: unknown")
    assert not (tmp_path / "runs").exists()
    # a directory that was there before stays
    (tmp_path / "runs").mkdir()
    _refused(EWBD + ["--backend", "vcan", "--channel", "ewbdnosuch0", "--duration", "1"], tmp_path, "ewbdnosuch0")
    assert (tmp_path / "runs").is_dir()


def test_default_log_directory_is_made_for_a_run(tmp_path):
    p = _run(EWBD + ["--fast", "--duration", "0.2", "--profile", "step:1000"], tmp_path)
    assert p.returncode == 0, p.stderr
    [log] = (tmp_path / "runs").iterdir()
    assert log.name.startswith("ewbd-") and log.suffix == ".mcap" and log.stat().st_size > 1000


def test_an_existing_log_is_not_overwritten_without_overwrite(tmp_path):
    log = tmp_path / "old.mcap"
    log.write_bytes(b"precious" * 1000)
    line = _refused(EWBD + ["--fast", "--duration", "0.2", "--log", "old.mcap"], tmp_path, "log file old.mcap: exists")
    assert "--overwrite" in line
    assert log.read_bytes() == b"precious" * 1000
    p = _run(EWBD + ["--fast", "--duration", "0.2", "--log", "old.mcap", "--overwrite"], tmp_path)
    assert p.returncode == 0, p.stderr
    assert log.read_bytes()[:8] == b"\x89MCAP0\r\n"


# ---------------------------------------------------------------- protocol bus load
def test_bus_load_beyond_the_capacity_warns(tmp_path):
    p = _run(EWBD + ["protocol", "--bus-load", "--rate", "5000"], tmp_path)
    assert p.returncode == 0 and "116.35%" in p.stdout
    assert p.stderr.strip().splitlines() == [
        "ewbd: warning: bus load 116.35 % at 5000 Hz on 1 Mbit/s exceeds the bus capacity (100 %): "
        "the cyclic frames cannot all be sent; lower the rate"]
    p = _run(EWBD + ["protocol", "--bus-load", "--rate", "1500", "--json"], tmp_path)
    assert json.loads(p.stdout)["warnings"] == ["bus load 35.85 % at 1500 Hz on 1 Mbit/s is above the 30 % target"]
    assert "above the 30 % target" in p.stderr
    p = _run(EWBD + ["protocol", "--bus-load"], tmp_path)
    assert p.returncode == 0 and p.stderr == ""  # 24.35 % at 1 kHz: within the target


# ---------------------------------------------------------------- ewbctl
@pytest.mark.parametrize("value", ["-1", "inf", "nan", "0", "1e10", "soon"])
def test_ewbctl_timeout_is_checked(tmp_path, value):
    line = _refused(EWBCTL + ["--socket", str(tmp_path / "none.sock"), "--timeout", value, "status"], tmp_path,
                    "ewbctl: error: argument --timeout:")
    assert repr(value) in line


def test_ewbctl_bad_command_and_no_daemon(tmp_path):
    sock = str(tmp_path / "none.sock")
    _refused(EWBCTL + ["--socket", sock, "launch"], tmp_path, "invalid choice: 'launch'")
    _refused(EWBCTL + ["--socket", sock, "setpoint", "nan"], tmp_path, "'nan' is not a finite number")
    _refused(EWBCTL + ["--socket", sock, "status"], tmp_path, "(is ewbd serve running?)")


@pytest.fixture
def stub_server(tmp_path):
    seen: list[dict] = []

    def handler(req: dict) -> dict:
        seen.append(req)
        return {"ok": True, "message": f"{req.get('cmd')}: done"}
    with ControlServer(str(tmp_path / "ctl.sock"), handler) as server:
        yield server, seen


def test_ewbctl_estop_sends_estop(stub_server, capsys):
    server, seen = stub_server
    assert ewbctl.main(["--socket", server.address, "estop"]) == 0
    assert seen == [{"cmd": "estop"}]
    assert capsys.readouterr().out.strip() == "estop: done"


def test_empty_request_line_gets_an_error_reply(stub_server):
    server, seen = stub_server
    with socket.socket(socket.AF_UNIX) as s:
        s.connect(server.address)
        s.sendall(b"\n  \r\n{\"cmd\": \"status\"}\n")
        f = s.makefile("rb")
        replies = [json.loads(f.readline()) for _ in range(3)]
    assert replies[0] == replies[1] == {"ok": False,
                                        "error": "empty request line (expected one JSON object per line)"}
    assert replies[2]["ok"] is True and seen == [{"cmd": "status"}]


# ---------------------------------------------------------------- serve --socket, EWBD_SOCKET
def _serve_until_socket(tmp_path: Path, args: list[str], env: dict, expect: Path) -> subprocess.CompletedProcess:
    cfg = tmp_path / "svc.yaml"
    cfg.write_text(f"logging:\n  directory: {tmp_path / 'logs'}\nservice:\n  backend: sim\n"
                   f"  socket: {tmp_path / 'config.sock'}\n")
    (tmp_path / "logs").mkdir(exist_ok=True)
    proc = subprocess.Popen(EWBD + ["serve", "--config", str(cfg)] + args, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, **env})
    try:
        deadline = time.monotonic() + 60
        while not expect.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert expect.exists(), proc.communicate(timeout=30) if proc.poll() is not None else "no socket"
        # the loop ticks (signals are handled from then on: a SIGTERM during start-up is not this test's point)
        while time.monotonic() < deadline:
            st = _run(EWBCTL + ["--socket", str(expect), "--json", "status"], tmp_path)
            assert st.returncode == 0 and json.loads(st.stdout)["ok"] is True, st.stderr
            if json.loads(st.stdout).get("tick", 0) > 0:
                break
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_serve_socket_flag_wins_over_the_environment(tmp_path):
    flag, env = tmp_path / "flag.sock", tmp_path / "env.sock"
    p = _serve_until_socket(tmp_path, ["--socket", str(flag)], {"EWBD_SOCKET": str(env)}, flag)
    assert p.returncode == 0, p.stderr
    assert not env.exists() and not (tmp_path / "config.sock").exists()


def test_serve_honours_ewbd_socket(tmp_path):
    env = tmp_path / "env.sock"
    p = _serve_until_socket(tmp_path, [], {"EWBD_SOCKET": str(env)}, env)
    assert p.returncode == 0, p.stderr
    assert not (tmp_path / "config.sock").exists()


def test_serve_socket_in_a_missing_directory(tmp_path):
    cfg = tmp_path / "svc.yaml"
    cfg.write_text(f"logging:\n  directory: {tmp_path / 'logs'}\nservice:\n  backend: sim\n")
    (tmp_path / "logs").mkdir()
    _refused(EWBD + ["serve", "--config", "svc.yaml", "--socket", str(tmp_path / "no" / "x.sock")], tmp_path,
             f"directory {tmp_path / 'no'} does not exist")
