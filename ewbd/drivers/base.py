"""The motor-driver abstraction: the narrow seam every backend implements.

Modelled on python-can's BusABC: a backend is a class behind this interface, chosen by
name from ``BACKENDS``. The loop calls, each period, ``read(now)`` -> control ->
``command_voltage(v)`` (ros2_control's read -> update -> write).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, NamedTuple

from firmware_protocol import DriverState  # the driver's own state, from the DBC's value table

__all__ = ["BACKENDS", "BackendFault", "DriverHealth", "DriverState", "MotorDriver", "TelemetrySample", "register"]


class TelemetrySample:
    """One telemetry sample. ``time_s`` is the sample's own timestamp on the backend's
    clock (simulated time on the model; the kernel receive time on CAN)."""

    __slots__ = ("time_s", "current_a", "encoder_counts", "encoder_angle_rad", "force_n",
                 "driver_state", "fault_bits", "output_enabled")

    def __init__(self, time_s: float, current_a: float, encoder_counts: int, encoder_angle_rad: float,
                 force_n: float, driver_state: DriverState, fault_bits: int, output_enabled: bool):
        self.time_s = time_s
        self.current_a = current_a
        self.encoder_counts = encoder_counts
        self.encoder_angle_rad = encoder_angle_rad
        self.force_n = force_n
        self.driver_state = driver_state
        self.fault_bits = fault_bits
        self.output_enabled = output_enabled

    def __repr__(self) -> str:
        return ("TelemetrySample(" + ", ".join(f"{k}={getattr(self, k)!r}" for k in self.__slots__) + ")")


class BackendFault(Exception):
    """A backend's own detection that ends the run in the safe state (raised by ``read``): ``kind``
    names the fault as the safety layer's detections are named, ``cause`` says what happened."""

    def __init__(self, kind: str, cause: str):
        super().__init__(f"{kind}: {cause}")
        self.kind, self.cause = kind, cause


class DriverHealth(NamedTuple):
    """What the safety layer needs beyond the sample itself."""

    sample_age_s: float          # age of the newest valid telemetry (inf before the first)
    heartbeat_age_s: float       # age of the newest valid status frame (0 where there is none to wait for)
    e2e_errors: int              # cumulative: CRC errors + rejected (stale/replayed) counters + counter jumps
    bus_state: str               # "ok", "error-warning", "error-passive", "bus-off", "down"


class MotorDriver(ABC):
    """A motor driver: open/close, enable/disable the output, command a voltage, read telemetry."""

    name: ClassVar[str]
    #: whether the backend has a simulated clock (then ``--fast`` is possible)
    supports_fast: ClassVar[bool] = False
    #: whether telemetry arrives over a bus (then staleness and heartbeat are supervised)
    on_bus: ClassVar[bool] = True
    #: whether the backend records its raw frames (``take_frames``) for the log's /ewb/can
    records_frames: ClassVar[bool] = False

    @abstractmethod
    def open(self) -> None:
        """Acquire the backend (bus, plant). Raise an ``EwbdError`` naming what is missing."""

    @abstractmethod
    def close(self) -> None:
        """Release the backend. Idempotent."""

    @abstractmethod
    def enable(self) -> None:
        """Ask for the output stage on."""

    @abstractmethod
    def disable(self) -> None:
        """Output stage off (a disabled output is 0 V at the motor terminals)."""

    @abstractmethod
    def command_voltage(self, voltage_v: float) -> None:
        """The write phase: the motor voltage to apply until the next command."""

    @abstractmethod
    def read(self, now_s: float) -> TelemetrySample | None:
        """The read phase: the newest telemetry as of ``now_s`` (loop clock), or None if none yet.
        Raises ``BackendFault`` when the backend itself detects a fault that ends the run."""

    @abstractmethod
    def sample_age_s(self, now_s: float) -> float:
        """Health: age of the newest sample on the loop clock (inf before the first)."""

    def health(self, now_s: float) -> DriverHealth:
        """Health on the loop clock; backends with a bus override this."""
        return DriverHealth(self.sample_age_s(now_s), 0.0, 0, "ok")

    def safe_state(self) -> None:
        """The safe state: 0 V commanded first, then the output disabled (the one sequence
        every stop, fault and exit uses)."""
        self.command_voltage(0.0)
        self.disable()

    def estop(self) -> bool:
        """Emergency stop: the output off now and until enabled again. A backend with an
        E-stop frame sends it (returns True when sent); the default only disables."""
        self.safe_state()
        return True

    def reset_faults(self) -> bool:
        """Clear the driver's own latched faults (a backend with a fault-reset frame sends it)."""
        return True

    def counters(self) -> dict:
        """Backend counters for the run's summary (frames, errors...); none by default."""
        return {}

    def take_frames(self) -> bytes:
        """The raw frames received and sent since the last call, packed (ewbd/canlog.py); none here."""
        return b""

    def alive_counters(self) -> tuple[int, int]:
        """E2E alive counters of the newest telemetry frame and of the command sent last; -1 without a bus."""
        return -1, -1

    def plant_state(self) -> tuple[float, ...] | None:
        """The true plant state, where the backend has one (the model); else None."""
        return None


BACKENDS: dict[str, type[MotorDriver]] = {}


def register(cls: type[MotorDriver]) -> type[MotorDriver]:
    BACKENDS[cls.name] = cls
    return cls
