"""The configuration schema (one place) and its loading: defaults file, user file, --set.

The values of the reference build live in ``ewbd/defaults/ewbd.yaml``; a user file is
merged over it key by key, then ``--set`` overrides. Everything is validated at once:
unknown keys, wrong types and out-of-range values raise ``ConfigError`` naming the key.
"""
from __future__ import annotations

import copy
import math
import re
from pathlib import Path
from typing import Any, Literal, Mapping

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, conlist, model_validator

from ewbd.errors import ConfigError, SelfLockingError
from sim_backend.params import PlantParams, RigParams, SelfLockingDesign, SensorParams

DEFAULTS_FILE = Path(__file__).with_name("defaults") / "ewbd.yaml"
# allow_inf_nan=False: a NaN or infinite value is never a setting (the walk in build_config names
# the key for every section, the plant's and sensors' included)
_STRICT = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


# the controller section: the PID (ewbd/controller.py) takes it as is
Method = Literal["forward_euler", "backward_euler", "tustin"]


class ControllerParams(BaseModel):
    # finite only: a NaN or infinite gain or limit would pass every comparison below and fault at the first tick
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)

    # gains >= 0: a negative gain is positive feedback (the loop runs away)
    kp: float = Field(ge=0, description="V/N")
    ki: float = Field(ge=0, description="V/(N s)")
    kd: float = Field(ge=0, description="V s/N")
    tf: float = Field(ge=0, description="derivative filter time constant, s")
    integral_method: Method
    derivative_method: Method
    output_min_v: float
    output_max_v: float
    anti_windup: Literal["none", "clamping", "back_calculation"]
    tracking_time_s: float | None = Field(default=None, gt=0,
                                          description="back-calculation Tt; default sqrt(Ti*Td)")
    derivative_on: Literal["error", "measurement"]
    setpoint_weight: float = Field(ge=0, description="b: weight of the setpoint in the P term")

    @model_validator(mode="after")
    def _check(self) -> "ControllerParams":
        if self.output_min_v >= self.output_max_v:
            raise ValueError("output_min_v must be below output_max_v")
        if self.derivative_method == "forward_euler" and self.tf <= 0:
            raise ValueError("tf must be > 0 with derivative_method forward_euler")
        return self

    def updated(self, changes: Mapping[str, Any]) -> "ControllerParams":
        """These parameters with ``changes`` merged in, the whole section's rules checked again
        (limits ordered, tf with forward Euler, ...). The one merge for config, service, scheduler,
        tuning and replay. Raises ``ControllerChangeError`` naming the key."""
        if not changes:
            return self
        try:
            return ControllerParams.model_validate({**self.model_dump(), **changes})
        except ValidationError as exc:
            err = exc.errors()[0]
            raise ControllerChangeError(".".join(str(p) for p in err["loc"]), err["msg"]) from None

    def tracking_time(self) -> float:
        if self.tracking_time_s is not None:
            return self.tracking_time_s
        if self.kp > 0 and self.ki > 0 and self.kd > 0:
            return ((self.kp / self.ki) * (self.kd / self.kp)) ** 0.5  # Astrom & Hagglund's sqrt(Ti Td)
        return 0.1


class ControllerChangeError(ConfigError):
    """A change to the controller section breaks one of its rules: ``where`` is the key (empty for
    a rule of the whole section), ``reason`` pydantic's message."""

    def __init__(self, where: str, reason: str):
        super().__init__(f"{where or 'controller'}: {reason}")
        self.where, self.reason = where, reason


class RealtimeParams(BaseModel):
    """Real-time settings of the loop thread; each is applied or reported with the reason why not."""

    model_config = _STRICT
    sched_fifo_priority: int | None = Field(ge=1, le=99, description="SCHED_FIFO for the loop thread only")
    cpu_affinity: list[int] | None = Field(description="CPUs the loop thread may run on")
    mlockall: bool
    gc: Literal["freeze", "disable", "none"] = Field(description="garbage collector around the loop")
    cpu_dma_latency_us: int | None = Field(ge=0, description="hold /dev/cpu_dma_latency at this (0: no deep C-states)")


MAX_RATE_HZ = 20000.0
COMMANDS_PER_WATCHDOG = 2  # one lost or late command frame never trips the driver's watchdog


