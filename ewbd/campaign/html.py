"""report.html from the record: self-contained (no network: styles inline, plots as PNG data URIs).

The rule: one summary table (PASS / MARGINAL / FAIL / ERROR colours, regressions and
improvements against the baseline), then one section per case: force against setpoint with the
limits drawn (overshoot bound and its marginal band, settling band from the settling-time
limit, rise-time limit), the step table (every measurement, coloured by its outcome, its limit
on hover), the run figures, events and faults, and the relative path of the case's MCAP.
"""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path

from ewbd.campaign.judge import OUTCOMES, fmt, limit_text, words
from ewbd.campaign.plan import RUN_FIELDS, STEP_FIELDS

REPORT = "report.html"
COLOURS = {"PASS": "#2e7d32", "MARGINAL": "#ef8f00", "FAIL": "#c62828", "ERROR": "#6a1b9a", "TIMEOUT": "#ad1457",
           "ABORTED": "#546e7a", "NOT RUN": "#9e9e9e"}
CSS = """
body{font-family:DejaVu Sans,Helvetica,Arial,sans-serif;margin:24px;color:#212121;background:#fff}
h1{font-size:22px;margin:0 0 4px} h2{font-size:17px;margin:28px 0 6px;border-top:1px solid #ddd;padding-top:14px}
table{border-collapse:collapse;margin:8px 0 12px;font-size:12.5px} td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}
th{background:#f3f3f3} td.l,th.l{text-align:left}
.badge{display:inline-block;color:#fff;font-weight:bold;padding:2px 8px;border-radius:3px;font-size:12px}
.cell-PASS{background:#e8f5e9} .cell-MARGINAL{background:#fff3e0} .cell-FAIL{background:#ffebee;font-weight:bold}
.reg{color:#c62828;font-weight:bold} .imp{color:#2e7d32;font-weight:bold} .meta td{text-align:left}
.small{font-size:12px;color:#555} img{max-width:100%;border:1px solid #eee} ul{margin:4px 0 8px}
"""


def badge(outcome: str) -> str:
    return f'<span class="badge" style="background:{COLOURS.get(outcome, "#757575")}">{html.escape(outcome)}</span>'


def _e(x) -> str:
    return html.escape("" if x is None else str(x))


