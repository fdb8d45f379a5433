"""The ``ewbd`` command line. Every EwbdError becomes one line on stderr and its exit status.

SIGINT and SIGTERM are caught first, before any heavy import (``EarlySignals``): `ewbd run` and
`ewbd serve` honour one as soon as their loop runs (safe state, log closed, exit 0); every other
command gets it back as it always did (KeyboardInterrupt: 130; SIGTERM: the process ends).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from ewbd.errors import EwbdError, RunFaulted
from ewbd.loop.stop_signals import EarlySignals


class OneLineParser(argparse.ArgumentParser):
    """A usage error is one line and exit 2, like every other bad input (not argparse's usage block)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _config_args(p: argparse.ArgumentParser) -> None:
    from ewbd.config import add_config_arguments
    add_config_arguments(p)


def _load(args, extra: list[str] = ()):  # -> (EwbdConfig, dict)
    from ewbd.config import load_config
    return load_config(args.config, list(args.overrides) + list(extra))


def _rate(args) -> list[str]:
    """--rate as the override it is (loop.rate_hz: its range is the config's)."""
    return [f"loop.rate_hz={args.rate!r}"] if args.rate is not None else []


def _checked_ticks(args, config, profile, *, in_memory: bool = False) -> int:
    """The run's length (--duration, else the profile's) within its bounds, before anything is made."""
    from ewbd.programmes import checked_ticks
    if args.duration is None:
        return checked_ticks(profile.duration_s, config.loop.rate_hz, f"profile {profile.name}", in_memory=in_memory)
    return checked_ticks(args.duration, config.loop.rate_hz, f"--duration {args.duration:g}", in_memory=in_memory)


def cmd_design(args) -> int:
    from ewbd.tools.design import format_sizing, sizing
    extra = []
    if args.geometry:
        extra.append(f"plant.geometry={args.geometry}")
    if args.mu is not None:
        extra.append(f"plant.mu={args.mu!r}")
    if args.alpha is not None:
        extra.append(f"plant.alpha_deg={args.alpha!r}")
    if args.braking_force is not None:
        extra.append(f"design.braking_force_n={args.braking_force!r}")
    config, _ = _load(args, extra)
    s = sizing(config)
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        print(format_sizing(s))
    for w in s["warnings"]:
        print(f"ewbd: warning: {w}", file=sys.stderr)
    return 0


def cmd_simulate(args) -> int:
    from ewbd.engine import simulate
    from ewbd.metrics import format_table, metrics_of_result
    from ewbd.programmes import parse_programme
    config, _ = _load(args, _rate(args))
    profile = parse_programme(args.profile)
    _checked_ticks(args, config, profile, in_memory=True)
    result = simulate(config, profile, args.duration)
    steps = metrics_of_result(result)
    if args.json:
        print(json.dumps({"profile": profile.name, "rate_hz": config.loop.rate_hz,
                          "duration_s": float(result.t_s[-1]), "steps": [s.as_dict() for s in steps],
                          "fault": result.fault, "fault_cause": result.fault_cause}, indent=2))
    else:
        print(f"profile {profile.name}, {config.loop.rate_hz:g} Hz, {result.t_s[-1]:.3f} s simulated")
        print(format_table(steps))
    if result.fault is not None:  # the plant self-locked: the run ended there, as `ewbd run` ends in a fault
        raise RunFaulted(f"simulation ended early: {result.fault}: {result.fault_cause}")
    return 0


def _make_dirs(d: Path) -> list[Path]:
    """mkdir -p; returns the directories it created, deepest first (to remove them again)."""
    missing = [p for p in (d, *d.parents) if not p.exists()]
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _remove_empty(missing)
        raise _log_error(f"log directory {d}: cannot create ({exc.strerror or exc})") from None
    return missing


def _remove_empty(dirs: list[Path]) -> None:
    for p in dirs:
        try:
            p.rmdir()  # only if empty
        except OSError:
            return


def _live_view(args) -> tuple[str, int] | None:
    """--live [--live-host H] [--live-port P], checked before anything starts."""
    from ewbd.errors import ConfigError
    if not args.live:
        if args.live_host is not None or args.live_port is not None:
            raise ConfigError("--live-host/--live-port need --live")
        return None
    if args.log == "none":
        raise ConfigError("--live needs a log: the live view is fed by the log's writer (drop --log none)")
    port = 8765 if args.live_port is None else args.live_port
    if not 0 <= port <= 65535:
        raise ConfigError(f"--live-port {port}: not a TCP port (0 .. 65535; 0: any free one)")
    return (args.live_host or "127.0.0.1", port)


def cmd_run(args, early: EarlySignals | None = None) -> int:
    from datetime import datetime, timezone

    if args.log != "none":  # the writer's interpreter and imports overlap ours from here on (unused if refused)
        from ewbd.mcaplog import start_ahead
        start_ahead()
    from ewbd import daemon
    from ewbd.errors import NeverArmed
    from ewbd.programmes import parse_programme
    config, raw = _load(args, _rate(args))
    profile = parse_programme(args.profile)
    _checked_ticks(args, config, profile)
    live_view = _live_view(args)
    created: list[Path] = []
    if args.log == "none":
        log = None
    elif args.log:
        log = Path(args.log)
    else:
        d = Path(config.logging.directory)
        created = _make_dirs(d)
        log = d / f"ewbd-{datetime.now(timezone.utc):%Y%m%dT%H%M%SZ}.mcap"
    opts = daemon.RunOptions(backend=args.backend, channel=args.channel, profile=profile, duration_s=args.duration,
                             log_path=log, fast=args.fast, live=sys.stderr.isatty() and not args.json,
                             config_file=args.config, overwrite=args.overwrite, live_view=live_view)
    try:
        summary = daemon.run(config, raw, opts, early=early)
    finally:
        _remove_empty(created)  # a run refused before its log was created leaves no directory either
    log_data = summary.pop("log_data", None)  # the ticks the writer wrote (None: too long a run to keep)
    if log is not None and summary.get("logger", {}).get("ticks_logged"):
        from ewbd.tools.report import checked, load, report_steps
        steps = report_steps(checked(log_data, log) if log_data is not None else load(log))
        summary["steps"] = [s.as_dict() for s in steps]
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
    else:
        from ewbd.metrics import format_table
        print(daemon.format_summary(summary))
        if "steps" in summary:
            print(format_table([s.metrics for s in steps], notes=[s.note for s in steps]))
    lp = summary["loop"]
    if lp["final_state"] == "fault":
        print(f"ewbd: error: run ended in fault: {lp['fault_cause']}", file=sys.stderr)
        return RunFaulted.exit_code
    if lp["ended"].startswith("never armed"):  # its programme never ran: not a success (README: Exit statuses)
        print(f"ewbd: error: run {lp['ended']}", file=sys.stderr)
        return NeverArmed.exit_code
    return 0


def cmd_report(args) -> int:
    if len(args.logs) != 1:  # `ewbd report A B`: two runs side by side
        from ewbd.tools.compare import cmd_compare
        return cmd_compare(args)
    args.log = args.logs[0]
    from ewbd.tools.plotting import check_plot_path
    from ewbd.tools.report import format_report, load, plot, report, report_steps
    if args.plot:
        check_plot_path(args.plot)  # before reading: a bad --plot costs nothing and writes nothing
    log = load(args.log)
    rep = report(log, args.log)
    if args.plot:
        plot(log, args.plot, title=Path(args.log).name)
    if args.json:
        print(json.dumps(rep, indent=2))
    else:
        print(format_report(rep, report_steps(log)))
    return 0


def cmd_serve(args, early: EarlySignals | None = None) -> int:
    from ewbd.service import DEFAULT_CONFIG
    from ewbd.service.serve import Service
    if args.config is None:
        args.config = DEFAULT_CONFIG
    # the socket: --socket, else $EWBD_SOCKET (as ewbctl), else service.socket
    socket_path = args.socket or os.environ.get("EWBD_SOCKET")
    config, raw = _load(args, [f"service.socket={json.dumps(socket_path)}"] if socket_path else [])
    svc = Service(config, raw, args.backend or config.service.backend, args.channel, args.config)
    result = svc.serve(early=early)
    print(f"ewbd serve: stopped ({result['stopped_by'] or 'end'}), state {result['final_state']}, "
          f"{result['ticks']} ticks, last log {result['log']}"
          + (f"; live view {result['live'].get('url')}: {result['live'].get('ticks_published', 0)} ticks published, "
             f"{result['live']['dropped']} batches dropped" if result.get("live") else ""), file=sys.stderr)
    return _serve_exit_status(result)


def _serve_exit_status(result: dict) -> int:
    """Stopped by a signal: 0, whatever state it was in (a latched fault is in the log; `systemctl
    stop` must not leave the unit failed). Ended by itself: 3, the backend or the log writer was
    lost (README: exit statuses; the unit's Restart=on-abnormal does not restart it)."""
    if result["stopped_by"]:
        return 0
    return 3


def cmd_protocol(args) -> int:
    from firmware_protocol.busload import bus_load_report, format_bus_load
    from firmware_protocol.codec import get_protocol
    if args.rate is not None and not args.rate > 0:
        raise _bad(f"--rate {args.rate:g}: must be > 0 Hz")
    if args.bitrate is not None and not args.bitrate > 0:
        raise _bad(f"--bitrate {args.bitrate}: must be > 0 bit/s")
    proto = get_protocol()
    rate = args.rate or 1000.0
    bitrate = args.bitrate or proto.bitrate
    if args.bus_load:
        report = bus_load_report(rate_hz=rate, bitrate=bitrate)
        print(json.dumps(report, indent=2) if args.json else format_bus_load(report))
        for w in report["warnings"]:
            print(f"ewbd: warning: {w}", file=sys.stderr)
    else:
        print(f"protocol version {proto.version}, {proto.bus_type} at {proto.bitrate} bit/s, "
              f"DBC {proto.dbc_path}")
        for name in proto.frames:
            cyc = proto.cycle_time_s(name, rate)
            print(f"  0x{proto.frame_id(name):03x} {name:<16} " + (f"every {cyc * 1e3:g} ms" if cyc else "on event"))
    return 0


def _log_error(message: str) -> EwbdError:
    from ewbd.errors import LogPathError
    return LogPathError(message)


def _bad(message: str) -> EwbdError:
    from ewbd.errors import ConfigError
    return ConfigError(message)


def cmd_firmware_sim(args) -> int:
    if args.rate is not None and not args.rate > 0:
        raise _bad(f"--rate {args.rate:g}: must be > 0 Hz")
    if args.duration is not None and args.duration < 0:
        raise _bad(f"--duration {args.duration:g}: must be >= 0 s")
    from ewbd.loop.clock import Deadlines, MonotonicClock
    from sim_backend.node import run_firmware
    config, _ = _load(args, _rate(args))
    channel = args.channel or config.can.channel or "vcan0"
    return run_firmware(config, channel, config.loop.rate_hz, args.duration, args.interface,
                        clock=MonotonicClock(), deadlines_from=Deadlines)


def add_firmware_sim_parser(subparsers) -> None:
    """``ewbd firmware-sim``: the other node on the bus (the driver board, simulated)."""
    p = subparsers.add_parser("firmware-sim", help="simulated driver firmware on a CAN interface (for vcan tests)",
                              description="A simulated EWB driver board on a CAN interface: the model plant "
                                          "behind the driver's protocol (telemetry, heartbeat, command watchdog, "
                                          "E2E checks, E-stop); see sim_backend/firmware_sim.py.")
    p.add_argument("--channel", metavar="IF", help="CAN interface (default: can.channel, else vcan0)")
    p.add_argument("--rate", type=float, metavar="HZ", help="firmware period rate (default: loop.rate_hz)")
    _config_args(p)
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until SIGTERM)")
    p.add_argument("--interface", default="socketcan", choices=("socketcan", "virtual"),
                   help="python-can interface (default socketcan)")
    p.set_defaults(func=cmd_firmware_sim)


