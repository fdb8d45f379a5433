"""`ewbd check`: the rig readiness check's command line and the declared list of checks, in the order
they run (cheap reads first, then the measurements one at a time, then what they feed).
"""
from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

from ewbd.check.base import Check, Figures, Record, exit_status, format_record, format_summary, run_checks
from ewbd.check.can import (CanBitrateCheck, CanInterfaceCheck, CanStateCheck, CanTxQueueCheck, DriverCheck,
                            LinkSnapshot)
from ewbd.check.files import ConfigCheck, LogDirectoryCheck, LogSpaceCheck
from ewbd.check.host import DmaLatencyCheck, GovernorCheck, Host, IsolationCheck, MemlockCheck, RtPriorityCheck
from ewbd.check.iplink import IpCommand, LinkSource
from ewbd.check.probes import Cyclictest, EwbdRun, LoopProbe, TimerLoop, WakeupProbe
from ewbd.check.service import ControlSocketCheck, LiveControlCheck, ServiceRunningCheck
from ewbd.check.timing import CyclictestCheck, RateCheck, TickCostCheck, WakeupCheck
from ewbd.config import EwbdConfig, add_config_arguments
from ewbd.errors import ConfigError

DEFAULT_SECONDS = 3.0
MAX_SECONDS = 600.0

DESCRIPTION = """\
Is this PC ready to run the loop? In order: the config; a running `ewbd serve`; the real-time
limits (RLIMIT_RTPRIO / CAP_SYS_NICE, RLIMIT_MEMLOCK / CAP_IPC_LOCK) and the CPUs (governor,
isolcpus / nohz_full, cpu_dma_latency); the wake-up latency of a bare timer loop at the loop's
policy and priority (and cyclictest's, where installed); on socketcan / vcan the interface (ip
-details -statistics -json link: up, bitrate, error state and counters, txqueuelen) and the
driver board (heartbeat, telemetry, fault bits); the real loop (`ewbd run`) on the backend for
its tick cost; whether loop.rate_hz holds and with what margin; the log directory and its free
space; the control socket's directory and group; with service.live_control on, a warning of
what the live view's unauthenticated console lets anyone who reaches its port do.

One line per check: ok / warn / fail, the measured value, the limit, the remedy. On a backend
that drives hardware (socketcan) the loop runs disarmed: the check never moves the brake."""

EXIT_STATUSES = """\
exit status:
  0  nothing failed (warnings allowed): the rig is ready
  1  a check failed: the line says what, the limit, and what to change
  2  bad input (config, options): one line, nothing measured"""


def _probe_profile(config: EwbdConfig, seconds: float) -> str:
    """A step to the middle of the service's setpoint range, early in the run: the armed tick."""
    sv = config.service
    return f"step:{(sv.min_setpoint_n + sv.max_setpoint_n) / 2:g}@{min(0.1, seconds / 4):g}"


def can_checks(config: EwbdConfig, backend: str, channel: str, links: LinkSource) -> list[Check]:
    """The interface as ip reports it, then the board on it through the real backend, opened as
    `ewbd run` opens it."""
    from ewbd.drivers.socketcan import SocketCanDriver
    from ewbd.runtime import open_backend
    snapshot = LinkSnapshot(links, channel)

    def open_driver() -> SocketCanDriver:
        driver = open_backend(config, backend, channel, fast=False)
        assert isinstance(driver, SocketCanDriver)  # build_checks asks only the SocketCAN backends
        return driver

    return [CanInterfaceCheck(snapshot, config.can.bitrate), CanBitrateCheck(snapshot, config.can.bitrate),
            CanStateCheck(snapshot), CanTxQueueCheck(snapshot),
            DriverCheck(open_driver, config.can, window_s=max(1.0, 5 * config.can.heartbeat_timeout_s))]


