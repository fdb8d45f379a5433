"""`ewbd firmware-sim` as a process: the simulated driver board (sim_backend.firmware_sim) on a
bus, one firmware period per absolute deadline, until SIGTERM/SIGINT or a duration; output off
on the way out.

The rule: the node is given its clock and its deadlines (``run_firmware(clock=...,
deadlines_from=...)``; the CLI gives ewbd.loop.clock's ``MonotonicClock`` and ``Deadlines``),
because the device side sits below the loop's layer and imports nothing of it.
"""
from __future__ import annotations

import signal
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

from ewbd.errors import InterfaceError
from firmware_protocol import DRIVER_NODE
from firmware_protocol.bus import BusUnavailable, open_bus
from sim_backend.firmware_sim import FirmwareSim

if TYPE_CHECKING:
    from ewbd.config import EwbdConfig


class NodeClock(Protocol):
    """What the node reads of a clock: seconds now, and a wait to an absolute time."""

    def now(self) -> float: ...

    def sleep_until(self, t_s: float) -> None: ...


class NodeDeadlines(Protocol):
    """Absolute deadlines start + k * period; a late period skips the missed ones (counted)."""

    overruns: int
    skipped: int

    @property
    def deadline_s(self) -> float: ...

    def advance(self, now_s: float) -> int: ...


def run_firmware(config: EwbdConfig, channel: str, rate_hz: float, duration_s: float | None,
                 interface: str = "socketcan", *, clock: NodeClock,
                 deadlines_from: Callable[[float, float], NodeDeadlines], **sim_kwargs) -> int:
    """The board (``FirmwareSim(config, bus, rate_hz, **sim_kwargs)``) on ``channel`` at its own
    fixed rate until SIGTERM/SIGINT or ``duration_s``; output off on the way out. ``deadlines_from
    (start_s, period_s)`` makes the deadlines. A bus that cannot be opened is an InterfaceError."""
    try:
        bus, _ = open_bus(DRIVER_NODE, channel, config.can.bitrate, interface)
    except BusUnavailable as exc:
        raise InterfaceError(str(exc)) from None
    stop: list[int] = []

    def on_signal(signum, _frame):
        stop.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        sim = FirmwareSim(config, bus, rate_hz, **sim_kwargs)
        print(f"ewbd firmware-sim: {channel} ({interface}), {sim.rate_hz:g} Hz, protocol v{sim.protocol_version}, "
              f"command timeout {sim.command_timeout_s:g} s", file=sys.stderr, flush=True)
        dl = _run_periods(sim, clock, deadlines_from, duration_s, stop)
        sim.output_off()
        c = sim.counters()
        print("ewbd firmware-sim: stopped (" + ", ".join(f"{k} {v}" for k, v in c.items())
              + f", overruns {dl.overruns}, skipped {dl.skipped}, faults 0x{sim.faults:x})",
              file=sys.stderr, flush=True)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        bus.shutdown()
    return 0


def _run_periods(sim: FirmwareSim, clock: NodeClock, deadlines_from: Callable[[float, float], NodeDeadlines],
                 duration_s: float | None, stop: list[int]) -> NodeDeadlines:
    """One ``sim.step`` per deadline (the periods a late wake-up missed caught up by the plant)
    until ``stop`` has a signal or ``duration_s`` is over; the deadlines, for their counts."""
    start = clock.now()
    dl = deadlines_from(start, sim.dt_s)
    end = None if duration_s is None else start + duration_s
    missed = 0
    while not stop:
        clock.sleep_until(dl.deadline_s)
        now = clock.now()
        if end is not None and now >= end:
            break
        sim.step(now, 1 + missed)
        missed = dl.advance(clock.now())
    return dl