class ArmGateParams(BaseModel):
    """The arming gate (ewbd/loop/arm_gate.py): the loop arms only while, over the last ``window_s``,
    at most ``max_overrun_share`` of its ticks overran and no gap between two ticks exceeded
    ``max_gap_periods`` periods. A simulated clock (--fast) is on time by construction."""

    model_config = _STRICT
    window_s: float = Field(ge=0, le=60, description="judged over the loop's last window_s (0: no gate, arm at once)")
    max_overrun_share: float = Field(ge=0, le=1, description="overrun ticks / ticks executed, over the window")
    max_gap_periods: int = Field(ge=1, description="longest gap between two executed ticks, in periods (1: none skipped)")


class LoopParams(BaseModel):
    model_config = _STRICT
    rate_hz: float = Field(gt=0, le=MAX_RATE_HZ, description="range: EwbdConfig.rate_range_hz")
    auto_arm: bool = Field(description="`ewbd run` arms by itself once the driver is healthy")
    arm_gate: ArmGateParams
    realtime: RealtimeParams
    status_interval_s: float = Field(gt=0, description="live status line / notify STATUS period")


class LoggingParams(BaseModel):
    model_config = _STRICT
    directory: str = Field(description="where `ewbd run` writes its MCAP when --log is not given")
    batch_ticks: int = Field(ge=1, le=10000)
    max_queued_batches: int = Field(ge=1)


class CanParams(BaseModel):
    """The CAN link to the driver board. Times in seconds; cyclic frames follow loop.rate_hz."""

    model_config = _STRICT
    channel: str | None = Field(description="null: can0 for --backend socketcan, vcan0 for --backend vcan")
    bitrate: int = Field(gt=0)
    heartbeat_wait_s: float = Field(gt=0, description="wait this long for the driver's heartbeat at start")
    telemetry_timeout_s: float = Field(gt=0, description="no valid telemetry for this long: stale")
    heartbeat_timeout_s: float = Field(gt=0, description="no valid status frame for this long: stale")
    command_timeout_s: float = Field(gt=0, description="firmware: no valid command for this long -> output off, fault")


class SafetyParams(BaseModel):
    """Detections that lead to the safe state (0 V, then output disabled), in seconds or counts."""

    model_config = _STRICT
    max_force_n: float = Field(gt=0)
    max_current_a: float = Field(gt=0)
    max_motor_speed_radps: float = Field(gt=0)
    min_travel_rad: float = Field(description="encoder angle limits of the wedge travel (motor shaft)")
    max_travel_rad: float
    e2e_error_limit: int = Field(ge=1, description="CRC/counter errors within e2e_error_window_s that fault")
    e2e_error_window_s: float = Field(gt=0)
    plausibility_band_n: float = Field(gt=0, description="|force - force predicted from the encoder| allowed ...")
    plausibility_band_fraction: float = Field(ge=0, description="... plus this fraction of the force")
    plausibility_time_s: float = Field(ge=0, description="residual beyond the band for this long faults")
    max_consecutive_overruns: int = Field(ge=1)
    experiment_force_margin_n: float = Field(gt=0, description="an open-loop experiment's force beyond its plan "
                                                               "(0 N off the disc) by more than this stops it")
    self_lock_release_force_n: float = Field(gt=0, description="a self_locking fault releases actively (the "
                                                               "controller on 0 N) until the measured force is "
                                                               "below this [N] ...")
    self_lock_release_s: float = Field(ge=0, description="... or for at most this long [s], whichever first, then "
                                                         "the safe state; 0: the safe state at once")


SETTABLE_KEYS = ("controller.kp", "controller.ki", "controller.kd", "controller.tf",
                 "controller.output_min_v", "controller.output_max_v", "controller.setpoint_weight",
                 "controller.tracking_time_s")


