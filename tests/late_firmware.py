"""A firmware-sim that takes its steps late: the test hook of tests/test_experiment_guard.py.

``python -m tests.late_firmware ARGS...`` is ``ewbd firmware-sim ARGS...`` whose board, from its
first armed step on, is not scheduled for ``STALL_S`` once every ``EVERY_S``, the first time
``PHASE_S`` in: the node (sim_backend/node.py, unchanged) then catches the plant up on the periods
it missed, with the command it has at that moment, as a loaded guest's firmware-sim does. The
stalls keep one phase of ``ident-steps`` (0.08 s steps, +L -L -L +L 0 in each 0.4 s): each one
swallows the second -L and is caught up in the middle of the +L after it (0.26 s in; the +L lasts
to 0.32 s: room for the guest's jitter and the arm's first frame), so the open-loop programme drifts
towards the disc by about 2 L x 0.08 s of motor speed per 0.4 s. Production code carries no
such hook: this substitutes the node's board class (``sim_backend.node.FirmwareSim``) before the
CLI runs it.

``StallSchedule`` is the same schedule for the in-process rig, whose firmware runs on a
simulated clock (tests/test_experiment_guard.py's ``LateFirmware``).
"""
from __future__ import annotations

import sys
import time

from firmware_protocol import DriverState
from sim_backend import node
from sim_backend.firmware_sim import FirmwareSim

PHASE_S, EVERY_S, STALL_S = 0.15, 0.4, 0.11


class StallSchedule:
    """When the board stalls: ``due(now_s, armed)`` is True at the first step of each stall."""

    def __init__(self) -> None:
        self.next_s: float | None = None

    def due(self, now_s: float, armed: bool) -> bool:
        if self.next_s is None:
            if armed:
                self.next_s = now_s + PHASE_S
            return False
        if now_s >= self.next_s - 1e-9:
            self.next_s += EVERY_S
            return True
        return False


class LateFirmwareSim(FirmwareSim):
    """The board, not scheduled for STALL_S after each step the schedule names (real time)."""

    def reset(self) -> None:
        super().reset()
        self.schedule = StallSchedule()
        self.stalls = 0

    def step(self, now_s: float, periods: int = 1) -> None:
        super().step(now_s, periods)
        if self.schedule.due(now_s, self.state is DriverState.ARMED):
            self.stalls += 1
            time.sleep(STALL_S)  # the node's next step catches up on the missed periods

    def counters(self) -> dict[str, int]:
        return {**super().counters(), "late_stalls": self.stalls}


if __name__ == "__main__":
    node.FirmwareSim = LateFirmwareSim
    from ewbd.cli import main
    sys.exit(main(["firmware-sim", *sys.argv[1:]]))
