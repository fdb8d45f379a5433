"""The simulated driver firmware (sim_backend.firmware_sim), stepped by hand on python-can's
``virtual`` bus: a "PC" bus crafts frames with the codec (or breaks them)."""
from __future__ import annotations

import argparse
import itertools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from ewbd.config import load_config
from ewbd.drivers.base import DriverState
from ewbd.errors import ConfigError, InterfaceError
from ewbd.cli import add_firmware_sim_parser as add_parser, cmd_firmware_sim
from ewbd.loop.clock import Deadlines, MonotonicClock
from sim_backend.node import run_firmware
from sim_backend.firmware_sim import FirmwareSim
from firmware_protocol import get_protocol
from sim_backend.plant import Plant
from sim_backend.sensors import Sensors

P = get_protocol()
ROOT = Path(__file__).resolve().parents[1]
_n = itertools.count()


def config(*sets):
    return load_config(None, list(sets))[0]


class Pc:
    """The bench PC side: frames built with the codec, one counter per frame."""

    def __init__(self, channel):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.counters = {n: 0 for n in P.tx_frames("BENCH_PC")}

    def send(self, name, signals, counter=None, corrupt=False):
        c = self.counters[name] if counter is None else counter
        if counter is None:
            self.counters[name] = (c + 1) % 16
        fid, data = P.encode(name, signals, c)
        data = bytearray(data)
        if corrupt:
            data[-1] ^= 0x40
        self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    def cmd(self, v, enable=1, mode=0, **kw):
        self.send("PC_DriverCmd", {"Cmd_Voltage": v, "Cmd_OutputEnable": enable, "Cmd_Mode": mode}, **kw)

    def estop(self, **kw):
        self.send("PC_EStop", {"PcEStop_Active": 1}, **kw)

    def reset(self, **kw):
        self.send("PC_FaultReset", {"FltRst_Request": 1}, **kw)

    def frames(self):
        out = []
        while (m := self.bus.recv(0)) is not None:
            out.append(P.decode(m.arbitration_id, m.data))
        return out

    def status(self):
        st = [f for f in self.frames() if f.name == "DRV_Status"]
        return st[-1].signals if st else None


@pytest.fixture
def rig():
    ch = f"fwtest-{time.monotonic_ns()}-{next(_n)}"
    pc = Pc(ch)
    bus = can.Bus(interface="virtual", channel=ch)
    sims = []

    def make(rate=1000.0, *sets, **kw):
        sim = FirmwareSim(config(*sets), bus, rate, **kw)
        sims.append(sim)
        return sim
    yield pc, make
    bus.shutdown()
    pc.bus.shutdown()


class Clock:
    def __init__(self, sim):
        self.sim, self.t = sim, 0.0

    def run(self, n=1):
        for _ in range(n):
            self.sim.step(self.t)
            self.t += self.sim.dt_s


def test_cyclic_frames_counters_and_crc(rig):
    pc, make = rig
    sim = make(200.0)
    clk = Clock(sim)
    clk.run(40)                              # 0.2 s at 200 Hz
    frames = pc.frames()                     # decode() checked every CRC
    tlm = [f for f in frames if f.name == "DRV_Telemetry"]
    sts = [f for f in frames if f.name == "DRV_Status"]
    assert len(tlm) == 40                    # every period (5 ms at 200 Hz)
    assert len(sts) == 20                    # every 10 ms, independent of the rate
    assert [f.counter for f in tlm] == [k % 16 for k in range(40)]
    assert [f.counter for f in sts] == [k % 16 for k in range(20)]
    s = sts[0].signals
    assert s["Sts_ProtocolVersion"] == P.version and s["Sts_DriverState"] == 0 and s["Sts_FaultActive"] == 0
    sim1k = make(1000.0)
    assert sim1k.status_period_s == pytest.approx(0.010) and sim1k.dt_s == pytest.approx(0.001)


