"""A real systemd (PID 1) for the service tests: a User-Mode-Linux guest over the host's /.

``with-systemd.sh`` boots the guest, ``setup-systemd-uml.sh`` fetches its kernel (and udev where
the host has none) once, ``systemd-venv.sh`` builds the service's venv /opt/ewbd/venv from the
system Python on the host (cached). A scenario is a bash script under ``tests/harness/systemd/``
(``scenario-NAME.sh``) run as root in the guest once the system is up; it writes its results as
files into ``$OUT``, which the tests read after the guest powered off. One scenario = one boot
(~5-7 s of boot and poweroff around it). See tests/harness/README.md, "systemd".
"""
from __future__ import annotations

import os
import re
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from tests.harness.speed import GuestSpeed
from tests.harness.vcan import _run_group, _tail

HARNESS_DIR = Path(__file__).resolve().parent
REPO = HARNESS_DIR.parents[1]


class SystemdHarnessError(RuntimeError):
    """The harness failed (setup, venv, or the guest did not boot), not a test step."""


class GuestTimeout(SystemdHarnessError):
    """The guest booted but its scenario did not end in time: a failure of the run, never a reason
    to skip (a slow or busy host makes the scenario's own waits longer, tests/harness/speed.py)."""


def default_cache_dir() -> Path:
    if os.environ.get("SD_UML_CACHE"):
        return Path(os.environ["SD_UML_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ewbd-systemd-uml"


@dataclass
class GuestRun:
    """The results of one scenario: ``out`` holds the files the scenario wrote."""

    out: Path
    returncode: int
    times: dict[str, float]
    stderr: str
    wall_s: float

    def text(self, name: str) -> str:
        p = self.out / name
        assert p.exists(), f"the scenario wrote no {name} (it stopped earlier: see {self.out}/inside.txt)"
        return p.read_text(errors="replace")

    def rc(self, name: str) -> int:
        return int(self.text(f"{name}.rc").strip())

    def props(self, name: str) -> dict[str, str]:
        """A `systemctl show -p ...` output as a dict (the last unit's value of a key wins)."""
        return dict(line.split("=", 1) for line in self.text(name).splitlines() if "=" in line)

    def journal(self) -> str:
        return self.text("journal.txt")

    def speed(self) -> GuestSpeed:
        """The guest's measured speed (install.sh runs tests/harness/speed.py in it)."""
        return GuestSpeed.from_json(self.text("guest-speed.json"))

    def speed_edit(self) -> dict:
        """The config edit derived from it and merged into /etc/ewbd/ewbd.yaml (nested, as YAML)."""
        import yaml
        return yaml.safe_load(self.text("guest-speed.yaml"))


@dataclass
class SystemdGuest:
    cache_dir: Path
    venv: Path  # host path of the venv that appears as /opt/ewbd/venv in the guest
    setup_s: float = 0.0
    runs: list[GuestRun] = field(default_factory=list)

    def run(self, scenario: str, run_dir: Path, timeout_s: float = 240.0) -> GuestRun:
        script = HARNESS_DIR / "systemd" / f"scenario-{scenario}.sh"
        if not script.exists():
            raise FileNotFoundError(script)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "binds").write_text(f"{self.venv} /opt/ewbd/venv\n")
        forced = os.environ.get("EWBD_GUEST_FACTOR", "").strip()  # tests/harness/speed.py's knob, into the guest
        (run_dir / "inside.sh").write_text(f"REPO={REPO}\nexport REPO\n"
                                           + (f"export EWBD_GUEST_FACTOR={float(forced)!r}\n" if forced else "")
                                           + f". {script}\n")
        env = dict(os.environ, SD_UML_CACHE=str(self.cache_dir), SD_TIMEOUT=f"{timeout_s:.0f}")
        t0 = time.monotonic()
        try:
            cp = _run_group(["bash", str(HARNESS_DIR / "with-systemd.sh"), str(run_dir)], timeout_s + 30, env=env)
        except subprocess.TimeoutExpired as exc:
            raise GuestTimeout(f"the guest did not end within {timeout_s + 30:.0f} s (partial results: "
                               f"{run_dir}/out)") from exc
        wall = time.monotonic() - t0
        out = run_dir / "out"
        times = {}
        if (out / "times.txt").exists():
            for line in (out / "times.txt").read_text().splitlines():
                k, _, v = line.partition(" ")
                times[k] = float(v)
        if cp.returncode == 125 or not (out / "inside.rc").exists():
            if "uml rc=124" in cp.stderr:  # with-systemd.sh's `timeout SD_TIMEOUT` ended it
                raise GuestTimeout(f"the scenario did not end within {timeout_s:.0f} s (partial results: {out}): "
                                   f"{_tail(cp.stderr, 8)}")
            raise SystemdHarnessError(f"the guest failed (rc={cp.returncode}): {_tail(cp.stderr, 8)}")
        run = GuestRun(out, cp.returncode, times, cp.stderr, wall)
        self.runs.append(run)
        print(f"\n[systemd] scenario {scenario}: " + ", ".join(f"{k} {v:.2f} s" for k, v in times.items()))
        if (out / "guest-speed.json").exists():
            print(f"[systemd] {run.speed().describe()}; derived: {run.speed_edit()}")
        return run


def find_systemd_guest(cache_dir: Path | None = None) -> tuple[SystemdGuest | None, str]:
    """(guest, "") or (None, why not). Fetches the kernel and builds the venv when needed."""
    cache = cache_dir or default_cache_dir()
    if os.geteuid() != 0:
        return None, "not root (the harness builds the venv at /opt/ewbd/venv in a mount namespace)"
    if not Path("/lib/systemd/systemd").exists():
        return None, "no /lib/systemd/systemd on the host (apt-get install systemd)"
    env = dict(os.environ, SD_UML_CACHE=str(cache))
    t0 = time.monotonic()
    for step in (["bash", str(HARNESS_DIR / "setup-systemd-uml.sh")],
                 ["bash", str(HARNESS_DIR / "systemd-venv.sh"), str(REPO)]):
        try:
            cp = _run_group(step, float(os.environ.get("EWBD_SD_SETUP_TIMEOUT", "900")), env=env)
        except subprocess.TimeoutExpired:
            return None, f"{Path(step[1]).name} timed out"
        if cp.returncode != 0:
            return None, f"{Path(step[1]).name}: {_tail(cp.stderr or cp.stdout)}"
    venv = Path(cp.stdout.strip().splitlines()[-1])
    return SystemdGuest(cache, venv, setup_s=time.monotonic() - t0), ""


def journal_lines(journal: str, pattern: str) -> list[tuple[float, str]]:
    """(monotonic s, line) of the journal lines (short-monotonic) matching the regex."""
    found = []
    for line in journal.splitlines():
        m = re.match(r"\[\s*(\d+\.\d+)\]\s+(.*)", line)
        if m and re.search(pattern, m.group(2)):
            found.append((float(m.group(1)), m.group(2)))
    return found
