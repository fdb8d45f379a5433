"""junit.xml from the record: one testcase per case and repetition.

The rule (what CI servers read): FAIL is a ``<failure>`` whose message is the first failed
limit ("apply step 3 (0→4087 N): overshoot 5.31 % > 5.5 %") and whose text lists them all;
ERROR, TIMEOUT and ABORTED are an ``<error>`` of that type with the reason; a case that never
ran is ``<skipped>``; MARGINAL passes, with an ``outcome`` property and a note in system-out.
A regression beyond tolerance is a ``<failure type="regression">`` (the campaign exits non-zero
on it). Every measured value is a property ``<name>`` (its limit ``<name>.limit``), and the
outcome a property ``outcome``.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from ewbd.campaign.judge import ABORTED, ERROR, FAIL, MARGINAL, NOT_RUN, TIMEOUT, fmt, limit_text

JUNIT = "junit.xml"


def _value(v) -> str:
    if v is None:
        return "none"
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else str(v)


def _testcase(suite: ET.Element, record: dict, c: dict) -> tuple[str, float]:
    tc = ET.SubElement(suite, "testcase", name=c["key"], classname=f"{record['campaign']}.{c['case_id']}",
                       time=f"{c.get('wall_s') or 0.0:.3f}")
    props = ET.SubElement(tc, "properties")
    ET.SubElement(props, "property", name="outcome", value=c["outcome"])
    for k in ("profile", "backend", "mcap"):
        if c.get(k) is not None:
            ET.SubElement(props, "property", name=k, value=str(c[k]))
    for m in c.get("measurements", []):
        ET.SubElement(props, "property", name=m["name"], value=_value(m["value"]))
        if m.get("limit"):
            ET.SubElement(props, "property", name=f"{m['name']}.limit", value=limit_text(m["limit"], m["field"]))
        if m.get("regression") not in (None, "same"):
            ET.SubElement(props, "property", name=f"{m['name']}.{m['regression']}",
                          value=f"{fmt(m['baseline'], m['field'])} -> {fmt(m['value'], m['field'])}")
    outcome, out_lines = c["outcome"], []
    if outcome == FAIL:
        el = ET.SubElement(tc, "failure", message=c["failures"][0], type="limit")
        el.text = "\n".join(c["failures"])
    elif outcome in (ERROR, TIMEOUT, ABORTED):
        el = ET.SubElement(tc, "error", message=c.get("reason") or outcome.lower(), type=outcome)
        el.text = "\n".join([c.get("reason") or ""] + c.get("failures", []))
    elif outcome == NOT_RUN:
        ET.SubElement(tc, "skipped", message=c.get("reason") or "not run")
    if outcome == MARGINAL:
        out_lines += [f"MARGINAL: {m}" for m in c.get("marginals", [])]
    regressions = c.get("regression", {}).get("regressions", []) if c.get("regression") else []
    if regressions and outcome not in (FAIL, ERROR, TIMEOUT, ABORTED, NOT_RUN):
        el = ET.SubElement(tc, "failure", message=f"regression: {regressions[0]}", type="regression")
        el.text = "\n".join(regressions)
    reg = c.get("regression") or {}
    out_lines += [f"regression: {r}" for r in reg.get("regressions", [])]
    out_lines += [f"improvement: {r}" for r in reg.get("improvements", [])]
    if c.get("mcap"):
        out_lines.append(f"log: {c['mcap']}")
    if out_lines:
        ET.SubElement(tc, "system-out").text = "\n".join(out_lines)
    return outcome, c.get("wall_s") or 0.0


def write_junit(record: dict, directory: Path) -> Path:
    suites = ET.Element("testsuites", name=record["campaign"])
    suite = ET.SubElement(suites, "testsuite", name=record["campaign"], timestamp=record["started_utc"][:19],
                          hostname=record.get("versions", {}).get("host", ""))
    props = ET.SubElement(suite, "properties")
    for k, v in (record.get("metadata") or {}).items():
        if v is not None:
            ET.SubElement(props, "property", name=f"metadata.{k}", value=str(v))
    ET.SubElement(props, "property", name="mode", value=str(record["options"].get("mode")))
    if record.get("baseline"):
        ET.SubElement(props, "property", name="baseline", value=record["baseline"]["dir"])
    results = [_testcase(suite, record, c) for c in record["cases"]]
    counts = {"tests": len(results),
              "failures": sum(1 for o, _ in results if o == FAIL) + sum(
                  1 for c in record["cases"] if c["outcome"] not in (FAIL, ERROR, TIMEOUT, ABORTED, NOT_RUN)
                  and (c.get("regression") or {}).get("regressions")),
              "errors": sum(1 for o, _ in results if o in (ERROR, TIMEOUT, ABORTED)),
              "skipped": sum(1 for o, _ in results if o == NOT_RUN)}
    total_s = sum(t for _, t in results)
    for el in (suites, suite):
        for k, v in counts.items():
            el.set(k, str(v))
        el.set("time", f"{total_s:.3f}")
    ET.indent(suites)
    path = directory / JUNIT
    ET.ElementTree(suites).write(path, encoding="utf-8", xml_declaration=True)
    return path
