"""record.json: the whole campaign (plan, options, versions, every case's config, measurements,
limits, outcomes and timings), written after every case.

The rule: the record is the one source of the reports (`ewbd campaign --report DIR` rebuilds
junit.xml and report.html from it alone) and of a resume (`--resume DIR` runs the cases whose
entry is not finished). It is replaced atomically (a temporary file renamed over it), so an
interrupted campaign always leaves a readable record.
"""
from __future__ import annotations

import json
import math
import os
import platform
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from ewbd import __version__
from ewbd.campaign.judge import FINISHED, NOT_RUN, OUTCOMES
from ewbd.errors import ConfigError

RECORD = "record.json"
FORMAT = "ewbd-campaign-record"
FORMAT_VERSION = 1


def utc_now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def versions() -> dict[str, str]:
    """The campaign's own (each case's MCAP carries the versions of the run that wrote it)."""
    return {"ewbd": __version__, "python": platform.python_version(), "platform": platform.platform(),
            "host": platform.node()}


def _clean(x: Any) -> Any:
    """JSON without NaN or infinity (strict readers refuse them): None instead."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def save(record: dict, directory: Path) -> None:
    """Replace DIR/record.json atomically."""
    path = directory / RECORD
    tmp = path.with_name(f".{RECORD}.tmp")
    tmp.write_text(json.dumps(_clean(record), indent=1, allow_nan=False) + "\n")
    os.replace(tmp, path)


def load(directory: str | Path, option: str) -> dict:
    """A campaign directory's record, or one ConfigError naming ``option`` (--report, --resume, --baseline)."""
    path = Path(directory) / RECORD
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{option} {directory}: no {RECORD} (not a campaign directory)") from None
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{option} {directory}: {RECORD} is not readable ({getattr(exc, 'strerror', None) or exc})") \
            from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("cases"), list):
        raise ConfigError(f"{option} {directory}: {RECORD} is not an ewbd campaign record")
    if data.get("format_version") != FORMAT_VERSION:
        raise ConfigError(f"{option} {directory}: {RECORD} format version {data.get('format_version')!r} "
                          f"(this ewbd reads {FORMAT_VERSION})")
    return data


def new_record(plan_file: str, plan_dir: Path, plan_data: dict, options: dict, cases: list) -> dict:
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "campaign": plan_data["campaign"],
            "description": plan_data.get("description"), "plan_file": plan_file, "plan_dir": str(plan_dir),
            "plan": plan_data, "metadata": plan_data.get("metadata") or {}, "options": options,
            "versions": versions(), "started_utc": utc_now(), "sessions": [], "baseline": None,
            "cases": [case_stub(c) for c in cases], "summary": {}}


def case_stub(case) -> dict:
    """A case's entry before it runs: what it is (the plan's keys, its config) and NOT RUN."""
    return {"key": case.key, "case_id": case.case_id, "rep": case.rep, "reps": case.reps, "where": case.where,
            "slug": case.slug, "profile": case.profile.name, "profile_s": case.profile.duration_s,
            "backend": case.backend, "rate_hz": case.rate_hz, "timeout_s": case.timeout_s,
            "overrides": list(case.overrides), "changed_keys": list(case.changed_keys),
            "config_file": case.config_file, "config": case.raw_config,
            "limits": case.limits.model_dump(exclude_none=True), "outcome": NOT_RUN, "reason": None}


def reset(entry: dict, case) -> None:
    """The entry as before its case ran: what an earlier (aborted) run left is forgotten."""
    entry.clear()
    entry.update(case_stub(case))


def finished(entry: dict) -> bool:
    return entry.get("outcome") in FINISHED


def summarize(record: dict) -> dict:
    counts = {o: 0 for o in OUTCOMES}
    for c in record["cases"]:
        counts[c.get("outcome", NOT_RUN)] = counts.get(c.get("outcome", NOT_RUN), 0) + 1
    reg = [(c["key"], r) for c in record["cases"] for r in c.get("regression", {}).get("regressions", [])]
    imp = [(c["key"], r) for c in record["cases"] for r in c.get("regression", {}).get("improvements", [])]
    return {"cases": len(record["cases"]), "counts": counts, "regressions": len(reg), "improvements": len(imp),
            "wall_s": sum(c.get("wall_s") or 0.0 for c in record["cases"])}
