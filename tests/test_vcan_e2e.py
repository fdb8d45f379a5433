"""End to end on a real SocketCAN vcan0 (native, or a User-Mode-Linux guest per run):
candump + ``ewbd firmware-sim`` + the daemon ``ewbd run --backend vcan``, all started
by ONE bash script (in UML every run is a fresh kernel).

Checks: the daemon's loop reaches the 2000 N step within 2 %; the bus as recorded by
candump and decoded with the DBC by cantools agrees with the MCAP log:

* every distinct telemetry sample in /ewb/telemetry is matched by its alive counter
  (``telemetry_alive_counter``) to a DRV_Telemetry frame in the candump log (among the
  frames of the nearest periods: the 4-bit counter wraps every 16 frames), and its
  force (and current, and encoder counts mod 2^16) equal that frame's to the signal's
  resolution;
* the PC_DriverCmd frames on the bus carry /ewb/control's ``command_alive_counter`` and
  ``voltage_cmd_v`` of every tick, in order, to 0.5 mV (one command per tick).

Timing bounds are generous: the guest has one CPU and slow system calls. The rate, the run's
length and the timeouts are this guest's (``vcan_env.timing``, tests/harness/speed.py): the nominal
values below hold on the reference guest and are scaled by the guest's measured speed.
"""
from __future__ import annotations

import json
import shlex
import sys
import textwrap
from pathlib import Path

import cantools
import numpy as np

from firmware_protocol import DBC_PATH

from tests.harness.fixtures import vcan_env  # noqa: F401  (fixture)
from tests.harness.speed import GuestTiming
from tests.harness.vcan import VcanEnvironment

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
#: nominal (the reference guest): a run takes ``vcan_env.rate_hz_for(RATE)``
RATE = 200
FORCE = 2000.0
DURATION_S = 3.0  # nominal: scaled by the guest's speed (a slower loop's integrator settles slower)
# The brief's 0.05 s is too tight for the UML guest: one CPU shared by the daemon, its
# MCAP writer process, the firmware simulator and candump; stalls of 75-90 ms were
# measured there (telemetry age p50 4 ms, p99 9 ms, max 88 ms). Natively 0.05 s holds.
# Nominal values, scaled by the guest's speed (``e2e_timing``).
NATIVE_TLM_TIMEOUT_S, GUEST_TLM_TIMEOUT_S = 0.05, 0.25
CMD_TIMEOUT_S = 0.25
#: unscaled, for a test that does not take the guest's timing (tests/test_can_export.py)
TLM_TIMEOUT_S = (NATIVE_TLM_TIMEOUT_S if __import__("os").environ.get("EWBD_VCAN_MODE") == "native"
                 else GUEST_TLM_TIMEOUT_S)


def tlm_timeout_s(vcan_env: VcanEnvironment) -> float:
    """The nominal telemetry timeout where the runs go: natively the brief's, in a guest raised."""
    return NATIVE_TLM_TIMEOUT_S if vcan_env.kind == "native" else GUEST_TLM_TIMEOUT_S


def e2e_timing(vcan_env: VcanEnvironment) -> GuestTiming:
    """This guest's rate and timeouts for a closed-loop step run (also tests/test_replay_vcan.py's).
    The gate is open (arm at once): the guest overruns tens of times a second under load (40/s at
    200 Hz on a busy host), so the on-time stretch the rig's gate asks for may never come there, and
    these runs judge the protocol and the control however the loop kept its time (the gate itself:
    tests/test_operator_safety.py)."""
    return vcan_env.timing(rate_hz=RATE, telemetry_timeout_s=tlm_timeout_s(vcan_env), command_timeout_s=CMD_TIMEOUT_S,
                           arm_on_time_s=None)


def _launchers() -> tuple[str, str, list[str]]:
    """The command lines of the firmware simulator and the daemon (no notes any more: both
    are registered in ewbd.cli)."""
    return f"{PY} -m ewbd firmware-sim", f"{PY} -m ewbd run", []


def _candump(path: Path, db) -> dict[str, list[tuple[float, dict]]]:
    out: dict[str, list[tuple[float, dict]]] = {}
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) != 3:
            continue
        ts, _iface, frame = parts
        fid_s, _, data_s = frame.partition("#")
        msg = db.get_message_by_frame_id(int(fid_s, 16))
        sig = msg.decode(bytes.fromhex(data_s), decode_choices=False)
        out.setdefault(msg.name, []).append((float(ts.strip("()")), sig))
    return out


