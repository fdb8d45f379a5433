"""`ewbd replay`: a log's recorded telemetry and setpoints through the controller, offline.

One engine, many faces: the loop's own ``PID`` and ``ControlCycle``; only the driver is the
log (``LogDriver``: each read returns the tick's recorded sample, each command is kept).
Each tick is replayed as the loop ran it: a tick with the output enabled ran
``cycle.update`` and ``cycle.write``; a disarmed, fault or exit tick ran ``cycle.hold``
(the controller reset, 0 V).

Restarting exactly: every tick's record holds the controller's memories after that tick
(the integral ``i_term_v``, the derivative filter's output ``d_term_v``, and the inputs
``setpoint_n`` and ``force_n`` that give the previous error and derivative input,
``PID.resume``). So the first armed tick of a file (``ewbd serve`` rotated it: the tick
before is in the previous file) and the first armed tick after a gap (dropped batches) seed
the controller, and every tick after them is recomputed and compared. A disarmed tick needs
no memory (the loop reset the controller), so an armed tick after it is compared too.

The parameters: the ``controller`` and ``loop`` sections of the log's ``config`` metadata
(over the defaults: a log from before a key existed, or from when an unrelated section was
different, still loads), then ``--config`` and ``--set``; then every run-time change the
log records in /ewb/events, each with its exact float (``set``: ``controller.kp =
0.0003``, written with ``repr``; ``controller``: the whole parameter set as JSON, written
when ``ewbd serve`` starts a new file), applied at the tick the loop applied it, except the
keys ``--config``/``--set`` name (the user's value wins).
"""
from __future__ import annotations

import ast
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ewbd.config import (  # the loader's own merge and --set: one config schema
    EwbdConfig, apply_set, build_config, default_config_text, merge_config, parse_yaml, read_config_file,
    without_retired)
from ewbd.controller import PID, ControllerParams
from ewbd.drivers.base import DriverState, MotorDriver, TelemetrySample
from ewbd.tools.plotting import save_figure
from ewbd.errors import ConfigError
from ewbd.loop.cycle import ControlCycle
from ewbd.tools.report import LogReadError, load

#: what replay reads from each topic (a log without one of them cannot be replayed)
NEEDED = {
    "/ewb/telemetry": ("force_n", "current_a", "encoder_counts", "encoder_angle_rad"),
    "/ewb/control": ("setpoint_n", "voltage_cmd_v", "p_term_v", "i_term_v", "d_term_v", "saturated",
                     "output_enabled"),
    "/ewb/loop": ("tick", "lateness_us", "compute_us"),
}
#: the sections of the log's config that replay takes (the controller and its period)
REPLAYED_SECTIONS = ("controller", "loop")
_OVERRUN = re.compile(r"tick (\d+) overran: skipped (\d+) period")
_SET = re.compile(r"controller\.([a-z_]+) = (.+?)(?=, controller\.|$)")  # "controller.kp = 0.0003, ..."
_STATE_OK = next(iter(DriverState))


class LogDriver(MotorDriver):
    """The log as the driver: ``read`` returns the current tick's recorded sample; the
    commands written are kept in ``commanded_v``. Not a backend of `ewbd run` (not registered)."""

    name = "replay"
    on_bus = False

    def __init__(self):
        self.sample: TelemetrySample | None = None
        self.commanded_v = 0.0

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def enable(self) -> None:
        pass

    def disable(self) -> None:
        pass

    def command_voltage(self, voltage_v: float) -> None:
        self.commanded_v = voltage_v

    def read(self, now_s: float) -> TelemetrySample | None:
        return self.sample

    def sample_age_s(self, now_s: float) -> float:
        return 0.0


@dataclass
class Ticks:
    """The log's ticks, joined over /ewb/telemetry, /ewb/control and /ewb/loop by log time."""

    log_time_ns: np.ndarray
    tick: np.ndarray
    setpoint_n: np.ndarray
    force_n: np.ndarray
    current_a: np.ndarray
    encoder_counts: np.ndarray
    encoder_angle_rad: np.ndarray
    voltage_cmd_v: np.ndarray
    p_term_v: np.ndarray
    i_term_v: np.ndarray
    d_term_v: np.ndarray
    saturated: np.ndarray
    output_enabled: np.ndarray
    busy_ns: np.ndarray        # lateness + compute: when the tick had ended after its deadline
    exit_record: np.ndarray    # the run's exit record (no lateness: a safe-state hold after the last tick)

    def __len__(self) -> int:
        return len(self.log_time_ns)


