"""The live view's systemd drop-in (systemd/ewbd-live-view.conf): the unit alone allows no IP; with
the drop-in, AF_INET and loopback addresses only -- checked with systemd-analyze's offline security
analysis of the unit as installed (/etc/systemd/system/ewbd.service + ewbd.service.d/live-view.conf)."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "ewbd.service"
DROPIN = ROOT / "systemd" / "ewbd-live-view.conf"


def _security(root: Path) -> str:
    cp = subprocess.run(["systemd-analyze", "security", "--offline=yes", f"--root={root}", "--no-pager",
                         "ewbd.service"], capture_output=True, text=True, timeout=60)
    assert "Overall exposure level" in cp.stdout, cp.stdout + cp.stderr
    return cp.stdout


def _installed(tmp: Path, with_dropin: bool) -> Path:
    d = tmp / ("with" if with_dropin else "without") / "etc" / "systemd" / "system"
    d.mkdir(parents=True)
    shutil.copy(UNIT, d / "ewbd.service")
    if with_dropin:
        (d / "ewbd.service.d").mkdir()
        shutil.copy(DROPIN, d / "ewbd.service.d" / "live-view.conf")
    return tmp / ("with" if with_dropin else "without")


def _line(text: str, check: str) -> str:
    [line] = [ln for ln in text.splitlines() if check in ln]
    return line


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_the_dropin_opens_loopback_only(tmp_path):
    plain = _security(_installed(tmp_path, False))
    live = _security(_installed(tmp_path, True))
    inet = "RestrictAddressFamilies=~AF_(INET|INET6)"
    assert _line(plain, inet).lstrip().startswith("✓")  # the unit alone: no Internet sockets
    assert _line(live, inet).lstrip().startswith("✗")   # the drop-in: AF_INET
    assert "only localhost entries" in _line(live, "IPAddressDeny=")  # ... to loopback addresses only
    assert _line(plain, "IPAddressDeny=").lstrip().startswith("✓")
    exposure = float(_line(live, "Overall exposure level").split("ewbd.service:")[1].split()[0])
    assert exposure <= 2.0, live
    # the drop-in sets exactly these two keys, in [Service]
    body = [ln for ln in DROPIN.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert body == ["[Service]", "RestrictAddressFamilies=AF_INET", "IPAddressAllow=localhost"]
    # and it is not next to the unit file (systemd would read it as the unit's own drop-in)
    assert not (ROOT / "systemd" / "ewbd.service.d").exists()
