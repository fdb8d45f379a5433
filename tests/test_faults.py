"""Fault injection, in process: virtual bus, simulated clock, time counted in ticks.

For each fault injected at a known tick: the safe state on the bus (0 V commanded,
output disabled) no later than the detection threshold plus two periods, the event
recorded (level ERROR), the latch (arming refused), and that a reset is needed.
"""
from __future__ import annotations

import copy
import math

import can
import pytest

from ewbd.loop.runner import NullSink
from ewbd.safety import LoopState
from tests.faultrig import PROTO, FaultRig

K_INJ = 300          # inject at tick 300 (0.3 s into a 2 kN step at 1 kHz)
N_TICKS = 600
DT = 1e-3
TLM_ID = PROTO.frame_id("DRV_Telemetry")
STS_ID = PROTO.frame_id("DRV_Status")


def _from(k, fn):
    def hook(rig, tick):
        if tick == k:
            fn(rig)
    return hook


def _tap_from(k, fn):
    """From tick k on, every frame the firmware sends goes through fn(msg) -> [frames]."""
    def hook(rig, tick):
        if tick == k:
            rig.fw_bus.hook = fn
    return hook


def _corrupt_crc(msg):
    m = copy.deepcopy(msg)
    m.data = bytearray(m.data)
    m.data[0] ^= 0x5A  # the CRC byte
    return [m]


class _Replay:
    """Send the first frame seen again and again instead of the fresh ones (stale counter)."""

    def __init__(self):
        self.frames = {}

    def __call__(self, msg):
        old = self.frames.setdefault(msg.arbitration_id, copy.deepcopy(msg))
        return [old]


def _stuck_encoder(msg):
    if msg.arbitration_id != TLM_ID:
        return [msg]
    m = copy.deepcopy(msg)
    frame = PROTO.decode(m.arbitration_id, m.data)
    sig = {k: v for k, v in frame.signals.items() if k not in ("Tlm_CRC", "Tlm_Counter")}
    sig["Tlm_EncoderCounts"] = _stuck_encoder.counts.setdefault("c", sig["Tlm_EncoderCounts"])
    _, data = PROTO.encode("DRV_Telemetry", sig, frame.counter)
    m.data = bytearray(data)
    return [m]


_stuck_encoder.counts = {}


def _kill(rig):
    rig.firmware_alive = False


def _no_status(msg):
    return [] if msg.arbitration_id == STS_ID else [msg]


def _nan_force(rig):
    real = rig.driver.read

    def read(now_s):
        s = real(now_s)
        if s is not None:
            s.force_n = math.nan
        return s
    rig.driver.read = read


def _bus_down(rig):
    def down(*a, **k):
        raise can.CanOperationError("Network is down", error_code=100)  # ENETDOWN
    rig.driver.bus.send = down
    rig.driver.bus.recv = down


def _estop_hw(rig):
    rig.firmware.hardware_estop(True)


def _overload_force(rig):
    real = rig.driver.read

    def read(now_s):
        s = real(now_s)
        if s is not None:
            s.force_n = 16000.0
        return s
    rig.driver.read = read


# name, hook, threshold_s (detection threshold measured from the injection), fault kind
FAULTS = [
    ("firmware killed", _from(K_INJ, _kill), 0.005, "telemetry_stale"),
    ("bad CRC frames", _tap_from(K_INJ, _corrupt_crc), 0.003, "e2e_errors"),
    ("replayed frames (stale counter)", _tap_from(K_INJ, _Replay()), 0.003, "e2e_errors"),
    ("heartbeat lost", _tap_from(K_INJ, _no_status), 0.110, "heartbeat_stale"),
    ("NaN force", _from(K_INJ, _nan_force), 0.0, "non_finite"),
    ("force beyond limit", _from(K_INJ, _overload_force), 0.0, "limit"),
    ("driver fault bits (hardware E-stop)", _from(K_INJ, _estop_hw), 0.002, "driver_fault"),
    ("CAN interface down", _from(K_INJ, _bus_down), 0.0, "backend"),
]