def _plot_png(c: dict) -> str | None:
    """Force and setpoint of the case's decimated trace, with its apply/release limits drawn."""
    tr = c.get("trace")
    if not tr or not tr.get("t_s"):
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(10, 3.4), constrained_layout=True)
    ax.plot(tr["t_s"], tr["setpoint_n"], "k--", lw=1, label="setpoint")
    ax.plot(tr["t_s"], tr["force_n"], lw=1.2, color="#1565c0", label="clamping force")
    limits = c.get("limits") or {}
    steps = c.get("steps") or []
    for i, st in enumerate(steps):
        lim = limits.get(st["direction"]) or {}
        end = steps[i + 1]["t_step_s"] if i + 1 < len(steps) else st["t_step_s"] + st["hold_s"]
        size = st["to_n"] - st["from_n"]
        os_lim = lim.get("overshoot_pct") or {}
        for key, style, colour in (("maximum", "-", "#c62828"), ("marginal_maximum", ":", "#ef8f00")):
            if key in os_lim:
                y = st["to_n"] + size * os_lim[key] / 100.0
                ax.hlines(y, st["t_step_s"], end, colors=colour, linestyles=style, lw=1)
        settle = (lim.get("settling_time_s") or {}).get("maximum")
        if settle is not None and st["t_step_s"] + settle < end:
            band = 0.02 * abs(size)
            ax.fill_between([st["t_step_s"] + settle, end], st["to_n"] - band, st["to_n"] + band, color="#2e7d32",
                            alpha=0.18, lw=0)
        rise = (lim.get("rise_time_s") or {}).get("maximum")
        if rise is not None:
            ax.axvline(st["t_step_s"] + rise, color="#6a1b9a", lw=0.6, alpha=0.5)
    for f in c.get("faults") or []:
        ax.axvline(f["t_s"], color="red", lw=1.2)
    ax.set_xlabel("time since the first tick [s]")
    ax.set_ylabel("force [N]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"{c['key']}: red line overshoot limit, orange its marginal bound, green the 2 % band after the "
                 "settling limit, purple the rise-time limit", fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _cell(m: dict | None) -> str:
    if m is None:
        return "<td></td>"
    cls = f' class="cell-{m["outcome"]}"' if m.get("outcome") else ""
    tip = limit_text(m.get("limit"), m["field"])
    if m.get("baseline") is not None:
        tip += f" | baseline {fmt(m['baseline'], m['field'])}"
    mark = {"regression": ' <span class="reg">▲ regression</span>', "improvement": ' <span class="imp">▼ better</span>',
            "changed": ' <span class="small">changed</span>'}.get(m.get("regression"), "")
    return f'<td{cls} title="{_e(tip)}">{_e(fmt(m["value"], m["field"]))}{mark}</td>'


def _step_table(c: dict) -> str:
    rows: dict[str, dict[str, dict]] = {}
    for m in c.get("measurements", []):
        if m["group"] != "run" and m["field"] in STEP_FIELDS:
            rows.setdefault(m["group"], {})[m["field"]] = m
    if not rows:
        return '<p class="small">no steps in the log</p>'
    limits = c.get("limits") or {}
    head = "".join(f"<th>{_e(words(f))}</th>" for f in STEP_FIELDS)
    out = [f'<table><tr><th class="l">step</th>{head}</tr>']
    for direction in ("apply", "release"):
        lim = limits.get(direction) or {}
        if lim:
            out.append(f'<tr><td class="l small">{direction} limits</td>'
                       + "".join(f'<td class="small">{_e(limit_text(lim.get(f), f))}</td>' for f in STEP_FIELDS) + "</tr>")
        for group, ms in rows.items():
            if group.startswith(direction):
                out.append(f'<tr><td class="l">{_e(group)}</td>' + "".join(_cell(ms.get(f)) for f in STEP_FIELDS) + "</tr>")
    return "".join(out) + "</table>"


def _run_table(c: dict) -> str:
    ms = {m["field"]: m for m in c.get("measurements", []) if m["group"] == "run"}
    head = "".join(f"<th>{_e(words(f))}</th>" for f in RUN_FIELDS)
    lims = "".join(f'<td class="small">{_e(limit_text(ms[f]["limit"], f) if f in ms else "")}</td>' for f in RUN_FIELDS)
    return (f'<table><tr><th class="l">run</th>{head}</tr><tr><td class="l small">limits</td>{lims}</tr>'
            f'<tr><td class="l">measured</td>{"".join(_cell(ms.get(f)) for f in RUN_FIELDS)}</tr></table>')


def _events(c: dict) -> str:
    events = c.get("events") or []
    faults = c.get("faults") or []
    out = [f"<p><b>faults:</b> {len(faults)}" + "".join(f"<br>{f['t_s']:.3f} s {_e(f['message'])}" for f in faults)
           + "</p>"]
    if events:
        out.append(f'<details><summary>events ({c.get("events_total", len(events))}, overrun warnings '
                   f'{c.get("overrun_events", 0)})</summary><table><tr><th>t s</th><th class="l">level</th>'
                   '<th class="l">name</th><th class="l">message</th></tr>')
        out += [f'<tr><td>{e["t_s"]:.3f}</td><td class="l">{_e(e["level"])}</td><td class="l">{_e(e["name"])}</td>'
                f'<td class="l">{_e(e["message"])}</td></tr>' for e in events]
        out.append("</table></details>")
    return "".join(out)


def _case_section(c: dict) -> str:
    out = [f'<h2 id="{_e(c["slug"])}">{badge(c["outcome"])} {_e(c["key"])}</h2>',
           f'<p class="small">profile {_e(c["profile"])} ({c["profile_s"]:g} s), backend {_e(c["backend"] or "the service")}, '
           f'{c["rate_hz"]:g} Hz; wall time {c.get("wall_s") or 0:.2f} s; started {_e(c.get("started_utc"))}<br>'
           f'config: {_e(", ".join(c.get("overrides") or []) or "the defaults")}'
           + (f" over {_e(c['config_file'])}" if c.get("config_file") else "") + "<br>"
           + (f'MCAP: <a href="{_e(c["mcap"])}">{_e(c["mcap"])}</a>' if c.get("mcap") else "no MCAP") + "</p>"]
    if c.get("reason"):
        out.append(f"<p><b>{_e(c['outcome'])}:</b> {_e(c['reason'])}</p>")
    notes = [("failed", c.get("failures") or []), ("marginal", c.get("marginals") or [])]
    reg = c.get("regression") or {}
    notes += [("regression", reg.get("regressions", [])), ("improvement", reg.get("improvements", []))]
    for title, items in notes:
        if items:
            out.append(f"<p><b>{title}:</b></p><ul>" + "".join(f"<li>{_e(i)}</li>" for i in items) + "</ul>")
    png = _plot_png(c)
    if png:
        out.append(f'<img alt="force and setpoint of {_e(c["key"])}" src="data:image/png;base64,{png}">')
    out += [_step_table(c), _run_table(c), _events(c)]
    return "".join(out)


def _summary(record: dict) -> str:
    s = record.get("summary") or {}
    counts = s.get("counts", {})
    out = ["<p>" + " ".join(f"{badge(o)} {counts.get(o, 0)}" for o in OUTCOMES if counts.get(o)) + "</p>"]
    base = record.get("baseline")
    if base:
        out.append(f'<p>baseline: {_e(base["campaign"])} of {_e(base["started_utc"])} ({_e(base["dir"])}): '
                   f'<span class="reg">{s.get("regressions", 0)} regressions</span>, '
                   f'<span class="imp">{s.get("improvements", 0)} improvements</span></p>')
    out.append('<table><tr><th class="l">case</th><th>outcome</th><th class="l">first failure or reason</th>'
               '<th>regressions</th><th>improvements</th><th>wall s</th></tr>')
    for c in record["cases"]:
        reg = c.get("regression") or {}
        first = c.get("reason") or (c.get("failures") or c.get("marginals") or [""])[0]
        out.append(f'<tr><td class="l"><a href="#{_e(c["slug"])}">{_e(c["key"])}</a></td><td>{badge(c["outcome"])}</td>'
                   f'<td class="l">{_e(first)}</td><td>{len(reg.get("regressions", []))}</td>'
                   f'<td>{len(reg.get("improvements", []))}</td><td>{c.get("wall_s") or 0:.2f}</td></tr>')
    return "".join(out) + "</table>"


def _header(record: dict) -> str:
    meta = record.get("metadata") or {}
    rows = [("campaign", record["campaign"]), ("description", record.get("description")),
            *[(k, v) for k, v in meta.items() if v is not None], ("mode", record["options"].get("mode")),
            ("plan", record.get("plan_file")), ("started", record.get("started_utc")),
            ("ewbd", record["versions"].get("ewbd")), ("host", record["versions"].get("host")),
            ("exit status", (record.get("summary") or {}).get("exit_status"))]
    return '<table class="meta">' + "".join(f"<tr><th class='l'>{_e(k)}</th><td>{_e(v)}</td></tr>"
                                            for k, v in rows if v is not None) + "</table>"


def write_html(record: dict, directory: Path) -> Path:
    body = [f"<h1>ewbd campaign {_e(record['campaign'])}</h1>", _header(record), _summary(record)]
    body += [_case_section(c) for c in record["cases"]]
    page = (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>ewbd campaign '
            f'{_e(record["campaign"])}</title><style>{CSS}</style></head><body>{"".join(body)}</body></html>\n')
    path = directory / REPORT
    path.write_text(page)
    return path
