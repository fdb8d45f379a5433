"""Identification from a log recorded over a real vcan0 with the firmware-sim (issue 15).

The same motor (non-default parameters, current noise on, encoder quantized) is recorded
twice with ``ident-prbs`` at 100 Hz: in-process on the model backend (``--fast``), and over
vcan0 (``ewbd firmware-sim`` as the driver board, ``ewbd run --backend vcan``: the
protocol's scaling of voltage, current, encoder and force, its quantization, and the bus's
timing). ``ewbd identify`` on each must agree within their standard errors. The vcan
harness is the project's (tests/harness/fixtures.py ``vcan_env``, a User-Mode-Linux guest
where the kernel has no vcan, with the guest's raised timeouts and an arming gate that waits for
0.2 s of on-time ticks); in CI a missing vcan is a failure, not a skip. The rate and the timeouts
are this guest's (``_timing``: the nominal values below scaled by its measured speed), and the
model-backend run uses the same rate.
"""
from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import textwrap
from pathlib import Path

from tests.harness.fixtures import vcan_env  # noqa: F401  (fixture)
from tests.harness.speed import GuestTiming
from tests.test_identify import CHANGED, TRUE
from tests.test_vcan_e2e import tlm_timeout_s

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
#: 100 Hz, not the 200 Hz of the other guest tests: in the guest the firmware-sim stalls for up
#: to ~280 ms (one slow CPU shared with the daemon and its writer) and then catches up with the
#: command it has at that moment, so around each stall the applied voltage is only approximately
#: reconstructible from the log. At 200 Hz (8 s) that cost J_m its identifiability (named not
#: identifiable), and a 12 s run drifted into the travel limit (the safety layer's safe state);
#: at 100 Hz the guest keeps up well enough. Nominal (the reference guest): a slower guest runs
#: slower (``_timing``); the identification holds down to 50 Hz (measured on the model backend).
RATE = 100
PROFILE = "ident-prbs:amplitude_v=2,duration_s=10"
#: what even a disturbed guest run pins down; the mechanical side (K_e, K_t, J_m, D_m) rests on the
#: speed, which the guest's stalls disturb most: when a run cannot pin one of them it must say so
#: (named in not_identifiable), never give a number outside the agreement below
MUST_ESTIMATE = ("plant.motor_resistance_ohm", "plant.motor_inductance_h")
ALL_KEYS = ("plant.motor_resistance_ohm", "plant.motor_inductance_h", "plant.motor_back_emf_v_s_per_rad",
            "plant.motor_torque_constant_nm_per_a", "plant.motor_inertia_kg_m2", "plant.motor_friction_nm_s_per_rad")
#: agreement: |vcan - model| within this many combined standard errors, sqrt(se_a^2 + se_b^2):
#: two independent estimates differ by more than one combined standard error a third of the
#: time, by more than two 5 % of the time
K_SE = 2.0
#: A known limitation outside identification, worked around here (reported to the protocol's
#: owner): the PC's EncoderUnwrapper takes the first 16-bit sample as is (0..65535). With the
#: air gap the firmware-sim's plant at rest sits a rounding error below its rest angle, the
#: encoder floors that to -1 count, and the PC starts at 65535 counts = +100.5 rad. The safety
#: layer's plausibility check (force vs angle through the model) then faults at once. The
#: identification itself is offset-free (the fit has an encoder offset), so only that check is
#: widened for this run. The guest's stalls also make the open-loop programme drift (a stall
#: holds one level for up to ~0.3 s): tens of rad over a run, hence 2 V and 10 s, and the
#: travel away from the disc widened (-20 -> -80 rad; the wedge backs off, the pad cannot touch);
#: the travel towards the disc keeps its default (150 rad). After a
#: stall the firmware-sim's catch-up step moves the encoder by up to ~2 rad between two frames a
#: few ms apart, which the speed check reads as ~1000 rad/s (the motor turns at <= 60 rad/s at
#: 3 V): that check is widened too. All three are guest artefacts, not identification.
#: a recording is used only if at most this share of the firmware-sim's steps came late (> 1.5
#: periods after the previous one); a driver board keeps its rate, the guest's scheduler may not
MAX_LATE_FRACTION = 0.15
ATTEMPTS = 3
#: the firmware's command watchdog: the guest's daemon stalls for up to ~0.3 s under load (nominal)
CMD_TIMEOUT_S = 0.5
#: the arming gate: the experiment is open loop and starts at the arm, so a stall in its first steps
#: (the log writer's start takes the guest's one CPU for ~1 s) holds one level long enough to drift;
#: the loop must have been on time this long first
ARM_ON_TIME_S = 0.2
DAEMON_EXTRA = ("--set safety.plausibility_band_n=1e9 --set safety.min_travel_rad=-80 "
                "--set safety.max_motor_speed_radps=1e4")


def _sets() -> str:
    return " ".join(f"--set {shlex.quote(s)}" for s in CHANGED)


def _identify(path: Path) -> dict:
    cp = subprocess.run([PY, "-m", "ewbd", "identify", str(path), "--json"], capture_output=True, text=True,
                        timeout=120, cwd=ROOT)
    assert cp.returncode == 0, cp.stderr
    return json.loads(cp.stdout)


