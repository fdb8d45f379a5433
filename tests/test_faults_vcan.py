"""Bus-level faults over a real SocketCAN vcan0 (native, or a User-Mode-Linux guest per run).

The in-process suite (tests/test_faults.py) covers every fault deterministically on a
simulated clock. This one injects the faults that live on the bus through the real
kernel CAN stack, one guest boot per scenario. ONE bash script per scenario starts
``candump -L vcan0``, ``ewbd firmware-sim`` and the daemon ``ewbd run --backend vcan``,
waits until candump shows an enabled PC_DriverCmd (the daemon armed), waits a fixed
``INJECT_AFTER_ARMED_S`` more, records the injection time (``date``: the guest's
CLOCK_REALTIME, the clock of candump's kernel timestamps and of the MCAP log_time) and
injects:

* ``firmware_sigkill``  ``kill -9`` of the firmware-sim          -> telemetry_stale
* ``bad_crc``           10 DRV_Telemetry frames (ID 0x180) with a wrong E2E CRC
                        (built from the DBC in Python, CRC byte flipped), 2 ms apart
                                                                   -> e2e_errors
* ``replay``            the newest real DRV_Telemetry frame from the candump log, sent
                        again 10 times 2 ms apart (stale/out-of-order counter) -> e2e_errors
* ``unknown_id_flood``  0x7A0 frames at up to 7,500 frames/s (a 1 Mbit/s bus carries
                        ~7,400 8-byte frames/s) for 1.5 s     -> NO fault, step reached

and stops the daemon with SIGTERM ``POST_S`` after the injection (its summary then says
``stopped_by: SIGTERM``; a fault still makes the exit status 1).
* ``interface_down``    ``ip link set vcan0 down``, up again after twice the firmware's command
                        watchdog (0.5 s at the nominal 0.25 s) -> bus (or backend)

For every fault: the daemon exits 1 with the expected kind counted once in the summary
and a level-4 "fault" event both in the summary and in the MCAP's /ewb/events within
``MAX_DETECT_S`` of the injection; on the bus (candump decoded with the DBC) the first
0 V / output-disabled PC_DriverCmd after the injection comes within ``MAX_DETECT_S`` and
every later command is 0 V disabled; the firmware's telemetry then reports its output
off. With the interface down nothing can be sent, so there the daemon-side outcome is
asserted, and, after the interface is back up, the firmware-side one (its command
timeout latched CmdTimeout, output off) and that the daemon only sends the safe state.

Timing bounds are generous (the guest has one CPU, slow system calls, stalls of tens
of ms): the test judges function; the measured injection -> safe-state times are printed.
The rate, the timeouts and the waits are this guest's (``_plan``: the nominal values below,
scaled by the guest's measured speed, tests/harness/speed.py).
"""
from __future__ import annotations

import json
import math
import os
import re
import shlex
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from firmware_protocol import CrcError, get_protocol

from tests.harness.fixtures import vcan_env  # noqa: F401  (fixture)
from tests.harness.speed import GuestTiming
from tests.test_vcan_e2e import e2e_timing

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
# Nominal values (the reference guest), scaled by the guest's speed in ``_plan``; the rate, the
# CAN timeouts and the arming gate (open: arm at once) are tests/test_vcan_e2e.py's e2e_timing.
FORCE = 2000.0
DURATION_S = 20.0             # --duration: a backstop only; the script stops the daemon (SIGTERM)
INJECT_AFTER_ARMED_S = 1.0
POST_S = 2.0                  # ... POST_S after the injection. Not a fixed --duration: the loop's first
                              # tick sometimes stalls ~2 s in the guest, which would eat the run's time
MAX_DETECT_S = 1.0            # injection -> fault event / safe state on the bus (generous)
ARM_WAIT_S = 30.0             # the script waits this long for the daemon to arm: python starts slowly there


@dataclass(frozen=True)
class Plan:
    """One scenario's rate, timeouts and waits on this guest."""

    timing: GuestTiming
    duration_s: float
    inject_after_s: float
    post_s: float
    max_detect_s: float
    arm_wait_s: float

    @property
    def rate(self) -> float:
        return self.timing.rate_hz


def _plan(vcan_env) -> Plan:  # noqa: F811
    s = vcan_env.scaled
    return Plan(e2e_timing(vcan_env), round(s(DURATION_S), 1), round(s(INJECT_AFTER_ARMED_S), 2),
                round(s(POST_S), 2), s(MAX_DETECT_S), s(ARM_WAIT_S))