def build_checks(config: EwbdConfig, *, backend: str, channel: str | None, seconds: float, config_source: str,
                 overrides: tuple[str, ...], figures: Figures, loop_probe: LoopProbe, host: Host = Host(),
                 links: LinkSource | None = None, wakeup_probe: WakeupProbe | None = None,
                 cyclictest: Cyclictest | None = None, socket_path: str | None = None) -> list[Check]:
    """Every check for this config and backend, in order (the environment defaults to this machine's)."""
    from ewbd.drivers import BACKENDS
    from ewbd.drivers.socketcan import SocketCanDriver
    cls = BACKENDS[backend]
    on_can = issubclass(cls, SocketCanDriver)
    rt, rate = config.loop.realtime, config.loop.rate_hz
    socket_path = socket_path or os.environ.get("EWBD_SOCKET") or config.service.socket  # as `ewbd serve`
    wakeup = WakeupCheck(wakeup_probe or TimerLoop(rt, rate), rt, rate, seconds, figures)
    checks: list[Check] = [
        ConfigCheck(config_source, overrides, list(config.plant.warnings())),
        ServiceRunningCheck(socket_path, on_bus=cls.on_bus),
        RtPriorityCheck(rt, host), MemlockCheck(rt, host), GovernorCheck(host), IsolationCheck(rt, host),
        DmaLatencyCheck(rt, rate, host),
        wakeup, CyclictestCheck(cyclictest or Cyclictest.installed(), wakeup, rt, rate, seconds)]
    if on_can:
        checks += can_checks(config, backend, channel or config.can.channel or cls.default_channel,
                             links or IpCommand())
    checks += [TickCostCheck(loop_probe, backend, rt, rate, seconds, figures,
                             needs=("can.driver",) if on_can else ("service.running",) if cls.on_bus else ()),
               RateCheck(rt, rate, config.rate_range_hz[0], figures, config.loop.arm_gate.max_overrun_share),
               LogDirectoryCheck(Path(config.logging.directory)),
               LogSpaceCheck(Path(config.logging.directory), config.service.log_keep_gb, figures),
               ControlSocketCheck(socket_path, config.service.socket_group)]
    sv = config.service
    if sv.live_view and sv.live_control != "off":  # (config refuses control without the live view)
        checks.append(LiveControlCheck(sv.live_control, sv.live_host, sv.live_port))
    return checks


def _checked_seconds(seconds: float) -> float:
    if not (math.isfinite(seconds) and 0 < seconds <= MAX_SECONDS):
        raise ConfigError(f"--seconds {seconds:g}: must be a finite number of seconds in (0, {MAX_SECONDS:g}]")
    return seconds


def cmd_check(args) -> int:
    from ewbd.config import load_config
    from ewbd.runtime import backend_class
    from ewbd.safety import check_timeouts_fit_rate
    seconds = _checked_seconds(args.seconds)
    config, _raw = load_config(args.config, args.overrides)
    backend = args.backend or config.service.backend
    if backend_class(backend).on_bus:
        check_timeouts_fit_rate(config)  # refused as `ewbd run` refuses it: bad input, not a finding
    overrides = tuple(args.overrides)
    probe = EwbdRun(args.config, overrides, args.channel, _probe_profile(config, seconds), config.can.heartbeat_wait_s)
    checks = build_checks(config, backend=backend, channel=args.channel, seconds=seconds,
                          config_source=args.config or "the reference defaults", overrides=overrides,
                          figures=Figures(), loop_probe=probe)
    if args.json:
        records = run_checks(checks)
        print(json.dumps([r.as_dict() for r in records], indent=2, default=float, allow_nan=False))
    else:
        print(f"ewbd check: backend {backend}, loop.rate_hz {config.loop.rate_hz:g} "
              f"(period {1e6 / config.loop.rate_hz:g} us), {seconds:g} s per measurement, "
              f"config {args.config or 'defaults'}", flush=True)
        records = run_checks(checks, on_record=_print_record)
        print(format_summary(records))
    return exit_status(records)


def _print_record(record: Record) -> None:
    print(format_record(record), flush=True)


def add_parsers(sub) -> None:
    p = sub.add_parser(
        "check", help="rig readiness: real-time limits, CPU, wake-up and tick timing at loop.rate_hz, CAN, "
                      "the driver board, logs, the control socket (exit 1 if anything fails)",
        description=DESCRIPTION,
        epilog=EXIT_STATUSES, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(p, set_example="loop.rate_hz=500")
    p.add_argument("--backend", help="sim | socketcan | vcan (default: service.backend, as ewbd serve)")
    p.add_argument("--channel", metavar="IF", help="CAN interface (default: can.channel, else can0/vcan0)")
    p.add_argument("--seconds", type=float, default=DEFAULT_SECONDS, metavar="S",
                   help=f"length of each timing measurement (default {DEFAULT_SECONDS:g})")
    p.add_argument("--json", action="store_true", help="the same as a list of records (name, status, value, "
                                                        "limit, remedy, figures)")
    p.set_defaults(func=cmd_check)