def test_daemon_and_firmware_sim_over_vcan(vcan_env, tmp_path):  # noqa: F811
    fw, run, notes = _launchers()
    for n in notes:
        print(f"\n[e2e] note: {n}")
    timing = e2e_timing(vcan_env)
    rate, duration = timing.rate_hz, round(vcan_env.scaled(DURATION_S), 1)
    script = textwrap.dedent(f"""\
        cd {shlex.quote(str(tmp_path))}
        candump -L vcan0 > bus.log 2> candump.err & CD=$!
        {fw} --channel vcan0 {timing.firmware_args()} 2> fw.err & FW=$!
        {run} --backend vcan {timing.daemon_args()} --profile step:{FORCE:g}@0.3 --duration {duration:g} \\
            --log run.mcap --json > summary.json 2> daemon.err
        RC=$?
        kill -TERM $FW; wait $FW; FWRC=$?
        sleep 0.2; kill -INT $CD; wait $CD
        echo "daemon=$RC firmware=$FWRC"
        exit 0
    """)
    cp = vcan_env.run_script(script, timeout_s=vcan_env.scaled(90), cwd=ROOT, env={**__import__("os").environ,
                                                                   "PYTHONPATH": str(ROOT)})
    err = {n: (tmp_path / n).read_text() if (tmp_path / n).exists() else "" for n in ("fw.err", "daemon.err")}
    print(f"\n[e2e/{vcan_env.kind}] {vcan_env.last_run_s:.1f} s at {rate:g} Hz for {duration:g} s; "
          f"{cp.stdout.strip()}\n"
          f"firmware: {err['fw.err'].strip()}\ndaemon: {err['daemon.err'].strip()}")
    assert cp.returncode == 0, cp.stderr
    assert "daemon=0 firmware=0" in cp.stdout, (cp.stdout, err)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["loop"]["final_state"] != "fault", summary

    # ---- the MCAP
    from ewbd.mcaplog.reader import read_log
    log = read_log(tmp_path / "run.mcap")
    assert not log.truncated
    tel, ctl = log["/ewb/telemetry"], log["/ewb/control"]
    assert len(tel) > 0.3 * duration * rate, len(tel)
    f = tel["force_n"]
    t = (tel.log_time - tel.log_time[0]) * 1e-9

    # ---- the bus, decoded with the DBC by cantools
    db = cantools.database.load_file(str(DBC_PATH))
    bus = _candump(tmp_path / "bus.log", db)
    tlm, cmd = bus.get("DRV_Telemetry", []), bus.get("PC_DriverCmd", [])
    assert len(tlm) > 0.8 * duration * rate and len(cmd) >= len(ctl)
    # telemetry, matched by alive counter: each distinct sample (by publish time) to the bus
    # frame with the same Tlm_Counter among the frames of the nearest few periods (the counter
    # wraps every 16 frames; the kernel timestamp only narrows the window)
    bus_t = np.array([ts for ts, _ in tlm])
    bus_ctr = np.array([sg["Tlm_Counter"] for _, sg in tlm])
    pub = tel.publish_time
    ctr = tel["telemetry_alive_counter"]
    distinct = np.flatnonzero(np.diff(pub, prepend=pub[0] - 1) != 0)
    matched = 0
    for i in distinct:
        near = np.flatnonzero((np.abs(bus_t - pub[i] * 1e-9) < 6.0 / rate) & (bus_ctr == ctr[i]))
        if near.size != 1:
            continue
        sig = tlm[int(near[0])][1]
        assert abs(sig["Tlm_ClampForce"] - f[i]) <= 0.25, (i, sig, f[i])
        assert abs(sig["Tlm_Current"] - tel["current_a"][i]) <= 0.00125
        assert sig["Tlm_EncoderCounts"] == int(tel["encoder_counts"][i]) & 0xFFFF
        matched += 1
    assert matched >= 0.95 * len(distinct), (matched, len(distinct))
    # commands, matched by alive counter: one PC_DriverCmd per tick, in order; tick k's
    # command carries /ewb/control.command_alive_counter[k] and its voltage_cmd_v
    # (the last /ewb/control message is the exit's safe-state record: 0 V, then the output off,
    # two frames on the bus; checked with the tail below)
    u_log = ctl["voltage_cmd_v"][:-1]
    c_log = ctl["command_alive_counter"][:-1]
    c_bus = np.array([s["Cmd_Counter"] for _, s in cmd])
    u_bus = np.array([s["Cmd_Voltage"] for _, s in cmd])
    # the daemon's first commands (before the first logged tick) shift the sequence: find the
    # offset where the counters line up, then every tick must agree in counter and voltage
    offsets = [o for o in range(0, 16) if o + len(c_log) <= len(c_bus) and np.all(c_bus[o:o + len(c_log)] == c_log)]
    assert offsets, "no alignment of the bus command counters with /ewb/control's"
    best = offsets[0]
    diff = np.abs(u_bus[best:best + len(u_log)] - u_log)
    assert np.all(diff <= 0.00026), (best, int(np.sum(diff > 0.00026)), len(u_log))
    assert np.max(np.abs(u_log)) > 1.0  # the step really was driven
    tail = cmd[best + len(u_log):]
    assert tail and all(s["Cmd_OutputEnable"] == 0 and s["Cmd_Voltage"] == 0 for _, s in tail[-2:])
    assert ctl["voltage_cmd_v"][-1] == 0 and not ctl["output_enabled"][-1]
    assert int(ctl["command_alive_counter"][-1]) in [s["Cmd_Counter"] for _, s in tail]
    # ---- the loop reached the step within 2 % (checked last: the protocol checks above
    # hold however slow the guest is; control quality needs the loop to keep its rate, which is
    # why the rate is this guest's and the run longer on a slower one)
    late = f[t > duration - 0.3]
    ok = late.size > 0 and bool(np.all(np.abs(late - FORCE) <= 0.02 * FORCE))
    apply = [s for s in summary.get("steps", []) if s["direction"] == "apply"]
    loop = summary["loop"]
    skipped = loop["skipped_periods"] / max(1, loop["ticks"])
    print(f"[e2e] {len(tel)} ticks logged, {len(distinct)} distinct samples, {matched} matched to bus frames; "
          f"{len(cmd)} commands on the bus (offset {best}), final force {f[-1]:.1f} N; "
          f"loop skipped {skipped:.0%} of its periods (overruns {loop['overruns']}, read p50 {loop['read_us_p50']:.0f} us); "
          f"step metrics {apply}")
    assert ok, (f"force over the last 0.3 s {late.min() if late.size else np.nan:.0f}.."
                f"{late.max() if late.size else np.nan:.0f} N, not within 2 % of {FORCE:g} N; "
                f"the loop skipped {skipped:.0%} of its periods at {rate:g} Hz", apply)
    for st in apply:  # the metrics `ewbd report` computes (2 % band), when the CLI attached them
        assert abs(st["steady_state_error_n"]) <= 0.02 * FORCE, st
