"""Motor-driver backends behind one narrow interface, chosen by name."""
from ewbd.drivers.base import BACKENDS, DriverState, MotorDriver, TelemetrySample
from ewbd.drivers import model  # noqa: F401  (registers "sim")
from ewbd.drivers import socketcan  # noqa: F401  (registers "socketcan" and "vcan")

__all__ = ["BACKENDS", "DriverState", "MotorDriver", "TelemetrySample"]