def is_loopback_host(host: str) -> bool:
    """``localhost`` or a loopback address (127.0.0.0/8, ::1), by its text: nothing is resolved."""
    import ipaddress
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ServiceParams(BaseModel):
    """`ewbd serve`: control socket, request bounds, log rotation and retention."""

    model_config = _STRICT
    backend: str = Field(description="backend of `ewbd serve` (sim, socketcan, vcan); --backend overrides")
    socket: str
    socket_mode: str = Field(pattern=r"^0?[0-7]{3}$", description="octal, e.g. '0660'")
    socket_group: str | None
    max_clients: int = Field(ge=1)
    client_timeout_s: float = Field(gt=0)
    max_requests_per_s: float = Field(gt=0, description="all clients together: bounds the server's share of the GIL")
    request_timeout_s: float = Field(gt=0, description="how long a request waits for the loop to apply it")
    arm_wait_s: float = Field(gt=0, description="`ewbctl arm` waits this long for a closed arming gate "
                                                "(below request_timeout_s: the reply must come first)")
    min_setpoint_n: float
    max_setpoint_n: float
    max_profile_points: int = Field(ge=2)
    max_profile_duration_s: float = Field(gt=0)
    settable: dict[str, conlist(float, min_length=2, max_length=2)] = Field(
        description="runtime-changeable keys (`ewbctl set KEY VALUE`) and their [min, max]")
    log_rotate_minutes: float = Field(gt=0)
    log_rotate_mb: float = Field(gt=0)
    log_keep_days: float = Field(gt=0)
    log_keep_gb: float = Field(gt=0)
    live_view: bool = Field(description="serve the log's channels over the Foxglove WebSocket protocol (ewbd/live.py)")
    live_host: str = Field(min_length=1, description="address the live view binds (loopback: the unit's drop-in)")
    live_port: int = Field(ge=0, le=65535, description="its TCP port (0: any free one)")
    live_control: Literal["off", "safe", "full"] = Field(
        description="Foxglove services and parameters on the live view (ewbd/service/console.py): off; safe "
                    "(E-stop, disarm, status); full (also arm, reset, setpoint, run and the settable parameters)")
    live_control_remote: bool = Field(description="with live_control on, allow live_host other than loopback "
                                                  "(foxglove-sdk's server has no authentication)")

    @property
    def socket_mode_bits(self) -> int:
        return int(self.socket_mode, 8)

    @model_validator(mode="before")
    @classmethod
    def _off_is_a_word(cls, data: Any) -> Any:
        """YAML 1.1 reads a bare ``off`` as false: ``live_control: off`` means the mode "off"."""
        if isinstance(data, dict) and data.get("live_control") is False:
            return {**data, "live_control": "off"}
        return data

    def _check_live_control(self) -> None:
        if self.live_control == "off":
            return
        if not self.live_view:
            raise ValueError(f"live_control {self.live_control} needs live_view: true (the live view serves the "
                             "controls)")
        if not self.live_control_remote and not is_loopback_host(self.live_host):
            raise ValueError(f"live_control {self.live_control} with live_host {self.live_host}: the live view "
                             "binds to loopback only (its server has no authentication: anyone who reaches the port "
                             "can operate the brake); use SSH port forwarding, or set live_control_remote: true")

    @model_validator(mode="after")
    def _check(self) -> "ServiceParams":
        self._check_live_control()
        if self.min_setpoint_n > self.max_setpoint_n:
            raise ValueError("min_setpoint_n must not exceed max_setpoint_n")
        if self.arm_wait_s >= self.request_timeout_s:
            raise ValueError(f"arm_wait_s {self.arm_wait_s:g} s must be below request_timeout_s "
                             f"{self.request_timeout_s:g} s (a deferred arm answers before the request times out)")
        for key, (lo, hi) in self.settable.items():
            if key not in SETTABLE_KEYS:
                raise ValueError(f"settable: {key!r} cannot change while running (allowed: {', '.join(SETTABLE_KEYS)})")
            if lo > hi:
                raise ValueError(f"settable: {key}: min above max")
        return self


class DesignParams(BaseModel):
    model_config = _STRICT
    braking_force_n: float = Field(gt=0)
    sizing_efficiency: float = Field(gt=0, le=1)
    sizing_gear_ratio: float = Field(gt=0)
    travel_m: float = Field(gt=0)
    apply_time_s: float = Field(gt=0)


class TuningBounds(BaseModel):
    """Search ranges [min, max] of the tuned controller keys (kp, ki, kd, tf searched on a log scale)."""

    model_config = _STRICT
    kp: conlist(float, min_length=2, max_length=2)
    ki: conlist(float, min_length=2, max_length=2)
    kd: conlist(float, min_length=2, max_length=2)
    tf: conlist(float, min_length=2, max_length=2)
    setpoint_weight: conlist(float, min_length=2, max_length=2)

    @model_validator(mode="after")
    def _check(self) -> "TuningBounds":
        for key in ("kp", "ki", "kd", "tf"):
            lo, hi = getattr(self, key)
            if not 0 < lo < hi:
                raise ValueError(f"{key}: needs 0 < min < max (searched on a log scale)")
        lo, hi = self.setpoint_weight
        if not 0 <= lo < hi:
            raise ValueError("setpoint_weight: needs 0 <= min < max")
        return self


