"""The CAN backend (ewbd.drivers.socketcan) on python-can's in-process ``virtual`` bus.

A "fake firmware" bus crafts frames with the protocol codec (or breaks them on
purpose); FirmwareSim is the whole simulated board. Each test uses its own channel
name. Kernel receive filters cannot be exercised here (the virtual interface has no
kernel): the backend does not install them on ``virtual``, so frames the PC does not
receive reach it and are counted in ``unknown_frames``; the e2e test on a real vcan
covers the socketcan path.
"""
from __future__ import annotations

import itertools
import math
import threading
import time

import can
import pytest

from ewbd.config import load_config
from ewbd.controller import PID
from ewbd.drivers.base import BACKENDS, DriverState
from ewbd.drivers.socketcan import (BUS_ERROR_ACTIVE, BUS_ERROR_PASSIVE, BUS_ERROR_WARNING, BUS_OFF,
                                    FAULT_PENDING, NoHeartbeatError, ProtocolVersionError, SocketCanDriver,
                                    VcanDriver, check_interface)
from ewbd.errors import InterfaceError
from sim_backend.firmware_sim import FirmwareSim
from ewbd.loop.cycle import ControlCycle
from ewbd.profiles import step
from firmware_protocol import get_protocol

P = get_protocol()
_n = itertools.count()


@pytest.fixture
def chan():
    return f"ewbtest-{time.monotonic_ns()}-{next(_n)}"


def config(*sets):
    return load_config(None, ["can.heartbeat_wait_s=1.0", *sets])[0]


class FakeFirmware:
    """Frames from the driver side, built with the codec; a counter per frame."""

    def __init__(self, channel, **kw):
        self.bus = can.Bus(interface="virtual", channel=channel, **kw)
        self.counters = {n: 0 for n in P.tx_frames("EWB_DRIVER")}

    def frame(self, name, signals, counter=None):
        c = self.counters[name] if counter is None else counter
        if counter is None:
            self.counters[name] = (c + 1) % 16
        fid, data = P.encode(name, signals, c)
        return can.Message(arbitration_id=fid, data=data, is_extended_id=False)

    def send(self, name, signals, counter=None, corrupt=False, timestamp=None):
        msg = self.frame(name, signals, counter)
        if corrupt:
            msg.data[-1] ^= 0x01
        if timestamp is not None:
            msg.timestamp = timestamp
        self.bus.send(msg)
        return msg

    def status(self, version=None, state=0, **faults):
        sig = {n: 0 for n in P.fault_signals()}
        sig.update({f"Sts_Flt_{k}": v for k, v in faults.items()})
        sig.update(Sts_DriverState=state, Sts_OutputEnabled=0, Sts_FaultActive=1 if any(faults.values()) else 0,
                   Sts_SupplyVoltage=24.0, Sts_Temperature=25, Sts_ProtocolVersion=P.version if version is None else version)
        return self.send("DRV_Status", sig)

    def telemetry(self, counts=0, current=0.0, force=0.0, state=0, enabled=0, fault=0, **kw):
        return self.send("DRV_Telemetry", {"Tlm_DriverState": state, "Tlm_OutputEnabled": enabled,
                                           "Tlm_FaultActive": fault, "Tlm_EncoderCounts": counts,
                                           "Tlm_Current": current, "Tlm_ClampForce": force}, **kw)

    def recv_all(self):
        out = []
        while (m := self.bus.recv(0)) is not None:
            out.append(P.decode(m.arbitration_id, m.data))
        return out

    def close(self):
        self.bus.shutdown()


def heartbeat_in_background(fake_or_sim, period_s=0.005):
    """Keep a heartbeat going while driver.open() waits (the only place a thread is used)."""
    stop = threading.Event()

    def pump():
        t = 0.0
        while not stop.is_set():
            if isinstance(fake_or_sim, FirmwareSim):
                fake_or_sim.step(t)
                t += fake_or_sim.dt_s
            else:
                fake_or_sim.status()
            time.sleep(period_s)

    th = threading.Thread(target=pump, daemon=True)
    th.start()

    def done():
        stop.set()
        th.join()
    return done


@pytest.fixture
def link(chan):
    """(fake firmware, opened driver) on a fresh virtual channel."""
    fake = FakeFirmware(chan)
    drv = SocketCanDriver(config(), channel=chan, interface="virtual")
    done = heartbeat_in_background(fake)
    try:
        drv.open()
    finally:
        done()
    fake.recv_all()
    drv.read(time.monotonic())
    yield fake, drv
    drv.close()
    fake.close()


