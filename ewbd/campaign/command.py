"""`ewbd campaign`: its command line, and everything refused before the first case runs.

The rule: a bad plan, bad options, a bad baseline, an existing output directory, keys the mode
cannot apply: one line naming the key, exit 2, nothing run and no directory made. Then the
campaign runs (execute.py) and its exit status is the verdict (README: Test campaigns).
"""
from __future__ import annotations

import argparse
import sys
from datetime import datetime, timezone
from pathlib import Path

from ewbd.errors import ConfigError

DESCRIPTION = """\
Run a test plan (YAML: cases = profile x config overrides x repetitions, limits on the step
metrics and the run, metadata; README: Test campaigns) unattended, and write junit.xml,
report.html (self-contained), record.json and every case's MCAP into one directory.

  ewbd campaign PLAN.yaml --backend sim --fast        the model, as fast as it goes
  ewbd campaign PLAN.yaml --backend vcan|socketcan    ewbd run per case (vcan: with an ewbd firmware-sim)
  ewbd campaign PLAN.yaml --socket PATH               through a running ewbd serve (what ewbctl can do)
  ewbd campaign --resume DIR                          run what an interrupted campaign left
  ewbd campaign --report DIR                          rebuild junit.xml and report.html from record.json"""

EXIT_STATUSES = """\
exit status:
  0    every case PASS or MARGINAL (MARGINAL fails with --strict), no regression beyond tolerance
  1    a case FAIL, ERROR (a fault, a failed run), TIMEOUT or NOT RUN (on_fault stop), or a regression
  2    bad input (plan, options, baseline, output directory): one line, nothing run
  130  stopped by SIGINT, 143 by SIGTERM: the case in progress ABORTED (safe state), reports written"""


