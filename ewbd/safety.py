"""The daemon's driver state machine and the checks that lead to the safe state.

States: ``disarmed`` (at start-up and after any restart), ``armed``, ``fault`` (latched;
leaving it needs an explicit reset). Safe state: command 0 V, then disable the output.
With tan(alpha) > mu (refused otherwise at config time) the wedge backs off by itself,
so an unpowered motor releases the brake.
"""
from __future__ import annotations

import math
from enum import Enum

from ewbd.drivers.base import DriverState, TelemetrySample


class LoopState(str, Enum):
    DISARMED = "disarmed"
    ARMED = "armed"
    FAULT = "fault"


class Safety:
    """Decides, once per tick between read and update, whether the loop may drive the motor."""

    def __init__(self, config, stale_after_s: float | None):
        self.state = LoopState.DISARMED
        self.fault_cause: str | None = None
        self.stale_after_s = stale_after_s
        self.counts: dict[str, int] = {}

    def healthy_for_arming(self, sample: TelemetrySample | None, age_s: float) -> str | None:
        """None if the driver may be armed, else why not."""
        if sample is None:
            return "no telemetry from the driver yet"
        if sample.fault_bits:
            return f"driver reports fault bits 0x{sample.fault_bits:x}"
        if sample.driver_state == DriverState.FAULT:
            return "driver is in fault"
        if self.stale_after_s is not None and age_s > self.stale_after_s:
            return f"telemetry is {age_s * 1e3:.1f} ms old"
        return None

    def check(self, sample: TelemetrySample | None, age_s: float, armed: bool) -> str | None:
        """A fault cause for this tick, or None. Only checked while armed."""
        if not armed:
            return None
        if sample is None:
            return "telemetry missing"
        if self.stale_after_s is not None and age_s > self.stale_after_s:
            return f"telemetry stale: newest sample {age_s * 1e3:.1f} ms old (limit {self.stale_after_s * 1e3:.1f} ms)"
        for name in ("force_n", "current_a", "encoder_angle_rad"):
            v = getattr(sample, name)
            if not math.isfinite(v):
                return f"non-finite {name} = {v}"
        if sample.fault_bits:
            return f"driver fault bits 0x{sample.fault_bits:x}"
        return None

    def latch(self, cause: str) -> None:
        self.state = LoopState.FAULT
        self.fault_cause = cause
        key = cause.split(":")[0]
        self.counts[key] = self.counts.get(key, 0) + 1

    def reset(self) -> bool:
        if self.state is LoopState.FAULT:
            self.state = LoopState.DISARMED
            self.fault_cause = None
            return True
        return False