# ------------------------------------------------------------------ registry / open
def test_registered_by_name_with_default_channels():
    assert BACKENDS["socketcan"] is SocketCanDriver and BACKENDS["vcan"] is VcanDriver
    assert SocketCanDriver(config()).channel == "can0"
    assert VcanDriver(config()).channel == "vcan0"
    assert VcanDriver(config("can.channel=vcan3")).channel == "vcan3"
    assert VcanDriver(config("can.channel=vcan3"), channel="vcan9").channel == "vcan9"
    assert SocketCanDriver.supports_fast is False


def test_missing_interface_names_the_commands(tmp_path):
    with pytest.raises(InterfaceError) as e:
        VcanDriver(config(), channel="vcan-nope").open()
    msg = str(e.value)
    assert "\n" not in msg and "vcan-nope" in msg
    assert "ip link add dev vcan-nope type vcan && ip link set up vcan-nope" in msg
    assert e.value.exit_code == 2
    with pytest.raises(InterfaceError, match=r"ip link set can7 up type can bitrate 500000$"):
        SocketCanDriver(config("can.bitrate=500000"), channel="can7").open()


def test_down_interface_names_the_command(tmp_path):
    (tmp_path / "can0").mkdir()
    (tmp_path / "can0" / "flags").write_text("0x80\n")  # not IFF_UP
    with pytest.raises(InterfaceError, match=r"can0 is down; bring it up with: ip link set can0 up type can "
                                             r"bitrate 1000000$"):
        check_interface("can0", 1_000_000, sys_class_net=str(tmp_path))
    (tmp_path / "vcan1").mkdir()
    (tmp_path / "vcan1" / "flags").write_text("0x0\n")
    with pytest.raises(InterfaceError, match=r"ip link add dev vcan1 type vcan && ip link set up vcan1$"):
        check_interface("vcan1", 1_000_000, sys_class_net=str(tmp_path))
    (tmp_path / "vcan1" / "flags").write_text("0xc1\n")
    check_interface("vcan1", 1_000_000, sys_class_net=str(tmp_path))  # up: fine


def test_open_waits_for_the_heartbeat(chan):
    fake = FakeFirmware(chan)
    drv = SocketCanDriver(config(), channel=chan, interface="virtual")

    sent = []

    def later():
        time.sleep(0.15)
        sent.append(time.monotonic())
        fake.status()
    th = threading.Thread(target=later)
    t0 = time.monotonic()
    th.start()
    drv.open()
    took = time.monotonic() - t0
    th.join()
    # it waited for the heartbeat and returned once it came (judged from when it was sent: a loaded
    # host may start the sender late)
    assert 0.1 < took and took - (sent[0] - t0) < 0.75, (took, sent[0] - t0)
    assert drv.firmware_version == P.version and drv.link.status_frames == 1
    assert drv.heartbeat_age_s(time.monotonic()) < 0.5
    drv.close()
    fake.close()


def test_open_without_heartbeat_fails_and_releases_the_bus(chan):
    fake = FakeFirmware(chan)
    fake.telemetry()  # telemetry is not a heartbeat -- and it is sent before the driver listens anyway
    drv = SocketCanDriver(config("can.heartbeat_wait_s=0.2"), channel=chan, interface="virtual")
    t0 = time.monotonic()
    with pytest.raises(NoHeartbeatError, match=rf"no heartbeat \(DRV_Status\) from the driver on {chan} within 0.2 s"):
        drv.open()
    assert 0.19 < time.monotonic() - t0 < 1.0
    assert NoHeartbeatError.exit_code == 3
    assert drv.bus is None
    drv.close()  # idempotent after a failed open
    fake.close()


def test_protocol_version_mismatch_is_refused(chan):
    bus = can.Bus(interface="virtual", channel=chan)
    sim = FirmwareSim(config(), bus, 1000, protocol_version=P.version + 1)
    drv = SocketCanDriver(config(), channel=chan, interface="virtual")
    done = heartbeat_in_background(sim, 0.001)
    try:
        with pytest.raises(ProtocolVersionError, match=rf"version {P.version + 1}, the DBC is version {P.version}"):
            drv.open()
    finally:
        done()
    assert drv.bus is None
    bus.shutdown()


