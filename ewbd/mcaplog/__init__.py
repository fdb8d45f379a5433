"""MCAP logging for ewbd: a writer process fed binary tick batches by the control loop."""
from .errors import LogPathError
from .records import TICK_FIELDS, TICK_STRUCT, pack_tick
from .writer import LoggerStats, McapLogger

__all__ = ["LogPathError", "LoggerStats", "McapLogger", "TICK_FIELDS", "TICK_STRUCT", "pack_tick"]