def test_arm_apply_voltage_and_disarm(rig):
    pc, make = rig
    sim = make()
    clk = Clock(sim)
    clk.run()
    pc.cmd(3.0, enable=0)
    clk.run()
    assert sim.state is DriverState.DISARMED and sim.applied_v == 0.0
    pc.cmd(3.0)
    clk.run()
    assert sim.state is DriverState.ARMED and sim.output_enabled and sim.applied_v == 3.0
    pc.cmd(15.0)
    clk.run()
    assert sim.applied_v == 12.0                        # the driver's accepted range
    pc.cmd(-4.0, mode=2)                                # brake: 0 V at the terminals
    clk.run()
    assert sim.applied_v == 0.0
    pc.cmd(-4.0)
    clk.run()
    assert sim.applied_v == -4.0
    tlm = [f for f in pc.frames() if f.name == "DRV_Telemetry"][-1].signals
    assert tlm["Tlm_DriverState"] == 1 and tlm["Tlm_OutputEnabled"] == 1
    pc.cmd(2.0, enable=0)
    clk.run()
    assert sim.state is DriverState.DISARMED and not sim.output_enabled and sim.applied_v == 0.0


def test_plant_follows_the_applied_voltage(rig):
    pc, make = rig
    cfg = config()
    sim = make(1000.0)
    ref, sens = Plant(cfg.plant, 0.001), Sensors(cfg.sensors)
    clk = Clock(sim)
    pc.cmd(6.0)
    for _ in range(300):
        pc.cmd(6.0)
        clk.run()
        ref.step(6.0)
    # the first command arrived before the first step, so both saw 6 V throughout
    tlm = [f for f in pc.frames() if f.name == "DRV_Telemetry"][-1].signals
    cur, counts, _a, force = sens.read(ref.x[2], ref.x[4], ref.force_n)
    assert tlm["Tlm_ClampForce"] == pytest.approx(force, abs=0.25) and force > 100
    assert tlm["Tlm_Current"] == pytest.approx(cur, abs=0.00125)
    assert tlm["Tlm_EncoderCounts"] == counts & 0xFFFF
    assert sim.counter_errors == 0


def test_command_timeout_latches_until_reset(rig):
    pc, make = rig
    sim = make(1000.0, "can.command_timeout_s=0.02")
    clk = Clock(sim)
    clk.run(50)                                   # disarmed and no commands: no supervision, no fault
    assert sim.faults == 0
    for _ in range(10):
        pc.cmd(2.0)
        clk.run()
    assert sim.state is DriverState.ARMED
    clk.run(20)                                   # 20 ms: at the limit, still armed
    assert sim.state is DriverState.ARMED
    clk.run(2)
    assert sim.state is DriverState.FAULT and not sim.output_enabled and sim.applied_v == 0.0
    clk.run(10)
    st = pc.status()
    assert st["Sts_Flt_CmdTimeout"] == 1 and st["Sts_FaultActive"] == 1 and st["Sts_DriverState"] == 2
    for _ in range(5):                            # commands again: the fault stays latched
        pc.cmd(2.0)
        clk.run()
    assert sim.state is DriverState.FAULT and sim.applied_v == 0.0
    pc.reset()
    clk.run()
    assert sim.state is DriverState.DISARMED and sim.faults == 0
    pc.cmd(2.0)
    clk.run()
    assert sim.state is DriverState.ARMED and sim.applied_v == 2.0


def test_bad_crc_command_rejected_and_latched(rig):
    pc, make = rig
    sim = make()
    clk = Clock(sim)
    pc.cmd(1.0)
    clk.run()
    pc.cmd(5.0, corrupt=True)
    clk.run()
    assert sim.crc_errors == 1 and sim.voltage_cmd_v == 1.0      # never applied
    assert sim.state is DriverState.FAULT and sim.faults == sim.bit["BadCrc"] and sim.applied_v == 0.0
    clk.run(10)
    assert pc.status()["Sts_Flt_BadCrc"] == 1


def test_bad_frames_not_latched_when_configured(rig):
    pc, make = rig
    sim = make(latch_bad_frames=False)
    clk = Clock(sim)
    pc.cmd(1.0)
    clk.run()
    pc.cmd(5.0, corrupt=True)
    pc.cmd(6.0, counter=0)                  # repeated counter
    clk.run()
    assert sim.crc_errors == 1 and sim.counter_errors == 1
    assert sim.state is DriverState.ARMED and sim.faults == 0 and sim.applied_v == 1.0
    clk.run(10)
    st = pc.status()                        # reported once, in the next status
    assert st["Sts_Flt_BadCrc"] == 1 and st["Sts_Flt_CounterError"] == 1
    pc.cmd(2.0)
    clk.run(10)
    st = pc.status()
    assert st["Sts_Flt_BadCrc"] == 0 and st["Sts_FaultActive"] == 0 and sim.applied_v == 2.0