# ------------------------------------------------------------------------ commands
def test_commands_carry_enable_counter_and_crc(link):
    fake, drv = link
    drv.command_voltage(3.21)          # not enabled: 0 V, enable bit clear
    drv.enable()
    for k in range(20):
        drv.command_voltage(3.21 + k * 0.1)
    frames = fake.recv_all()
    assert [f.name for f in frames] == ["PC_DriverCmd"] * 21
    assert frames[0].signals["Cmd_OutputEnable"] == 0 and frames[0].signals["Cmd_Voltage"] == 0
    assert [f.counter for f in frames] == [k % 16 for k in range(21)]  # decode() checked each CRC
    for k, f in enumerate(frames[1:]):
        assert f.signals["Cmd_OutputEnable"] == 1 and f.signals["Cmd_Mode"] == 0
        assert f.signals["Cmd_Voltage"] == pytest.approx(3.21 + k * 0.1, abs=0.00025)
    drv.command_voltage(float("nan"))
    drv.command_voltage(99.0)
    drv.command_voltage(-99.0)
    nan_f, hi_f, lo_f = fake.recv_all()
    assert nan_f.signals["Cmd_Voltage"] == 0 and drv.link.invalid_commands == 1
    assert (lo_f.signals["Cmd_Voltage"], hi_f.signals["Cmd_Voltage"]) == P.signal_range("PC_DriverCmd", "Cmd_Voltage")
    drv.disable()                      # sends a disabled 0 V command at once
    (f,) = fake.recv_all()
    assert f.signals["Cmd_OutputEnable"] == 0 and f.signals["Cmd_Voltage"] == 0
    drv.command_voltage(5.0)
    (f,) = fake.recv_all()
    assert f.signals["Cmd_OutputEnable"] == 0 and f.signals["Cmd_Voltage"] == 0
    assert drv.sender.tx_errors == 0


def test_estop_reset_and_close(link):
    fake, drv = link
    drv.enable()
    drv.estop()
    drv.command_voltage(2.0)
    drv.reset_faults()
    drv.estop()
    frames = fake.recv_all()
    assert [f.name for f in frames] == ["PC_EStop", "PC_DriverCmd", "PC_FaultReset", "PC_EStop"]
    assert frames[0].signals["PcEStop_Active"] == 1 and frames[2].signals["FltRst_Request"] == 1
    assert frames[1].signals["Cmd_OutputEnable"] == 0  # E-stop disables subsequent commands
    assert [f.counter for f in frames] == [0, 0, 0, 1]   # one alive counter per frame
    drv.enable()
    drv.close()
    (f,) = fake.recv_all()
    assert f.name == "PC_DriverCmd" and f.signals["Cmd_OutputEnable"] == 0 and f.signals["Cmd_Voltage"] == 0
    drv.close()
    drv.command_voltage(1.0)  # after close: nothing sent, nothing raised
    assert fake.recv_all() == []


# ----------------------------------------------------------------------- telemetry
def test_telemetry_decode_and_encoder_unwrap(link):
    fake, drv = link
    assert drv.read(time.monotonic()) is None and drv.sample_age_s(time.monotonic()) == math.inf
    raw = [65530, 65535, 4, 10, 65000, 100]   # forward over the wrap, then back over it
    # the first sample is signed (6 counts below rest); 4 is +5 past 65535; 10 -> 65000 is
    # -546 counts; 65000 -> 100 is +636
    expect = [-6, -1, 4, 10, -536, 100]
    cpr = drv.config.sensors.encoder_counts_per_rev
    for r, e in zip(raw, expect):
        fake.telemetry(counts=r, current=-1.2345, force=1234.5, state=1, enabled=1)
        s = drv.read(time.monotonic())
        assert s.encoder_counts == e
        assert s.encoder_angle_rad == pytest.approx(e * 2 * math.pi / cpr)
    assert s.current_a == pytest.approx(-1.2350, abs=0.00125) and s.force_n == 1234.5
    assert s.driver_state is DriverState.ARMED and s.output_enabled is True and s.fault_bits == 0


def test_read_drains_everything_and_keeps_the_newest(link):
    fake, drv = link
    for k in range(50):
        fake.telemetry(force=float(k))
    s = drv.read(time.monotonic())
    assert drv.link.telemetry_frames == 50 and s.force_n == 49.0
    assert drv.read(time.monotonic()) is s  # nothing new: the same (ageing) sample


