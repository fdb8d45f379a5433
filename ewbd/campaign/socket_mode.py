"""Cases through a running `ewbd serve` (``--socket PATH``), as a client that does only what
ewbctl does: it *is* ewbctl (``python -m ewbd.service.ewbctl --json``, one process per command).

The rule: per case, ``gains`` (the case's controller, checked before anything runs by the
service's own request validation against its ``service.settable``), ``log rotate`` (the case's
own log file), ``arm``, ``run PROFILE``, status until the profile has ended, ``disarm`` (always:
the safe state before the next case), ``log rotate`` again. The case's file is never read while
the service writes it: the campaign holds it open (so the service's retention cannot take it)
and copies it once it ends with the MCAP magic that closes a finished file. Keys the service
cannot change (plant, loop, a rate, a backend, a config file) are refused before anything runs.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from ewbd.campaign.cases import CaseOutput, CaseRunner, Interrupt, Progress, wait_step
from ewbd.campaign.expand import CaseRun
from ewbd.config import load_config
from ewbd.errors import ConfigError, EwbdError
from ewbd.profiles import check_profile_forces
from ewbd.service import DEFAULT_CONFIG
from ewbd.service.protocol import RequestError, validate_request

MCAP_MAGIC = b"\x89MCAP0\r\n"
POLL_S = 0.25
#: how long the service may take to rotate its log (its supervisor looks every loop.status_interval_s)
ROTATE_WAIT_S = 30.0


class ServiceError(Exception):
    """ewbctl could not talk to the service, or the service refused: the case's error line."""


def ewbctl(socket: str, *args: str) -> dict:
    """One ewbctl command, its JSON reply (ServiceError: the connection failed or it refused)."""
    cp = subprocess.run([sys.executable, "-m", "ewbd.service.ewbctl", "--socket", socket, "--json", *args],
                        capture_output=True, text=True, stdin=subprocess.DEVNULL, timeout=120)
    if cp.returncode == 2 or not cp.stdout.strip():
        raise ServiceError((cp.stderr.strip().splitlines() or [f"ewbctl exited {cp.returncode}"])[-1])
    reply = json.loads(cp.stdout.strip().splitlines()[-1])
    if reply.get("ok") is not True:
        raise ServiceError(f"ewbctl {' '.join(args)}: {reply.get('error', 'refused')}")
    return reply