def _add_design_parser(sub) -> None:
    p = sub.add_parser("design", help="sizing of the EWB (reference section 4) and the plant's model")
    _config_args(p)
    p.add_argument("--geometry", choices=("optimized", "normal"))
    p.add_argument("--mu", type=float)
    p.add_argument("--alpha", type=float, metavar="DEG")
    p.add_argument("--braking-force", type=float, metavar="N")
    p.add_argument("--json", action="store_true", help="one JSON object")
    p.set_defaults(func=cmd_design)


def _add_run_parser(sub) -> None:
    p = sub.add_parser("run", help="the daemon: fixed-rate loop on a backend, MCAP log (default command)")
    _config_args(p)
    p.add_argument("--backend", default="sim", help="sim (model plant, default) | socketcan | vcan")
    p.add_argument("--channel", help="CAN interface (default can0 for socketcan, vcan0 for vcan)")
    p.add_argument("--rate", type=float, metavar="HZ", help="loop rate (sets loop.rate_hz)")
    p.add_argument("--duration", type=float, metavar="S", help="run length (default: the profile's own)")
    p.add_argument("--profile", default="step:10217", metavar="SPEC",
                   help="step:FORCE_N[@T_S] | programme | FILE.yaml (default: step:10217)")
    p.add_argument("--log", metavar="FILE.mcap", help="MCAP log (default: logging.directory/ewbd-<UTC>.mcap; none: no log)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --log file (refused otherwise)")
    p.add_argument("--fast", action="store_true", help="simulated clock, as fast as possible (model backend only)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--live", action="store_true", help="serve the log's channels to Foxglove over WebSocket")
    p.add_argument("--live-host", metavar="ADDR", help="address the live view binds (default 127.0.0.1)")
    p.add_argument("--live-port", type=int, metavar="PORT", help="its port (default 8765; 0: any free one)")
    p.set_defaults(func=cmd_run)