@pytest.mark.parametrize("name, hook, threshold_s, kind", FAULTS, ids=[f[0] for f in FAULTS])
def test_fault_reaches_safe_state_latches_and_needs_reset(name, hook, threshold_s, kind):
    rig = FaultRig()
    rig.on_tick_hooks.append(hook)
    rep = rig.run(N_TICKS)
    try:
        assert rep.final_state == "fault", (name, rep.fault_cause)
        assert rig.runner.safety.fault_kind == kind, rep.fault_cause
        events = rig.fault_events()
        assert len(events) == 1 and events[0][3].startswith(kind)
        t_fault = events[0][0]
        k_fault = round(t_fault / DT)
        assert K_INJ <= k_fault <= K_INJ + math.ceil(threshold_s / DT) + 2, (k_fault, threshold_s)
        if kind != "backend":  # with the interface down nothing reaches the bus: the firmware's timeout acts
            k_safe = rig.safe_state_tick(K_INJ)
            assert k_safe is not None and k_safe <= K_INJ + math.ceil(threshold_s / DT) + 2, k_safe
            # and it stays there: every later command is 0 V, disabled
            assert all(f.signals["Cmd_OutputEnable"] == 0 and f.signals["Cmd_Voltage"] == 0
                       for f in rig.commands_after(k_safe))
        # latched: arming is refused until a reset
        assert rig.runner.arm(rig.clock.now()) is not None
        assert rig.runner.safety.state is LoopState.FAULT
        assert rig.runner.reset_fault(rig.clock.now())
        assert rig.runner.safety.state is LoopState.DISARMED
        assert rep.fault_counts == {kind: 1}
    finally:
        rig.close()


def _reading_offset(field, offset):
    """From the injection on, the driver's reading of ``field`` is off by ``offset``."""
    def inject(rig):
        real = rig.driver.read

        def read(now_s):
            s = real(now_s)
            if s is not None:
                setattr(s, field, getattr(s, field) + offset)
            return s
        rig.driver.read = read
    return inject


# an open-loop experiment off its plan: the pad on the disc (the load cell reads 400 N), the wedge
# beyond its predicted travel (the encoder 25 rad further); the cause names the experiment and the value
EXPERIMENT_FAULTS = [("force beyond the planned 0 N + margin", _reading_offset("force_n", 400.0), "force 400 N beyond"),
                     ("angle beyond the planned travel + margin", _reading_offset("encoder_angle_rad", 25.0),
                      "rad from its start, outside its planned")]


@pytest.mark.parametrize("name, inject, says", EXPERIMENT_FAULTS, ids=[f[0] for f in EXPERIMENT_FAULTS])
def test_experiment_off_its_plan_reaches_safe_state_latches_and_needs_reset(name, inject, says):
    from tests.test_experiment_guard import experiment_rig
    rig, exp = experiment_rig("ident-prbs")
    rig.on_tick_hooks.append(_from(K_INJ, inject))
    rep = rig.run(N_TICKS)
    try:
        assert rig.runner.safety.fault_kind == "experiment" and rep.fault_counts == {"experiment": 1}, rep.fault_cause
        assert rep.fault_cause.startswith(f"experiment {exp.name}: ") and says in rep.fault_cause, rep.fault_cause
        events = rig.fault_events()
        assert len(events) == 1 and events[0][3] == f"experiment: {rep.fault_cause}"
        k_fault = round(events[0][0] / DT)
        assert K_INJ <= k_fault <= K_INJ + 2, k_fault  # at once: the reading of the injection's tick
        k_safe = rig.safe_state_tick(K_INJ)
        assert k_safe is not None and k_safe <= K_INJ + 2, k_safe
        assert all(f.signals["Cmd_OutputEnable"] == 0 and f.signals["Cmd_Voltage"] == 0
                   for f in rig.commands_after(k_safe))
        assert rig.runner.arm(rig.clock.now()) is not None and rig.runner.safety.state is LoopState.FAULT
        assert rig.runner.reset_fault(rig.clock.now()) and rig.runner.safety.state is LoopState.DISARMED
    finally:
        rig.close()


