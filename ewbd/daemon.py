"""`ewbd run`: the daemon on a backend, a profile, a log; signals; the summary.

Order matters for bad input: everything is validated first, then the backend opened,
then the log file created; a failure at any step leaves nothing behind. The parts it
assembles are the shared runtime's (ewbd/runtime.py, also `ewbd serve`'s).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ewbd.config import EwbdConfig
from ewbd.errors import ProfileError
from ewbd.loop.runner import WARNING, LoopReport, LoopRunner
from ewbd.loop.sink import LoggerStats, NullSink
from ewbd.mcaplog import start_ahead
from ewbd.mcaplog.writer import check_log_path
from ewbd.profiles import Profile, check_profile_forces
from ewbd.programmes import checked_ticks, n_ticks
from ewbd.runtime import EarlySignals, make_runner, new_logger, open_backend, run_threaded, safe_close, start_live_view
from ewbd.safety import DETECTIONS
from ewbd.service.notify import LoopNotifier, Notifier


@dataclass
class RunOptions:
    backend: str = "sim"
    channel: str | None = None
    profile: Profile | None = None
    duration_s: float | None = None
    log_path: Path | None = None
    fast: bool = False
    live: bool = False
    config_file: str | None = None
    overwrite: bool = False  # replace an existing log file (--overwrite); refused otherwise
    live_view: tuple[str, int] | None = None  # (host, port): serve the channels to Foxglove (ewbd/live.py)


def _pctl(values, q) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else float("nan")


def loop_summary(rep: LoopReport, rate_hz: float) -> dict:
    return {"ticks": rep.ticks, "ticks_executed": rep.ticks_executed, "rate_hz": rate_hz,
            "simulated_s": rep.ticks / rate_hz, "wall_s": rep.wall_s,  # loop start to log closed
            "realtime_factor": (rep.ticks / rate_hz) / rep.wall_s if rep.wall_s > 0 else float("nan"),
            "overruns": rep.overruns, "skipped_periods": rep.skipped_periods,
            "lateness_us_p50": _pctl(rep.lateness_us, 50), "lateness_us_p99": _pctl(rep.lateness_us, 99),
            "lateness_us_max": rep.max_lateness_us, "compute_us_p50": _pctl(rep.compute_us, 50),
            "compute_us_p99": _pctl(rep.compute_us, 99), "read_us_p50": _pctl(rep.read_us, 50),
            "read_us_p99": _pctl(rep.read_us, 99), "update_us_p50": _pctl(rep.update_us, 50),
            "update_us_p99": _pctl(rep.update_us, 99), "write_us_p50": _pctl(rep.write_us, 50),
            "write_us_p99": _pctl(rep.write_us, 99),
            "final_state": rep.final_state, "fault_cause": rep.fault_cause, "stopped_by": rep.stopped_by,
            "never_armed": rep.never_armed}


def run_ended(rep: LoopReport, opts: RunOptions, auto_arm: bool) -> str:
    """How the run ended, the summary's ``ended`` (README: Exit statuses), first match:
    ``fault: KIND: CAUSE`` (exit 1), ``signal SIGTERM`` (0), ``never armed: WHY`` (4, ``NeverArmed``),
    ``disarmed: loop.auto_arm is off`` (0: a disarmed recording, as configured), ``duration`` (0:
    --duration elapsed), ``programme end`` (0: the programme ran its length)."""
    if rep.final_state == "fault":
        return f"fault: {rep.fault_kind}: {rep.fault_cause}"
    if rep.stopped_by:
        return f"signal {rep.stopped_by}"
    if rep.never_armed is not None:
        return f"never armed: {rep.never_armed}"
    if not auto_arm:
        return "disarmed: loop.auto_arm is off"
    return "duration" if opts.duration_s is not None else "programme end"


def check_profile_limits(profile: Profile, config: EwbdConfig) -> None:
    """`ewbd run` bounds its profile as the service bounds a client's (service.min/max_setpoint_n)."""
    try:
        check_profile_forces(profile, config.service)
    except ProfileError as exc:
        raise ProfileError(f"{exc} (service.min_setpoint_n, service.max_setpoint_n)") from None