def test_kernel_timestamp_moves_onto_the_loop_clock(chan):
    fake = FakeFirmware(chan, preserve_timestamps=True)
    drv = SocketCanDriver(config(), channel=chan, interface="virtual")
    done = heartbeat_in_background(fake)
    try:
        drv.open()
    finally:
        done()
    drv.read(time.monotonic())
    # a frame "received" 1.5 s ago (wall clock): its sample is 1.5 s old on the monotonic clock
    now, wall = time.monotonic(), time.time()  # together: nothing between them a loaded host could stretch
    fake.telemetry(force=10.0, timestamp=wall - 1.5)
    s = drv.read(now)
    assert s.time_s == pytest.approx(now - 1.5, abs=0.005)
    assert drv.sample_age_s(now) == pytest.approx(1.5, abs=0.005)
    assert drv.sample_age_s(now + 1.0) == pytest.approx(2.5, abs=0.005)
    # a frame waiting in the queue keeps its arrival time, not the read time
    t_sent, wall = time.monotonic(), time.time()
    fake.telemetry(force=11.0, timestamp=wall)
    time.sleep(0.05)
    now = time.monotonic()
    s = drv.read(now)
    assert s.time_s == pytest.approx(t_sent, abs=0.005) and drv.sample_age_s(now) >= 0.045
    drv.close()
    fake.close()


def test_bad_crc_and_length_rejected(link):
    fake, drv = link
    fake.telemetry(force=100.0)
    fake.telemetry(force=200.0, corrupt=True)
    fake.bus.send(can.Message(arbitration_id=P.frame_id("DRV_Telemetry"), data=b"\x00" * 7, is_extended_id=False))
    s = drv.read(time.monotonic())
    assert drv.link.crc_errors == 1 and drv.link.length_errors == 1 and s.force_n == 100.0
    fake.status(CmdTimeout=1)
    fake.send("DRV_Status", {**{n: 0 for n in P.fault_signals()}, "Sts_DriverState": 0, "Sts_OutputEnabled": 0,
                             "Sts_FaultActive": 0, "Sts_SupplyVoltage": 24.0, "Sts_Temperature": 25,
                             "Sts_ProtocolVersion": P.version}, corrupt=True)
    drv.read(time.monotonic())
    assert drv.link.crc_errors == 2 and drv.active_faults() == ["CmdTimeout"]


def test_repeated_counter_rejected_jump_counted(link):
    fake, drv = link
    fake.telemetry(force=1.0, counter=5)
    fake.telemetry(force=2.0, counter=5)   # replayed / stale: rejected
    s = drv.read(time.monotonic())
    assert s.force_n == 1.0 and drv.link.counter_repeats == 1
    fake.telemetry(force=3.0, counter=7)   # one frame lost: tolerated (max_lost 1), accepted, counted
    s = drv.read(time.monotonic())
    assert s.force_n == 3.0 and drv.link.counter_jumps == 1 and drv.link.lost_frames == 1
    fake.telemetry(force=4.0, counter=10)  # two lost: more than tolerated, rejected (counted), resync
    s = drv.read(time.monotonic())
    assert s.force_n == 3.0 and drv.link.counter_jumps == 2 and drv.link.lost_frames == 3
    fake.telemetry(force=5.0, counter=11)
    assert drv.read(time.monotonic()).force_n == 5.0
    fake.telemetry(force=1.0, counter=9)   # an old frame replayed out of order: never fresh data
    fake.telemetry(force=6.0, counter=12)  # the next real one jumps from the replay's counter: also rejected
    fake.telemetry(force=7.0, counter=13)
    s = drv.read(time.monotonic())
    assert s.force_n == 7.0 and drv.link.counter_repeats == 1 and drv.link.counter_jumps == 4


def test_unknown_ids_counted(link):
    fake, drv = link
    fake.bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
    fake.bus.send(can.Message(arbitration_id=P.frame_id("PC_DriverCmd"), data=bytes(4), is_extended_id=False))
    fake.bus.send(can.Message(arbitration_id=0x180, data=bytes(8), is_extended_id=True))
    fake.telemetry(force=7.0)
    s = drv.read(time.monotonic())
    assert drv.link.unknown_frames == 3 and s.force_n == 7.0 and drv.link.crc_errors == 0


