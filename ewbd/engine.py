"""The closed-loop simulation engine: controller + sensors + plant over a profile.

No wall clock and no I/O: this is the one engine the daemon's ``--fast`` mode, the
report, tuning and replay reuse. ``simulate`` runs the daemon's own control cycle on the
model backend and records the sampled signals; ``simulate_batch`` steps N such loops at
once as numpy arrays (sweeps, tuning), each sample with its own plant, sensor and
controller keys, in the same order as ``simulate``: the plant advances with the
previous command (none at tick 0), the sensors read it, the controller acts on the reading.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ewbd.config import EwbdConfig
from collections.abc import Mapping, Sequence
from typing import Any

from ewbd.controller import PID, BatchPID
from ewbd.drivers.base import BackendFault
from ewbd.drivers.model import ModelDriver
from ewbd.loop.cycle import ControlCycle
from ewbd.profiles import Profile
from sim_backend.model import PlantValues
from sim_backend.plant import BatchPlant
from sim_backend.sensors import BatchSensors
# the run length's bounds live with the programme, below the daemon that checks them too
# (MAX_RUN_S and MAX_SIMULATE_TICKS stay importable from here, as before)
from ewbd.programmes import MAX_RUN_S, MAX_SIMULATE_TICKS, checked_ticks  # noqa: F401


@dataclass(frozen=True)
class SimResult:
    """Signals sampled at the control rate; index k is time k/rate_hz."""

    rate_hz: float
    t_s: np.ndarray
    setpoint_n: np.ndarray
    force_n: np.ndarray            # as measured by the load cell (what the controller sees)
    current_a: np.ndarray          # as measured
    encoder_counts: np.ndarray
    encoder_angle_rad: np.ndarray
    voltage_cmd_v: np.ndarray      # after limits
    p_term_v: np.ndarray
    i_term_v: np.ndarray
    d_term_v: np.ndarray
    saturated: np.ndarray
    x_w_m: np.ndarray              # the true plant state from here on
    v_w_mps: np.ndarray
    theta_m_rad: np.ndarray
    omega_m_radps: np.ndarray
    i_m_a: np.ndarray
    clamp_force_n: np.ndarray
    pad_temp_c: np.ndarray         # the plant's pad temperature and friction (the friction model;
    plant_mu: np.ndarray           #   constant without it)
    screw_back_driven: np.ndarray  # the screw's mode (screw efficiency by direction; False without it)
    fault: str | None = None       # what ended the run early (plant_self_locked); None: it ran to its end
    fault_cause: str | None = None  # the fault's one-line cause


_SIGNALS = [f.name for f in fields(SimResult) if f.name not in ("rate_hz", "fault", "fault_cause")]


def simulate(config: EwbdConfig, profile: Profile, duration_s: float | None = None) -> SimResult:
    """Run the closed loop from rest for the profile's length (or ``duration_s``, which wins)."""
    duration = profile.duration_s if duration_s is None else duration_s
    ticks = checked_ticks(duration, config.loop.rate_hz,
                          f"profile {profile.name}" if duration_s is None else "duration", in_memory=True)
    dt = config.dt_s
    driver = ModelDriver(config)
    driver.open()
    driver.enable()
    pid = PID(config.controller, dt)
    cycle = ControlCycle(driver, pid, profile.value)
    plant = driver.plant
    tick = cycle.tick
    rows = []
    append = rows.append
    fault = cause = None
    try:
        for k in range(ticks):
            t = k * dt
            s = tick(t, t)
            x = plant.x
            append((t, cycle.setpoint_n, s.force_n, s.current_a, s.encoder_counts, s.encoder_angle_rad,
                    pid.voltage_cmd_v, pid.p_term_v, pid.i_term_v, pid.d_term_v, pid.saturated,
                    x[0], x[1], x[2] - plant.theta_rest_rad, x[3], x[4], plant.force_n,
                    plant.pad_temp_c, plant.mu, plant.screw_mode))
    except BackendFault as exc:  # the plant self-locked: the run ends at the last whole tick
        fault, cause = exc.kind, exc.cause
    cols = np.array(rows, dtype=float).reshape(-1, len(_SIGNALS)).T
    data = dict(zip(_SIGNALS, cols))
    data["encoder_counts"] = data["encoder_counts"].astype(np.int64)
    data["saturated"] = data["saturated"].astype(bool)
    data["screw_back_driven"] = data["screw_back_driven"].astype(bool)
    return SimResult(rate_hz=config.loop.rate_hz, **data, fault=fault, fault_cause=cause)