def test_stuck_encoder_is_caught_by_plausibility():
    _stuck_encoder.counts.clear()
    rig = FaultRig()
    rig.on_tick_hooks.append(_tap_from(50, _stuck_encoder))  # early in the 2 kN step: force still rising
    rep = rig.run(N_TICKS)
    try:
        assert rig.runner.safety.fault_kind == "plausibility", rep.fault_cause
        p = rig.config.safety
        # the residual leaves the band once force exceeds band/(1 - fraction) above the stuck value;
        # detection follows plausibility_time_s later: bound it by the time the force took to get there
        k_fault = round(rig.fault_events()[0][0] / DT)
        assert k_fault <= 50 + 200 + math.ceil(p.plausibility_time_s / DT) + 2
        assert rig.safe_state_tick(50) <= k_fault + 1
    finally:
        rig.close()


def test_flood_of_unknown_ids_is_counted_and_control_continues():
    # a 1 Mbit/s bus carries ~7,400 frames/s: 7-8 unknown frames per 1 ms tick
    def flood(rig, tick):
        for i in range(7 + (tick % 5 < 2)):
            rig.fw_bus.bus.send(can.Message(arbitration_id=0x7A0 + (i % 8), is_extended_id=False,
                                            data=bytes(8)))
    rig = FaultRig(profile=None)
    rig.on_tick_hooks.append(flood)
    rep = rig.run(N_TICKS)
    try:
        assert rep.final_state == "armed" and rep.fault_counts == {}
        assert rig.driver.link.unknown_frames >= 7 * (N_TICKS - 1)
        force = rig.driver._sample.force_n
        assert abs(force - 2000.0) < 0.1 * 2000.0
    finally:
        rig.close()


def test_consecutive_overruns_fault():
    rig = FaultRig(overrides=["safety.max_consecutive_overruns=3"])
    real = rig.driver.read

    def slow(now_s):
        if rig.tick >= K_INJ:
            rig.clock.advance(1.5 * DT)  # each tick now takes 1.5 periods
        return real(now_s)
    rig.driver.read = slow
    rep = rig.run(N_TICKS)
    try:
        assert rig.runner.safety.fault_kind == "overruns", rep.fault_cause
        assert rig.safe_state_tick(K_INJ) is not None
    finally:
        rig.close()


def test_log_writer_failure_ends_the_run_in_the_safe_state():
    class FailingSink(NullSink):
        def __init__(self):
            self.n = 0

        def log_tick(self, values):
            self.n += 1

        def log_event(self, *a):
            pass

        @property
        def writer_error(self):
            return "No space left on device" if self.n > K_INJ else None

    rig = FaultRig(sink=FailingSink())
    rep = rig.run(N_TICKS)
    try:
        assert rig.runner.safety.fault_kind == "log_writer" and "No space" in rep.fault_cause
        assert rep.ticks <= K_INJ + 3  # the run ended right away, in the safe state
        assert rig.safe_state_tick(K_INJ) is not None
    finally:
        rig.close()


def test_no_fault_without_injection():
    rig = FaultRig()
    rep = rig.run(1500)
    try:
        assert rep.final_state == "armed" and rep.fault_counts == {}
        assert rig.driver.e2e_errors == 0
        assert abs(rig.driver._sample.force_n - 2000.0) < 0.02 * 2000.0
    finally:
        rig.close()


def test_hardware_estop_released_then_reset_rearms():
    rig = FaultRig()
    rig.on_tick_hooks.append(_from(K_INJ, _estop_hw))
    rep = rig.run(400)
    try:
        assert rig.runner.safety.fault_kind == "driver_fault"
        rig.firmware.hardware_estop(False)           # the operator releases the E-stop
        assert rig.runner.reset_fault(rig.clock.now())
        rig.driver.reset_faults()                    # PC_FaultReset: the board's latch
        rig.on_tick_hooks.clear()
        rep = rig.run(800)                           # auto-arm once the driver is healthy again
        assert rep.final_state == "armed", rep.fault_cause
        assert rig.driver._sample.fault_bits == 0
    finally:
        rig.close()
