"""The shape of a readiness check: a ``Check`` has a name and ``run() -> Result``; nothing else.

A check reads its environment only through what its constructor was given (paths, runners,
probes), so that a test substitutes them; it never prints, and it never changes the rig. What
one check measures and a later one judges (the wake-up latency, the loop's tick cost, the log
rate) goes through one shared ``Figures``, filled in the order the checks run.
"""
from __future__ import annotations

import enum
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any


class Status(enum.Enum):
    OK = "ok"
    WARN = "warn"
    FAIL = "fail"


#: ``ewbd check``'s exit statuses (README: Exit statuses; the command's --help)
EXIT_READY = 0      # nothing failed (warnings allowed)
EXIT_NOT_READY = 1  # at least one check failed
# bad input (config, options) is 2, raised as ConfigError before any check runs


@dataclass(frozen=True)
class Result:
    """A check's verdict: the measured ``value`` judged against ``limit``; ``remedy`` says what to
    change (empty when there is nothing to do). ``figures`` holds the numbers behind ``value``
    for --json (units in the keys)."""

    status: Status
    value: str
    limit: str
    remedy: str = ""
    figures: dict[str, Any] = field(default_factory=dict)


@dataclass
class Figures:
    """Measurements shared between checks (None until the check that measures them has run)."""

    wakeup_us_p99: float | None = None   # the bare timer loop (timing.wakeup)
    tick_us_p99: float | None = None     # the loop's own compute per tick (timing.tick)
    overrun_share: float | None = None   # overrun ticks / ticks of the loop run (timing.tick)
    log_bytes_per_s: float | None = None  # the loop run's log, per second of run (timing.tick)


class Check(ABC):
    """One readiness check. ``needs``: checks whose failure leaves nothing to measure here (this
    one then fails as "not measured" without running)."""

    name: str
    needs: tuple[str, ...] = ()

    @abstractmethod
    def run(self) -> Result:
        """Measure and judge; raise nothing for a finding (that is a FAIL result)."""


@dataclass(frozen=True)
class Record:
    name: str
    result: Result

    def as_dict(self) -> dict[str, Any]:
        """For --json: strict JSON (a figure that has no finite value is null)."""
        r = self.result
        return {"name": self.name, "status": r.status.value, "value": r.value, "limit": r.limit,
                "remedy": r.remedy, "figures": _finite(r.figures)}


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def run_checks(checks: Iterable[Check], on_record: Callable[[Record], None] | None = None) -> list[Record]:
    """Run ``checks`` in order; ``on_record`` sees each record as soon as it is there."""
    records: list[Record] = []
    failed: set[str] = set()
    for check in checks:
        blocked = [n for n in check.needs if n in failed]
        if blocked:
            result = Result(Status.FAIL, "not measured", f"needs {', '.join(blocked)}",
                            f"fix {blocked[0]} first")
        else:
            try:
                result = check.run()
            except Exception as exc:  # noqa: BLE001  one broken check must not hide the others' findings
                result = Result(Status.FAIL, f"could not check: {type(exc).__name__}: {exc}", "-",
                                "this is a bug in ewbd check: please report it with this line")
        if result.status is Status.FAIL:
            failed.add(check.name)
        record = Record(check.name, result)
        records.append(record)
        if on_record is not None:
            on_record(record)
    return records


def exit_status(records: Iterable[Record]) -> int:
    return EXIT_NOT_READY if any(r.result.status is Status.FAIL for r in records) else EXIT_READY


def format_record(record: Record) -> str:
    """One line: status, name, the measured value, the limit, the remedy."""
    r = record.result
    line = f"{r.status.value:<4}  {record.name:<18} {r.value}  [limit: {r.limit}]"
    return line + (f"  -> {r.remedy}" if r.remedy else "")


def format_summary(records: list[Record]) -> str:
    n = {s: sum(1 for r in records if r.result.status is s) for s in Status}
    verdict = "not ready" if n[Status.FAIL] else "ready" + (" (with warnings)" if n[Status.WARN] else "")
    return (f"ewbd check: {n[Status.OK]} ok, {n[Status.WARN]} warn, {n[Status.FAIL]} fail: {verdict} "
            f"(exit {exit_status(records)})")
