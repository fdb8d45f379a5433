"""The model-plant backend: the sim_backend plant and sensors, in-process.

The plant advances in whole periods up to the time given to ``read`` with the last
commanded voltage held (zero-order hold), so a loop that skips periods still sees a
plant that kept moving under the old command, as a real one would — for at most
``can.command_timeout_s`` after that command, as the driver's command watchdog allows;
then 0 V until the next command (unlike the firmware-sim, this backend does not latch a
fault for it: it is the plant, not the driver's state machine).
"""
from __future__ import annotations

from ewbd.drivers.base import DriverState, MotorDriver, TelemetrySample, register
from sim_backend.plant import Plant
from sim_backend.sensors import Sensors


@register
class ModelDriver(MotorDriver):
    name = "sim"
    supports_fast = True
    on_bus = False

    def __init__(self, config, **_ignored):
        self.config = config
        self.plant = Plant(config.plant, config.dt_s)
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
        if self._t0 is None:
            self._t0 = now_s  # plant time zero is the first read
        # whole periods elapsed (floor: a late wake-up within a period adds no step)
        n = int((now_s - self._t0) / self._dt + 1e-6) - plant.steps
        u = self._voltage if self._enabled else 0.0
        if n == 1 and plant.steps - self._cmd_step < self._hold_steps:
            plant.step(u)
        else:  # a stall: the held command for at most the watchdog's time, then 0 V
            for _ in range(n):
                plant.step(u if plant.steps - self._cmd_step < self._hold_steps else 0.0)
        x = plant.x
        r = self.sensors.read(x[2] - plant.theta_rest_rad, x[4], plant.force_n)
        t = self._t0 + plant.steps * self._dt  # on the loop's clock
        self._last_sample_time = t
        return TelemetrySample(t, r[0], r[1], r[2], r[3],
                               DriverState.ARMED if self._enabled else DriverState.DISARMED, 0, self._enabled)

    def sample_age_s(self, now_s: float) -> float:
        return float("inf") if self._last_sample_time is None else max(0.0, now_s - self._last_sample_time)

    def plant_state(self) -> tuple[float, ...]:
        return self.plant.state
