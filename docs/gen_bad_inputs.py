"""The bad-input table (docs/bad-inputs.md): each input an operator may get wrong, run for real.

Every case runs `ewbd` or `ewbctl` as a subprocess in a fresh temporary directory (with the
files the case needs), and records the message (stderr), the exit status and the files the
command created, changed or removed there. The expectation for every refused input: one line
that names the problem, exit 2, nothing left behind.

    .venv/bin/python docs/gen_bad_inputs.py [--out docs/bad-inputs.md]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXE = {"ewbd": [sys.executable, "-m", "ewbd"], "ewbctl": [sys.executable, "-m", "ewbd.service.ewbctl"]}
MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class Case:
    what: str
    argv: list[str]                                   # argv[0] is ewbd or ewbctl
    files: dict[str, str | bytes] = field(default_factory=dict)  # made in the case's directory first
    needs_log: bool = False                           # a real log as run.mcap (and a cut one as cut.mcap)
    needs_server: bool = False                        # an `ewbd serve` running on ./ctl.sock


SERVE_CFG = "logging:\n  directory: logs\nservice:\n  backend: sim\n  socket: ctl.sock\n"
PROFILE_OK = "points: [[0, 0], [0.1, 0], [0.1, 1000], [0.5, 1000]]\n"

CASES = [
    # configuration values
    Case("NaN gain in a config file (`ewbd design --config`)", ["ewbd", "design", "--config", "nan.yaml"],
         {"nan.yaml": "controller:\n  kp: .nan\n"}),
    Case("NaN gain on the command line", ["ewbd", "simulate", "--set", "controller.kp=.nan"]),
    Case("infinite gain (1e999 reads as inf)", ["ewbd", "run", "--set", "controller.kp=1e999", "--duration", "1"]),
    Case("negative gain", ["ewbd", "run", "--set", "controller.kd=-1e-5", "--duration", "1"]),
    Case("infinite safety limit", ["ewbd", "run", "--set", "safety.max_force_n=.inf", "--duration", "1"]),
    Case("NaN in a plant key", ["ewbd", "simulate", "--set", "plant.wedge_mass_kg=.nan"]),
    Case("unknown config key", ["ewbd", "run", "--set", "plant.nosuch=1", "--duration", "1"]),
    Case("unknown section in a config file", ["ewbd", "design", "--config", "c.yaml"], {"c.yaml": "plants:\n  mu: 0.4\n"}),
    Case("wrong type", ["ewbd", "run", "--set", "controller.kp=abc", "--duration", "1"]),
    Case("bad --set syntax", ["ewbd", "run", "--set", "plant.mu", "--duration", "1"]),
    Case("self-locking friction", ["ewbd", "run", "--set", "plant.mu=0.5", "--duration", "1"]),
    Case("self-locking design", ["ewbd", "design", "--mu", "0.5"]),
    Case("self-locking screw (back-driven efficiency <= 0)",
         ["ewbd", "run", "--set", "plant.screw_efficiency_by_direction=true", "--set", "plant.screw_efficiency=0.45",
          "--duration", "1"]),
    Case("negative disc speed", ["ewbd", "run", "--set", "rig.disc_speed_radps=-5", "--duration", "1"]),
    Case("disc speed table going negative",
         ["ewbd", "simulate", "--set", "rig.disc_speed_radps=[[0, 50], [10, -1]]"]),
    Case("wet table factor of zero", ["ewbd", "run", "--set", "plant.wet_table=[[0, 1.0], [5, 0.0]]",
                                      "--duration", "1"]),
    Case("duplicate key in a config file", ["ewbd", "design", "--config", "dup.yaml"],
         {"dup.yaml": "controller:\n  kp: 1e-4\n  ki: 1e-4\n  kp: 2e-4\n"}),
    Case("config file not YAML", ["ewbd", "design", "--config", "bad.yaml"], {"bad.yaml": "plant: [mu: 0.4\n"}),
    Case("config file not a mapping", ["ewbd", "design", "--config", "list.yaml"], {"list.yaml": "- 1\n- 2\n"}),
    Case("missing config file", ["ewbd", "run", "--config", "missing.yaml", "--duration", "1"]),
    Case("config path is a directory", ["ewbd", "design", "--config", "."]),
    Case("config file not text", ["ewbd", "design", "--config", "bin.yaml"], {"bin.yaml": b"\xff\xfe\x00plant"}),
    # rate and run length
    Case("rate too low for the command watchdog", ["ewbd", "run", "--rate", "1", "--duration", "1"]),
    Case("rate too high", ["ewbd", "run", "--rate", "30000", "--duration", "1"]),
    Case("rate not a number", ["ewbd", "run", "--rate", "fast"]),
    Case("infinite duration", ["ewbd", "run", "--duration", "inf"]),
    Case("negative duration", ["ewbd", "run", "--duration", "-1"]),
    Case("duration beyond a day", ["ewbd", "run", "--fast", "--duration", "1e12"]),
    Case("simulate: duration beyond memory", ["ewbd", "simulate", "--duration", "1e12"]),
    Case("simulate: step at 1e9 s", ["ewbd", "simulate", "--profile", "step:5000@1e9"]),
    Case("run: step at 1e9 s", ["ewbd", "run", "--fast", "--profile", "step:5000@1e9"]),
    # profiles
    Case("profile: not a number", ["ewbd", "run", "--profile", "step:lots", "--duration", "1"]),
    Case("profile: negative step time", ["ewbd", "simulate", "--profile", "step:1000@-1"]),
    Case("profile: unknown name", ["ewbd", "simulate", "--profile", "ramp"]),
    Case("profile: missing file", ["ewbd", "simulate", "--profile", "missing.yaml"]),
    Case("profile: decreasing times", ["ewbd", "simulate", "--profile", "p.yaml"],
         {"p.yaml": "points: [[0, 0], [1, 100], [0.5, 200]]\n"}),
    Case("profile: duplicate key", ["ewbd", "simulate", "--profile", "p.yaml"],
         {"p.yaml": "points: [[0, 0], [1, 500]]\npoints: [[0, 0]]\n"}),
    Case("profile beyond the setpoint limit", ["ewbd", "run", "--fast", "--profile", "step:20000"]),
    Case("negative force profile", ["ewbd", "run", "--fast", "--profile", "step:-5000"]),
    # backends
    Case("unknown backend", ["ewbd", "run", "--backend", "nosuch", "--duration", "1"]),
    Case("vcan backend, no vcan on this machine", ["ewbd", "run", "--backend", "vcan", "--duration", "1"]),
    Case("--fast with vcan", ["ewbd", "run", "--fast", "--backend", "vcan", "--duration", "1"]),
    # log files
    Case("log directory missing", ["ewbd", "run", "--fast", "--duration", "1", "--log", "no/dir/x.mcap"]),
    Case("log path is a directory", ["ewbd", "run", "--fast", "--duration", "1", "--log", "."]),
    Case("log directory cannot be made", ["ewbd", "run", "--fast", "--duration", "1", "--set",
                                          "logging.directory=/proc/ewbd-runs"]),
    Case("existing log without --overwrite", ["ewbd", "run", "--fast", "--duration", "1", "--log", "old.mcap"],
         {"old.mcap": b"an earlier run\n" * 100}),
    # report
    Case("report: missing file", ["ewbd", "report", "missing.mcap"]),
    Case("report: empty file", ["ewbd", "report", "empty.mcap"], {"empty.mcap": b""}),
    Case("report: a README", ["ewbd", "report", "README.md"], {"README.md": "# ewbd\n\nThe rig controller.\n"}),
    Case("report: 20 bytes", ["ewbd", "report", "x.mcap"], {"x.mcap": bytes(range(20))}),
    Case("report: the first 20 bytes of a log", ["ewbd", "report", "head.mcap"], needs_log=True),
    Case("report: truncated log (read, cut step marked)", ["ewbd", "report", "cut.mcap"], needs_log=True),
    Case("report: --plot with a text extension", ["ewbd", "report", "run.mcap", "--plot", "x.txt"], needs_log=True),
    Case("report: --plot in a missing directory", ["ewbd", "report", "run.mcap", "--plot", "no/x.png"],
         needs_log=True),
    # replay, can-export, report A B, live view
    Case("replay: missing file", ["ewbd", "replay", "missing.mcap"]),
    Case("replay: a README", ["ewbd", "replay", "README.md"], {"README.md": "# ewbd\n\nThe rig controller.\n"}),
    Case("replay: the first 20 bytes of a log", ["ewbd", "replay", "head.mcap"], needs_log=True),
    Case("replay: truncated log (replayed up to its last chunk)", ["ewbd", "replay", "cut.mcap"], needs_log=True),
    Case("replay: --set of an unknown key", ["ewbd", "replay", "run.mcap", "--set", "controller.nope=1"],
         needs_log=True),
    Case("replay: --set of a negative gain", ["ewbd", "replay", "run.mcap", "--set", "controller.kp=-1"],
         needs_log=True),
    Case("replay: --plot with a text extension", ["ewbd", "replay", "run.mcap", "--plot", "x.txt"], needs_log=True),
    Case("can-export: a model-backend log (no /ewb/can)", ["ewbd", "can-export", "run.mcap", "--format", "log"],
         needs_log=True),
    Case("can-export: unknown format", ["ewbd", "can-export", "run.mcap", "--format", "trc"], needs_log=True),
    Case("can-export: -o with another format's extension",
         ["ewbd", "can-export", "run.mcap", "--format", "blf", "-o", "x.log"], needs_log=True),
    Case("report A B: three logs", ["ewbd", "report", "run.mcap", "run.mcap", "cut.mcap"], needs_log=True),
    Case("report A B: B missing", ["ewbd", "report", "run.mcap", "missing.mcap"], needs_log=True),
    Case("run --live without a log", ["ewbd", "run", "--fast", "--live", "--log", "none"]),
    Case("run --live-port out of range", ["ewbd", "run", "--fast", "--live", "--live-port", "70000", "--log", "x.mcap"]),
    # protocol
    Case("bus load beyond the bus capacity (warns, exit 0)", ["ewbd", "protocol", "--bus-load", "--rate", "5000"]),
    Case("protocol: zero rate", ["ewbd", "protocol", "--rate", "0"]),
    # service
    Case("serve: socket directory missing", ["ewbd", "serve", "--config", "svc.yaml", "--socket", "no/dir/x.sock"],
         {"svc.yaml": SERVE_CFG, "logs/.keep": ""}),
    Case("serve: socket of a running instance", ["ewbd", "serve", "--config", "svc.yaml"],
         {"svc.yaml": SERVE_CFG, "logs/.keep": ""}, needs_server=True),
    Case("ewbctl: no daemon", ["ewbctl", "--socket", "none.sock", "status"]),
    Case("ewbctl: negative timeout", ["ewbctl", "--socket", "none.sock", "--timeout", "-1", "status"]),
    Case("ewbctl: infinite timeout", ["ewbctl", "--socket", "none.sock", "--timeout", "inf", "status"]),
    Case("ewbctl: NaN timeout", ["ewbctl", "--socket", "none.sock", "--timeout", "nan", "status"]),
    Case("ewbctl: unknown command", ["ewbctl", "--socket", "none.sock", "launch"]),
    Case("ewbctl: setpoint not a number", ["ewbctl", "--socket", "none.sock", "setpoint", "much"]),
    Case("ewbctl: set without a value", ["ewbctl", "--socket", "none.sock", "set", "controller.kp"]),
    Case("ewbctl: profile file missing", ["ewbctl", "--socket", "none.sock", "run", "ramp.yaml"]),
    Case("ewbctl: setpoint beyond the limit (daemon's reply)", ["ewbctl", "--socket", "ctl.sock", "setpoint", "1e6"],
         {"svc.yaml": SERVE_CFG, "logs/.keep": ""}, needs_server=True),
    Case("ewbctl: unknown key for set (daemon's reply)",
         ["ewbctl", "--socket", "ctl.sock", "set", "plant.mu", "0.4"],
         {"svc.yaml": SERVE_CFG, "logs/.keep": ""}, needs_server=True),
]


def _snapshot(d: Path) -> dict[str, str]:
    out = {}
    for p in sorted(d.rglob("*")):
        rel = str(p.relative_to(d))
        if p.is_dir():
            out[rel + "/"] = "dir"
        elif p.is_socket():
            out[rel] = "socket"
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _changes(before: dict[str, str], after: dict[str, str]) -> str:
    made = [k for k in after if k not in before]
    changed = [k for k in after if k in before and after[k] != before[k]]
    gone = [k for k in before if k not in after]
    parts = ([f"created {', '.join(made)}"] if made else []) + ([f"changed {', '.join(changed)}"] if changed else []) \
        + ([f"removed {', '.join(gone)}"] if gone else [])
    return "; ".join(parts) or "none"


def _make_log(d: Path) -> Path:
    log = d / "run.mcap"
    subprocess.run(EXE["ewbd"] + ["run", "--fast", "--profile", "step:2000@0.1", "--log", str(log), "--json"],
                   check=True, capture_output=True, timeout=120)
    return log


def _start_server(d: Path) -> subprocess.Popen:
    proc = subprocess.Popen(EXE["ewbd"] + ["serve", "--config", "svc.yaml", "--socket", "ctl.sock"], cwd=d,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # until the loop ticks (then SIGTERM is handled)
        p = subprocess.run(EXE["ewbctl"] + ["--socket", "ctl.sock", "--json", "status"], cwd=d, capture_output=True,
                           text=True)
        if p.returncode == 0 and json.loads(p.stdout).get("tick", 0) > 0:
            return proc
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("ewbd serve did not start")


def _clean(text: str, d: Path) -> str:
    text = text.replace(str(d) + "/", "").replace(str(d), ".")
    return re.sub(r"ewbd-\d{8}T\d{6}(\.\d+)?Z\.mcap", "ewbd-<UTC>.mcap", text)


def run_case(case: Case, d: Path, log: Path) -> dict:
    for name, content in case.files.items():
        p = d / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(content if isinstance(content, bytes) else content.encode())
    if case.needs_log:
        data = log.read_bytes()
        (d / "run.mcap").write_bytes(data)
        (d / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
        (d / "head.mcap").write_bytes(data[:20])
    server = _start_server(d) if case.needs_server else None
    try:
        before = _snapshot(d)
        p = subprocess.run(EXE[case.argv[0]] + case.argv[1:], cwd=d, capture_output=True, text=True, timeout=300,
                           env={k: v for k, v in os.environ.items() if k not in ("EWBD_SOCKET", "NOTIFY_SOCKET")})
        after = _snapshot(d)
    finally:
        if server is not None:
            server.send_signal(signal.SIGTERM)
            server.wait(60)
    if server is not None:  # the running instance's own log grows meanwhile: not the case's doing
        for k in after:
            if k in before and k.startswith("logs/"):
                after[k] = before[k]
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    return {"input": " ".join(shlex.quote(a) for a in case.argv), "what": case.what, "status": p.returncode,
            "message": _clean(" / ".join(lines), d) if lines else "(none)", "lines": len(lines),
            "files": _clean(_changes(before, after), d),
            "stdout": _clean(p.stdout.strip().splitlines()[0], d) if p.stdout.strip() else ""}


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def markdown(rows: list[dict]) -> str:
    refused = [r for r in rows if r["status"] != 0]
    clean = [r for r in refused if r["lines"] == 1 and r["files"] == "none" and "Traceback" not in r["message"]]
    out = ["# Bad inputs", "",
           "Generated by `.venv/bin/python docs/gen_bad_inputs.py`: each input run as a real subprocess in a fresh",
           "temporary directory (holding only the files the case needs). *Files* is what the command created,",
           "changed or removed there. Exit statuses: 0 ok, 1 a fault / the daemon refused a request (ewbctl),",
           "2 bad input (README, *Exit statuses*).", "",
           f"{len(rows)} inputs; {len(refused)} refused, {len(clean)} of them with exactly one line and no file "
           "left behind.", "",
           "| # | input | what | exit | message (stderr) | files |", "|---|---|---|---|---|---|"]
    for i, r in enumerate(rows, 1):
        msg = r["message"] if r["status"] != 0 or r["message"] != "(none)" else f"(stdout: {r['stdout']})"
        out.append(f"| {i} | `{_cell(r['input'])}` | {_cell(r['what'])} | {r['status']} | {_cell(msg)} | "
                   f"{_cell(r['files'])} |")
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(REPO / "docs" / "bad-inputs.md"))
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="ewbd-bad-") as tmp:
        base = Path(tmp)
        (base / "log").mkdir()
        log = _make_log(base / "log")
        for i, case in enumerate(CASES, 1):
            d = base / f"case{i:02d}"
            d.mkdir()
            row = run_case(case, d, log)
            rows.append(row)
            print(f"{i:3d} exit {row['status']}  {row['input']}\n      {row['message'][:150]}\n      files: "
                  f"{row['files']}", file=sys.stderr)
            shutil.rmtree(d, ignore_errors=True)
    Path(args.out).write_text(markdown(rows))
    print(f"wrote {args.out} ({len(rows)} inputs)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
