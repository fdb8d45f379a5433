"""One control cycle, shared by the simulation engine and the daemon's loop.

read -> update -> write, as ros2_control does it: the same object runs a simulated
step in the engine, a ``--fast`` tick and a real-time tick, so all three agree.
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

    def tick(self, now_s: float, run_time_s: float) -> TelemetrySample | None:
        """One period: newest telemetry as of ``now_s``, the setpoint at ``run_time_s``, command out."""
        s = self.driver.read(now_s)
        self.sample = s
        r = self.setpoint_n = self.setpoint_at(run_time_s)
        if s is None:  # no telemetry yet: hold the output at zero
            self.driver.command_voltage(0.0)
            return None
        self.driver.command_voltage(self.controller.update(r, s.force_n))
        return s
