"""The DBC's value tables (``VAL_`` lines), read without cantools; ``DriverState`` from them.

The one rule: only the ``BO_`` headers (frame id -> message name) and the ``VAL_`` lines of
``ewb.dbc`` are read here, everything else in the DBC is cantools' (codec.py). Every backend's
loop needs the driver's state, only the bus backends need cantools: so the model backend does
not import it (~0.1 s of its start-up) to learn three names. tests/test_startup.py checks each
table here against cantools' reading of the same file.
"""
from __future__ import annotations

import enum
import functools
import re
from pathlib import Path

DBC_PATH = Path(__file__).with_name("ewb.dbc")

_FRAME = re.compile(r"^BO_\s+(\d+)\s+(\w+)\s*:", re.MULTILINE)
_TABLE = re.compile(r"^VAL_\s+(\d+)\s+(\w+)((?:\s+-?\d+\s+\"[^\"]*\")+)\s*;", re.MULTILINE)
_CHOICE = re.compile(r"(-?\d+)\s+\"([^\"]*)\"")


@functools.lru_cache(maxsize=None)
def value_tables(dbc_path: str = str(DBC_PATH)) -> dict[tuple[str, str], dict[str, int]]:
    """(message name, signal name) -> {choice name: value}, for each ``VAL_`` line of the DBC."""
    text = Path(dbc_path).read_text(encoding="cp1252")  # cantools' default encoding for a DBC
    names = {int(frame_id): name for frame_id, name in _FRAME.findall(text)}
    return {(names[int(frame_id)], signal): {name: int(value) for value, name in _CHOICE.findall(choices)}
            for frame_id, signal, choices in _TABLE.findall(text)}


def enum_named(name: str, message_name: str, signal: str) -> type[enum.IntEnum]:
    """An IntEnum of the signal's value table, members in value order (as ``Protocol.enum_named``)."""
    table = value_tables().get((message_name, signal))
    if not table:
        raise ValueError(f"{message_name}.{signal} has no value table")
    return enum.IntEnum(name, sorted(table.items(), key=lambda kv: kv[1]),  # type: ignore[return-value]
                        module="firmware_protocol")


#: The driver's own state (DISARMED, ARMED, FAULT), from the DBC's value table of
#: ``Tlm_DriverState`` (``Sts_DriverState`` has the same table; tests/test_protocol.py checks it)
DriverState = enum_named("DriverState", "DRV_Telemetry", "Tlm_DriverState")