def _checked_duration(config: EwbdConfig, opts: RunOptions) -> float:
    """The run's length, its profile's forces and its log path checked, before anything is opened."""
    profile = opts.profile
    check_profile_limits(profile, config)
    duration = profile.duration_s if opts.duration_s is None else opts.duration_s
    checked_ticks(duration, config.loop.rate_hz,
                  f"profile {profile.name}" if opts.duration_s is None else f"--duration {duration:g}")
    if opts.log_path is not None:
        check_log_path(opts.log_path, overwrite=opts.overwrite)
    return duration


def run(config: EwbdConfig, raw_config: dict, opts: RunOptions, early: EarlySignals | None = None) -> dict:
    """Run the daemon; returns the summary (its loop.ended tells how the run ended). ``early``: the
    stop signals the command line installed first (restored by it); else they are installed here."""
    profile = opts.profile
    duration = _checked_duration(config, opts)
    warnings = list(config.plant.warnings())
    own_signals = early is None
    if early is None:
        early = EarlySignals().install()  # a stop while the backend opens must still finalize the log
    if opts.log_path is not None:  # the writer's interpreter and imports overlap the backend's opening
        start_ahead()
    try:
        driver = open_backend(config, opts.backend, opts.channel, opts.fast)
    except BaseException:
        if own_signals:
            early.restore()
        raise
    sink = NullSink()
    view = None
    try:
        pid = profile.make_controller(config)  # the PID, or an experiment's voltage programme
        if opts.live_view is not None:
            view = start_live_view(*opts.live_view, driver)
        if opts.log_path is not None:
            sink = new_logger(opts.log_path, config, raw_config, pid, driver, blocking=opts.fast,
                              config_file=opts.config_file, keep_columns=True,
                              live_socket=view.socket_path if view is not None else None,
                              run_info={"backend": opts.backend, "profile": profile.name,
                                        "duration_s": repr(duration), "fast": str(opts.fast)})
            sink.start()
        runner = make_runner(config, driver, pid, profile, fast=opts.fast,
                             n_ticks=n_ticks(duration, config.loop.rate_hz), sink=sink,
                             auto_arm=config.loop.auto_arm, live=opts.live)
        rep = _run_notified(runner, config, opts, warnings, early)
    finally:
        stats = safe_close(driver, sink)
        if own_signals:
            early.restore()  # only now: a stop signal until here must not kill a log being closed
        live = view.stop() if view is not None else None
    # the run's own speed: from the loop's start until the last tick is in the file
    rep.wall_s = time.perf_counter() - runner.wall0_s
    summary = run_summary(opts, config, warnings, runner, rep, stats)
    if live is not None:
        summary["live"] = {**live, "dropped": stats.live_dropped}
    return summary


def _run_notified(runner: LoopRunner, config: EwbdConfig, opts: RunOptions, warnings: list[str],
                  early: EarlySignals) -> LoopReport:
    """The threaded run, with systemd told its progress (when there is a systemd to tell)."""
    notify = LoopNotifier(Notifier(unset_environment=True), runner, config.loop.status_interval_s,
                          lambda: f"profile {opts.profile.name}")
    notify.start()
    try:
        return run_threaded(runner, config, opts.fast, warnings,
                            on_signal=lambda s: notify.notifier.stopping("stopping: safe state"), early=early)
    finally:
        notify.stop()


