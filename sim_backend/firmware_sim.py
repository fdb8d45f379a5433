"""A simulated EWB driver firmware on a CAN bus: ``ewbd firmware-sim``.

It behaves as the driver board does, over the same protocol module as the daemon
(``firmware_protocol``, from the DBC): it receives PC_DriverCmd / PC_EStop /
PC_FaultReset, applies the commanded voltage to the ``sim_backend`` plant at its own
fixed rate (plant dt = 1/rate, absolute deadlines on ``time.monotonic``), and sends
DRV_Telemetry every period and DRV_Status at its (absolute, 10 ms) cycle time, each
with its alive counter and E2E CRC.

Driver state machine (``DriverState``)::

    DISARMED --valid enabled command, no fault latched--> ARMED
    ARMED    --valid disabled command--> DISARMED
    any      --fault latched--> FAULT (output off)
    FAULT    --PC_FaultReset (Request=1)--> DISARMED (faults whose cause is gone cleared)

Faults (bits of DRV_Status ``Sts_Flt_*``):

* CmdTimeout: while ARMED, no valid PC_DriverCmd for ``can.command_timeout_s``.
  Supervision runs only while armed (a disarmed output has nothing to protect, and a
  PC that is not running yet or has exited cleanly is not a fault).
* BadCrc / CounterError: a received PC frame with a bad E2E CRC, or a PC_DriverCmd /
  PC_FaultReset whose alive counter repeats (stale or replayed frame) or jumps by more
  than ``max_lost`` + 1. Such a frame is ALWAYS rejected (never applied). By default
  (``latch_bad_frames=True``) it also latches the fault: the DBC says the driver
  "disables its output on command timeout, bad CRC or counter error", and on a CAN
  bus, whose own CRC already catches line errors, an E2E failure means a broken
  sender or gateway. With ``latch_bad_frames=False`` the bit is only reported in the
  next DRV_Status and the rejected frame is otherwise ignored (the command timeout
  then covers a sender that keeps failing).
  The command counter is resynchronised (the next counter is taken as is) after a
  gap longer than the command timeout, so a restarted daemon is no counter error;
  event frames (E-stop, reset) likewise after ``EVENT_RESYNC_S``.
* EStop: PC_EStop with Active=1 (honoured even with a repeated counter: it is the
  safe direction), or the simulated hardware input (``hardware_estop``), which also
  sends DRV_EStop, repeated every GenMsgDelayTime while active.
* Internal: a non-finite telemetry value, or the plant self-locked (``PlantSelfLocked``: its
  friction reached tan(alpha), where the wedge holds its force at 0 V and the linear model ends).
  A self-locked plant is stepped no more (its state, and so the telemetry, stay where it locked),
  and PC_FaultReset does not clear the bit: its cause stays until the power-on ``reset``. The
  daemon sees a driver fault (Sts_FaultActive) and reaches its safe state.

Cmd_Mode COAST and BRAKE are both modelled as 0 V at the motor terminals (the plant
has no open-circuit mode). Voltages are clamped to +-``max_voltage_v`` (12 V, the
driver's accepted range) and the supply.
"""
from __future__ import annotations

import math
from typing import Any

from firmware_protocol import DRIVER_NODE, CrcError, DriverState, LengthError, get_protocol, wrap_counts
from firmware_protocol.bus import FrameSender
from firmware_protocol.codec import FAULT_MARKER
from sim_backend.plant import Plant, PlantSelfLocked
from sim_backend.sensors import Sensors

EVENT_RESYNC_S = 1.0


