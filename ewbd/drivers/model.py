"""The model-plant backend: the sim_backend plant and sensors, in-process.

The plant advances in whole periods up to the time given to ``read`` with the last
commanded voltage held (zero-order hold), so a loop that skips periods still sees a
plant that kept moving under the old command, as a real one would — for at most
``can.command_timeout_s`` after that command, as the driver's command watchdog allows;
then 0 V until the next command (unlike the firmware-sim, this backend does not latch a
fault for it: it is the plant, not the driver's state machine).
"""
from __future__ import annotations

from ewbd.drivers.base import BackendFault, DriverHealth, DriverState, MotorDriver, TelemetrySample, register
from sim_backend.friction import MODE_NAMES
from sim_backend.plant import Plant, PlantSelfLocked, PlantState
from sim_backend.sensors import Sensors

# read once: an enum member's lookup and a NamedTuple's Python-level __new__ cost more than the
# rest of a health report (``health`` is asked every period)
_ARMED, _DISARMED = DriverState.ARMED, DriverState.DISARMED
_new_tuple = tuple.__new__
_INF = float("inf")


@register
class ModelDriver(MotorDriver):
    name = "sim"
    supports_fast = True
    on_bus = False

    def __init__(self, config, **_ignored):
        self.config = config
        self.plant = Plant(config.plant, config.dt_s, config.rig)
        self.sensors = Sensors(config.sensors)
        self._dt = config.dt_s
        self._voltage = 0.0
        self._enabled = False
        self._last_sample_time = None
        self._t0 = None
        self._cmd_step = 0
        self._hold_steps = max(1, int(config.can.command_timeout_s / config.dt_s + 1e-9))

    def open(self) -> None:
        self.plant.reset()
        self.sensors.reset()
        self._voltage = 0.0
        self._enabled = False
        self._t0 = None

    def close(self) -> None:
        self._enabled = False
        self._voltage = 0.0

    def enable(self) -> None:
        self._enabled = True

    def disable(self) -> None:
        self._enabled = False

    def command_voltage(self, voltage_v: float) -> None:
        self._voltage = voltage_v
        self._cmd_step = self.plant.steps

    def read(self, now_s: float) -> TelemetrySample:
        plant = self.plant
        t0 = self._t0
        if t0 is None:
            t0 = self._t0 = now_s  # plant time zero is the first read
        # whole periods elapsed (floor: a late wake-up within a period adds no step)
        steps = plant.steps
        n = int((now_s - t0) / self._dt + 1e-6) - steps
        enabled = self._enabled
        u = self._voltage if enabled else 0.0
        try:
            if n == 1 and steps - self._cmd_step < self._hold_steps:
                force = plant.step(u)
            else:  # a stall: the held command for at most the watchdog's time, then 0 V
                for _ in range(n):
                    plant.step(u if plant.steps - self._cmd_step < self._hold_steps else 0.0)
                force = plant.force_n
        except PlantSelfLocked as exc:  # the plant's friction reached tan(alpha): the run ends here
            raise BackendFault("plant_self_locked", str(exc)) from exc
        x = plant.x
        current, counts, angle, force = self.sensors.read(x[2] - plant.theta_rest_rad, x[4], force)
        t = self._last_sample_time = t0 + plant.steps * self._dt  # on the loop's clock
        return TelemetrySample(t, current, counts, angle, force, _ARMED if enabled else _DISARMED, 0, enabled)

    def sample_age_s(self, now_s: float) -> float:
        last = self._last_sample_time
        if last is None:
            return _INF
        age = now_s - last
        return age if age > 0.0 else 0.0  # max(0.0, age) exactly

    def health(self, now_s: float) -> DriverHealth:
        """As ``MotorDriver.health`` (no bus: nothing to wait for), built without NamedTuple's __new__
        and with ``sample_age_s`` inline."""
        last = self._last_sample_time
        if last is None:
            return _new_tuple(DriverHealth, (_INF, 0.0, 0, "ok"))
        age = now_s - last
        return _new_tuple(DriverHealth, (age if age > 0.0 else 0.0, 0.0, 0, "ok"))

    def counters(self) -> dict:
        """With the plant's extensions on, where they ended: the screw's mode switches and mode, the
        pad temperature and the plant's mu (the run's summary; the log has every tick)."""
        plant, p = self.plant, self.config.plant
        if not p.extensions_on:
            return {}
        out: dict = {}
        if p.screw_efficiency_by_direction:
            out["screw_mode_switches"] = plant.screw_mode_switches
            out["screw_mode"] = MODE_NAMES[plant.screw_mode]
        if p.friction_varies:
            out["pad_temp_c"] = plant.pad_temp_c
            out["plant_mu"] = plant.mu
        return {"plant": out}

    def plant_state(self) -> PlantState:
        return self.plant.state