#: signals of the plant's extensions, which the batched engine does not model (PlantValues refuses them)
_SCALAR_ONLY = ("pad_temp_c", "plant_mu", "screw_back_driven")
#: what ``simulate_batch`` can record
BATCH_SIGNALS = tuple(s for s in _SIGNALS if s not in _SCALAR_ONLY)

#: the signals the step metrics need (``simulate_batch`` records these unless told otherwise)
METRIC_SIGNALS = ("force_n", "current_a", "voltage_cmd_v", "omega_m_radps", "saturated")


@dataclass(frozen=True)
class BatchResult:
    """N closed loops over one profile: ``t_s`` and ``setpoint_n`` (T,) shared, each recorded
    signal of ``SimResult`` (N, T), row i the sample i."""

    rate_hz: float
    t_s: np.ndarray
    setpoint_n: np.ndarray
    signals: dict[str, np.ndarray]

    def __getattr__(self, name: str) -> np.ndarray:
        try:
            return self.signals[name]
        except KeyError:
            raise AttributeError(f"BatchResult has no signal {name!r} (not recorded)") from None


def simulate_batch(config: EwbdConfig, profile: Profile, n: int, *, plant: Mapping[str, Any] | None = None,
                   controller: Mapping[str, Any] | None = None, sensors: Mapping[str, Any] | None = None,
                   duration_s: float | None = None, signals: Sequence[str] = METRIC_SIGNALS) -> BatchResult:
    """``simulate`` for N samples of ``config`` at once: ``plant``/``controller``/``sensors`` map a
    key of that section to N values (or one, for all). Sample i equals ``simulate`` of the config
    with those keys set to their i-th values, within rounding (tests/test_engine_batch.py)."""
    bad = sorted(set(signals) - set(BATCH_SIGNALS))
    if bad:
        raise KeyError(f"no signal {bad[0]!r} (signals: {', '.join(BATCH_SIGNALS)})")
    duration = profile.duration_s if duration_s is None else duration_s
    ticks = checked_ticks(duration, config.loop.rate_hz,
                          f"profile {profile.name}" if duration_s is None else "duration", in_memory=True)
    dt = config.dt_s
    bplant = BatchPlant(PlantValues(config.plant, plant or {}, n), dt)
    bsens = BatchSensors(config.sensors, sensors or {}, n, ticks)
    pid = BatchPID(config.controller, controller or {}, n, dt)
    t = np.arange(ticks) * dt
    r = np.array([profile.value(k * dt) for k in range(ticks)], dtype=float)
    keep = [s for s in BATCH_SIGNALS[2:] if s in signals]  # t_s and setpoint_n: shared, below
    out = {s: np.empty((ticks, n), dtype=bool if s == "saturated" else np.int64 if s == "encoder_counts"
                       else float) for s in keep}
    record = _recorder(out, bplant, pid)
    u = None
    for k in range(ticks):
        force = bplant.force_n if u is None else bplant.step(u)
        current, force_m = bsens.read(k, bplant.x[4], force)
        u = pid.update(float(r[k]), force_m)
        record(k, current, force_m, bsens)
    return BatchResult(config.loop.rate_hz, t, r, {s: a.T for s, a in out.items()})


def _recorder(out: dict[str, np.ndarray], plant: BatchPlant, pid: BatchPID):
    """The per-tick write of the recorded signals into their (T, N) arrays, each from its source
    as ``simulate`` takes it (the reading, the controller, the true state): one small function
    per signal, chosen once."""
    state_rows = {"x_w_m": 0, "v_w_mps": 1, "omega_m_radps": 3, "i_m_a": 4}
    sources = {"force_n": lambda r: r[1], "current_a": lambda r: r[0], "clamp_force_n": lambda r: plant.force_n,
               "theta_m_rad": lambda r: plant.x[2] - plant.theta_rest_rad,
               "encoder_counts": lambda r: r[2].encoder(plant.x[2] - plant.theta_rest_rad)[0],
               "encoder_angle_rad": lambda r: r[2].encoder(plant.x[2] - plant.theta_rest_rad)[1]}
    for name, row in state_rows.items():
        sources[name] = lambda r, row=row: plant.x[row]
    for name in ("voltage_cmd_v", "p_term_v", "i_term_v", "d_term_v", "saturated"):
        sources[name] = lambda r, name=name: getattr(pid, name)
    writes = [(out[name], sources[name]) for name in out]

    def record(k: int, current: np.ndarray, force_m: np.ndarray, sensors: BatchSensors) -> None:
        reading = (current, force_m, sensors)
        for column, source in writes:
            column[k] = source(reading)
    return record
