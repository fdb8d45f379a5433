"""One control cycle, shared by the simulation engine and the daemon's loop.

read -> update -> write, as ros2_control does it: the same object runs a simulated
step in the engine, a ``--fast`` tick and a real-time tick, so all three agree. The
runner calls the three phases itself (to time them and to check safety between read
and update); the engine calls ``tick``.
"""
from __future__ import annotations

from typing import Callable

from ewbd.controller import PID
from ewbd.drivers.base import MotorDriver, TelemetrySample


class ControlCycle:
    __slots__ = ("driver", "controller", "setpoint_at", "setpoint_n", "sample")

    def __init__(self, driver: MotorDriver, controller: PID, setpoint_at: Callable[[float], float]):
        self.driver = driver
        self.controller = controller
        self.setpoint_at = setpoint_at
        self.setpoint_n = 0.0
        self.sample: TelemetrySample | None = None

    def read(self, now_s: float) -> TelemetrySample | None:
        s = self.sample = self.driver.read(now_s)
        return s

    def update(self, run_time_s: float) -> float:
        """The controller on the newest sample; the setpoint is taken at ``run_time_s``."""
        r = self.setpoint_n = self.setpoint_at(run_time_s)
        s = self.sample
        if s is None:  # no telemetry yet: nothing to act on
            return 0.0
        return self.controller.update(r, s.force_n)

    def write(self, voltage_v: float) -> None:
        self.driver.command_voltage(voltage_v)

    def hold(self, run_time_s: float) -> None:
        """Disarmed: the setpoint tracked, the controller held at rest, 0 V out."""
        self.setpoint_n = self.setpoint_at(run_time_s)
        self.controller.reset()
        self.driver.command_voltage(0.0)

    def tick(self, now_s: float, run_time_s: float) -> TelemetrySample | None:
        """One whole period: newest telemetry as of ``now_s``, the setpoint at ``run_time_s``, command out."""
        s = self.read(now_s)
        self.write(self.update(run_time_s))
        return s
