"""MCAP logging for ewbd: a writer process fed binary tick batches by the control loop.

Rule: the names below are imported on first use, so that ``start_ahead`` (ewbd.mcaplog._spawn,
standard library only) can start the writer process before numpy is imported.
"""
from importlib import import_module

_EXPORTS = {"LogPathError": ".errors", "LoggerStats": "ewbd.loop.sink", "McapLogger": ".writer",
            "TICK_FIELDS": ".records", "TICK_STRUCT": ".records", "pack_tick": ".records",
            "start_ahead": "._spawn"}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