def add_parsers(sub) -> None:
    p = sub.add_parser("campaign", help="run a test plan's cases against limits: JUnit XML, HTML report, JSON record",
                       description=DESCRIPTION, epilog=EXIT_STATUSES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("plan", nargs="?", metavar="PLAN.yaml", help="the test plan")
    p.add_argument("--backend", choices=("sim", "vcan", "socketcan"), help="backend of the cases (default sim)")
    p.add_argument("--fast", action="store_true", help="simulated clock, as fast as it goes (sim only)")
    p.add_argument("--channel", metavar="IF", help="CAN interface (vcan, socketcan)")
    p.add_argument("--socket", metavar="PATH", help="run the cases through the ewbd serve listening here")
    p.add_argument("--service-config", metavar="FILE",
                   help="with --socket: the service's config (its service.settable and gains; "
                        "default /etc/ewbd/ewbd.yaml)")
    p.add_argument("--out", metavar="DIR", help="the campaign's directory (default campaigns/<campaign>-<UTC time>)")
    p.add_argument("--baseline", metavar="DIR", help="an earlier campaign to compare every measurement with")
    p.add_argument("--strict", action="store_true", help="MARGINAL fails the campaign")
    p.add_argument("--resume", metavar="DIR", help="run only the cases an interrupted campaign did not finish")
    p.add_argument("--report", metavar="DIR", help="rebuild junit.xml and report.html from DIR/record.json")
    p.set_defaults(func=cmd_campaign)


def _refuse_mixed(args) -> None:
    given = [f"--{k.replace('_', '-')}" for k in ("backend", "fast", "channel", "socket", "service_config", "out",
                                                    "baseline", "strict") if getattr(args, k)]
    for option in ("report", "resume"):
        if getattr(args, option):
            other = [o for o in ("report", "resume") if o != option and getattr(args, o)]
            if args.plan or given or other:
                raise ConfigError(f"--{option} DIR takes no plan and no other option (it uses the campaign's own: "
                                  f"{(['PLAN'] if args.plan else []) + given + ['--' + o for o in other]} given)")
    if not (args.plan or args.report or args.resume):
        raise ConfigError("campaign: give a PLAN.yaml (or --resume DIR, --report DIR)")
    if args.socket and (args.backend or args.fast or args.channel):
        raise ConfigError("--socket runs the cases through the service, on its backend: no --backend, --fast, --channel")
    if args.service_config and not args.socket:
        raise ConfigError("--service-config is the config of the service --socket talks to: give --socket")
    if args.fast and (args.backend or "sim") != "sim":
        raise ConfigError(f"--fast runs the model only (--backend sim), not {args.backend}")


def _options(args) -> dict:
    backend = None if args.socket else (args.backend or "sim")
    mode = (f"socket {args.socket}" if args.socket else f"{backend}" + (" --fast" if args.fast else "")
            + (f" on {args.channel}" if args.channel else ""))
    return {"mode": mode, "backend": backend, "fast": bool(args.fast), "channel": args.channel,
            "socket": str(Path(args.socket).resolve()) if args.socket else None,
            "service_config": str(Path(args.service_config).resolve()) if args.service_config else None,
            "strict": bool(args.strict)}


def _base_config(options: dict) -> str | None:
    """--socket: every case is the service's config and the case's gains (checked readable here)."""
    if not options["socket"]:
        return None
    from ewbd.config import load_config
    from ewbd.errors import EwbdError
    from ewbd.service import DEFAULT_CONFIG
    path = options["service_config"] or DEFAULT_CONFIG
    try:
        load_config(path)
    except EwbdError as exc:
        raise ConfigError(f"--service-config {path}: {exc}") from None
    return path


def make_runner(options: dict):
    if options["socket"]:
        from ewbd.campaign.socket_mode import SocketRunner
        return SocketRunner(options["socket"], options["service_config"])
    from ewbd.campaign.run_mode import RunRunner
    return RunRunner(options["fast"], options["channel"])


def _out_dir(args, campaign: str) -> Path:
    d = Path(args.out) if args.out else Path("campaigns") / f"{campaign}-{datetime.now(timezone.utc):%Y%m%dT%H%M%SZ}"
    if d.exists() and (not d.is_dir() or any(d.iterdir())):
        raise ConfigError(f"--out {d}: exists and is not an empty directory (--resume {d} continues a campaign)")
    if args.out and not d.parent.is_dir():  # (the default campaigns/ is made with it)
        raise ConfigError(f"--out {d}: directory {d.parent} does not exist")
    return d


def _make_dir(d: Path) -> None:
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {d}: cannot create ({exc.strerror or exc})") from None


def cmd_campaign(args) -> int:
    from ewbd.campaign import record as rec
    from ewbd.campaign.execute import run_campaign, write_reports
    from ewbd.campaign.expand import expand
    from ewbd.campaign.plan import parse_plan, read_plan
    from ewbd.campaign.regression import baseline_of
    _refuse_mixed(args)
    if args.report:
        d = Path(args.report)
        record = rec.load(d, "--report")
        write_reports(record, d)
        print(f"campaign {record['campaign']}: {d / 'junit.xml'}, {d / 'report.html'} rebuilt from {d / rec.RECORD}")
        return record["summary"]["exit_status"]
    if args.resume:
        d = Path(args.resume)
        record = rec.load(d, "--resume")
        plan = parse_plan(record["plan"], f"{record['plan_file']} (as recorded)")
        options = record["options"]
        cases = expand(plan, Path(record["plan_dir"]), options["backend"], options["fast"], _base_config(options))
        if [c.key for c in cases] != [c["key"] for c in record["cases"]]:
            raise ConfigError(f"--resume {d}: the recorded plan no longer expands to the recorded cases "
                              "(a file it names changed?)")
    else:
        plan, data = read_plan(args.plan)
        options = _options(args)
        plan_dir = Path(args.plan).resolve().parent
        cases = expand(plan, plan_dir, options["backend"], options["fast"], _base_config(options))
        baseline = rec.load(args.baseline, "--baseline") if args.baseline else None
        d = _out_dir(args, plan.campaign)
    runner = make_runner(options)
    runner.prepare(cases)
    if not args.resume:
        _make_dir(d)
        record = rec.new_record(str(args.plan), plan_dir, data, options, cases)
        if baseline is not None:
            record["baseline"] = baseline_of(baseline, args.baseline)
        rec.save(record, d)
    print(f"campaign {plan.campaign}: {len(cases)} cases, {options['mode']}, into {d}", file=sys.stderr)
    status = run_campaign(record, plan, cases, runner, d)
    s = record["summary"]
    counts = ", ".join(f"{n} {o}" for o, n in s["counts"].items() if n)
    print(f"campaign {plan.campaign}: {counts}" + (f"; {s['regressions']} regressions, {s['improvements']} "
                                                   "improvements against the baseline" if record.get("baseline") else "")
          + f"; exit status {status}")
    for c in record["cases"]:
        first = c.get("reason") or (c.get("failures") or c.get("marginals") or [""])[0]
        print(f"  {c['outcome']:<8} {c['key']}" + (f"  {first}" if first else ""))
    print(f"  {d / 'report.html'}  {d / 'junit.xml'}  {d / rec.RECORD}")
    return status
