"""How fast a test guest is, measured, and the rates, run lengths and timeouts the guest tests take
from it.

Rule: a guest test's loop rate, durations and timeouts are nominal values (what holds on the
reference guest, below) scaled by the guest's measured slowness (``GuestSpeed.factor``), never
constants tuned on one machine; and the arming gate of a guest run is written here only
(``arm_gate_settings``), so that a change of the gate's keys is one edit.

The measurement (``probe``, ~1.5 s, inside the guest: a User-Mode-Linux guest runs its user code at
the host's speed but every system call through the host, and it gets what the host's scheduler
leaves it):

* ``tick_us``: one tick of bench/bench_engine.py's bare numpy+PID loop (a 5x5 matrix step and a
  PID), wall time, mean over the measurement: the guest's compute speed and the CPU share it got;
* ``frame_us``: one CAN frame sent and received again on the interface (raw socket, own frames
  looped back), wall time: the cost of the bus's system calls, which dominate a guest's tick;
* ``start_s``: starting the interpreter and importing numpy (median of 3): what a process start
  costs there (the tests start 3-5 Python processes per run);
* ``stall_ms``: the longest wake-up of a 2 ms sleep loop over 0.6 s, reported (not used: too
  short a sample to predict the guest's rare long stalls; the timeouts scale with ``factor``).

The reference guest: this project's 2-core AMD EPYC VM, quiet (load <= 3), a UML guest per run:
medians of 8 probes ``tick_us`` 3.4, ``frame_us`` 26, ``start_s`` 0.38 (a probe there reads a
factor of 1.0-1.3; with other test suites and ``stress-ng --cpu 2 --cpu-load 60`` beside it, 1.4-3,
changing by the minute). The tests' nominal values (200 Hz, telemetry timeout 0.25 s, ...) were
measured to hold there.

Used on the host (``tests/harness/vcan.py``: ``VcanEnvironment.speed``, measured once per
session) and, as a script, inside the systemd guest (``python3 speed.py IFACE --systemd-edit
FILE``: the probe, and the guest's config edit derived from it), so it imports nothing of the
project and nothing outside the standard library and numpy.

Knob: ``EWBD_GUEST_FACTOR`` (a number >= 1) replaces the measured factor, e.g. to try the suite
as a slower machine would run it.
"""
from __future__ import annotations

import json
import math
import os
import socket
import statistics
import struct
import subprocess
import sys
import time
from dataclasses import asdict, dataclass

#: the reference guest's figures (module docstring)
REF_TICK_US = 3.4
REF_FRAME_US = 26.0
REF_START_S = 0.38
#: no rate below this: the tests' judgements (counts per second, the PID's discretization of the
#: default gains) are made for tens of ticks per period of the brake's dynamics
MIN_RATE_HZ = 50.0


@dataclass(frozen=True)
class GuestSpeed:
    tick_us: float
    frame_us: float
    start_s: float
    stall_ms: float
    forced_factor: float | None = None  # EWBD_GUEST_FACTOR, when set

    @property
    def factor(self) -> float:
        """How many times slower than the reference guest (>= 1): the worse of its tick (compute
        plus one frame's system calls) and its process start."""
        if self.forced_factor is not None:
            return max(1.0, self.forced_factor)
        tick = (self.tick_us + self.frame_us) / (REF_TICK_US + REF_FRAME_US)
        return max(1.0, tick, self.start_s / REF_START_S)

    def scaled(self, seconds: float) -> float:
        """A duration or timeout that holds on the reference guest, for this one."""
        return seconds * self.factor

    def rate_hz_for(self, nominal_hz: float) -> float:
        """The loop rate for this guest of a run that holds ``nominal_hz`` on the reference guest:
        the same load per second, in steps of 10 Hz, at least ``MIN_RATE_HZ`` (or the nominal)."""
        rate = math.floor(nominal_hz / self.factor / 10.0) * 10.0
        return max(min(nominal_hz, MIN_RATE_HZ), rate)

    def describe(self) -> str:
        forced = " (forced by EWBD_GUEST_FACTOR; measured " if self.forced_factor is not None else " ("
        return (f"guest speed factor {self.factor:.2f}{forced}bare numpy+PID tick {self.tick_us:.1f} us, "
                f"CAN frame {self.frame_us:.0f} us, process start {self.start_s:.2f} s, longest 2 ms sleep "
                f"{self.stall_ms:.1f} ms; reference {REF_TICK_US:g} us / {REF_FRAME_US:g} us / {REF_START_S:g} s)")

    def to_json(self) -> str:
        return json.dumps({**asdict(self), "factor": self.factor})

    @classmethod
    def from_json(cls, text: str) -> "GuestSpeed":
        data = json.loads(text.strip().splitlines()[-1])
        forced = _forced_factor()
        return cls(data["tick_us"], data["frame_us"], data["start_s"], data["stall_ms"],
                   forced if forced is not None else data.get("forced_factor"))