def test_repeated_and_stale_counters_rejected(rig):
    pc, make = rig
    sim = make()
    clk = Clock(sim)
    for v in (1.0, 1.5):
        pc.cmd(v)
        clk.run()
    pc.cmd(9.0, counter=1)                   # the same counter again: a replayed frame
    clk.run()
    assert sim.counter_errors == 1 and sim.voltage_cmd_v == 1.5 and sim.faults == sim.bit["CounterError"]
    pc.reset()
    clk.run()
    assert sim.faults == 0
    pc.counters["PC_DriverCmd"] = 2          # resume in sequence after the replay: 2
    pc.cmd(1.0)
    clk.run()
    assert sim.state is DriverState.ARMED
    pc.cmd(9.0, counter=0)                   # an old frame (stale: far behind) -> a jump of 13
    clk.run()
    assert sim.counter_errors == 2 and sim.voltage_cmd_v == 1.0 and sim.state is DriverState.FAULT


def test_one_lost_command_tolerated_and_restart_resyncs(rig):
    pc, make = rig
    sim = make(1000.0, "can.command_timeout_s=0.02")
    clk = Clock(sim)
    pc.cmd(1.0)
    clk.run()
    pc.counters["PC_DriverCmd"] += 1          # one frame lost
    pc.cmd(1.0)
    clk.run()
    assert sim.faults == 0 and sim.counter_errors == 0
    pc.cmd(0.0, enable=0)                     # the daemon stops cleanly ...
    clk.run(50)                               # ... and is restarted later with counter 0 again
    assert sim.faults == 0
    pc.counters["PC_DriverCmd"] = 0
    pc.cmd(1.0)
    clk.run()
    assert sim.faults == 0 and sim.state is DriverState.ARMED


def test_estop_latches_and_reset_clears(rig):
    pc, make = rig
    sim = make()
    clk = Clock(sim)
    pc.cmd(3.0)
    clk.run()
    pc.estop()
    pc.cmd(3.0)
    clk.run()
    assert sim.state is DriverState.FAULT and sim.faults == sim.bit["EStop"] and sim.applied_v == 0.0
    clk.run(10)
    assert pc.status()["Sts_Flt_EStop"] == 1
    pc.estop(counter=0)                       # repeated counter: still honoured (safe direction)
    clk.run()
    assert sim.estops == 2
    pc.reset()
    clk.run()
    assert sim.state is DriverState.DISARMED and sim.faults == 0


def test_hardware_estop_sends_drv_estop_and_survives_reset(rig):
    pc, make = rig
    sim = make()
    clk = Clock(sim)
    sim.hardware_estop(True)
    clk.run(25)
    est = [f for f in pc.frames() if f.name == "DRV_EStop"]
    assert len(est) == 3 and all(f.signals["DrvEStop_Active"] == 1 for f in est)  # every 10 ms
    pc.reset()
    clk.run()
    assert sim.faults == sim.bit["EStop"]   # the cause is still there
    sim.hardware_estop(False)
    pc.reset()
    clk.run()
    assert sim.faults == 0


def test_unknown_and_error_frames_counted(rig):
    pc, make = rig
    sim = make()
    pc.bus.send(can.Message(arbitration_id=0x555, data=b"\x00", is_extended_id=False))
    pc.bus.send(can.Message(arbitration_id=P.frame_id("DRV_Telemetry"), data=bytes(8), is_extended_id=False))
    pc.bus.send(can.Message(arbitration_id=0x40, data=bytes(8), is_error_frame=True))
    sim.step(0.0)
    assert sim.unknown_frames == 2 and sim.error_frames == 1 and sim.faults == 0


def test_output_off_sends_a_disabled_telemetry(rig):
    pc, make = rig
    sim = make()
    pc.cmd(3.0)
    sim.step(0.0)
    pc.frames()
    sim.output_off()
    names = {f.name: f.signals for f in pc.frames()}
    assert names["DRV_Telemetry"]["Tlm_OutputEnabled"] == 0 and names["DRV_Status"]["Sts_OutputEnabled"] == 0