PROTO = get_protocol()
CMD_ID = PROTO.frame_id("PC_DriverCmd")
TLM_ID = PROTO.frame_id("DRV_Telemetry")
STS_ID = PROTO.frame_id("DRV_Status")
FLOOD_ID = 0x7A0
DBC_IDS = frozenset(PROTO.frame_id(n) for n in PROTO.frames)

#: what a 1 Mbit/s bus carries: ~7,400 frames/s; cangen bursts of 15 every 2 ms = 7,500/s nominal
FLOOD = f"timeout 1.5 cangen vcan0 -I {FLOOD_ID:X} -L 8 -D r -g 2 -c 15 -i"


def _bad_crc_frame() -> str:
    """A DRV_Telemetry frame encoded from the DBC, then its CRC byte (Tlm_CRC, bits 0..7) flipped."""
    sig = {"Tlm_DriverState": 1, "Tlm_OutputEnabled": 1, "Tlm_FaultActive": 0, "Tlm_EncoderCounts": 1234,
           "Tlm_Current": 1.0, "Tlm_ClampForce": 2000.0}
    _, data = PROTO.encode("DRV_Telemetry", sig, 7)
    bad = bytearray(data)
    bad[0] ^= 0x5A
    with pytest.raises(CrcError):
        PROTO.decode(TLM_ID, bytes(bad))
    return bytes(bad).hex().upper()


# name -> (bash injection, expected fault kinds (empty: no fault))
SCENARIOS = {
    "firmware_sigkill": ("kill -9 $FW", ("telemetry_stale",)),
    "bad_crc": (f"cangen vcan0 -I {TLM_ID:X} -L 8 -D {{bad}} -n 10 -g 2", ("e2e_errors",)),
    "replay": (textwrap.dedent(f"""\
        F=$(grep -E ' {TLM_ID:X}#[0-9A-F]{{16}}$' bus.log | tail -n 1 | awk '{{print $3}}')
        echo "$F" > replayed.txt
        cangen vcan0 -I {TLM_ID:X} -L 8 -D ${{F#*#}} -n 10 -g 2"""), ("e2e_errors",)),
    "unknown_id_flood": (FLOOD + "; date +%s.%N > flood_end.txt", ()),
    "interface_down": (textwrap.dedent("""\
        ip link set vcan0 down
        date +%s.%N > down.txt
        sleep {down_s}
        ip link set vcan0 up
        date +%s.%N > up.txt
        candump -L vcan0 > bus2.log 2> candump2.err & CD2=$!"""), ("bus", "backend")),
}


def _script(tmp: Path, inject: str, plan: Plan) -> str:
    fw = f"{PY} -m ewbd firmware-sim"
    run = f"{PY} -m ewbd run"
    return textwrap.dedent(f"""\
        cd {shlex.quote(str(tmp))}
        now() {{ date +%s.%N; }}
        candump -L vcan0 > bus.log 2> candump.err & CD=$!
        {fw} --channel vcan0 {plan.timing.firmware_args()} 2> fw.err & FW=$!
        {run} --backend vcan {plan.timing.daemon_args()} --profile step:{FORCE:g}@0.3 --duration {plan.duration_s:g} \\
            --log run.mcap --json > summary.json 2> daemon.err & D=$!
        ARMED=
        for i in $(seq 1 {math.ceil(plan.arm_wait_s / 0.05)}); do   # python starts slowly in the guest
            if grep -qE ' {CMD_ID:X}#..[13579BDF]' bus.log; then ARMED=$(now); break; fi
            kill -0 $D 2>/dev/null || break
            sleep 0.05
        done
        if [ -z "$ARMED" ]; then echo "never armed"; kill -TERM $D $FW $CD; wait; exit 3; fi
        sleep {plan.inject_after_s:g}
        INJ=$(now)
        {textwrap.indent(inject, "        ").strip()}
        INJ_DONE=$(now)
        sleep {plan.post_s:g}
        kill -TERM $D 2>/dev/null
        wait $D; RC=$?
        kill -TERM $FW 2>/dev/null; wait $FW; FWRC=$?
        sleep 0.2
        kill -INT $CD 2>/dev/null; wait $CD 2>/dev/null
        [ -n "$CD2" ] && {{ kill -INT $CD2; wait $CD2; }}
        echo "{{\\"armed\\": $ARMED, \\"inject\\": $INJ, \\"inject_done\\": $INJ_DONE, \\"daemon_rc\\": $RC, \\"firmware_rc\\": $FWRC}}" > times.json
        cat times.json
        exit 0
    """)