def _forced_factor() -> float | None:
    v = os.environ.get("EWBD_GUEST_FACTOR", "").strip()
    return float(v) if v else None


# ------------------------------------------------------------------------- arming gate
def arm_gate_settings(on_time_s: float | None, rate_hz: float | None = None) -> dict[str, object]:
    """The arming gate of a test run (a guest's above all), as config settings (key -> value). The
    one place in the tests that names the gate's keys.

    ``None``: arm at once. A guest may never give the loop the on-time stretch the rig's gate asks
    for (one CPU for the daemon, its log writer, the firmware-sim and candump: tens of overruns a
    second under load), so a run that must arm whatever the guest does opens the gate.
    ``on_time_s``: the loop must have been on time that long first (e.g. past the stalls a guest
    shows in a run's first second: "tick 0 overran: skipped 295 period(s)" was measured under load),
    for a test that drives the brake as soon as it armed and judges what the loop made of it.
    ``rate_hz``, the run's rate: the window gate is set in seconds and needs none (accepted, so that a
    caller need not know which gate it is).
    """
    if on_time_s is None:
        return {"loop.arm_gate.window_s": 0}
    # on time throughout the window: no overrun, no period skipped (as loop.arm_after_ticks was)
    return {"loop.arm_gate.window_s": on_time_s, "loop.arm_gate.max_overrun_share": 0,
            "loop.arm_gate.max_gap_periods": 1}


def set_args(settings: dict[str, object]) -> str:
    """Settings as ``--set KEY=VALUE`` arguments for a shell command line."""
    return " ".join(f"--set {k}={json.dumps(v) if isinstance(v, str) else v}" for k, v in settings.items())


def nested(settings: dict[str, object]) -> dict:
    """Dotted settings as a nested mapping (a YAML config edit)."""
    out: dict = {}
    for key, value in settings.items():
        *parents, leaf = key.split(".")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


@dataclass(frozen=True)
class GuestTiming:
    """One vcan run's rate, timeouts and arming gate for this guest (``GuestTiming.derive``), as
    the daemon's and the firmware-sim's command-line arguments."""

    rate_hz: float
    telemetry_timeout_s: float  # the daemon's; its heartbeat timeout is twice this
    command_timeout_s: float    # the firmware-sim's command watchdog
    heartbeat_wait_s: float     # the daemon waits this long for the firmware-sim's first heartbeat
    arm_on_time_s: float | None  # arm_gate_settings

    @classmethod
    def derive(cls, speed: GuestSpeed, *, rate_hz: float, telemetry_timeout_s: float, command_timeout_s: float,
               arm_on_time_s: float | None, heartbeat_wait_s: float = 20.0) -> "GuestTiming":
        """From the nominal values (those that hold on the reference guest)."""
        return cls(speed.rate_hz_for(rate_hz), round(speed.scaled(telemetry_timeout_s), 3),
                   round(speed.scaled(command_timeout_s), 3), round(speed.scaled(heartbeat_wait_s), 1),
                   arm_on_time_s)

    @property
    def heartbeat_timeout_s(self) -> float:
        return 2 * self.telemetry_timeout_s

    def daemon_args(self) -> str:
        """``--rate`` and the settings of ``ewbd run --backend vcan``; the board's command watchdog
        too (the firmware-sim's), which the daemon checks its rate against (2 commands within it:
        below 100 Hz the default 0.02 s refuses the rate)."""
        return f"--rate {self.rate_hz:g} " + set_args({
            **arm_gate_settings(self.arm_on_time_s),
            "can.telemetry_timeout_s": self.telemetry_timeout_s, "can.heartbeat_wait_s": self.heartbeat_wait_s,
            "can.heartbeat_timeout_s": self.heartbeat_timeout_s, "can.command_timeout_s": self.command_timeout_s})

    def firmware_args(self) -> str:
        """``--rate`` and the command watchdog of ``ewbd firmware-sim``."""
        return f"--rate {self.rate_hz:g} " + set_args({"can.command_timeout_s": self.command_timeout_s})