def _add_serve_parser(sub) -> None:
    p = sub.add_parser("serve", help="service mode (systemd): loop until stopped, driven through ewbctl")
    _config_args(p)
    p.add_argument("--backend", help="overrides service.backend")
    p.add_argument("--channel", help="CAN interface (default: can.channel, else can0/vcan0)")
    p.add_argument("--socket", metavar="PATH",
                   help="control socket (sets service.socket; default: $EWBD_SOCKET, else the config's)")
    p.set_defaults(func=cmd_serve)


def _add_report_parser(sub) -> None:
    p = sub.add_parser("report", help="step metrics of a logged run; --plot draws it")
    p.add_argument("logs", metavar="LOG.mcap", nargs="+", help="a log, or two (A B) to compare side by side")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", metavar="FILE.png", help="draw the run (.png, .svg, .pdf, ...: matplotlib's formats)")
    p.set_defaults(func=cmd_report)


def _add_protocol_parser(sub) -> None:
    p = sub.add_parser("protocol", help="the CAN protocol (from the DBC): frames, --bus-load")
    p.add_argument("--bus-load", action="store_true", help="bus load with worst-case bit stuffing")
    p.add_argument("--rate", type=float, metavar="HZ", help="control rate (default 1000)")
    p.add_argument("--bitrate", type=int, help="bit/s (default: the DBC's)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_protocol)


def _add_simulate_parser(sub) -> None:
    p = sub.add_parser("simulate", help="closed loop on the model, simulated clock, no I/O: step metrics")
    _config_args(p)
    p.add_argument("--profile", default="programme", metavar="SPEC",
                   help="step:FORCE_N[@T_S] | programme | FILE.yaml (default: programme)")
    p.add_argument("--rate", type=float, metavar="HZ")
    p.add_argument("--duration", type=float, metavar="S")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_simulate)


#: the subcommands cli.py declares itself, by name, in the order --help lists them
BUILT_IN_PARSERS = {"design": _add_design_parser, "run": _add_run_parser, "serve": _add_serve_parser,
                    "report": _add_report_parser, "protocol": _add_protocol_parser,
                    "firmware-sim": add_firmware_sim_parser, "simulate": _add_simulate_parser}


#: subcommands whose modules take long to import (scipy, python-control, pydantic: most of a
#: second): their parsers are built only for their own command or for --help, so that `ewbd run`
#: and `ewbd report` do not pay for them at start-up
LAZY_COMMANDS = {"tune": "ewbd.tools.tune", "robustness": "ewbd.tools.tune", "identify": "ewbd.tools.identify", "motor-curve": "ewbd.tools.identify",
                 "replay": "ewbd.tools.replay", "can-export": "ewbd.tools.can_export",
                 "check": "ewbd.check.command", "campaign": "ewbd.campaign.command"}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``command``, the lazy subcommands other than that one are left out, and so
    are the other built-in ones when it is one of them (their --config/--set import the config
    schema: `ewbd report` has no use for pydantic)."""
    parser = OneLineParser(prog="ewbd", description="Electronic wedge brake rig controller daemon")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, add_parser in BUILT_IN_PARSERS.items():
        if command not in BUILT_IN_PARSERS or name == command:
            add_parser(sub)
    import importlib
    for module in dict.fromkeys(LAZY_COMMANDS.values()):  # their add_parsers(sub), only when needed
        if command is None or LAZY_COMMANDS.get(command) == module:
            importlib.import_module(module).add_parsers(sub)
    return parser


#: the commands whose loop honours a stop signal caught before it ran (``EarlySignals``)
_LOOP_COMMANDS = (cmd_run, cmd_serve)


def main(argv: list[str] | None = None, early: EarlySignals | None = None) -> int:
    """``early``: stop signals the caller installed first (``entry``), else installed here, before
    anything else, and restored on return."""
    own_signals = early is None
    if early is None:
        early = EarlySignals().install()
    try:
        return _main(argv, early)
    except KeyboardInterrupt:
        return 130
    finally:
        if own_signals:
            early.restore()


def _main(argv: list[str] | None, early: EarlySignals) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    first = argv[0] if argv else None
    try:
        parser = build_parser(None if first in ("-h", "--help") else first)
        known = set(parser._subparsers._group_actions[0].choices) | set(LAZY_COMMANDS)  # noqa: SLF001
        if not argv or (argv[0] not in known and argv[0] not in ("-h", "--help")):
            argv = ["run"] + argv  # `ewbd` alone means `ewbd run`
        args = parser.parse_args(argv)
    except BaseException:
        early.release()  # --help, a usage error: a signal meanwhile acts as it always did
        raise
    func = getattr(args, "func", None)  # None: no command given (`ewbd -h` style)
    if func not in _LOOP_COMMANDS:
        early.release()
    if func is None:
        parser.print_help()
        return 2
    try:
        return int((func(args, early) if func in _LOOP_COMMANDS else func(args)) or 0)
    except EwbdError as exc:
        print(f"ewbd: error: {exc}", file=sys.stderr)
        return exc.exit_code


def entry() -> None:
    """The console script and ``python -m ewbd``: main(), then the exit without the interpreter's
    teardown -- collecting numpy, scipy, pydantic and cantools takes ~0.1 s of every command --
    once the other threads are done, the exit handlers (the log writer's close among them) have
    run and the output is flushed."""
    early = EarlySignals().install()  # first of all: a stop from here on ends a run cleanly
    import atexit
    import threading
    code = main(early=early)
    for t in threading.enumerate():  # what a normal exit waits for
        if t is not threading.main_thread() and not t.daemon:
            t.join()
    atexit._run_exitfuncs()  # noqa: SLF001
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken pipe: nothing more to say
            pass
    os._exit(code)