class SocketRunner(CaseRunner):
    def __init__(self, socket: str, service_config: str | None):
        self.socket, self.config_path = socket, service_config or DEFAULT_CONFIG
        self.mode = f"socket {socket}"
        self.gains: dict[str, dict] = {}

    # ------------------------------------------------------------------ before anything runs
    def prepare(self, cases: list[CaseRun]) -> None:
        try:
            service, _ = load_config(self.config_path)
        except EwbdError as exc:
            raise ConfigError(f"--service-config {self.config_path}: {exc}") from None
        touched = sorted({k.split(".", 1)[1] for c in cases for k in c.changed_keys if k.startswith("controller.")})
        for c in cases:
            self.gains[c.key] = self._checked(c, service, touched, self.config_path)
        try:
            status = ewbctl(self.socket, "status")
        except ServiceError as exc:
            raise ConfigError(f"--socket {self.socket}: {exc}") from None
        if status["state"] != "disarmed":
            raise ConfigError(f"--socket {self.socket}: the service is {status['state']}"
                              + (f" ({status['fault']})" if status.get("fault") else "")
                              + ": a campaign starts on a disarmed loop (ewbctl disarm / reset first)")

    @staticmethod
    def _checked(case: CaseRun, service, touched: list[str], service_path: str) -> dict:
        """The case's gains request (every controller key any case changes, at this case's value),
        validated as the service validates it; anything else the case changes is refused."""
        head = f"plan: {case.where} ({case.key}) with --socket"
        if case.config_file != service_path:
            raise ConfigError(f"{head}: config: the service's config cannot be changed by a client "
                              "(give controller keys in set: or gains:)")
        for key in case.changed_keys:
            if not key.startswith("controller."):
                raise ConfigError(f"{head}: {key}: the service cannot change it at run time "
                                  "(through the socket only controller keys within service.settable)")
        if case.backend is not None:
            raise ConfigError(f"{head}: backend: the service runs its own backend")
        if case.profile_spec.startswith("ident-"):
            raise ConfigError(f"{head}: profile: {case.profile_spec}: the service runs force profiles only")
        try:
            check_profile_forces(case.profile, service.service)
        except EwbdError as exc:
            raise ConfigError(f"{head}: {exc} (the service's service.min/max_setpoint_n)") from None
        section = {k: getattr(case.config.controller, k) for k in touched}
        section = {k: v for k, v in section.items() if v is not None}
        if section:
            try:
                validate_request({"cmd": "gains", "controller": section}, service.service)
            except RequestError as exc:
                raise ConfigError(f"{head}: {exc}") from None
        return section

    # ------------------------------------------------------------------ a case
    def run(self, case: CaseRun, case_dir: Path, interrupt: Interrupt, progress: Progress) -> CaseOutput:
        status: dict = {}
        fd, own_log, before, ended, reason = None, None, {}, "end", None
        try:
            before = ewbctl(self.socket, "status")
            if before["state"] == "fault":  # a previous case's (on_fault: continue)
                ewbctl(self.socket, "reset")
            if self.gains[case.key]:
                gains = case_dir / "gains.yaml"
                gains.write_text(yaml.safe_dump({"controller": self.gains[case.key]}, sort_keys=False))
                ewbctl(self.socket, "gains", str(gains))
            own_log = self._rotate(before.get("log_file"), case.timeout_s)
            fd = os.open(own_log, os.O_RDONLY)  # held: the service's retention cannot take the data
            ended, reason, status = self._drive(case, interrupt, progress)
        except ServiceError as exc:
            ended, reason = "failed", str(exc)
        finally:
            status = self._safe_end(status)
        mcap = None
        if fd is not None:
            try:
                self._rotate(own_log, ROTATE_WAIT_S)
                mcap = self._copy_closed(fd, case_dir / "run.mcap", case.timeout_s)
            except ServiceError as exc:
                ended, reason = ("failed", f"{reason + '; ' if reason else ''}{exc}") if ended == "end" else (ended, reason)
            finally:
                os.close(fd)
        figures = self._figures(before, status, mcap)
        return CaseOutput(ended, reason, mcap, figures, ["ewbctl", "--socket", self.socket, "run", case.profile_spec],
                          {"status": status, "service_log": str(own_log) if own_log else None,
                           "gains": self.gains[case.key]})

    def _drive(self, case: CaseRun, interrupt: Interrupt, progress: Progress) -> tuple[str, str | None, dict]:
        """Arm (waiting out the service's arming gate), run the profile, wait for its end."""
        started = time.monotonic()
        while True:
            try:
                ewbctl(self.socket, "arm")
                break
            except ServiceError as exc:
                if "not on time" not in str(exc) or time.monotonic() - started > case.timeout_s:
                    raise
                time.sleep(POLL_S)
        ewbctl(self.socket, "run", case.profile_spec)
        t0 = started = time.monotonic()  # the timeout counts from the profile's start (arming had its own)
        while True:
            status = ewbctl(self.socket, "status")
            if status["state"] == "fault":
                return "fault", f"fault: {status.get('fault')}", status
            if status["state"] != "armed":
                return "failed", f"the service left armed: {status['state']}", status
            if not str(status.get("source", "")).startswith("profile "):
                return "end", None, status
            if interrupt.requested:
                return "aborted", "stopped by the campaign's stop request (disarmed: safe state)", status
            if time.monotonic() - started > case.timeout_s:
                return "timeout", f"did not end within its timeout of {case.timeout_s:g} s (disarmed)", status
            wait_step(case, t0, progress)
            time.sleep(POLL_S)

    def _safe_end(self, status: dict) -> dict:
        """Disarm (safe state) whatever happened; a latched fault stays latched."""
        try:
            ewbctl(self.socket, "disarm")
            return {**ewbctl(self.socket, "status"), "last_case_status": status}
        except ServiceError as exc:
            return {**status, "disarm_error": str(exc)}

    def _rotate(self, current: str | None, within_s: float) -> str:
        """Ask for a new log file; the name of the one the service writes now."""
        ewbctl(self.socket, "log", "rotate")
        deadline = time.monotonic() + max(within_s, ROTATE_WAIT_S)
        while time.monotonic() < deadline:
            now = ewbctl(self.socket, "status").get("log_file")
            if now and now != current:
                return now
            time.sleep(POLL_S)
        raise ServiceError(f"the service did not rotate its log within {max(within_s, ROTATE_WAIT_S):g} s")

    @staticmethod
    def _copy_closed(fd: int, dst: Path, within_s: float) -> Path:
        """Copy the file once the service has closed it (it ends with the MCAP magic)."""
        deadline = time.monotonic() + max(within_s, ROTATE_WAIT_S)
        while True:
            size = os.fstat(fd).st_size
            if size > len(MCAP_MAGIC) and os.pread(fd, len(MCAP_MAGIC), size - len(MCAP_MAGIC)) == MCAP_MAGIC:
                break
            if time.monotonic() > deadline:
                raise ServiceError("the service did not close the case's log file")
            time.sleep(POLL_S)
        with open(dst, "wb") as out, os.fdopen(os.dup(fd), "rb") as src:
            src.seek(0)
            shutil.copyfileobj(src, out)
        return dst

    @staticmethod
    def _figures(before: dict, after: dict, mcap: Path | None) -> dict:
        """Faults and overruns as the service counted them during the case, the ticks its logger
        dropped in the case's file (status before the rotation away from it); lateness from the
        case's own log."""
        faults = sum((after.get("faults") or {}).values()) - sum((before.get("faults") or {}).values())
        out = {"faults": faults if before else None,
               "overruns": (after.get("overruns", 0) - before.get("overruns", 0)) if before else None,
               "lateness_us_p99": None, "dropped_ticks": after.get("log_dropped_ticks")}
        if mcap is not None:
            try:
                from ewbd.mcaplog.reader import read_log
                loop = read_log(mcap)["/ewb/loop"]
                late = np.asarray(loop["lateness_us"], float)
                late = late[np.isfinite(late)]
                out["lateness_us_p99"] = float(np.percentile(late, 99)) if late.size else None
            except Exception:  # noqa: BLE001  the report will say the log is unreadable
                pass
        return out
