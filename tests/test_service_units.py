"""The systemd units (ewbd.service, ewbd-firmware-sim.service) checked offline: `systemd-analyze
verify` is clean, the security exposure is at most 2.5, and the essentials are there. Under a
real systemd they run in tests/test_systemd_service.py and tests/test_systemd_watchdog.py."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "ewbd.service"
FWSIM_UNIT = UNIT.with_name("ewbd-firmware-sim.service")
UNITS = (UNIT, FWSIM_UNIT)
ANALYZE = shutil.which("systemd-analyze")
MAX_EXPOSURE = 2.5

if ANALYZE is None:
    if os.environ.get("CI"):
        pytest.fail("systemd-analyze is required in CI", pytrace=False)
    pytest.skip("systemd-analyze not installed", allow_module_level=True)


def _exec_start(unit_text: str) -> str:
    m = re.search(r"^ExecStart=[-@:+!]*(\S+)", unit_text, re.M)
    assert m, "no ExecStart="
    return m.group(1)


def _exec_paths(unit_text: str) -> set[str]:
    """The programs of every Exec*= line (ExecStart=, ExecStopPost=, ...)."""
    return set(re.findall(r"^Exec\w+=[-@:+!]*(/\S+)", unit_text, re.M))


@pytest.fixture
def root(tmp_path: Path) -> Path:
    """A file system root with the units, a stub at each Exec*= path and the units they depend on."""
    (tmp_path / "etc/systemd/system").mkdir(parents=True)
    for unit in UNITS:
        text = unit.read_text()
        for path in _exec_paths(text):
            exe = tmp_path / path.lstrip("/")
            exe.parent.mkdir(parents=True, exist_ok=True)
            exe.write_text("#!/bin/sh\nexit 0\n")
            exe.chmod(0o755)
        (tmp_path / "etc/systemd/system" / unit.name).write_text(text)
    units = tmp_path / "usr/lib/systemd/system"
    host = Path("/usr/lib/systemd/system")
    if host.is_dir():
        shutil.copytree(host, units, symlinks=True)
    else:  # no systemd units on this machine: the targets DefaultDependencies= and [Install] name
        units.mkdir(parents=True)
        for t in ("sysinit", "basic", "shutdown", "multi-user"):
            (units / f"{t}.target").write_text(f"[Unit]\nDescription={t}\n")
    return tmp_path


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([ANALYZE, *args], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "SYSTEMD_LOG_COLOR": "0", "SYSTEMD_PAGER": "cat"})


@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.name)
def test_verify_is_clean(root: Path, unit: Path) -> None:
    r = _run("verify", f"--root={root}", f"/etc/systemd/system/{unit.name}")
    # verify exits 0 on some problems (an unparsable value is "ignored"): any output is a failure
    assert r.returncode == 0 and not r.stdout.strip() and not r.stderr.strip(), r.stdout + r.stderr


def test_verify_catches_a_missing_binary(root: Path) -> None:
    (root / _exec_start(UNIT.read_text()).lstrip("/")).unlink()
    r = _run("verify", f"--root={root}", "/etc/systemd/system/ewbd.service")
    assert r.returncode != 0 and "not executable" in r.stderr


@pytest.mark.parametrize("unit", UNITS, ids=lambda u: u.name)
def test_security_exposure_ok(unit: Path) -> None:
    r = _run("security", "--offline=yes", "--no-pager", str(unit))
    out = r.stdout + r.stderr
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?) (\w+)", out)
    assert m, out
    exposure = float(m.group(1))
    assert exposure <= MAX_EXPOSURE, out
    if unit is UNIT:  # the loop's needs stay allowed
        assert "RestrictRealtime=no" in UNIT.read_text()


def test_unit_essentials() -> None:
    text = UNIT.read_text()
    for line in ("Type=notify", "NotifyAccess=main", "WatchdogSec=2", "Restart=on-abnormal", "KillMode=mixed",
                 "RuntimeDirectory=ewbd", "StateDirectory=ewbd", "LogsDirectory=ewbd", "ProtectSystem=strict",
                 "NoNewPrivileges=yes", "MemoryDenyWriteExecute=yes", "IPAddressDeny=any",
                 "RestrictAddressFamilies=AF_CAN AF_UNIX AF_NETLINK", "BindsTo=sys-subsystem-net-devices-can0.device"):
        assert re.search(rf"^{re.escape(line)}$", text, re.M), line
    assert "sched_setscheduler" in text and "@system-service" in text
    # the documented install: a venv from the system Python where the sandbox shows it
    assert _exec_start(text) == "/opt/ewbd/venv/bin/ewbd"


def test_firmware_sim_unit_essentials() -> None:
    text = FWSIM_UNIT.read_text()
    assert _exec_start(text) == "/opt/ewbd/venv/bin/ewbd"
    assert re.search(r"^ExecStart=\S+ firmware-sim --config /etc/ewbd/ewbd.yaml$", text, re.M)
    for line in ("BindsTo=sys-subsystem-net-devices-can0.device", "Before=ewbd.service", "DynamicUser=yes",
                 "RestrictAddressFamilies=AF_CAN AF_UNIX AF_NETLINK"):
        assert re.search(rf"^{re.escape(line)}$", text, re.M), line