class TuningParams(BaseModel):
    """`ewbd tune` (targets, bounds, search effort) and `ewbd robustness` (its friction set)."""

    model_config = _STRICT
    mu: conlist(float, min_length=1) = Field(description="friction values of a tuning; several: robust (worst case)")
    geometries: list[Literal["optimized", "normal"]] | None = Field(description="null: plant.geometry")
    robustness_mu: conlist(float, min_length=1)
    objective: Literal["itae", "iae", "settling"]
    structure: Literal["pid", "2dof"]
    step_force_n: float = Field(gt=0, description="the full-demand step the targets apply to")
    hold_s: float = Field(gt=0, description="simulated time after the step")
    max_overshoot_pct: float = Field(ge=0)
    max_rise_time_s: float = Field(gt=0)
    max_settling_time_s: float | None = Field(gt=0, description="2 % band; null: not a constraint")
    max_steady_state_error_pct: float = Field(gt=0, description="|sse| over the last 10 % of the hold, % of the step")
    max_voltage_v: float = Field(gt=0, description="|command| bound for the full step (limiting allowed)")
    max_time_at_limit_s: float | None = Field(ge=0, description="null: any time at the limit is allowed")
    min_gain_margin_db: float
    min_phase_margin_deg: float
    bounds: TuningBounds
    generations: int = Field(ge=1, description="differential evolution: generations ...")
    population: int = Field(ge=5, description="... and candidates per generation")
    local_evaluations: int = Field(ge=0, description="candidates of the local refinement of the best (0: none)")
    local_method: Literal["evolution", "nelder_mead"] = Field(
        description="the local refinement: a (1+20) evolution strategy, 20 candidates a batch (fast on the "
                    "batched engine), or Nelder-Mead, one at a time (slower; finer on a single scenario)")
    seed: int
    workers: int | None = Field(ge=1, description="processes; null: one per CPU")


class GainSet(BaseModel):
    """One gain set of a schedule: the controller keys it changes, tuned at this mu."""

    model_config = _STRICT
    mu: float = Field(gt=0)
    controller: dict[str, float | str] = Field(description="controller keys (e.g. ewbd tune --mu X's gains)")


class SchedulingParams(BaseModel):
    """Gain scheduling over pad friction (ewbd/loop/scheduling.py): an online mu estimate from
    current per force at standstill, bumpless switching between sets, and a self-locking check."""

    model_config = _STRICT
    enabled: bool = Field(description="estimate mu, switch gain sets, latch a fault near self-locking")
    sets: list[GainSet] = Field(description="gain sets in increasing mu (empty: estimate and check only)")
    estimator_time_constant_s: float = Field(gt=0, description="low-pass of current and force")
    estimator_min_force_n: float = Field(gt=0, description="estimate only while holding at least this force ...")
    estimator_max_motor_speed_radps: float = Field(gt=0, description="... near standstill")
    switch_hysteresis_mu: float = Field(ge=0, description="past the midpoint between two sets by this much")
    self_lock_margin_mu: float = Field(gt=0, description="an estimate this close to tan(alpha) latches a fault")

    @model_validator(mode="after")
    def _check(self) -> "SchedulingParams":
        mus = [s.mu for s in self.sets]
        if mus != sorted(set(mus)):
            raise ValueError("sets: mu values must increase strictly")
        for s in self.sets:
            unknown = set(s.controller) - set(ControllerParams.model_fields)
            if unknown:
                raise ValueError(f"sets: mu {s.mu:g}: unknown controller keys {sorted(unknown)}")
        return self