def run_summary(opts: RunOptions, config: EwbdConfig, warnings: list[str], runner: LoopRunner, rep: LoopReport,
                stats: LoggerStats) -> dict:
    """What `ewbd run` prints (``--json``) and cmd_run reads: the loop, the faults, the driver, the log."""
    summary = {"backend": opts.backend, "profile": opts.profile.name, "fast": opts.fast,
               "log": str(opts.log_path) if opts.log_path else None, "warnings": warnings,
               "loop": loop_summary(rep, config.loop.rate_hz),
               "faults": {kind: rep.fault_counts.get(kind, 0) for kind in DETECTIONS},
               "events": [{"t_s": t - runner.start_s, "level": lv, "name": n, "message": m}
                          for t, lv, n, m in rep.events if lv >= WARNING or n == "state"][-200:]}
    summary["loop"]["spin_s"] = runner.clock.spin_s  # CPU time the hybrid wait spun (ewbd.loop.clock)
    summary["loop"]["ended"] = run_ended(rep, opts, config.loop.auto_arm)
    counters = runner.driver.counters()
    if counters:
        summary["driver"] = counters
    if opts.log_path is not None:  # without a log (--log none) the summary has no logger section
        summary["logger"] = {"ticks_logged": stats.ticks_logged, "ticks_dropped": stats.ticks_dropped,
                             "batches_dropped": stats.batches_dropped, "events_logged": stats.events_logged,
                             "bytes_written": stats.bytes_written, "writer_error": stats.writer_error,
                             "bus_frames_logged": stats.frames_logged, "bus_frames_dropped": stats.frames_dropped}
        summary["log_data"] = stats.log  # what the file holds, in memory (not JSON: cmd_run takes it out)
    return summary


def format_summary(summary: dict) -> str:
    lp = summary["loop"]
    lines = [f"run: backend {summary['backend']}, profile {summary['profile']}, "
             f"{'fast (simulated clock)' if summary['fast'] else 'real time'}, {lp['ticks']} ticks at {lp['rate_hz']:g} Hz"
             + (f", stopped by {lp['stopped_by']}" if lp["stopped_by"] else ""),
             f"  loop: lateness p50 {lp['lateness_us_p50']:.1f} us, p99 {lp['lateness_us_p99']:.1f} us, "
             f"max {lp['lateness_us_max']:.1f} us; compute p50 {lp['compute_us_p50']:.1f} us, "
             f"p99 {lp['compute_us_p99']:.1f} us (read {lp['read_us_p50']:.1f}, update {lp['update_us_p50']:.1f}, "
             f"write {lp['write_us_p50']:.1f} us p50); overruns {lp['overruns']} ({lp['skipped_periods']} periods skipped)",
             f"  ticks executed {lp['ticks_executed']} of {lp['ticks']}; wall time loop + log {lp['wall_s']:.3f} s "
             f"({lp['realtime_factor']:.1f}x real time)",
             f"  state at the end: {lp['final_state']}" + (f" ({lp['fault_cause']})" if lp["fault_cause"] else "")
             + "; on exit 0 V commanded, then the output disabled",
             f"  ended: {lp['ended']}" + (f" (it had not armed: {lp['never_armed']})"
                                          if lp["never_armed"] and not lp["ended"].startswith("never armed") else "")]
    plant = summary.get("driver", {}).get("plant")
    if plant:  # the model plant's extensions (ModelDriver.counters)
        parts = ([f"screw mode switches {plant['screw_mode_switches']} (ended {plant['screw_mode']})"]
                 if "screw_mode_switches" in plant else [])
        parts += [f"pad {plant['pad_temp_c']:.1f} C, plant mu {plant['plant_mu']:.4f} at the end"] if "pad_temp_c" in plant else []
        lines.append("  plant: " + "; ".join(parts))
    lg = summary.get("logger")
    if lg:
        lines.append(f"  log: {summary['log']}: {lg['ticks_logged']} ticks, {lg['bytes_written']} bytes, "
                     f"dropped {lg['ticks_dropped']} ticks" + (f", writer error: {lg['writer_error']}"
                                                                 if lg["writer_error"] else ""))
    return "\n".join(lines)