def _bus(path: Path) -> list[tuple[float, int, object]]:
    """candump -L log -> [(kernel timestamp, can id, DecodedFrame | "crc" | None)], None for IDs not in the DBC."""
    out = []
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) != 3 or "#" not in parts[2]:
            continue
        fid_s, _, data_s = parts[2].partition("#")
        fid = int(fid_s, 16)
        try:
            data = bytes.fromhex(data_s)
        except ValueError:
            continue  # a torn last line
        if fid not in DBC_IDS:
            out.append((float(parts[0].strip("()")), fid, None))
            continue
        try:
            frame = PROTO.decode(fid, data)
        except CrcError:
            frame = "crc"
        out.append((float(parts[0].strip("()")), fid, frame))
    return out


def _is_safe(frame) -> bool:
    return frame.signals["Cmd_Voltage"] == 0 and frame.signals["Cmd_OutputEnable"] == 0


def _run_scenario(vcan_env, tmp_path, name):  # noqa: F811
    inject, kinds = SCENARIOS[name]
    plan = _plan(vcan_env)
    # down for twice the firmware's command watchdog (0.5 s at the nominal 0.25 s): it must latch
    inject = inject.replace("{bad}", _bad_crc_frame()).replace("{down_s}", f"{2 * plan.timing.command_timeout_s:g}")
    cp = vcan_env.run_script(_script(tmp_path, inject, plan), timeout_s=vcan_env.scaled(120), cwd=ROOT,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    files = {n: (tmp_path / n).read_text() if (tmp_path / n).exists() else ""
             for n in ("fw.err", "daemon.err", "candump.err")}
    diag = f"{name} at {plan.rate:g} Hz: stdout {cp.stdout.strip()!r}\nstderr {cp.stderr.strip()[-1500:]!r}\n" + \
           "\n".join(f"{n}: {t.strip()[-1500:]}" for n, t in files.items())
    assert cp.returncode == 0 and (tmp_path / "times.json").exists(), diag
    times = json.loads((tmp_path / "times.json").read_text())
    summary = json.loads((tmp_path / "summary.json").read_text()) if (tmp_path / "summary.json").read_text() else None
    assert summary is not None, diag
    from ewbd.mcaplog.reader import read_log
    log = read_log(tmp_path / "run.mcap")
    bus = _bus(tmp_path / "bus.log")
    return times, summary, log, bus, files, diag, kinds, plan


def _fw_stats(fw_err: str) -> dict:
    m = re.search(r"stopped \((.*)\)", fw_err)
    if not m:
        return {}
    out = {}
    for part in m.group(1).split(", "):
        k, _, v = part.rpartition(" ")
        out[k] = int(v, 16) if v.startswith("0x") else int(v)
    return out


def _check_fault(name, times, summary, log, bus, files, diag, kinds, plan):
    rate, max_detect_s = plan.rate, plan.max_detect_s
    inj = times["inject"]
    loop = summary["loop"]
    drv = summary.get("driver")  # driver counters, when the summary carries them
    # ---- the daemon's own account: exit status, summary, events
    assert times["daemon_rc"] == 1, (times, diag)
    assert loop["final_state"] == "fault", loop
    faults = {k: v for k, v in summary["faults"].items() if v}  # every detection has a counter; the non-zero ones
    kind = next((k for k in kinds if faults == {k: 1}), None)
    assert kind is not None, (summary["faults"], loop["fault_cause"], kinds)
    # the daemon was running all along until the script stopped it (a "backend" fault ends the run)
    assert loop["stopped_by"] == "SIGTERM" or kind == "backend", loop
    ev = [e for e in summary["events"] if e["level"] == 4 and e["name"] == "fault"]
    assert len(ev) == 1 and ev[0]["message"].startswith(kind), summary["events"]
    # ---- the MCAP: the event at level 4 (ERROR), after the injection, within the bound
    assert not log.truncated, log.truncation_error
    errs = [e for e in log.events if e.level == 4]
    assert len(errs) == 1 and errs[0].name == "fault" and errs[0].message.startswith(kind), log.events
    t_event = errs[0].log_time_ns * 1e-9
    detect_s = t_event - inj
    assert -0.005 <= detect_s <= max_detect_s, (detect_s, errs[0])
    # the log's commands after the fault event are 0 V (the loop's view)
    ctl = log["/ewb/control"]
    after = ctl.log_time * 1e-9 > t_event + 1.5 / rate
    assert after.any() or kind == "backend"
    assert (ctl["voltage_cmd_v"][after] == 0).all(), ctl["voltage_cmd_v"][after][:20]
    # ---- the bus
    cmds = [(t, f) for t, fid, f in bus if fid == CMD_ID and f not in (None, "crc")]
    driving = [f for t, f in cmds if times["armed"] - 0.5 < t < inj and f.signals["Cmd_OutputEnable"] == 1]
    assert len(driving) >= 0.3 * rate * plan.inject_after_s, len(driving)  # it was driving the step
    assert max(abs(f.signals["Cmd_Voltage"]) for f in driving) > 0.5
    res = {"name": name, "kind": kind, "cause": loop["fault_cause"], "detect_ms": detect_s * 1e3, "driver": drv}
    if kind == "backend" or name == "interface_down":
        return res
    safe = next((t for t, f in cmds if t >= inj and _is_safe(f)), None)
    assert safe is not None, [(t - inj, f.signals) for t, f in cmds if t >= inj][:10]
    res["safe_ms"] = (safe - inj) * 1e3
    assert safe - inj <= max_detect_s, res
    later = [(t - inj, f.signals) for t, f in cmds if t >= safe and not _is_safe(f)]
    assert not later, later[:5]
    n_safe = sum(1 for t, f in cmds if t >= safe)
    assert n_safe >= 0.3 * rate * (plan.post_s - max_detect_s), n_safe  # it kept sending them, every tick
    res["safe_cmds"] = n_safe
    return res


@pytest.mark.parametrize("name", ["firmware_sigkill", "bad_crc", "replay"])
def test_bus_fault_reaches_safe_state_on_the_bus(vcan_env, tmp_path, name):  # noqa: F811
    times, summary, log, bus, files, diag, kinds, plan = _run_scenario(vcan_env, tmp_path, name)
    res = _check_fault(name, times, summary, log, bus, files, diag, kinds, plan)
    inj = times["inject"]
    tlm = [(t, f) for t, fid, f in bus if fid == TLM_ID and f not in (None, "crc")]
    drv = summary.get("driver") or {}
    fw = _fw_stats(files["fw.err"])
    if name == "firmware_sigkill":
        assert times["firmware_rc"] == 137, times  # SIGKILL
        # nothing from the firmware after the kill (a frame already queued may trail by a few ms)
        assert all(t <= times["inject_done"] + 0.05 for t, _ in tlm), [t - inj for t, _ in tlm if t > inj]
        assert "telemetry stale" in res["cause"]
    else:
        assert times["firmware_rc"] == 0, (times, files["fw.err"])
        if name == "replay":  # the replayed copies are old telemetry (output on): not the firmware's word now
            replayed = PROTO.decode(TLM_ID, bytes.fromhex((tmp_path / "replayed.txt").read_text().split("#")[1]))
            tlm = [(t, f) for t, f in tlm if f != replayed]
        # the firmware follows the daemon's safe state: its output reported off
        off = next((t for t, f in tlm if t >= inj + res["safe_ms"] * 1e-3 and f.signals["Tlm_OutputEnabled"] == 0), None)
        assert off is not None and off - inj <= plan.max_detect_s + 0.1, off
        res["fw_off_ms"] = (off - inj) * 1e3
        assert all(f.signals["Tlm_OutputEnabled"] == 0 for t, f in tlm if t > off)
        assert fw.get("faults", 0) == 0 and fw.get("crc_errors", 0) == 0, fw  # the PC's frames stayed valid
        injected = [t for t, fid, f in bus if fid == TLM_ID and t >= inj and
                    (f == "crc" if name == "bad_crc" else True)]
        if name == "bad_crc":
            assert len(injected) == 10, len(injected)  # all 10 bad frames were on the bus
            if drv:
                assert drv["crc_errors"] >= 3, drv
        else:
            replayed = (tmp_path / "replayed.txt").read_text().strip()
            assert re.fullmatch(rf"{TLM_ID:X}#[0-9A-F]{{16}}", replayed), replayed
            data = bytes.fromhex(replayed.split("#")[1])
            n = sum(1 for line in (tmp_path / "bus.log").read_text().splitlines()
                    if line.endswith(replayed) and float(line.split()[0].strip("()")) >= inj)
            assert n >= 10, n  # the 10 copies
            res["replayed_counter"] = PROTO.decode(TLM_ID, data).counter
            if drv:
                assert drv["counter_repeats"] + drv["counter_jumps"] >= 3, drv
    print(f"\n[faults-vcan/{vcan_env.kind}] {name}: {res['kind']} ({res['cause']}); injection -> fault event "
          f"{res['detect_ms']:.1f} ms, -> safe state on the bus {res['safe_ms']:.1f} ms"
          + (f", -> firmware output off {res['fw_off_ms']:.1f} ms" if "fw_off_ms" in res else "")
          + f"; {res['safe_cmds']} safe commands after; run {vcan_env.last_run_s:.1f} s"
          + (f"\n  driver counters: { {k: v for k, v in drv.items() if v} }" if drv else "")
          + (f"\n  firmware: {fw}" if fw else ""))


def test_interface_down_mid_run(vcan_env, tmp_path):  # noqa: F811
    """Daemon side (hard): fault ``bus`` (a send failed with ENETDOWN: health "down"; the loop goes
    on in the safe state) or ``backend`` (the receive failed first: the run ends in the safe state),
    once, in the summary and the MCAP, within MAX_DETECT_S; its sends failed; nothing but the safe
    state is sent once the interface is up again. Firmware side (the same interface): it lost the
    commands, so its watchdog must latch CmdTimeout with the output off, visible on the bus once the
    interface is up."""
    name = "interface_down"
    times, summary, log, bus, files, diag, kinds, plan = _run_scenario(vcan_env, tmp_path, name)
    res = _check_fault(name, times, summary, log, bus, files, diag, kinds, plan)
    inj = times["inject"]
    drv = summary.get("driver") or {}
    up = float((tmp_path / "up.txt").read_text())
    assert "Network is down" in res["cause"] or "down" in res["cause"], res
    if res["kind"] == "bus" and drv:
        assert drv["tx_errors"] >= 1, drv  # nothing could be sent: the daemon saw its sends fail
    # no enabled command reached the bus once the interface was down (nothing can), nor after it was up
    cmds = [(t, f) for t, fid, f in bus if fid == CMD_ID and f not in (None, "crc")]
    down = float((tmp_path / "down.txt").read_text())  # `ip link set down` returned (it takes ms in the guest)
    late = [(t - inj, f.signals) for t, f in cmds if t > down and not _is_safe(f)]
    assert not late, late[:5]
    bus2 = _bus(tmp_path / "bus2.log")
    tlm2 = [(t, f) for t, fid, f in bus2 if fid == TLM_ID and f not in (None, "crc")]
    sts2 = [(t, f) for t, fid, f in bus2 if fid == STS_ID and f not in (None, "crc")]
    cmd2 = [(t, f) for t, fid, f in bus2 if fid == CMD_ID and f not in (None, "crc")]
    assert all(_is_safe(f) for _, f in cmd2), [f.signals for _, f in cmd2 if not _is_safe(f)][:5]
    last_before = max((t for t, f in cmds if t <= inj + 0.1), default=inj)
    fw = _fw_stats(files["fw.err"])
    fw_crashed = times["firmware_rc"] != 0 and "Network is down" in files["fw.err"]
    print(f"\n[faults-vcan/{vcan_env.kind}] {name}: {res['kind']} ({res['cause']}); injection -> fault event "
          f"{res['detect_ms']:.1f} ms (`ip link set down` returned after {1e3 * (down - inj):.1f} ms); last command on "
          f"the bus {1e3 * (last_before - inj):+.1f} ms; interface up "
          f"again after {1e3 * (up - inj):.0f} ms: {len(tlm2)} telemetry, {len(sts2)} status frames, {len(cmd2)} daemon "
          f"commands (all 0 V disabled); daemon ran {summary['loop']['ticks']} ticks; firmware exit "
          f"{times['firmware_rc']}{' (CRASHED on ENETDOWN)' if fw_crashed else ''}; run {vcan_env.last_run_s:.1f} s"
          + (f"\n  driver counters: { {k: v for k, v in drv.items() if v} }" if drv else "")
          + (f"\n  firmware: {fw}" if fw else ""))
    if res["kind"] == "bus":
        assert len(cmd2) >= 0.3 * plan.rate * 0.5, len(cmd2)  # still running: the safe state, every tick
    # ---- the firmware side
    assert not fw_crashed, files["fw.err"]  # the firmware keeps running with the interface down
    assert times["firmware_rc"] == 0, (times, files["fw.err"])
    assert fw.get("faults", 0) & 1, fw  # bit 0: Sts_Flt_CmdTimeout
    assert tlm2 and all(f.signals["Tlm_OutputEnabled"] == 0 and f.signals["Tlm_FaultActive"] == 1 for _, f in tlm2)
    assert sts2 and all(f.signals["Sts_Flt_CmdTimeout"] == 1 for _, f in sts2)


def test_flood_of_unknown_ids_no_fault(vcan_env, tmp_path):  # noqa: F811
    name = "unknown_id_flood"
    times, summary, log, bus, files, diag, kinds, plan = _run_scenario(vcan_env, tmp_path, name)
    inj = times["inject"]
    end = float((tmp_path / "flood_end.txt").read_text())
    loop = summary["loop"]
    flood = [t for t, fid, _ in bus if fid == FLOOD_ID]
    rate = len(flood) / max(1e-9, end - inj)
    drv = summary.get("driver") or {}
    # the loop's own ticks (its log): through the flood, and in the (armed) second before it
    ctl_t = log["/ewb/control"].log_time * 1e-9
    before_s = min(1.0, plan.inject_after_s)
    ran_during = int(np.count_nonzero((ctl_t >= inj) & (ctl_t <= end)))
    ran_before = int(np.count_nonzero((ctl_t >= inj - before_s) & (ctl_t < inj)))
    print(f"\n[faults-vcan/{vcan_env.kind}] {name}: {len(flood)} frames of 0x{FLOOD_ID:X} in {end - inj:.2f} s "
          f"({rate:.0f} frames/s, on the bus as candump saw it); loop at {plan.rate:g} Hz ran {ran_during} ticks "
          f"through it ({ran_during / max(1e-9, end - inj):.0f}/s; {ran_before / before_s:.0f}/s before); "
          f"daemon {times['daemon_rc']}, "
          f"final state {loop['final_state']}, faults {summary['faults']}, overruns {loop['overruns']}, "
          f"skipped {loop['skipped_periods']}/{loop['ticks']}"
          + (f"\n  driver counters: { {k: v for k, v in drv.items() if v} }" if drv else ""))
    assert times["daemon_rc"] == 0 and loop["final_state"] == "armed" and not any(summary["faults"].values()), (summary, diag)
    assert loop["stopped_by"] == "SIGTERM", loop  # it ran through the flood until stopped
    assert not [e for e in log.events if e.level >= 4], log.events
    # the flood was real: thousands of frames/s (UML cannot reach 7,400/s with everything else running)
    assert len(flood) >= 1500, len(flood)
    # control continued through the flood and the step was reached: every tick the loop ran through
    # it put its command on the bus, output on (the log's deadlines and the bus's kernel times bound
    # the window a tick or two apart) ...
    cmds = [(t, f) for t, fid, f in bus if fid == CMD_ID and f not in (None, "crc")]
    during = [f for t, f in cmds if inj <= t <= end]
    assert len(during) >= 0.9 * ran_during - 2 and all(f.signals["Cmd_OutputEnable"] == 1 for f in during), (
        len(during), ran_during)
    # ... and the loop kept ticking through it: at least 0.3 of the rate it kept just before (the flood's
    # frames take the guest's one CPU too; the host's load is the same for both)
    assert ran_during / (end - inj) >= 0.3 * ran_before / before_s, (ran_during, ran_before)
    tel = log["/ewb/telemetry"]
    t = tel.log_time * 1e-9
    late = tel["force_n"][t > end + 0.3]
    assert late.size > 0 and abs(late.mean() - FORCE) <= 0.05 * FORCE, (late.min(), late.max())
    if drv:
        # socketcan installs kernel receive filters (the DBC's rx IDs): the daemon never sees the flood
        assert drv["unknown_frames"] == 0, drv
        assert drv["rx_frames"] - drv["telemetry_frames"] - drv["status_frames"] <= 5, drv