class EwbdConfig(BaseModel):
    model_config = _STRICT
    plant: PlantParams
    rig: RigParams
    sensors: SensorParams
    controller: ControllerParams
    loop: LoopParams
    logging: LoggingParams
    can: CanParams
    safety: SafetyParams
    service: ServiceParams
    design: DesignParams
    tuning: TuningParams
    scheduling: SchedulingParams

    @property
    def dt_s(self) -> float:
        return 1.0 / self.loop.rate_hz

    @property
    def rate_range_hz(self) -> tuple[float, float]:
        """Allowed loop.rate_hz: at least two commands within the driver's command watchdog
        (can.command_timeout_s; the model backend holds a command no longer either), at most MAX_RATE_HZ."""
        return COMMANDS_PER_WATCHDOG / self.can.command_timeout_s, MAX_RATE_HZ

    @model_validator(mode="after")
    def _rate_in_range(self) -> "EwbdConfig":
        lo, hi = self.rate_range_hz
        if not lo <= self.loop.rate_hz <= hi:
            raise ValueError(f"loop.rate_hz {self.loop.rate_hz:g}: outside the allowed range {lo:g}..{hi:g} Hz "
                             f"(at least {COMMANDS_PER_WATCHDOG} commands within can.command_timeout_s "
                             f"{self.can.command_timeout_s:g} s, the driver's command watchdog)")
        return self

    @model_validator(mode="after")
    def _gain_sets_valid(self) -> "EwbdConfig":
        tan_alpha = math.tan(math.radians(self.plant.alpha_deg))
        for s in self.scheduling.sets:
            if s.mu >= tan_alpha:
                raise ValueError(f"scheduling.sets: mu {s.mu:g} at or beyond self-locking (tan alpha {tan_alpha:.4f})")
            try:
                self.controller.updated(s.controller)
            except ControllerChangeError as exc:
                raise ValueError(f"scheduling.sets: mu {s.mu:g}: {exc.where}: {exc.reason}") from None
        return self


class _Loader(yaml.SafeLoader):
    """YAML 1.1 reads 1e-4 (no dot) as a string; accept it as the float it is."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                |\.[0-9_]+(?:[eE][-+][0-9]+)?
                |[-+]?\.(?:inf|Inf|INF)
                |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."))


def _check_unique_keys(node: yaml.Node, source: str, path: str = "", seen: set[int] | None = None) -> None:
    """Refuse a key given twice in one mapping (plain YAML keeps the last one silently)."""
    seen = set() if seen is None else seen
    if id(node) in seen:  # an alias: checked where the anchor is
        return
    seen.add(id(node))
    if isinstance(node, yaml.MappingNode):
        first_line: dict[tuple[str, str], int] = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = (key_node.tag, str(key_node.value)) if isinstance(key_node, yaml.ScalarNode) else None
            name = f"{path}{key_node.value}" if key is not None else path
            if key is not None:
                line = key_node.start_mark.line + 1
                if key in first_line:
                    raise ConfigError(f"{source}: duplicate key '{name}' at lines {first_line[key]} and {line} "
                                      "(give each key once)")
                first_line[key] = line
            _check_unique_keys(value_node, source, f"{name}.", seen)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _check_unique_keys(item, source, f"{path}{i}.", seen)


def add_config_arguments(parser, set_example: str = "plant.mu=0.4") -> None:
    """``--config FILE`` and ``--set KEY=VALUE`` (repeatable): every command that loads this
    schema takes them alike (``load_config(args.config, args.overrides)``)."""
    parser.add_argument("--config", metavar="FILE", help="YAML config merged over the reference defaults")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override one dotted config key, e.g. {set_example} (repeatable)")


def parse_yaml(text: str, source: str) -> Any:
    """The one YAML loader (configs, --set values, profile tables): floats like 1e-4, no duplicate keys."""
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_unique_keys(node, source)
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise ConfigError(f"{source}:{where} not valid YAML ({getattr(exc, 'problem', exc)})") from None
    finally:
        loader.dispose()


def default_config_text() -> str:
    return DEFAULTS_FILE.read_text()


def read_config_file(path: str | Path) -> str:
    try:
        return Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config file {path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None


def merge_config(base: dict, over: dict) -> dict:
    """``over`` merged into a copy of ``base`` key by key: a mapping in both is merged, any other value replaced."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_config(out[k], v)
        else:
            out[k] = v
    return out


#: keys a config may no longer set -> what took their place (a config that sets one is refused, naming it)
RETIRED_KEYS = {
    "loop.arm_after_ticks": "arming waits for the arming gate, judged over a window: loop.arm_gate.window_s "
                            "(0: arm at once), loop.arm_gate.max_overrun_share, loop.arm_gate.max_gap_periods "
                            "(README: Arming)",
}


_ABSENT = object()


def _retired(key: str) -> ConfigError:
    return ConfigError(f"config key '{key}': no longer a setting: {RETIRED_KEYS[key]}")