class FirmwareSim:
    """One simulated driver board on ``bus`` (a python-can bus); ``step(now_s)`` runs one
    firmware period: drain the received frames, supervise, drive the plant, send."""

    def __init__(self, config, bus, rate_hz: float | None = None, *, protocol_version: int | None = None,
                 latch_bad_frames: bool = True, max_lost: int = 1, supply_v: float = 24.0,
                 temperature_c: float = 25.0, max_voltage_v: float = 12.0):
        import can  # the bus is a python-can bus
        self._can = can
        self.config = config
        self.bus = bus
        self.proto = proto = get_protocol()
        self.rate_hz = float(rate_hz or config.loop.rate_hz)
        if not self.rate_hz > 0:
            raise ValueError(f"firmware rate {self.rate_hz!r} Hz: must be > 0")
        self.dt_s = 1.0 / self.rate_hz
        self.plant = Plant(config.plant, self.dt_s, config.rig)
        self.sensors = Sensors(config.sensors)
        self.status_period_s = proto.cycle_time_s("DRV_Status", self.rate_hz)
        self.estop_delay_s = (proto.spec("DRV_EStop").delay_time_ms or 10) / 1000.0
        self.command_timeout_s = config.can.command_timeout_s
        self.protocol_version = proto.version if protocol_version is None else protocol_version
        self.latch_bad_frames = latch_bad_frames
        self.max_lost = max_lost
        self.supply_v = supply_v
        self.temperature_c = temperature_c
        self.max_voltage_v = min(max_voltage_v, supply_v)
        self._fault_names = tuple(proto.fault_signals("DRV_Status"))
        self.bit = {n.split(FAULT_MARKER, 1)[1]: 1 << i for i, n in enumerate(self._fault_names)}
        self._ids = {proto.frame_id(n): n for n in proto.rx_frames(DRIVER_NODE)}
        self.sender = FrameSender(bus, DRIVER_NODE, proto)
        self._i_lim = proto.signal_range("DRV_Telemetry", "Tlm_Current")
        self._f_lim = proto.signal_range("DRV_Telemetry", "Tlm_ClampForce")
        self.reset()

    def reset(self) -> None:
        """Power-on state."""
        self.plant.reset()
        self.sensors.reset()
        self.state = DriverState.DISARMED
        self.faults = 0            # latched fault bits
        self.reported = 0          # non-latched bits for the next status (latch_bad_frames=False)
        self.output_enabled = False
        self.voltage_cmd_v = 0.0
        self.cmd_enable = False
        self.cmd_mode = 0
        self.applied_v = 0.0
        self.last_cmd_s: float | None = None
        self._last_event_s: dict[str, float] = {}
        self._checkers = self.proto.counter_checkers(DRIVER_NODE, self.max_lost)
        self._next_status_s: float | None = None
        self._next_drv_estop_s: float | None = None
        self.hw_estop_active = False
        self.plant_fault: str | None = None  # why the plant self-locked (PlantSelfLocked), None while it holds
        self.now_s = 0.0
        # counters
        self.rx_frames = self.commands = self.crc_errors = self.length_errors = 0
        self.counter_errors = self.unknown_frames = self.error_frames = 0
        self.rx_errors = 0
        self.telemetry_sent = self.status_sent = 0
        self.estops = self.fault_resets = 0

    # ---------------------------------------------------------------- faults
    def latch(self, name: str) -> None:
        self.faults |= self.bit[name]
        self.state = DriverState.FAULT
        self.output_enabled = False

    def _bad_frame(self, name: str) -> None:
        if self.latch_bad_frames:
            self.latch(name)
        else:
            self.reported |= self.bit[name]

    def hardware_estop(self, active: bool = True) -> None:
        """The simulated hardware E-stop input."""
        self.hw_estop_active = active
        if active:
            self.latch("EStop")
            self._next_drv_estop_s = None  # send at the next step

    # --------------------------------------------------------------- receive
    def _handle(self, msg, now_s: float) -> None:
        """One received frame: decoded and checked (``_decode``, ``_counter_ok``), then applied --
        an E-stop whatever its counter (the safe direction), any other frame only with a good one."""
        decoded = self._decode(msg)
        if decoded is None:
            return
        name, frame = decoded
        sig = frame.signals
        counter_ok = self._counter_ok(name, frame.counter, now_s)
        if name == "PC_EStop":
            if not counter_ok:
                self.counter_errors += 1
            if sig["PcEStop_Active"]:  # the safe direction: always honoured
                self.estops += 1
                self.latch("EStop")
            return
        if not counter_ok:
            self.counter_errors += 1
            self._bad_frame("CounterError")
            return
        if name == "PC_DriverCmd":
            self._command(sig, now_s)
        elif name == "PC_FaultReset" and sig["FltRst_Request"]:
            self._fault_reset()

    def _decode(self, msg) -> tuple[str, Any] | None:
        """A frame for this node, decoded with its E2E CRC checked; None (counted) for an error
        frame, a frame not for this node, or one with a bad CRC or length (a bad frame)."""
        if msg.is_error_frame:
            self.error_frames += 1
            return None
        self.rx_frames += 1
        name = None if (msg.is_extended_id or msg.is_remote_frame) else self._ids.get(msg.arbitration_id)
        if name is None:
            self.unknown_frames += 1
            return None
        try:
            return name, self.proto.decode(msg.arbitration_id, msg.data)
        except CrcError:
            self.crc_errors += 1
        except LengthError:
            self.length_errors += 1
        self._bad_frame("BadCrc")
        return None

    def _counter_ok(self, name: str, counter: int, now_s: float) -> bool:
        """The frame's alive counter checked, the checker resynchronised first after a gap (longer
        than the command timeout for PC_DriverCmd, than EVENT_RESYNC_S for the event frames)."""
        checker = self._checkers[name]
        if name == "PC_DriverCmd":
            if self.last_cmd_s is None or now_s - self.last_cmd_s > self.command_timeout_s:
                checker.reset()
        else:
            last = self._last_event_s.get(name)
            if last is None or now_s - last > EVENT_RESYNC_S:
                checker.reset()
            self._last_event_s[name] = now_s
        return checker.tolerated(checker.check(counter))

    def _command(self, sig: dict, now_s: float) -> None:
        """A valid PC_DriverCmd: the command taken, the state it asks for (FAULT while one is latched)."""
        self.commands += 1
        self.last_cmd_s = now_s
        self.voltage_cmd_v = sig["Cmd_Voltage"]
        self.cmd_enable = bool(sig["Cmd_OutputEnable"])
        self.cmd_mode = int(sig["Cmd_Mode"])
        if self.faults:
            self.state = DriverState.FAULT
        elif self.cmd_enable:
            self.state = DriverState.ARMED
        else:
            self.state = DriverState.DISARMED

    def _fault_reset(self) -> None:
        """PC_FaultReset: the faults whose cause is gone cleared (a held hardware E-stop stays)."""
        self.fault_resets += 1
        keep = (self.bit["EStop"] if self.hw_estop_active else 0) | (self.bit["Internal"] if self.plant_fault else 0)
        self.faults &= keep
        self.reported = 0
        self.cmd_enable = False
        self.state = DriverState.FAULT if self.faults else DriverState.DISARMED

    # ------------------------------------------------------------------ send
    def _send(self, name: str, signals: dict) -> None:
        self.sender.send(name, signals)

    def _status_signals(self) -> dict[str, Any]:
        bits = self.faults | self.reported
        s = {n: (bits >> i) & 1 for i, n in enumerate(self._fault_names)}
        s.update(Sts_DriverState=int(self.state), Sts_OutputEnabled=int(self.output_enabled),
                 Sts_FaultActive=1 if bits else 0, Sts_SupplyVoltage=round(self.supply_v, 2),
                 Sts_Temperature=round(self.temperature_c), Sts_ProtocolVersion=self.protocol_version)
        return s

    def send_status(self) -> None:
        self._send("DRV_Status", self._status_signals())
        self.status_sent += 1
        self.reported = 0

    def send_telemetry(self) -> None:
        plant = self.plant
        x = plant.x
        cur, counts, _angle, force = self.sensors.read(x[2] - plant.theta_rest_rad, x[4], plant.force_n)
        lo, hi = self._i_lim
        cur = lo if cur < lo else hi if cur > hi else cur
        lo, hi = self._f_lim
        force = lo if force < lo else hi if force > hi else force
        if not math.isfinite(cur) or not math.isfinite(force):
            self.latch("Internal")
            cur = force = 0.0
        self._send("DRV_Telemetry", {
            "Tlm_DriverState": int(self.state), "Tlm_OutputEnabled": int(self.output_enabled),
            "Tlm_FaultActive": 1 if (self.faults | self.reported) else 0,
            "Tlm_EncoderCounts": wrap_counts(counts), "Tlm_Current": cur, "Tlm_ClampForce": force})
        self.telemetry_sent += 1

    # ------------------------------------------------------------------ step
    def step(self, now_s: float, periods: int = 1) -> None:
        """One firmware period ending at ``now_s`` (``periods`` > 1: the plant catches up
        on periods the process missed; telemetry is still sent once)."""
        self.now_s = now_s
        bus = self.bus
        while True:
            try:
                msg = bus.recv(0.0)
            except (self._can.CanError, OSError):
                # interface down: nothing to receive; the command watchdog below turns the output off
                self.rx_errors += 1
                break
            if msg is None:
                break
            self._handle(msg, now_s)
        if (self.state is DriverState.ARMED and self.last_cmd_s is not None
                and now_s - self.last_cmd_s > self.command_timeout_s + 1e-9):
            self.latch("CmdTimeout")
        self.output_enabled = self.state is DriverState.ARMED and self.cmd_enable and not self.faults
        u = 0.0
        if self.output_enabled and self.cmd_mode == 0:
            lim = self.max_voltage_v
            v = self.voltage_cmd_v
            u = -lim if v < -lim else lim if v > lim else v
        self.applied_v = u
        if self.plant_fault is None:
            self._step_plant(u, periods)
        self.send_telemetry()
        if self._next_status_s is None or now_s >= self._next_status_s - 1e-9:
            self.send_status()
            nxt = (now_s if self._next_status_s is None else self._next_status_s) + self.status_period_s
            self._next_status_s = nxt if nxt > now_s else now_s + self.status_period_s
        if self.hw_estop_active and (self._next_drv_estop_s is None or now_s >= self._next_drv_estop_s):
            self._send("DRV_EStop", {"DrvEStop_Active": 1})
            self._next_drv_estop_s = now_s + self.estop_delay_s

    def _step_plant(self, u: float, periods: int) -> None:
        """The plant over ``periods`` (at least one); a self-locked plant latches Internal and stops
        there (the model no longer holds beyond it)."""
        try:
            for _ in range(max(1, periods)):
                self.plant.step(u)
        except PlantSelfLocked as exc:
            self.plant_fault = str(exc)
            self.latch("Internal")
            self.applied_v = 0.0

    def output_off(self) -> None:
        """Shut down: output off, one last telemetry + status saying so."""
        self.state = DriverState.FAULT if self.faults else DriverState.DISARMED
        self.cmd_enable = False
        self.output_enabled = False
        self.applied_v = 0.0
        self.send_telemetry()
        self.send_status()

    def counters(self) -> dict[str, int]:
        keys = ("rx_frames", "commands", "crc_errors", "length_errors", "counter_errors", "unknown_frames",
                "error_frames", "telemetry_sent", "status_sent", "estops", "fault_resets")
        return {**{k: getattr(self, k) for k in keys}, "tx_frames": self.sender.tx_frames,
                "tx_errors": self.sender.tx_errors, "plant_self_locked": int(self.plant_fault is not None)}
