"""Cases as `ewbd run` processes: ``--backend sim [--fast]``, ``vcan`` (with an ``ewbd
firmware-sim`` per case, given the case's plant keys) and ``socketcan`` (the rig).

The rule: each case is one `python -m ewbd run ... --json` in its own process group, its summary
parsed; the campaign never drives the loop itself. A timeout or a stop request is SIGTERM to
that process (the loop commands its safe state and closes its log, as for an operator's
SIGTERM), then SIGKILL only if it does not end within the grace.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from ewbd.campaign.cases import CaseOutput, CaseRunner, Interrupt, Progress, wait_step
from ewbd.campaign.expand import CaseRun

#: how long a stopped `ewbd run` may take to command its safe state and close its log
STOP_GRACE_S = 60.0
POLL_S = 0.2


def ewbd_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "ewbd", *args]


def config_args(case: CaseRun) -> list[str]:
    """``--config FILE --set KEY=VALUE ...``: the case's config as `ewbd run` takes it."""
    out = ["--config", case.config_file] if case.config_file else []
    for o in case.overrides:
        out += ["--set", o]
    return out


def run_figures(summary: dict) -> dict:
    """The run limits' figures from `ewbd run --json`'s summary."""
    loop = summary.get("loop", {})
    return {"faults": sum(summary.get("faults", {}).values()), "overruns": loop.get("overruns"),
            "lateness_us_p99": loop.get("lateness_us_p99"),
            "dropped_ticks": summary.get("logger", {}).get("ticks_dropped")}


def _error_line(stderr: Path) -> str:
    try:
        lines = [ln for ln in stderr.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "no output"
    errors = [ln for ln in lines if "error" in ln]
    return (errors or lines or ["no output"])[-1][:500]


def stop_process(proc: subprocess.Popen, grace_s: float = STOP_GRACE_S) -> None:
    """SIGTERM to the process, as an operator's `kill` (the safe state, the log closed; its log
    writer ignores it and finishes the file), SIGKILL to its group after the grace."""
    if proc.poll() is not None:
        return
    try:
        proc.send_signal(signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def start(cmd: list[str], stdout: Path | None, stderr: Path) -> subprocess.Popen:
    """A child in its own process group (a terminal's ^C reaches the campaign, which stops it)."""
    with open(stderr, "w") as err, open(stdout or os.devnull, "w") as out:
        return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=err, start_new_session=True)


class RunRunner(CaseRunner):
    """`ewbd run` per case on the campaign's backend (or the case's own)."""

    def __init__(self, fast: bool, channel: str | None):
        self.fast, self.channel = fast, channel
        self.mode = "run" + (" --fast" if fast else "")

    def _firmware(self, case: CaseRun, case_dir: Path) -> subprocess.Popen | None:
        """vcan: the simulated driver board for this case, with the case's config (its plant keys)."""
        if case.backend != "vcan":
            return None
        cmd = ewbd_command("firmware-sim", "--channel", self.channel or case.config.can.channel or "vcan0",
                           *config_args(case))
        (case_dir / "firmware-sim.cmd").write_text(" ".join(cmd) + "\n")
        return start(cmd, None, case_dir / "firmware-sim.stderr")

    def run(self, case: CaseRun, case_dir: Path, interrupt: Interrupt, progress: Progress) -> CaseOutput:
        mcap, summary_path, stderr = case_dir / "run.mcap", case_dir / "summary.json", case_dir / "run.stderr"
        cmd = ewbd_command("run", "--backend", case.backend, "--profile", case.profile_spec, "--log", str(mcap),
                           "--json", *(["--fast"] if self.fast else []),
                           *(["--channel", self.channel] if self.channel else []), *config_args(case))
        firmware = self._firmware(case, case_dir)
        started = time.monotonic()
        proc = start(cmd, summary_path, stderr)
        ended = None
        try:
            while True:
                try:
                    proc.wait(POLL_S)
                    break
                except subprocess.TimeoutExpired:
                    pass
                if not self.fast:
                    wait_step(case, started, progress)
                if interrupt.requested and ended is None:
                    ended = "aborted"
                    stop_process(proc)
                elif time.monotonic() - started > case.timeout_s and ended is None:
                    ended = "timeout"
                    stop_process(proc)
        finally:
            stop_process(proc)
            if firmware is not None:
                stop_process(firmware)
        return self._output(case, cmd, proc.returncode, ended, mcap, summary_path, stderr, firmware)

    @staticmethod
    def _output(case: CaseRun, cmd: list[str], rc: int, ended: str | None, mcap: Path, summary_path: Path,
                stderr: Path, firmware: subprocess.Popen | None) -> CaseOutput:
        try:
            summary = json.loads(summary_path.read_text())
        except (OSError, ValueError):
            summary = {}
        figures = run_figures(summary) if summary else {}
        loop = summary.get("loop", {})
        summary = {k: v for k, v in summary.items() if k not in ("events", "steps")}  # those come from the MCAP
        log = mcap if mcap.exists() else None
        if ended == "timeout":
            return CaseOutput("timeout", f"did not end within its timeout of {case.timeout_s:g} s", log, figures, cmd,
                              summary)
        if ended == "aborted":
            return CaseOutput("aborted", "stopped by the campaign's stop request", log, figures, cmd, summary)
        if loop.get("final_state") == "fault":  # (exit 1 alone may be an uncaught exception)
            return CaseOutput("fault", f"fault: {loop.get('fault_cause') or _error_line(stderr)}", log, figures, cmd,
                              summary)
        if rc != 0 or not summary:  # e.g. exit 4, never armed: the summary says why (loop.ended)
            why = f"{loop['ended']}" if loop.get("ended") else _error_line(stderr)
            if firmware is not None and firmware.returncode not in (0, -signal.SIGTERM):
                why += f"; firmware-sim: {_error_line(stderr.with_name('firmware-sim.stderr'))}"
            return CaseOutput("failed", f"ewbd run exited {rc}: {why}", log, figures, cmd, summary)
        return CaseOutput("end", None, log, figures, cmd, summary)