def without_retired(data: dict) -> dict:
    """A recorded config (a log's metadata) as today's schema reads it: the retired keys left out,
    so that an old log still replays (a config a user gives is refused instead, naming them)."""
    out = copy.deepcopy(data)
    for key in RETIRED_KEYS:
        *parents, leaf = key.split(".")
        node: Any = out
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)
    return out


def _refuse_retired(data: dict) -> None:
    """A retired key (``RETIRED_KEYS``) anywhere in the plain config: one line naming what replaced it."""
    for key in RETIRED_KEYS:
        node: Any = data
        for part in key.split("."):
            node = node.get(part, _ABSENT) if isinstance(node, dict) else _ABSENT
        if node is not _ABSENT:
            raise _retired(key)


def apply_set(data: dict, assignment: str) -> None:
    """One ``--set KEY=VALUE`` into the plain config dict ``data``, in place: the dotted key must
    exist already (an unknown key is named with what is allowed there); the value is YAML."""
    key, sep, raw = assignment.partition("=")
    if not sep or not key:
        raise ConfigError(f"--set {assignment!r}: expected KEY=VALUE, e.g. plant.mu=0.4")
    if key in RETIRED_KEYS:
        raise _retired(key)
    parts = key.split(".")
    node = data
    for i, part in enumerate(parts[:-1]):
        nxt = node.get(part) if isinstance(node, dict) else None
        if not isinstance(nxt, dict):
            raise ConfigError(f"config key '{key}': unknown key '{'.'.join(parts[:i + 1])}'")
        node = nxt
    if parts[-1] not in node:
        raise ConfigError(f"config key '{key}': unknown key (allowed under "
                          f"'{'.'.join(parts[:-1]) or '(top)'}': {', '.join(sorted(node))})")
    node[parts[-1]] = parse_yaml(raw, f"--set {key}") if raw.strip() else raw


def _describe(err: dict, data: dict) -> str:
    loc = ".".join(str(p) for p in err["loc"])
    kind, msg = err["type"], err["msg"]
    if kind == "extra_forbidden":
        section = err["loc"][:-1]
        model = EwbdConfig
        for name in section:
            field = model.model_fields.get(name) if isinstance(name, str) else None
            model = field.annotation if field is not None else None
            if model is None or not hasattr(model, "model_fields"):
                break
        allowed = ", ".join(model.model_fields) if model is not None and hasattr(model, "model_fields") else ""
        return f"config key '{loc}': unknown key" + (f" (allowed: {allowed})" if allowed else "")
    if kind == "missing":
        return f"config key '{loc}': missing"
    value = err.get("input")
    msg = re.sub(r"^Value error, ", "", msg)
    if kind.startswith("value_error"):  # a model's own check: its message names the keys
        return f"config section '{loc}': {msg}" if err["loc"] else msg
    return f"config key '{loc}': {msg} (got {value!r})"


def _first_non_finite(node: Any, path: str = "") -> tuple[str, float] | None:
    """The first NaN or infinite float in the merged config, with its dotted key."""
    if isinstance(node, float) and not math.isfinite(node):
        return path.rstrip("."), node
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        found = _first_non_finite(v, f"{path}{k}.")
        if found is not None:
            return found
    return None


def build_config(data: Any, source: str = "config") -> EwbdConfig:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of sections (plant, controller, loop, ...)")
    _refuse_retired(data)
    bad = _first_non_finite(data)
    if bad is not None:
        raise ConfigError(f"config key '{bad[0]}': must be a finite number (got {bad[1]!r})")
    try:
        return EwbdConfig.model_validate(data)
    except SelfLockingDesign as exc:
        raise SelfLockingError(f"plant: {exc}") from None
    except ValidationError as exc:
        for err in exc.errors():
            ctx = err.get("ctx", {}).get("error")
            if isinstance(ctx, SelfLockingDesign):
                raise SelfLockingError(f"plant: {ctx}") from None
        raise ConfigError(_describe(exc.errors()[0], data)) from None


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> tuple[EwbdConfig, dict]:
    """Effective config and the merged plain dict (for logging it verbatim)."""
    data = parse_yaml(default_config_text(), "defaults")
    if path is not None:
        user = parse_yaml(read_config_file(path), str(path))
        if user is None:
            user = {}
        if not isinstance(user, dict):
            raise ConfigError(f"config file {path}: expected a mapping of sections (plant, controller, loop, ...)")
        data = merge_config(data, user)
    for assignment in overrides:
        apply_set(data, assignment)
    return build_config(data, str(path or "defaults")), data