def ticks_of(log, path: str) -> Ticks:
    """The ticks every needed topic has (a truncated file may end with a partial tick group)."""
    for topic, names in NEEDED.items():
        td = log.topics.get(topic)
        if td is None or len(td) == 0:
            raise LogReadError(f"log file {path}: no {topic} messages (replay needs them)")
        missing = [n for n in names if n not in td.fields]
        if missing:
            raise LogReadError(f"log file {path}: {topic} has no field {', '.join(missing)} (replay needs it)")
    tel, ctl, lp = log["/ewb/telemetry"], log["/ewb/control"], log["/ewb/loop"]
    common = np.intersect1d(np.intersect1d(tel.log_time, ctl.log_time), lp.log_time)
    it, ic, il = (np.searchsorted(td.log_time, common) for td in (tel, ctl, lp))
    late_raw = lp["lateness_us"][il].astype(np.float64)
    late = np.nan_to_num(late_raw, nan=0.0)
    comp = np.nan_to_num(lp["compute_us"][il].astype(np.float64), nan=0.0)
    return Ticks(common.astype(np.int64), lp["tick"][il].astype(np.int64),
                 *(ctl[n][ic] for n in ("setpoint_n",)), tel["force_n"][it], tel["current_a"][it],
                 tel["encoder_counts"][it], tel["encoder_angle_rad"][it],
                 *(ctl[n][ic] for n in ("voltage_cmd_v", "p_term_v", "i_term_v", "d_term_v", "saturated",
                                        "output_enabled")),
                 ((late + comp) * 1e3).astype(np.int64), np.isnan(late_raw))


def log_config(log, path: str, config_file: str | None, overrides: list[str]) -> tuple[EwbdConfig, set[str]]:
    """The run's config from the log's metadata, then --config and --set; and the controller keys
    the user set (run-time changes of those are not applied: the user's value wins)."""
    meta = log.metadata.get("config", {})
    if "yaml" not in meta:
        raise LogReadError(f"log file {path}: no 'config' metadata (replay needs the run's config)")
    data = parse_yaml(default_config_text(), "defaults")
    recorded = parse_yaml(meta["yaml"], f"{path}: config metadata")
    if not isinstance(recorded, dict):
        raise LogReadError(f"log file {path}: the 'config' metadata is not a mapping of sections")
    # what the controller depends on: its own section and the loop's (the rate); the other sections
    # stay the defaults, so that a log keeps replaying when keys of unrelated sections change
    data = merge_config(data, {k: v for k, v in without_retired(recorded).items() if k in REPLAYED_SECTIONS})
    # the one key outside them that the rate is validated against (its allowed range): a log
    # recorded below 100 Hz carried a longer command watchdog, else its rate would be refused
    watchdog = (recorded.get("can") or {}).get("command_timeout_s") if isinstance(recorded.get("can"), dict) else None
    if watchdog is not None:
        data = merge_config(data, {"can": {"command_timeout_s": watchdog}})
    user_keys: set[str] = set()
    if config_file is not None:
        user = parse_yaml(read_config_file(config_file), str(config_file)) or {}
        if not isinstance(user, dict):
            raise ConfigError(f"config file {config_file}: expected a mapping of sections (plant, controller, ...)")
        data = merge_config(data, user)
        user_keys |= {f"controller.{k}" for k in (user.get("controller") or {})}
    for assignment in overrides:
        apply_set(data, assignment)
        user_keys.add(assignment.partition("=")[0].strip())
    return build_config(data, f"{path} (config metadata)"), user_keys


@dataclass
class Change:
    """What the loop did to the controller between two ticks, as the log records it: ``set``/``gains``
    (new parameters, then -- while armed -- the memories set so the output continues: ``ewbd serve``'s
    bumpless retune), ``controller`` (the parameters a rotated file starts with: no memory change),
    ``arm``/``disarm`` (the state the loop was in when a later change of the same tick came)."""

    log_time_ns: int
    kind: str
    update: dict
    text: str


def run_time_changes(log) -> list[Change]:
    out = []
    for e in log.events:
        if e.name in ("set", "gains"):
            update = {k: ast.literal_eval(v) for k, v in _SET.findall(e.message)}
            # a change whose values the event does not carry (e.g. "scheduled set 2 ...") cannot be replayed
            out.append(Change(e.log_time_ns, e.name if update else "unknown", update, e.message))
        elif e.name == "controller":  # the parameter set a rotated file starts with
            try:
                params = json.loads(e.message)
            except ValueError:
                continue
            if isinstance(params, dict):
                out.append(Change(e.log_time_ns, "controller", params,
                                  "the controller's parameters (a rotated file's start, or the set the loop armed with)"))
        elif e.name == "state" and e.message.startswith("armed"):
            out.append(Change(e.log_time_ns, "arm", {}, e.message))
        elif (e.name == "state" and e.message.startswith("disarmed")) or e.name == "fault":
            out.append(Change(e.log_time_ns, "disarm", {}, e.message))
    return out