def _timing(vcan_env) -> GuestTiming:  # noqa: F811
    return vcan_env.timing(rate_hz=RATE, telemetry_timeout_s=tlm_timeout_s(vcan_env), command_timeout_s=CMD_TIMEOUT_S,
                           arm_on_time_s=ARM_ON_TIME_S)


def _late_fraction(path: Path, rate: float) -> float:
    """Share of the driver's steps (distinct telemetry samples) more than 1.5 periods after the
    previous one: how far the guest's scheduler kept the firmware-sim from its own rate."""
    import numpy as np

    from ewbd.mcaplog.reader import read_log
    t = np.unique(read_log(path)["/ewb/telemetry"].publish_time)
    return float(np.mean(np.diff(t) * 1e-9 * rate > 1.5)) if len(t) > 2 else 1.0


def _record_over_vcan(vcan_env, d: Path, timing: GuestTiming) -> tuple[bool, str]:  # noqa: F811
    script = textwrap.dedent(f"""\
        cd {shlex.quote(str(d))}
        {PY} -m ewbd firmware-sim --channel vcan0 {timing.firmware_args()} {_sets()} 2> fw.err & FW=$!
        {PY} -m ewbd run --backend vcan {timing.daemon_args()} --profile {PROFILE} --log vcan.mcap \\
            --json {DAEMON_EXTRA} {_sets()} > summary.json 2> daemon.err
        RC=$?
        kill -TERM $FW; wait $FW; FWRC=$?
        echo "daemon=$RC firmware=$FWRC"
        exit 0
    """)
    cp = vcan_env.run_script(script, timeout_s=vcan_env.scaled(150), cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    err = {n: (d / n).read_text() if (d / n).exists() else "" for n in ("fw.err", "daemon.err")}
    assert cp.returncode == 0, cp.stderr
    ok = "daemon=0 firmware=0" in cp.stdout
    late = _late_fraction(d / "vcan.mcap", timing.rate_hz) if (d / "vcan.mcap").exists() else 1.0
    note = (f"{vcan_env.last_run_s:.1f} s at {timing.rate_hz:g} Hz (speed factor {vcan_env.speed.factor:.2f}); "
            f"{cp.stdout.strip()}; late driver steps {100 * late:.1f} %")
    if not ok:
        note += f"; {err['daemon.err'].strip().splitlines()[-1:]}"
    return ok and late <= MAX_LATE_FRACTION, note


def test_identify_over_vcan_agrees_with_the_model_backend(vcan_env, tmp_path):  # noqa: F811
    # a recording the guest's scheduler disturbed beyond what a driver board ever does (a fault of
    # the guest's timing, or too many late firmware steps) is recorded again, at most ATTEMPTS times;
    # that includes the experiment guard's stop (safety.py): late firmware steps hold a level long
    # enough to drift the open-loop experiment out of its planned angles, which is what it is for
    notes = []
    for attempt in range(ATTEMPTS):
        d = tmp_path / f"attempt{attempt}"
        d.mkdir()
        if attempt:  # the host's load changes over a session: the next attempt at the guest's speed (remeasure)
            vcan_env.remeasure()
        timing = _timing(vcan_env)
        ok, note = _record_over_vcan(vcan_env, d, timing)
        notes.append(note)
        print(f"\n[identify/{vcan_env.kind}] attempt {attempt + 1}: {note}")
        if ok:
            break
    assert ok, notes
    tmp_path = d
    # the same experiment on the model backend, in-process, at the same rate
    # ... with the recording's safety settings too: at some rates (60 and 70 Hz measured) the programme's
    # own plan swings past the default travel away from the disc (-20.11 rad at 60 Hz)
    sim = subprocess.run([PY, "-m", "ewbd", "run", "--fast", "--rate", f"{timing.rate_hz:g}", "--profile", PROFILE,
                          "--set", f"can.command_timeout_s={timing.command_timeout_s}", *shlex.split(DAEMON_EXTRA),
                          "--log", str(tmp_path / "sim.mcap"), *sum((["--set", s] for s in CHANGED), [])],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert sim.returncode == 0, sim.stderr
    a, b = _identify(tmp_path / "vcan.mcap"), _identify(tmp_path / "sim.mcap")
    assert a["backend"] == "vcan" and b["backend"] == "sim"
    assert set(MUST_ESTIMATE) <= set(a["estimates"]) and set(MUST_ESTIMATE) <= set(b["estimates"]), (
        a["not_identifiable"], b["not_identifiable"])
    for key, ea in a["estimates"].items():
        if key not in b["estimates"]:
            continue
        eb = b["estimates"][key]
        se = (ea["stderr"] ** 2 + eb["stderr"] ** 2) ** 0.5
        print(f"  {key:<40} vcan {ea['value']:.5g} +- {ea['stderr']:.2g}  model {eb['value']:.5g} +- "
              f"{eb['stderr']:.2g}  ({abs(ea['value'] - eb['value']) / se:.2f} se)  truth {TRUE.get(key, float('nan')):.5g}")
        assert abs(ea["value"] - eb["value"]) <= K_SE * se, (key, ea, eb)
    assert set(a["estimates"]) | set(a["not_identifiable"]) == set(ALL_KEYS)
    # the current is fitted through the guest's stalls; the differentiated encoder carries their glitches
    assert a["vaf_pct_by_channel"]["current"] > 70.0, a["vaf_pct_by_channel"]
