"""Checks of what the daemon reads and writes on disk: the config (already valid: a bad one never
gets here, it is exit 2), the log directory (written to for real, then cleaned up) and its free
space against the retention limit or hours of logging at the rate the loop run measured.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from ewbd.check.base import Check, Figures, Result, Status

#: hours of logging the log directory must hold at least (a day's bench work) when it cannot hold
#: service.log_keep_gb
MIN_LOG_HOURS = 8.0
GB = 1e9


class ConfigCheck(Check):
    """The config loaded and validated (a bad one is a one-line exit 2 before any check); its
    warnings (e.g. a plant close to self-locking) are this check's."""

    name = "config"

    def __init__(self, source: str, overrides: tuple[str, ...], warnings: list[str]):
        self.source, self.overrides, self.warnings = source, overrides, warnings

    def run(self) -> Result:
        what = f"valid: {self.source}" + (f" with {len(self.overrides)} --set" if self.overrides else "")
        if self.warnings:
            return Result(Status.WARN, f"{what}; " + "; ".join(self.warnings), "loads, no warnings",
                          "see the warning", {"warnings": self.warnings})
        return Result(Status.OK, what, "loads, no warnings")


def existing_ancestor(d: Path) -> Path:
    """``d`` or its nearest ancestor that exists."""
    p = d.absolute()
    while not p.exists() and p.parent != p:
        p = p.parent
    return p


def _can_write(d: Path) -> str | None:
    """Why a file cannot be made in ``d`` (one is made and removed), or None."""
    try:
        fd, name = tempfile.mkstemp(dir=d, prefix=".ewbd-check-")
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(name)
    return None


class LogDirectoryCheck(Check):
    """logging.directory (where `ewbd run` and `ewbd serve` write): writable, or makeable."""

    name = "log.directory"

    def __init__(self, directory: Path):
        self.directory = directory

    def run(self) -> Result:
        d = self.directory
        base = existing_ancestor(d)
        limit = "writable by this user (or makeable)"
        remedy = (f"mkdir -p {d} and give it to the user that runs ewbd (the unit: LogsDirectory=ewbd, "
                  "/var/log/ewbd), or set logging.directory to a writable place")
        if not base.is_dir():
            return Result(Status.FAIL, f"{d}: {base} is not a directory", limit, remedy)
        why = _can_write(base)
        if why is not None:
            where = "" if base == d.absolute() else f" (nor can it be made in {base})"
            return Result(Status.FAIL, f"{d}: not writable{where}: {why}", limit, remedy)
        if base != d.absolute():
            return Result(Status.OK, f"{d}: does not exist yet; made in {base} on the first run", limit)
        return Result(Status.OK, f"{d}: writable", limit)


class LogSpaceCheck(Check):
    """Free space in the log directory's file system: room for service.log_keep_gb (what the
    service keeps, its own old logs counted as room), else for MIN_LOG_HOURS at the log rate the
    loop run measured."""

    name = "log.space"
    needs = ("log.directory",)

    def __init__(self, directory: Path, keep_gb: float, figures: Figures,
                 disk_usage: Callable[[str], tuple[int, int, int]] = shutil.disk_usage):
        self.directory, self.keep_gb, self.figures, self.disk_usage = directory, keep_gb, figures, disk_usage

    def run(self) -> Result:
        d = self.directory
        free = self.disk_usage(str(existing_ancestor(d)))[2]
        kept = sum(p.stat().st_size for p in d.glob("ewbd-*.mcap")) if d.is_dir() else 0
        rate = self.figures.log_bytes_per_s
        hours = free / rate / 3600 if rate else None
        figures = {"free_bytes": free, "ewbd_logs_bytes": kept, "keep_bytes": self.keep_gb * GB,
                   "log_bytes_per_s": rate, "hours_of_logging": hours}
        at_rate = f", {hours:.0f} h of logging at {rate / 1e6:.2f} MB/s" if hours is not None else ""
        value = f"{free / GB:.1f} GB free" + (f" (+ {kept / GB:.1f} GB of ewbd logs)" if kept else "") + at_rate
        limit = f"service.log_keep_gb {self.keep_gb:g} GB, else {MIN_LOG_HOURS:g} h of logging"
        if free + kept >= self.keep_gb * GB:
            return Result(Status.OK, value, limit, figures=figures)
        remedy = (f"free space on {existing_ancestor(d)}, move logging.directory, or lower service.log_keep_gb "
                  f"to {(free + kept) / GB * 0.9:.1f} (the service then deletes old logs before the disk fills)")
        if hours is None:
            return Result(Status.WARN, value + "; the log rate was not measured (see timing.tick)", limit, remedy,
                          figures)
        if hours >= MIN_LOG_HOURS:
            return Result(Status.WARN, value + ": the disk fills before the service's retention limit", limit,
                          remedy, figures)
        return Result(Status.FAIL, value, limit, remedy, figures)
