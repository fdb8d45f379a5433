"""SIGINT and SIGTERM as requests to stop the loop: noted, never fatal, until the handlers are restored.

The rule: nothing heavy here (only ``signal``), so that the command line installs ``EarlySignals``
before it imports anything else; a stop from then on ends an `ewbd run` or `ewbd serve` cleanly
(safe state, log closed, the documented exit status), whenever it comes.
"""
from __future__ import annotations

import signal
from typing import Self

__all__ = ["EarlySignals", "StopSignalHandlers"]


class StopSignalHandlers:
    """SIGINT/SIGTERM, noted in ``received`` (in order), until ``restore`` puts the previous handlers back."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.received: list[str] = []
        self._old: dict = {}

    def install(self) -> Self:
        for s in self.SIGNALS:
            self._old[s] = signal.signal(s, self.handle)
        return self

    def handle(self, signum: int, _frame: object = None) -> None:
        self.received.append(signal.Signals(signum).name)

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()


class EarlySignals(StopSignalHandlers):
    """SIGINT/SIGTERM before the loop's own handlers are in (start-up, backend opening, log starting):
    remembered and honoured as soon as the loop runs (it then stops at once, in the safe state, with
    a complete log), instead of killing the process half-way."""

    def release(self) -> None:
        """For a command without a loop: the previous handlers back, and a signal received meanwhile
        delivered to them now (SIGINT: KeyboardInterrupt; SIGTERM: the process ends, as ever)."""
        received = list(dict.fromkeys(self.received))
        self.restore()
        for name in received:
            signal.raise_signal(signal.Signals[name])
