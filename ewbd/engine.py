"""The closed-loop simulation engine: controller + sensors + plant over a profile.

No wall clock and no I/O: this is the one engine the daemon's ``--fast`` mode, the
report, tuning and replay reuse. It runs the daemon's own control cycle on the model
backend and records the sampled signals.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ewbd.config import EwbdConfig
from ewbd.controller import PID
from ewbd.drivers.model import ModelDriver
from ewbd.loop.cycle import ControlCycle
from ewbd.profiles import Profile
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


_SIGNALS = [f.name for f in fields(SimResult)][1:]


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
    for k in range(ticks):
        t = k * dt
        s = tick(t, t)
        x = plant.x
        append((t, cycle.setpoint_n, s.force_n, s.current_a, s.encoder_counts, s.encoder_angle_rad,
                pid.voltage_cmd_v, pid.p_term_v, pid.i_term_v, pid.d_term_v, pid.saturated,
                x[0], x[1], x[2] - plant.theta_rest_rad, x[3], x[4], plant.force_n))
    cols = np.array(rows, dtype=float).reshape(-1, len(_SIGNALS)).T
    data = dict(zip(_SIGNALS, cols))
    data["encoder_counts"] = data["encoder_counts"].astype(np.int64)
    data["saturated"] = data["saturated"].astype(bool)
    return SimResult(rate_hz=config.loop.rate_hz, **data)