def skipped_after(log) -> dict[int, int]:
    """Periods the loop skipped after each overrunning tick (its overrun events)."""
    out = {}
    for e in log.events:
        if e.name == "overrun":
            m = _OVERRUN.match(e.message)
            if m is not None:
                out[int(m.group(1))] = int(m.group(2))
    return out


@dataclass
class ReplayResult:
    log: str
    ticks: Ticks
    recomputed_v: np.ndarray
    terms_v: dict[str, np.ndarray]     # p, i, d recomputed
    compared: np.ndarray               # bool per tick: recomputed and compared (not a seed)
    seeds: list[int]                   # tick indexes (into ``ticks``) that seeded the controller
    gaps: list[tuple[int, int]]        # (last tick before, first tick after) of each gap
    changes: list[dict] = field(default_factory=list)
    overrides: list[str] = field(default_factory=list)
    truncated: bool = False
    unreplayable: list[dict] = field(default_factory=list)  # run-time changes whose values the log lacks

    def summary(self) -> dict:
        c = self.compared
        t = self.ticks
        diff = self.recomputed_v[c] - t.voltage_cmd_v[c]
        absd = np.abs(diff)
        worst = int(np.flatnonzero(c)[np.argmax(absd)]) if absd.size else None
        t0 = int(t.log_time_ns[0])
        terms = {name: (float(np.max(np.abs(self.terms_v[name][c & t.output_enabled]
                                             - getattr(t, f"{name}_term_v")[c & t.output_enabled])))
                        if np.any(c & t.output_enabled) else 0.0) for name in ("p", "i", "d")}
        return {
            "log": self.log,
            "ticks": len(t),
            "samples": int(np.count_nonzero(c)),
            "samples_armed": int(np.count_nonzero(c & t.output_enabled)),
            "seeds": len(self.seeds),
            "gaps": [{"after_tick": int(t.tick[a]), "before_tick": int(t.tick[b])} for a, b in self.gaps],
            "max_abs_diff_v": float(absd.max()) if absd.size else 0.0,
            "rms_diff_v": float(np.sqrt(np.mean(diff ** 2))) if absd.size else 0.0,
            "ticks_differing": int(np.count_nonzero(diff != 0)),
            "bit_exact": bool(absd.size and np.array_equal(self.recomputed_v[c], t.voltage_cmd_v[c])),
            "max_diff_at_s": None if worst is None or absd.max() == 0 else (int(t.log_time_ns[worst]) - t0) / 1e9,
            "terms_max_abs_diff_v": terms,
            "run_time_changes": self.changes,
            "unreplayable_changes": self.unreplayable,
            "overrides": self.overrides,
            "truncated": self.truncated,
        }


