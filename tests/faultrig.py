"""A deterministic rig for fault injection: the daemon's loop on a simulated clock, the
SocketCAN backend and the firmware-sim on one python-can virtual bus, in one process.

Time is counted in ticks. At each loop deadline the clock first runs the firmware's
period (it applies the last command and sends telemetry), then the loop reads, decides
and commands. A tap on the firmware's bus can drop, corrupt, replay or add frames; a
listener records every frame the PC sends, stamped with the tick, so a test can assert
the safe state *on the bus*.
"""
from __future__ import annotations

import itertools
import threading

import can

from ewbd.config import load_config
from ewbd.controller import PID
from ewbd.drivers.socketcan import SocketCanDriver
from sim_backend.firmware_sim import FirmwareSim
from ewbd.loop.clock import SimulatedClock
from ewbd.loop.cycle import ControlCycle
from ewbd.loop.runner import ERROR, LoopRunner, NullSink
from ewbd.profiles import step
from ewbd.safety import Safety
from firmware_protocol import get_protocol

_channels = itertools.count()
PROTO = get_protocol()


class Tap:
    """Wraps the firmware's bus: every frame it sends passes ``self.hook(msg)``, which
    returns the list of frames to put on the bus instead (default: the frame itself)."""

    def __init__(self, bus):
        self.bus = bus
        self.hook = None

    def send(self, msg, timeout=None):
        out = [msg] if self.hook is None else self.hook(msg)
        for m in out:
            self.bus.send(m, timeout=timeout)

    def recv(self, timeout=None):
        return self.bus.recv(timeout)

    def shutdown(self):
        self.bus.shutdown()


class RigClock(SimulatedClock):
    def __init__(self, rig):
        super().__init__(0.0)
        self.rig = rig

    def sleep_until(self, t_s):
        super().sleep_until(t_s)
        self.rig.on_tick(t_s)


class SimTimeDriver(SocketCanDriver):
    """Kernel timestamps of the virtual bus are wall time; on the rig a frame is received at
    the simulated time it is drained."""

    rig = None

    def loop_time(self, kernel_timestamp):
        return self.rig.clock.now()


class FaultRig:
    def __init__(self, overrides=(), profile=None, sink=None, n_ticks=None, auto_arm=True):
        self.config, _ = load_config(overrides=list(overrides))
        c = self.config
        self.dt = c.dt_s
        self.chan = f"faultrig{next(_channels)}"
        self.fw_bus = Tap(can.Bus(interface="virtual", channel=self.chan))
        self.listener = can.Bus(interface="virtual", channel=self.chan)
        self.firmware = FirmwareSim(c, self.fw_bus, c.loop.rate_hz)
        self.firmware_alive = True
        self.clock = RigClock(self)
        self.driver = SimTimeDriver(c, channel=self.chan, interface="virtual")
        self.driver.rig = self
        self.tick = -1
        self.on_tick_hooks = []      # f(rig, tick) before the firmware's period
        self.sent = []               # (tick, decoded PC frame)
        # the driver waits for a heartbeat when it opens: let the firmware beat meanwhile
        opened = threading.Event()

        def beat():
            t = 0.0
            while not opened.wait(0.005):
                t += 0.01
                self.firmware.step(t)
        beater = threading.Thread(target=beat, daemon=True)
        beater.start()
        try:
            self.driver.open()
        finally:
            opened.set()
            beater.join()
        self.firmware.reset()  # power-on state, simulated time from zero
        self.driver.read(0.0)  # drop what the heartbeat phase left
        self.profile = profile or step(2000.0, 0.01)
        self.pid = PID(c.controller, self.dt)
        self.runner = LoopRunner(cycle=ControlCycle(self.driver, self.pid, self.profile.value),
                                 safety=Safety(c, on_bus=True), clock=self.clock, rate_hz=c.loop.rate_hz,
                                 n_ticks=n_ticks, sink=sink or NullSink(), epoch_offset_ns=0, auto_arm=auto_arm,
                                 with_plant=False, stop=threading.Event())

    # called by the clock at each loop deadline, before the loop's tick
    def on_tick(self, t_s):
        self.tick = int(round(t_s / self.dt))
        self._drain_listener(self.tick - 1)  # frames the PC sent during the previous tick
        for hook in list(self.on_tick_hooks):
            hook(self, self.tick)
        if self.firmware_alive:
            self.firmware.step(t_s)

    def _drain_listener(self, tick):
        while True:
            m = self.listener.recv(0)
            if m is None:
                return
            if m.arbitration_id in (PROTO.frame_id("PC_DriverCmd"), PROTO.frame_id("PC_EStop"),
                                    PROTO.frame_id("PC_FaultReset")):
                self.sent.append((tick, PROTO.decode(m.arbitration_id, m.data)))

    def run(self, n_ticks):
        self.runner.n_ticks = n_ticks
        rep = self.runner.run()
        self._drain_listener(self.tick)
        return rep

    # ------------------------------------------------------------ assertions helpers
    def safe_state_tick(self, after_tick):
        """First tick >= after_tick whose command on the bus is 0 V with the output disabled."""
        for tick, f in self.sent:
            if tick >= after_tick and f.name == "PC_DriverCmd" and f.signals["Cmd_OutputEnable"] == 0 \
                    and f.signals["Cmd_Voltage"] == 0:
                return tick
        return None

    def commands_after(self, tick):
        return [f for t, f in self.sent if t > tick and f.name == "PC_DriverCmd"]

    def fault_events(self):
        return [e for e in self.runner.report.events if e[1] == ERROR and e[2] == "fault"]

    def close(self):
        self.driver.close()
        self.fw_bus.shutdown()
        self.listener.shutdown()