# ------------------------------------------------------------------- the systemd guest
#: the systemd guest's nominal values (tests/harness/systemd/ewbd-guest.yaml says why each)
SYSTEMD_RATE_HZ = 100.0
SYSTEMD_ARM_ON_TIME_S = 0.1
SYSTEMD_CAN_S = {"can.telemetry_timeout_s": 0.5, "can.heartbeat_timeout_s": 1.0, "can.heartbeat_wait_s": 20.0,
                 "can.command_timeout_s": 0.5}


def systemd_settings(speed: GuestSpeed) -> dict[str, object]:
    """The systemd guest's config edit derived from its speed (merged over ewbd-guest.yaml)."""
    rate = speed.rate_hz_for(SYSTEMD_RATE_HZ)
    out: dict[str, object] = {"loop.rate_hz": rate}
    out.update(arm_gate_settings(SYSTEMD_ARM_ON_TIME_S))
    out.update({k: round(speed.scaled(v), 3) for k, v in SYSTEMD_CAN_S.items()})
    return out


# ------------------------------------------------------------------------- the probe
def probe(interface: str, seconds: float = 0.6, block: int = 200) -> GuestSpeed:
    """Measure here (inside the guest); see the module docstring."""
    import numpy as np

    ad = np.eye(5) * 0.999
    ad[0, 1] = 1e-4
    bd = np.full(5, 1e-4)
    x = np.zeros(5)
    integ = 0.0
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_RECV_OWN_MSGS, 1)
    sock.bind((interface,))
    frame = struct.pack("=IB3x8s", 0x7FF, 8, bytes(8))
    n, compute_s, frames_s = 0, 0.0, 0.0
    perf = time.perf_counter
    end = perf() + seconds
    while perf() < end:  # alternating blocks: both see the same moments of the host's load
        t0 = perf()
        for _ in range(block):
            e = 1000.0 - 1e5 * x[0]
            integ += 1e-6 * e
            u = min(12.0, max(-12.0, 1e-3 * e + integ))
            x = ad @ x + bd * u
        t1 = perf()
        for _ in range(block):
            sock.send(frame)
            sock.recv(16)
        compute_s += t1 - t0
        frames_s += perf() - t1
        n += block
    sock.close()
    stall, prev = 0.0, perf()
    end = prev + seconds
    while prev < end:
        time.sleep(0.002)
        now = perf()
        stall, prev = max(stall, now - prev), now
    starts = []
    for _ in range(3):
        t0 = perf()
        subprocess.run([sys.executable, "-c", "import numpy"], check=True)
        starts.append(perf() - t0)
    return GuestSpeed(compute_s / n * 1e6, frames_s / n * 1e6, statistics.median(starts), stall * 1e3,
                      _forced_factor())


def main(argv: list[str]) -> int:
    """``speed.py IFACE [--systemd-edit FILE]``: the probe as JSON on stdout (last line); with
    --systemd-edit, also the systemd guest's config edit into FILE (YAML)."""
    speed = probe(argv[0])
    if len(argv) >= 3 and argv[1] == "--systemd-edit":
        import yaml
        with open(argv[2], "w") as f:
            f.write(f"# derived by tests/harness/speed.py: {speed.describe()}\n")
            yaml.safe_dump(nested(systemd_settings(speed)), f, sort_keys=False)
    print(speed.to_json())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