def contiguous_ticks(ticks: Ticks, skipped: dict[int, int]) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Per tick, whether it follows the tick before (plus the periods an overrun skipped: ``skipped``);
    and the gaps, (last tick before, first tick after), where it does not."""
    n = len(ticks)
    tk = ticks.tick
    follows = np.zeros(n, dtype=bool)
    follows[0] = tk[0] == 0  # the run's first tick: the controller as constructed, at rest
    if n > 1:
        expected = tk[:-1] + 1 + np.array([skipped.get(int(k), 0) for k in tk[:-1]], dtype=np.int64)
        # the exit record is numbered after the last tick, whatever that tick skipped
        follows[1:] = (tk[1:] == expected) | ticks.exit_record[1:]
    return follows, [(i - 1, i) for i in np.flatnonzero(~follows).tolist() if i > 0]


def changes_by_tick(changes: list[Change], ticks: Ticks, gaps: list[tuple[int, int]]) -> dict[int, list[Change]]:
    """The tick index each change is applied before: the last tick that started at or before it (the
    loop serves requests at a tick's wake-up, before its read) -- unless a gap follows that tick and
    the change came after the tick had ended: then it was applied in the gap, before the seed after it."""
    lt = ticks.log_time_ns
    gap_after = {a for a, _b in gaps}
    at: dict[int, list[Change]] = {}
    for ch in changes:
        i = int(np.searchsorted(lt, ch.log_time_ns, "right")) - 1
        if i >= 0 and i in gap_after and ch.log_time_ns > lt[i] + ticks.busy_ns[i]:
            i += 1
        at.setdefault(max(i, 0), []).append(ch)
    return at


class _Recompute:
    """The loop's own PID and ControlCycle on the log as the driver, one tick at a time; what it
    recomputed, the seeds it took and the run-time changes it applied (or could not)."""

    def __init__(self, config: EwbdConfig, ticks: Ticks, user_keys: set[str]):
        self.ticks = ticks
        self.user_keys = user_keys
        self.pid = PID(config.controller, config.dt_s)
        self.driver = LogDriver()
        self.setpoint_n = 0.0
        self.cycle = ControlCycle(self.driver, self.pid, lambda _t: self.setpoint_n)
        n = len(ticks)
        self.recomputed_v = np.zeros(n)
        self.terms_v = {"p": np.zeros(n), "i": np.zeros(n), "d": np.zeros(n)}
        self.compared = np.zeros(n, dtype=bool)
        self.seeds: list[int] = []
        self.applied: list[dict] = []
        self.unreplayable: list[dict] = []

    def serve_changes(self, k: int, changes: list[Change], follows: bool) -> None:
        """The changes served at tick ``k``'s wake-up, in the loop's state then: as the tick before
        left it, then as this tick's own state events say (arm/disarm requests come before a change)."""
        t, pid = self.ticks, self.pid
        t0 = int(t.log_time_ns[0])
        armed_now = bool(k > 0 and follows and t.output_enabled[k - 1])
        for ch in changes:
            if ch.kind in ("arm", "disarm"):
                armed_now = ch.kind == "arm"
                if armed_now:
                    pid.reset()  # arming starts from rest
                continue
            if ch.kind == "unknown":
                self.unreplayable.append({"t_s": (ch.log_time_ns - t0) / 1e9, "tick": int(t.tick[k]),
                                          "change": ch.text})
                continue
            upd = {key: v for key, v in ch.update.items() if f"controller.{key}" not in self.user_keys}
            params = pid.params.updated(upd)
            if ch.kind != "controller" and armed_now and k > 0 and follows:
                # the loop's bumpless retune (LoopRunner.retune_bumpless): the same PID method, with the
                # setpoint of the tick before
                pid.retune_bumpless(params, float(t.setpoint_n[k - 1]))
            elif upd:
                pid.retune(params)
            if upd:
                self.applied.append({"t_s": (ch.log_time_ns - t0) / 1e9, "tick": int(t.tick[k]), "change": ch.text,
                                     "applied": upd})

    def tick(self, k: int, follows: bool) -> None:
        """Tick ``k`` as the loop ran it: armed, ``cycle.update`` and ``cycle.write``; else ``cycle.hold``.
        Every tick replayed leaves the memories known (a hold resets them); before the first tick of
        the file and after a gap they are not: an armed tick there seeds them from its record."""
        t, pid = self.ticks, self.pid
        self.setpoint_n = float(t.setpoint_n[k])
        self.driver.sample = TelemetrySample(t.log_time_ns[k] / 1e9, float(t.current_a[k]),
                                             int(t.encoder_counts[k]), float(t.encoder_angle_rad[k]),
                                             float(t.force_n[k]), _STATE_OK, 0, bool(t.output_enabled[k]))
        armed = bool(t.output_enabled[k])
        terms = self.terms_v
        if armed and not follows:
            pid.resume(float(t.setpoint_n[k]), float(t.force_n[k]), float(t.i_term_v[k]), float(t.d_term_v[k]),
                       float(t.voltage_cmd_v[k]))
            self.seeds.append(k)
            self.recomputed_v[k] = t.voltage_cmd_v[k]
            terms["p"][k], terms["i"][k], terms["d"][k] = t.p_term_v[k], t.i_term_v[k], t.d_term_v[k]
            return
        self.cycle.read(0.0)
        if armed:
            self.cycle.write(self.cycle.update(0.0))
            terms["p"][k], terms["i"][k], terms["d"][k] = pid.p_term_v, pid.i_term_v, pid.d_term_v
        else:
            self.cycle.hold(0.0)
        self.recomputed_v[k] = self.driver.commanded_v
        self.compared[k] = True


def replay(path: str, config_file: str | None = None, overrides: list[str] | None = None) -> ReplayResult:
    """Replay one log file; bad input (missing, not an MCAP, lacking what replay needs) is exit 2."""
    overrides = list(overrides or [])
    log = load(path)
    ticks = ticks_of(log, path)
    config, user_keys = log_config(log, path, config_file, overrides)
    follows, gaps = contiguous_ticks(ticks, skipped_after(log))
    at = changes_by_tick(run_time_changes(log), ticks, gaps)
    rc = _Recompute(config, ticks, user_keys)
    for k in range(len(ticks)):
        rc.serve_changes(k, at.get(k, []), bool(follows[k]))
        rc.tick(k, bool(follows[k]))
    return ReplayResult(path, ticks, rc.recomputed_v, rc.terms_v, rc.compared, rc.seeds, gaps, rc.applied, overrides,
                        log.truncated, rc.unreplayable)


def format_summary(s: dict) -> str:
    lines = [f"replay of {s['log']}: {s['ticks']} ticks, {s['samples']} recomputed and compared "
             f"({s['samples_armed']} armed), {s['seeds']} seed(s), {len(s['gaps'])} gap(s)"
             + (" (truncated file)" if s["truncated"] else "")]
    lines.append("  config: the log's own" + (f", with {', '.join(s['overrides'])}" if s["overrides"] else ""))
    for ch in s["run_time_changes"]:
        lines.append(f"  run-time change at {ch['t_s']:.3f} s (tick {ch['tick']}): {ch['change']}")
    for ch in s["unreplayable_changes"]:
        lines.append(f"  warning: change at {ch['t_s']:.3f} s (tick {ch['tick']}) not in the log with its values, "
                     f"not replayed: {ch['change']}")
    if s["bit_exact"]:
        lines.append("  voltage command: recomputed = recorded, bit for bit (max |difference| 0 V)")
    else:
        lines.append(f"  voltage command: max |recomputed - recorded| {s['max_abs_diff_v']:.6g} V"
                     + (f" at {s['max_diff_at_s']:.3f} s" if s["max_diff_at_s"] is not None else "")
                     + f", rms {s['rms_diff_v']:.6g} V, {s['ticks_differing']} tick(s) differ")
    terms = s["terms_max_abs_diff_v"]
    lines.append(f"  terms (armed ticks): max |diff| P {terms['p']:.6g} V, I {terms['i']:.6g} V, D {terms['d']:.6g} V")
    if s["overrides"]:
        lines.append("  (open loop: the recorded force is fed back, as the rig measured it with the old command)")
    return "\n".join(lines)


def plot(res: ReplayResult, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = res.ticks
    ts = (t.log_time_ns - t.log_time_ns[0]) / 1e9
    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(10, 7.5), constrained_layout=True)
    ax[0].plot(ts, t.setpoint_n, "k--", lw=1, label="setpoint")
    ax[0].plot(ts, t.force_n, lw=1.2, label="clamping force (recorded)")
    ax[0].set_ylabel("force [N]")
    ax[0].legend(loc="upper right")
    ax[1].plot(ts, t.voltage_cmd_v, lw=1.2, label="recorded command")
    ax[1].plot(ts, res.recomputed_v, lw=1, ls="--", label="recomputed (replay)")
    ax[1].set_ylabel("voltage cmd [V]")
    ax[1].legend(loc="upper right")
    diff = np.where(res.compared, res.recomputed_v - t.voltage_cmd_v, np.nan)
    ax[2].plot(ts, diff, lw=1)
    ax[2].set_ylabel("recomputed - recorded [V]")
    ax[2].set_xlabel("time since the first tick [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
    for k in res.seeds:
        for a in ax:
            a.axvline(ts[k], color="grey", lw=0.8, ls=":")
    fig.suptitle(f"ewbd replay: {Path(res.log).name}" + (f" with {', '.join(res.overrides)}" if res.overrides else ""))
    save_figure(fig, path)


def cmd_replay(args) -> int:
    from ewbd.tools.plotting import check_plot_path
    if args.plot:
        check_plot_path(args.plot)  # before reading: a bad --plot costs nothing and writes nothing
    res = replay(args.log, args.config, args.overrides)
    s = res.summary()
    if args.plot:
        plot(res, args.plot)
    print(json.dumps(s, indent=2) if args.json else format_summary(s))
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("replay", help="recorded telemetry and setpoints through the controller offline: "
                                      "recomputed vs recorded commands")
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--config", metavar="FILE", help="YAML merged over the log's own config (e.g. new gains)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one dotted key of the log's config, e.g. controller.kp=3e-4 (repeatable)")
    p.add_argument("--json", action="store_true", help="one JSON object (samples, max_abs_diff_v, ...)")
    p.add_argument("--plot", metavar="FILE.png", help="recorded and recomputed commands, and their difference")
    p.set_defaults(func=cmd_replay)


__all__ = ["LogDriver", "ReplayResult", "add_parsers", "format_summary", "replay"]
