"""Event levels of /ewb/events: foxglove.Log's LogLevel values, named once for the loop,
the log-line printer and the report."""
from __future__ import annotations

from enum import IntEnum


class Level(IntEnum):
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


def level_name(level: int) -> str:
    """'warning' for 3; the number itself for a level foxglove.Log does not define."""
    try:
        return Level(level).name.lower()
    except ValueError:
        return str(level)
