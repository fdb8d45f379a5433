"""The log sink the loop hands its ticks to, and what closing it reports: declared here, below
both the loop (ewbd/loop/runner.py) and the sinks (ewbd/mcaplog/writer.py, the service's rotating
sink), so that neither probes the other."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class LoggerStats:
    """What a closed sink wrote and dropped (all zero for the null sink)."""

    ticks_logged: int = 0
    ticks_dropped: int = 0
    batches_dropped: int = 0
    events_logged: int = 0
    events_dropped: int = 0
    bytes_written: int = 0
    writer_error: str | None = None
    fast_path: bool = False
    live_dropped: int = 0  # batches and events the writer could not hand to the live view (ewbd/live.py)
    frames_logged: int = 0  # raw bus frames written (/ewb/can: ewbd/canlog.py)
    frames_dropped: int = 0
    #: with ``keep_columns``: what the file holds for the step table (a LogData of the ticks
    #: and events written; None if the run was too long to keep or the writer failed)
    log: object | None = None



class LogSink:
    """Where the loop hands its ticks and events: the declared interface of every log sink
    (``McapLogger``, the service's rotating sink). This base logs nothing (no --log)."""

    def log_tick(self, values: tuple) -> None:
        """One tick, order = ``TICK_FIELDS``. Loop thread only; must never wait (except in --fast)."""

    def log_event(self, log_time_ns: int, level: int, name: str, message: str) -> None:
        """One /ewb/events entry. Any thread."""

    def log_frames(self, frames: bytes) -> None:
        """The raw bus frames of a tick (packed ``ewbd.canlog.FRAME_STRUCT`` records). Loop thread only."""

    def flush_pending(self) -> None:
        """Hand the loop-side batch over now (loop thread; before the sink is swapped out)."""

    def close(self) -> LoggerStats:
        """Finish the log; returns what it wrote (all zero without a log)."""
        return LoggerStats()

    @property
    def writer_error(self) -> str | None:
        return None

    @property
    def dropped_ticks(self) -> int:
        return 0


NullSink = LogSink
