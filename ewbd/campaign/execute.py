"""The campaign's order of work: cases in plan order, the record after each, the reports at the
end (also after a stop), and the exit status.

The rule: everything that can be refused is refused before the first case (command.py); here a
case's trouble is its outcome, never the campaign's exception. A fault with ``on_fault: stop``
leaves the remaining cases NOT RUN; SIGINT or SIGTERM stops the case in progress (its runner
brings the loop to the safe state: ABORTED) and runs no other. ``--resume`` comes here with the
finished cases already in the record: they are neither run nor judged again.
"""
from __future__ import annotations

import shutil
import signal
import time
from pathlib import Path

from ewbd.campaign.cases import CaseRunner, Interrupt, result_entry
from ewbd.campaign.html import write_html
from ewbd.campaign.judge import FAIL, NOT_RUN, passed
from ewbd.campaign.junit import write_junit
from ewbd.campaign.expand import CaseRun
from ewbd.campaign.plan import Plan
from ewbd.campaign.progress import progress_for
from ewbd.campaign.record import finished, reset, save, summarize, utc_now
from ewbd.campaign.regression import compare

#: exit statuses (README: Test campaigns); 2 (bad input) comes from ConfigError before anything runs
ALL_PASSED, NOT_ALL_PASSED = 0, 1
INTERRUPTED = {"SIGINT": 130, "SIGTERM": 143}


def exit_status(record: dict) -> int:
    strict = bool(record["options"].get("strict"))
    stopped = (record["sessions"][-1].get("stopped_by") if record.get("sessions") else None)
    if stopped in INTERRUPTED:
        return INTERRUPTED[stopped]
    ok = all(passed(c["outcome"], strict) and not (c.get("regression") or {}).get("regressions")
             for c in record["cases"])
    return ALL_PASSED if ok else NOT_ALL_PASSED


def write_reports(record: dict, directory: Path) -> None:
    record["summary"] = summarize(record)
    record["summary"]["exit_status"] = exit_status(record)
    save(record, directory)
    write_junit(record, directory)
    write_html(record, directory)


class _Signals:
    """SIGINT and SIGTERM ask the case in progress to stop (the runner does it safely)."""

    def __init__(self, interrupt: Interrupt):
        self.interrupt = interrupt
        self.saved = {}

    def __enter__(self) -> "_Signals":
        for s in (signal.SIGINT, signal.SIGTERM):
            self.saved[s] = signal.signal(s, lambda signum, _frame: self.interrupt.request(signum))
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self.saved.items():
            signal.signal(s, h)


def run_campaign(record: dict, plan: Plan, cases: list[CaseRun], runner: CaseRunner, directory: Path) -> int:
    """Run every case not finished yet; returns the exit status."""
    entries = {c["key"]: c for c in record["cases"]}
    todo = [c for c in cases if not finished(entries[c.key])]
    progress = progress_for(len(cases), sum(c.profile.duration_s for c in todo))
    interrupt = Interrupt()
    session = {"started_utc": utc_now(), "mode": record["options"].get("mode"), "cases_run": 0, "stopped_by": None}
    record["sessions"].append(session)
    t0 = time.monotonic()
    stopped_after: str | None = None
    with _Signals(interrupt):
        try:
            for case in todo:
                entry = entries[case.key]
                if stopped_after is not None:
                    entry.update(outcome=NOT_RUN, reason=f"not run: on_fault stop after the fault in {stopped_after}")
                    continue
                if interrupt.requested:
                    break
                _run_one(record, plan, case, entry, runner, directory, interrupt, progress,
                         cases.index(case) + 1)
                session["cases_run"] += 1
                if entry.get("ended") == "fault" and plan.on_fault == "stop":
                    stopped_after = case.key
        finally:
            runner.close()
            progress.close()
    session["stopped_by"] = interrupt.signal_name
    session["ended_utc"], session["wall_s"] = utc_now(), time.monotonic() - t0
    write_reports(record, directory)
    return exit_status(record)


def _run_one(record: dict, plan: Plan, case: CaseRun, entry: dict, runner: CaseRunner, directory: Path,
             interrupt: Interrupt, progress, n: int) -> None:
    case_dir = directory / "cases" / case.slug
    if case_dir.exists():  # what an aborted run of this case left: it reruns from the start
        shutil.rmtree(case_dir)
    case_dir.mkdir(parents=True)
    reset(entry, case)
    progress.case_started(n, case.key, case.profile.name)
    entry["started_utc"] = utc_now()
    t0 = time.monotonic()
    out = runner.run(case, case_dir, interrupt, progress)
    entry.update(result_entry(case, out, directory))
    entry["wall_s"] = time.monotonic() - t0
    entry["ended_utc"] = utc_now()
    regression = compare(entry, record.get("baseline"), plan.regression)
    if regression is not None:
        entry["regression"] = regression
    save(record, directory)
    why = entry.get("reason") or (entry["failures"][0] if entry["outcome"] == FAIL and entry["failures"] else None)
    progress.case_done(case.key, entry["outcome"], entry["wall_s"], why, case.profile.duration_s)