# ------------------------------------------------------------------ command line
def _parse(argv):
    parser = argparse.ArgumentParser(prog="ewbd")
    add_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def test_cli_arguments_and_bad_input():
    a = _parse(["firmware-sim", "--channel", "vcan1", "--rate", "200", "--set", "can.command_timeout_s=0.1",
                "--duration", "2"])
    assert (a.channel, a.rate, a.overrides, a.duration, a.interface) == ("vcan1", 200.0,
                                                                         ["can.command_timeout_s=0.1"], 2.0, "socketcan")
    assert a.func is cmd_firmware_sim
    with pytest.raises(ConfigError, match="--rate"):
        cmd_firmware_sim(_parse(["firmware-sim", "--rate", "0"]))
    with pytest.raises(ConfigError, match="--duration"):
        cmd_firmware_sim(_parse(["firmware-sim", "--duration", "-1"]))
    with pytest.raises(ConfigError, match="nope"):
        cmd_firmware_sim(_parse(["firmware-sim", "--set", "can.nope=1"]))
    with pytest.raises(InterfaceError, match="ip link add dev vcan-none type vcan"):
        cmd_firmware_sim(_parse(["firmware-sim", "--channel", "vcan-none"]))


def test_run_for_a_duration_on_a_virtual_bus():
    ch = f"fwrun-{time.monotonic_ns()}"
    pc = Pc(ch)
    t0 = time.monotonic()
    assert run_firmware(config(), ch, 200.0, 0.3, "virtual", clock=MonotonicClock(), deadlines_from=Deadlines) == 0
    took = time.monotonic() - t0
    frames = pc.frames()
    n_tlm = sum(f.name == "DRV_Telemetry" for f in frames)
    assert 0.28 < took < 1.0
    assert 45 <= n_tlm <= 62, n_tlm        # 60 periods + the final one, on a loaded machine maybe a few less
    assert sum(f.name == "DRV_Status" for f in frames) >= 25
    pc.bus.shutdown()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_with_output_off_and_exit_0(sig):
    proc = subprocess.Popen([sys.executable, "-m", "ewbd", "firmware-sim", "--interface", "virtual",
                             "--channel", "x", "--rate", "200"], cwd=ROOT, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.monotonic() + 20
    line = proc.stderr.readline()           # the start line: the loop is running
    assert "firmware-sim: x (virtual), 200 Hz" in line, line
    time.sleep(0.2)
    proc.send_signal(sig)
    rc = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    rest = proc.stderr.read()
    assert rc == 0, rest
    assert "stopped (" in rest and "telemetry_sent" in rest


def test_a_self_locked_plant_latches_internal_and_is_stepped_no_more(rig):
    # f_wet from 1 to 1.5 over 50 ms: mu = 0.35 f_wet reaches tan(24.5 deg) = 0.4557 at f_wet 1.302, t = 30.2 ms
    pc, make = rig
    sim = make(1000.0, "plant.wet_table=[[0.0, 1.0], [0.05, 1.5]]")
    clk = Clock(sim)
    for _ in range(29):
        pc.cmd(3.0)
        clk.run()
    assert sim.state is DriverState.ARMED and sim.plant_fault is None and sim.faults == 0
    for _ in range(5):                            # the step at t = 31 ms raises PlantSelfLocked: no crash
        pc.cmd(3.0)
        clk.run()
    assert sim.plant_fault is not None and "reached tan(alpha)" in sim.plant_fault
    assert sim.state is DriverState.FAULT and sim.faults == sim.bit["Internal"]
    assert not sim.output_enabled and sim.applied_v == 0.0
    locked_at, x = sim.plant.steps, list(sim.plant.x)
    assert locked_at == 31                        # steps 0..30 taken, the 32nd refused at t = 31 ms
    clk.run(20)
    assert sim.plant.steps == locked_at and sim.plant.x == x   # not stepped beyond the model
    frames = pc.frames()
    tlm = [f.signals for f in frames if f.name == "DRV_Telemetry"]
    st = [f.signals for f in frames if f.name == "DRV_Status"][-1]
    assert tlm[-1]["Tlm_FaultActive"] == 1 and tlm[-1]["Tlm_OutputEnabled"] == 0
    assert tlm[-1]["Tlm_ClampForce"] == tlm[-20]["Tlm_ClampForce"] > 10   # the locked wedge holds its force
    assert st["Sts_Flt_Internal"] == 1 and st["Sts_FaultActive"] == 1 and st["Sts_DriverState"] == 2
    pc.reset()                                    # the cause is still there: the bit stays
    clk.run()
    assert sim.faults == sim.bit["Internal"] and sim.state is DriverState.FAULT
    assert sim.counters()["plant_self_locked"] == 1
    sim.reset()                                   # power on: a new plant at rest
    assert sim.plant_fault is None and sim.faults == 0 and sim.plant.steps == 0
    assert sim.counters()["plant_self_locked"] == 0
