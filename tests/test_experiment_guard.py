"""Open-loop experiments held to their plan (issue 19, item 5): the safety layer's ``experiment``
detection.

An ``ident-*`` experiment drives the motor on voltage, the force controller bypassed; off the
disc it plans 0 N and the motor angle the configured model predicts. In a slow guest a
firmware-sim that took its steps late held levels for longer than planned and the programme
drove the pad onto the disc (5,223 N): nothing in the loop stopped it. Here the same failure
is made on purpose (``tests/late_firmware.py``: the board, from its first armed step, not
scheduled for 0.11 s once every 0.4 s, then caught up on the missed periods), on the
in-process rig (virtual bus, simulated clock: deterministic) and over vcan with the real
firmware-sim process; and a rig whose air gap is narrower than its model (the pad touches
inside the predicted travel) runs through `ewbd run` itself. Each must end in the safe state,
a latched ``experiment`` fault naming the experiment and the value, the force below the limit.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import shlex
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from ewbd.cli import main
from ewbd.config import load_config
from ewbd.drivers.base import BACKENDS
from ewbd.drivers.model import ModelDriver
from ewbd.errors import ConfigError, ProfileError
from ewbd.experiments import CONTACT_MARGIN_RAD, Experiment, predicted_angle_range_rad
from ewbd.loop.cycle import ControlCycle
from ewbd.loop.runner import LoopRunner, NullSink
from ewbd.programmes import parse_programme, planned_envelope
from ewbd.safety import LoopState, Safety
from firmware_protocol import DriverState
from sim_backend.model import contact_motor_angle_rad
from sim_backend.plant import Plant
from tests.faultrig import FaultRig
from tests.harness.fixtures import vcan_env  # noqa: F401  (fixture)
from tests.late_firmware import STALL_S, StallSchedule

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
GAP = ["plant.air_gap_enabled=true"]  # a motor experiment needs the gap: the pad off the disc at rest
#: what a guest's (and the late board's) timing needs of the PC side, as tests/test_identify_vcan.py
#: sets it: timeouts above the board's 0.11 s stalls, the travel away from the disc widened (a drift
#: that backs the wedge off must not end the run before one that drives it on), and the speed check
#: widened (a catch-up step moves the encoder by the whole stall's travel between two frames)
LATE_BOARD = ["can.telemetry_timeout_s=0.4", "can.heartbeat_timeout_s=0.8", "can.command_timeout_s=0.5",
              "safety.min_travel_rad=-80", "safety.max_motor_speed_radps=1e4"]
PROFILE = "ident-steps"


def _zero(_t_s: float) -> float:
    return 0.0


def experiment_rig(spec: str, overrides=(), *, guarded: bool = True) -> tuple[FaultRig, Experiment]:
    """The fault rig (tests/faultrig.py) running experiment ``spec`` as `ewbd run` does: its own
    controller, started when auto-arm arms; ``guarded=False`` is the loop as it was before the guard
    (no envelope handed to the safety layer)."""
    rig = FaultRig(overrides=[*GAP, *overrides])
    c = rig.config
    exp = parse_programme(spec)
    rig.runner = LoopRunner(cycle=ControlCycle(rig.driver, exp.make_controller(c), _zero),
                            safety=Safety(c, on_bus=True, experiment=planned_envelope(exp, c) if guarded else None),
                            clock=rig.clock, rate_hz=c.loop.rate_hz, n_ticks=None, sink=NullSink(), epoch_offset_ns=0,
                            auto_arm=True, with_plant=False, stop=threading.Event(), programme=exp)
    return rig, exp


class LateFirmware:
    """The rig's board, taking its steps late on the rig's simulated clock (tests/late_firmware.py's
    schedule): at each stall it skips STALL_S of periods, then steps once for all of them with the
    command it has then (``FirmwareSim.step(now, periods)``, as the node does after a late wake-up)."""

    def __init__(self, firmware, dt_s: float):
        self.firmware, self.dt_s = firmware, dt_s
        self.schedule = StallSchedule()
        self.resume_s: float | None = None
        self.missed = 0
        self.stalls = 0

    def step(self, now_s: float) -> None:
        if self.resume_s is not None:
            if now_s < self.resume_s - 1e-9:
                self.missed += 1
                return
            self.firmware.step(now_s, 1 + self.missed)
            self.resume_s, self.missed = None, 0
            return
        self.firmware.step(now_s)
        if self.schedule.due(now_s, self.firmware.state is DriverState.ARMED):
            self.stalls += 1
            self.resume_s = now_s + STALL_S

    def __getattr__(self, name):
        return getattr(self.firmware, name)


def _run_with_late_board(guarded: bool) -> tuple[FaultRig, Experiment, object, float]:
    """(rig, experiment, report, the plant's largest clamping force) of ident-steps on a late board."""
    rig, exp = experiment_rig(PROFILE, LATE_BOARD, guarded=guarded)
    rig.firmware = LateFirmware(rig.firmware, rig.dt)
    peak = [0.0]
    rig.on_tick_hooks.append(lambda r, _k: peak.__setitem__(0, max(peak[0], r.firmware.plant.force_n)))
    rep = rig.run(round(exp.duration_s / rig.dt) + 1)
    assert rig.firmware.stalls >= 2
    return rig, exp, rep, peak[0]


# ---------------------------------------------------------------------------------- the plan
def test_the_plan_is_the_models_prediction_and_ends_short_of_contact():
    c, _ = load_config(overrides=GAP)
    contact = contact_motor_angle_rad(c.plant)
    for spec in ("ident-steps", "ident-prbs", "ident-ramp", "ident-prbs:amplitude_v=2,duration_s=10"):
        exp = parse_programme(spec)
        env = planned_envelope(exp, c)
        assert env.experiment == exp.name and env.planned_max_force_n == 0.0
        assert env.planned_angle_rad == predicted_angle_range_rad(exp, c)
        assert env.angle_margin_rad == CONTACT_MARGIN_RAD
        assert env.planned_angle_rad[1] + env.angle_margin_rad <= contact  # from rest: the pad never touches
    # on the disc: the static force of the largest level, no planned angle
    c_disc, _ = load_config()
    env = planned_envelope(parse_programme("ident-steps:on_disc=1,amplitude_v=1"), c_disc)
    assert env.planned_angle_rad is None and 10_000 < env.planned_max_force_n < 0.8 * c_disc.safety.max_force_n
    # the experiment's own angle_margin_rad (a guest test's, say), never past pad contact
    wide = planned_envelope(parse_programme("ident-prbs:amplitude_v=2,angle_margin_rad=40"), c)
    assert wide.angle_margin_rad == 40.0 and wide.planned_angle_rad[1] + 40.0 <= contact
    with pytest.raises(ConfigError, match=r"angle_margin_rad 70 puts the guard's bound at .* past pad contact"):
        planned_envelope(parse_programme("ident-prbs:amplitude_v=2,angle_margin_rad=70"), c)
    with pytest.raises(ProfileError, match="angle_margin_rad must be > 0"):
        parse_programme("ident-ramp:angle_margin_rad=0")
    # a force profile plans nothing beyond its setpoints (closed loop), nor does a run without one
    assert planned_envelope(parse_programme("step:2000"), c) is None and planned_envelope(None, c) is None
    assert 0 < c.safety.experiment_force_margin_n <= 0.05 * c.safety.max_force_n


# ------------------------------------------------------------------ a board taking its steps late
def test_a_late_board_drives_the_pad_onto_the_disc_without_the_guard():
    """The failure of issue 19 made on purpose: without the guard the open-loop programme drifts
    onto the disc, past the force limit before the limit's own check sees it."""
    rig, _, rep, peak = _run_with_late_board(guarded=False)
    try:
        print(f"\nwithout the guard: {rep.final_state} ({rep.fault_cause}); plant force up to {peak:.0f} N")
        assert peak > 0.5 * rig.config.safety.max_force_n
        assert rep.fault_counts.get("experiment", 0) == 0
    finally:
        rig.close()


def test_a_late_board_is_stopped_before_the_pad_reaches_the_disc():
    rig, exp, rep, peak = _run_with_late_board(guarded=True)
    try:
        s = rig.config.safety
        print(f"\nwith the guard: {rep.fault_cause}; plant force up to {peak:.0f} N")
        assert rep.final_state == "fault" and rep.fault_counts == {"experiment": 1}, rep.fault_cause
        # named: the experiment, the value, its plan and the margin
        lo, hi = planned_envelope(exp, rig.config).planned_angle_rad
        assert rep.fault_cause.startswith(f"experiment {exp.name}: encoder angle "), rep.fault_cause
        assert f"outside its planned [{lo:+.2f}, {hi:+.2f}] rad + margin {CONTACT_MARGIN_RAD:g} rad" in rep.fault_cause
        # caught on the angle, before the pad touched: the force never left the planned 0 N + margin
        assert peak < s.experiment_force_margin_n < s.max_force_n
        # the safe state on the bus at the fault's tick (or the next), and from then on
        k_fault = round(rig.fault_events()[0][0] / rig.dt)
        k_safe = rig.safe_state_tick(k_fault)
        assert k_safe is not None and k_safe <= k_fault + 1
        assert all(f.signals["Cmd_OutputEnable"] == 0 and f.signals["Cmd_Voltage"] == 0
                   for f in rig.commands_after(k_safe))
        # latched: arming again needs a reset
        assert rig.runner.arm(rig.clock.now()) is not None and rig.runner.safety.state is LoopState.FAULT
    finally:
        rig.close()


# ------------------------------------------------- a rig whose gap is narrower than its model, via `ewbd run`
class NarrowGapModelDriver(ModelDriver):
    """The model backend on a rig whose air gap is a tenth of the configured one: the pad touches
    at ~6 rad, inside the travel the experiment predicts on the configured model."""

    name = "test-narrow-gap"

    def __init__(self, config, **kwargs):
        super().__init__(config, **kwargs)
        narrow = config.plant.model_copy(update={"air_gap_m": config.plant.air_gap_m / 10})
        self.plant = Plant(narrow, config.dt_s)


@pytest.fixture
def narrow_gap_backend():
    BACKENDS[NarrowGapModelDriver.name] = NarrowGapModelDriver
    try:
        yield NarrowGapModelDriver.name
    finally:
        del BACKENDS[NarrowGapModelDriver.name]


def _ewbd(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(argv))
    return rc, out.getvalue(), err.getvalue()


def test_ewbd_run_stops_an_experiment_that_touches_the_disc_by_its_force(narrow_gap_backend, tmp_path):
    log = tmp_path / "run.mcap"
    rc, out, err = _ewbd("run", "--fast", "--backend", narrow_gap_backend, "--profile", PROFILE, "--set", GAP[0],
                         "--log", str(log), "--json")
    summary = json.loads(out)
    cause = summary["loop"]["fault_cause"]
    print(f"\n{cause}")
    assert rc == 1 and summary["loop"]["final_state"] == "fault", err
    assert summary["faults"]["experiment"] == 1 and sum(summary["faults"].values()) == 1, summary["faults"]
    margin = load_config(overrides=GAP)[0].safety.experiment_force_margin_n
    assert cause.startswith(f"experiment {PROFILE}: force ") and cause.endswith(
        f"N beyond its planned 0 N + margin {margin:g} N (safety.experiment_force_margin_n)"), cause
    assert f"ewbd: error: run ended in fault: {cause}" in err
    from ewbd.mcaplog.reader import read_log
    data = read_log(log)
    force = data["/ewb/telemetry"]["force_n"]
    ctl = data["/ewb/control"]
    # stopped with the pad just on the disc: one tick's rise past the margin, and the coast after the stop
    assert margin < force.max() < 2 * margin, force.max()
    assert ctl["voltage_cmd_v"][-1] == 0.0 and not ctl["output_enabled"][-1]
    k = int(np.argmax(force > margin))
    assert not ctl["output_enabled"][k + 1:].any()


def test_a_plain_experiment_runs_to_its_end_unguarded_by_nothing(tmp_path):
    """The guard costs a healthy experiment nothing: it runs to its end (the plan holds on the model)."""
    rc, out, err = _ewbd("run", "--fast", "--profile", "ident-ramp", "--set", GAP[0], "--log", "none", "--json")
    summary = json.loads(out)
    assert rc == 0 and summary["loop"]["final_state"] == "armed", err
    assert summary["faults"]["experiment"] == 0


# --------------------------------------------------------------------- over vcan: a late firmware-sim
#: nominal (the reference guest), scaled by the guest's speed as the other guest tests are
RATE = 200
CMD_TIMEOUT_S = 0.5
TLM_TIMEOUT_S = 0.25
ARM_ON_TIME_S = 0.2  # the programme starts at the arm: past the log writer's start, as test_identify_vcan
ATTEMPTS = 3
#: the guest's own artefacts, as tests/test_identify_vcan.py has them, and the travel away from the
#: disc widened so that only a drift onto the disc is left to stop
DAEMON_EXTRA = "--set safety.min_travel_rad=-80 --set safety.max_motor_speed_radps=1e4"
#: a run the guest ended otherwise (its own stall beyond a timeout) is not the guard's: tried again
GUEST_ARTEFACTS = ("telemetry_stale", "heartbeat_stale", "overruns")


def _late_run_over_vcan(vcan_env, d: Path, timing) -> dict:  # noqa: F811
    script = textwrap.dedent(f"""\
        cd {shlex.quote(str(d))}
        {PY} -m tests.late_firmware --channel vcan0 {timing.firmware_args()} --set {GAP[0]} 2> fw.err & FW=$!
        {PY} -m ewbd run --backend vcan {timing.daemon_args()} --profile {PROFILE} --log run.mcap --json \\
            --set {GAP[0]} {DAEMON_EXTRA} > summary.json 2> daemon.err
        RC=$?
        kill -TERM $FW; wait $FW; FWRC=$?
        echo "daemon=$RC firmware=$FWRC"
        exit 0
    """)
    cp = vcan_env.run_script(script, timeout_s=vcan_env.scaled(120), cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    err = {n: (d / n).read_text() if (d / n).exists() else "" for n in ("fw.err", "daemon.err")}
    print(f"\n[guard/{vcan_env.kind}] {vcan_env.last_run_s:.1f} s at {timing.rate_hz:g} Hz; {cp.stdout.strip()}\n"
          f"firmware: {err['fw.err'].strip()}\ndaemon: {err['daemon.err'].strip()[-600:]}")
    assert cp.returncode == 0, cp.stderr
    assert "firmware=0" in cp.stdout and "late_stalls" in err["fw.err"], (cp.stdout, err)
    return json.loads((d / "summary.json").read_text())


def test_a_late_firmware_sim_over_vcan_is_stopped_below_the_limit(vcan_env, tmp_path):  # noqa: F811
    timing = vcan_env.timing(rate_hz=RATE, telemetry_timeout_s=TLM_TIMEOUT_S, command_timeout_s=CMD_TIMEOUT_S,
                             arm_on_time_s=ARM_ON_TIME_S)
    config = load_config(overrides=GAP)[0]
    notes = []
    for attempt in range(ATTEMPTS):
        d = tmp_path / f"attempt{attempt}"
        d.mkdir()
        summary = _late_run_over_vcan(vcan_env, d, timing)
        kinds = [k for k, n in summary["faults"].items() if n]
        notes.append(f"attempt {attempt + 1}: {summary['loop']['final_state']} {kinds} {summary['loop']['fault_cause']}")
        if not set(kinds) <= set(GUEST_ARTEFACTS) or not kinds:
            break
    print("\n" + "\n".join(notes))
    # stopped by the guard, nothing else: the limit never reached
    assert summary["loop"]["final_state"] == "fault" and kinds == ["experiment"], notes
    assert summary["loop"]["fault_cause"].startswith(f"experiment {PROFILE}: "), notes
    from ewbd.mcaplog.reader import read_log
    data = read_log(d / "run.mcap")
    force, ctl = data["/ewb/telemetry"]["force_n"], data["/ewb/control"]
    print(f"force up to {force.max():.0f} N (limit {config.safety.max_force_n:g} N)")
    assert force.max() < config.safety.max_force_n
    # the safe state from the fault on: 0 V, the output disabled, to the log's last record
    fault_ns = next(e.log_time_ns for e in data.events if e.name == "fault")
    after = ctl.log_time > fault_ns
    assert after.any() and not ctl["output_enabled"][after].any() and not ctl["voltage_cmd_v"][after].any()