def test_error_frames_decoded(link):
    fake, drv = link

    def err(cls, data=bytes(8)):
        fake.bus.send(can.Message(arbitration_id=cls, data=data, is_error_frame=True, is_extended_id=False))
        drv.read(time.monotonic())
    err(0x004, bytes([0, 0x08, 0, 0, 0, 0, 0, 0]))
    assert drv.errors.bus_state == BUS_ERROR_WARNING
    err(0x004 | 0x200, bytes([0, 0x20, 0, 0, 0, 0, 130, 7]))
    assert drv.errors.bus_state == BUS_ERROR_PASSIVE and (drv.errors.tx_error_counter, drv.errors.rx_error_counter) == (130, 7)
    err(0x040)
    assert drv.errors.bus_off and drv.errors.bus_state == BUS_OFF and drv.errors.bus_off_events == 1
    err(0x040)
    assert drv.errors.bus_off_events == 1
    err(0x100)
    assert not drv.errors.bus_off and drv.errors.bus_state == BUS_ERROR_ACTIVE and drv.errors.restarts == 1
    err(0x004, bytes([0, 0x01, 0, 0, 0, 0, 0, 0]))
    err(0x001 | 0x002 | 0x008 | 0x010 | 0x020 | 0x080)
    c = drv.counters()
    assert c["error_frames"] == 7 and c["rx_overflows"] == 1 and c["controller_errors"] == 3
    assert all(c[k] == 1 for k in ("tx_timeouts", "lost_arbitration", "protocol_violations",
                                   "transceiver_errors", "ack_errors", "bus_errors"))
    assert c["rx_frames"] == 0 or c["unknown_frames"] == 0  # error frames are not data frames
    assert drv.health(time.monotonic()).bus_state == "ok"
    err(0x040)
    assert drv.health(time.monotonic()).bus_state == "bus-off"


def test_health_for_the_safety_layer(link):
    fake, drv = link
    now = time.monotonic()
    h = drv.health(now)
    assert h.sample_age_s == math.inf and h.heartbeat_age_s < 1.0 and h.e2e_errors == 0 and h.bus_state == "ok"
    fake.telemetry(counter=3)
    fake.telemetry(counter=3)               # repeated
    fake.telemetry(counter=6)               # jump
    fake.telemetry(corrupt=True)            # CRC
    drv.read(time.monotonic())
    h = drv.health(time.monotonic())
    assert h.e2e_errors == 3 and h.sample_age_s < 0.5
    drv.close()
    assert drv.health(time.monotonic()).bus_state == "down"


def test_fault_bits_from_status_and_telemetry(link):
    fake, drv = link
    fake.telemetry(fault=1, state=2)
    s = drv.read(time.monotonic())
    assert s.fault_bits == FAULT_PENDING and s.driver_state is DriverState.FAULT
    fake.status(state=2, CmdTimeout=1, EStop=1)
    fake.telemetry(fault=1, state=2)
    s = drv.read(time.monotonic())
    assert s.fault_bits == (1 << 0) | (1 << 7) and drv.active_faults() == ["CmdTimeout", "EStop"]
    fake.telemetry(fault=0, state=0)   # newer telemetry: fault gone (before the next status)
    assert drv.read(time.monotonic()).fault_bits == 0
    fake.send("DRV_EStop", {"DrvEStop_Active": 1})
    fake.telemetry(fault=0)
    assert drv.read(time.monotonic()).fault_bits == 1 << 7 and drv.driver_estop


# ---------------------------------------------------------------------- closed loop
def test_closed_loop_reaches_a_1000_n_step_within_2_percent(chan):
    cfg = config()
    fwbus = can.Bus(interface="virtual", channel=chan)
    sim = FirmwareSim(cfg, fwbus, cfg.loop.rate_hz)
    drv = SocketCanDriver(cfg, channel=chan, interface="virtual")
    done = heartbeat_in_background(sim, 0.001)
    try:
        drv.open()
    finally:
        done()
    sim.reset()                        # the plant from rest, simulated time from 0
    drv.read(time.monotonic())
    profile = step(1000.0, 0.1)
    pid = PID(cfg.controller, cfg.dt_s)
    cycle = ControlCycle(drv, pid, profile.value)
    drv.enable()
    dt = cfg.dt_s
    n = int(round(1.2 / dt))
    forces = []
    for k in range(n):
        t = k * dt
        sim.step(t)                    # the firmware: last command applied, telemetry out
        s = cycle.tick(time.monotonic(), t)  # the PC: read -> PID -> command out
        forces.append(s.force_n)
    assert sim.faults == 0 and sim.state is DriverState.ARMED
    assert drv.link.crc_errors == drv.link.counter_repeats == drv.link.counter_jumps == drv.link.unknown_frames == 0
    assert sim.counter_errors == sim.crc_errors == 0 and sim.commands == n - 1  # the last one is still in flight
    tail = forces[-int(0.3 / dt):]
    assert max(abs(f - 1000.0) for f in tail) <= 20.0, (min(tail), max(tail))
    # settles within 2 % well before the end
    k_step = int(0.1 / dt)
    inside = [abs(f - 1000.0) <= 20.0 for f in forces]
    last_out = max(i for i, ok in enumerate(inside) if not ok)
    assert (last_out - k_step) * dt < 0.8
    drv.close()
    fwbus.shutdown()
