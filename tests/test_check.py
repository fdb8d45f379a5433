"""`ewbd check`, the rig readiness check (issue 19 item 4): the fail path of every check.

Each check gets its environment through its constructor (the /proc, /sys and /dev roots, the ip
source, the probes, the driver it opens), so most tests hand it a made-up one: a tree under
tmp_path, recorded `ip -json` output (tests/data/ip-json/), scripted measurements. The timing
verdicts are judged against the figures they were given or, for the real runs, against what the
check itself measured: nothing here needs a fast or an idle machine. The vcan tests run in the
project's harness (a user-mode-Linux guest where the kernel has no CAN).
"""
from __future__ import annotations

import json
import os
import resource
import shlex
import shutil
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from ewbd.check.base import (Check, Figures, Record, Result, Status, exit_status, format_record, format_summary,
                             run_checks)
from ewbd.check.can import (CanBitrateCheck, CanInterfaceCheck, CanStateCheck, CanTxQueueCheck, DriverCheck,
                            LinkSnapshot)
from ewbd.check.files import ConfigCheck, LogDirectoryCheck, LogSpaceCheck
from ewbd.check.host import (CAP_IPC_LOCK, CAP_SYS_NICE, DmaLatencyCheck, GovernorCheck, Host, IsolationCheck,
                             MemlockCheck, RtPriorityCheck, parse_cpu_list)
from ewbd.check.iplink import IpCommand, IpUnavailable, parse_link
from ewbd.check.probes import Cyclictest, LoopRunFailed, TimerLoop, Wakeups, wakeups_of
from ewbd.check.service import ControlSocketCheck, ServiceRunningCheck
from ewbd.check.timing import (MAX_OVERRUN_SHARE, CyclictestCheck, RateCheck, TickCostCheck, WakeupCheck,
                               overrun_share)
from ewbd.config import load_config
from ewbd.drivers.socketcan import SocketCanDriver
from sim_backend.firmware_sim import FirmwareSim

from tests.harness.fixtures import vcan_env  # noqa: F401  (fixture)
from tests.harness.vcan import in_ci

ROOT = Path(__file__).resolve().parents[1]
IP_JSON = ROOT / "tests" / "data" / "ip-json"
EWBD = [sys.executable, "-m", "ewbd"]
OK, WARN, FAIL = Status.OK, Status.WARN, Status.FAIL


def cfg(*sets: str):
    return load_config(None, list(sets))[0]


RT = cfg().loop.realtime  # the default real-time settings (none of them set)


# ---------------------------------------------------------------- substitutes for the environment
class RecordedIp:
    """A LinkSource from tests/data/ip-json/ (an interface without a file does not exist)."""

    def __init__(self, **files: str):
        self.files = files

    def link(self, ifname: str):
        f = self.files.get(ifname)
        return None if f is None else parse_link((IP_JSON / f).read_text(), ifname)


class NoIp:
    def link(self, ifname: str):
        raise IpUnavailable("ip (iproute2) is not installed")


def make_host(tmp: Path, *, cap_eff: int = 0, rtprio=(0, 0), memlock=(65536, 65536), vm_kib: int = 400_000,
              governors=(), isolated: str = "", nohz_full: str | None = None, cmdline: str = "quiet",
              idle_latency_us=(), dma_device: bool = True) -> Host:
    """A made-up /proc, /sys, /dev under ``tmp`` and an rlimit function."""
    proc, sysfs, dev = tmp / "proc", tmp / "sys", tmp / "dev"
    (proc / "self").mkdir(parents=True)
    (proc / "self" / "status").write_text(f"Name:\tpython\nVmSize:\t{vm_kib} kB\nCapEff:\t{cap_eff:016x}\n")
    (proc / "cmdline").write_text(cmdline + "\n")
    cpu = sysfs / "devices" / "system" / "cpu"
    for i in range(max(2, len(governors))):
        (cpu / f"cpu{i}").mkdir(parents=True)
    for i, g in enumerate(governors):
        (cpu / f"cpu{i}" / "cpufreq").mkdir()
        (cpu / f"cpu{i}" / "cpufreq" / "scaling_governor").write_text(g + "\n")
    for j, lat in enumerate(idle_latency_us):
        d = cpu / "cpu0" / "cpuidle" / f"state{j}"
        d.mkdir(parents=True)
        (d / "latency").write_text(f"{lat}\n")
    (cpu / "isolated").write_text(isolated + "\n")
    if nohz_full is not None:
        (cpu / "nohz_full").write_text(nohz_full + "\n")
    dev.mkdir()
    if dma_device:
        (dev / "cpu_dma_latency").write_bytes(b"")
    limits = {resource.RLIMIT_RTPRIO: rtprio, resource.RLIMIT_MEMLOCK: memlock}
    return Host(proc=proc, sys=sysfs, dev=dev, getrlimit=limits.__getitem__)


class ScriptedWakeups:
    def __init__(self, p99_us: float, policy: str = "SCHED_OTHER"):
        self.p99_us, self.policy = p99_us, policy

    def measure(self, seconds: float) -> Wakeups:
        return Wakeups("scripted", self.policy, 1000, self.p99_us / 2, self.p99_us, 2 * self.p99_us, 0.0)


def summary(*, compute_p99=40.0, update_p99=15.0, overruns=0, ticks=3000, final_state="armed", fault_cause=None,
            armed_at=0.1, events=(), bytes_written=600_000) -> dict:
    """An `ewbd run --json` summary with the figures the checks read."""
    ev = [{"t_s": 0.0, "level": 2, "name": "state", "message": "disarmed: loop started"}]
    if armed_at is not None:
        ev.append({"t_s": armed_at, "level": 2, "name": "state", "message": "armed"})
    ev += list(events)
    return {"warnings": [], "events": ev, "logger": {"ticks_logged": ticks, "bytes_written": bytes_written},
            "loop": {"ticks": ticks, "ticks_executed": ticks - overruns, "overruns": overruns, "rate_hz": 1000.0,
                     "compute_us_p50": compute_p99 / 2, "compute_us_p99": compute_p99, "read_us_p99": compute_p99 / 2,
                     "update_us_p99": update_p99, "write_us_p99": 2.0, "lateness_us_p50": 10.0,
                     "lateness_us_p99": 50.0, "final_state": final_state, "fault_cause": fault_cause}}


class ScriptedLoop:
    """A LoopProbe that returns ``summaries[backend]`` and remembers what it was asked."""

    def __init__(self, **summaries: dict):
        self.summaries, self.calls = summaries, []

    def run(self, backend: str, seconds: float, extra_sets=()) -> dict:
        self.calls.append((backend, tuple(extra_sets)))
        return self.summaries[backend]


class FailingLoop:
    def run(self, backend: str, seconds: float, extra_sets=()) -> dict:
        raise LoopRunFailed(f"`ewbd run --backend {backend}` exit 3: no heartbeat (DRV_Status) from the driver")


def run_one(check: Check) -> Result:
    return run_checks([check])[0].result


# ---------------------------------------------------------------- the shape: records, needs, exit status
class _Boom(Check):
    name = "boom"

    def run(self) -> Result:
        raise ValueError("broken")


class _Fixed(Check):
    def __init__(self, name: str, status: Status, needs=()):
        self.name, self.status, self.needs = name, status, needs

    def run(self) -> Result:
        return Result(self.status, "v", "l", "r" if self.status is not OK else "")


def test_records_needs_and_exit_status():
    seen = []
    records = run_checks([_Fixed("a", OK), _Fixed("b", FAIL), _Fixed("c", OK, needs=("b",)), _Boom(),
                          _Fixed("d", WARN, needs=("a",))], on_record=seen.append)
    assert [r.name for r in seen] == ["a", "b", "c", "boom", "d"]
    by = {r.name: r.result for r in records}
    assert by["c"].status is FAIL and by["c"].value == "not measured" and "b" in by["c"].limit
    assert by["boom"].status is FAIL and "ValueError: broken" in by["boom"].value
    assert by["d"].status is WARN  # its need passed
    assert exit_status(records) == 1
    assert exit_status(run_checks([_Fixed("a", OK), _Fixed("w", WARN)])) == 0  # warnings allowed
    inf = Record("x", Result(FAIL, "v", "l", figures={"p99_us": float("inf"), "n": [float("nan"), 1.0]}))
    assert inf.as_dict()["figures"] == {"p99_us": None, "n": [None, 1.0]}  # strict JSON
    d = records[1].as_dict()
    assert set(d) == {"name", "status", "value", "limit", "remedy", "figures"} and d["status"] == "fail"
    line = format_record(records[1])
    assert line.startswith("fail") and "[limit: l]" in line and line.endswith("-> r") and "\n" not in line
    assert "1 ok" in format_summary(records[:1]) and "exit 1" in format_summary(records)


# ---------------------------------------------------------------- bad input: one line, exit 2
def _refused(args, tmp_path, fragment):
    before = set(tmp_path.iterdir())
    p = subprocess.run(EWBD + ["check", *args], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0] and p.stdout == "", p.stderr
    assert set(tmp_path.iterdir()) == before


@pytest.mark.parametrize("args, fragment", [
    (["--config", "nan.yaml"], "'controller.kp': must be a finite number"),
    (["--set", "loop.rate_hz=50000"], "'loop.rate_hz'"),
    (["--set", "loop.no_such_key=1"], "config key 'loop.no_such_key': unknown key"),
    (["--seconds", "0"], "--seconds 0: must be a finite number"),
    (["--seconds", "nan"], "--seconds nan: must be a finite number"),
    (["--backend", "nope"], "--backend nope: unknown (available:"),
    (["--backend", "vcan", "--set", "can.telemetry_timeout_s=0.001"], "can.telemetry_timeout_s 0.001 s is shorter"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, fragment):
    (tmp_path / "nan.yaml").write_text("controller:\n  kp: .nan\n")
    _refused(args, tmp_path, fragment)


def test_help_documents_the_exit_statuses():
    p = subprocess.run(EWBD + ["check", "--help"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0
    for line in ("0  nothing failed (warnings allowed)", "1  a check failed", "2  bad input"):
        assert line in p.stdout
    for opt in ("--config", "--set", "--backend", "--channel", "--seconds", "--json"):
        assert opt in p.stdout


# ---------------------------------------------------------------- config
def test_config_warnings_are_a_warning():
    c = cfg("plant.brake_factor_warn_above=1.0")
    r = run_one(ConfigCheck("x.yaml", ("plant.brake_factor_warn_above=1.0",), list(c.plant.warnings())))
    assert r.status is WARN and "brake factor" in r.value and "with 1 --set" in r.value
    assert run_one(ConfigCheck("defaults", (), [])).status is OK


# ---------------------------------------------------------------- RT limits and the CPUs
def test_rt_priority_not_permitted_fails(tmp_path):
    rt = cfg("loop.realtime.sched_fifo_priority=80").loop.realtime
    r = run_one(RtPriorityCheck(rt, make_host(tmp_path, cap_eff=0, rtprio=(0, 0))))
    assert r.status is FAIL and "SCHED_FIFO 80 not permitted" in r.value and "RLIMIT_RTPRIO 0" in r.value
    assert "ulimit -r 80" in r.remedy
    assert run_one(RtPriorityCheck(rt, make_host(tmp_path / "a", rtprio=(90, 90)))).status is OK
    assert run_one(RtPriorityCheck(rt, make_host(tmp_path / "b", cap_eff=1 << CAP_SYS_NICE))).status is OK
    unset = run_one(RtPriorityCheck(cfg().loop.realtime, make_host(tmp_path / "c")))
    assert unset.status is WARN and "sched_fifo_priority: 80" in unset.remedy


def test_memlock_below_the_address_space_fails(tmp_path):
    rt = cfg("loop.realtime.mlockall=true").loop.realtime
    r = run_one(MemlockCheck(rt, make_host(tmp_path, memlock=(65536, 65536), vm_kib=400_000)))
    assert r.status is FAIL and "mlockall would fail" in r.value and "RLIMIT_MEMLOCK 65536" in r.value
    inf = (resource.RLIM_INFINITY, resource.RLIM_INFINITY)
    assert run_one(MemlockCheck(rt, make_host(tmp_path / "a", memlock=inf))).status is OK
    assert run_one(MemlockCheck(rt, make_host(tmp_path / "b", cap_eff=1 << CAP_IPC_LOCK))).status is OK
    fits = run_one(MemlockCheck(rt, make_host(tmp_path / "d", memlock=(2**30, 2**30), vm_kib=400_000)))
    assert fits.status is WARN and "LimitMEMLOCK=infinity" in fits.remedy
    assert run_one(MemlockCheck(cfg().loop.realtime, make_host(tmp_path / "c"))).status is WARN  # mlockall off


def test_governor_other_than_performance_warns(tmp_path):
    r = run_one(GovernorCheck(make_host(tmp_path, governors=("performance", "powersave"))))
    assert r.status is WARN and "powersave on CPU 1" in r.value and "cpupower" in r.remedy
    assert run_one(GovernorCheck(make_host(tmp_path / "a", governors=("performance",) * 2))).status is OK
    assert run_one(GovernorCheck(make_host(tmp_path / "b"))).status is OK  # no cpufreq: nothing to change


def test_isolation(tmp_path):
    pinned = cfg("loop.realtime.cpu_affinity=[1]").loop.realtime
    r = run_one(IsolationCheck(pinned, make_host(tmp_path, isolated="")))
    assert r.status is WARN and "not isolated" in r.value and "isolcpus=1" in r.remedy
    ok = run_one(IsolationCheck(pinned, make_host(tmp_path / "a", isolated="1", nohz_full="1",
                                                  cmdline="quiet isolcpus=1 nohz_full=1")))
    assert ok.status is OK and "isolcpus=1 nohz_full=1" in ok.value
    free = run_one(IsolationCheck(cfg().loop.realtime, make_host(tmp_path / "b", isolated="2-3")))
    assert free.status is WARN and "cpu_affinity: [2]" in free.remedy
    assert parse_cpu_list("0-2,5\n") == {0, 1, 2, 5} and parse_cpu_list("") == set()


def test_dma_latency(tmp_path):
    want = cfg("loop.realtime.cpu_dma_latency_us=0").loop.realtime
    r = run_one(DmaLatencyCheck(want, 1000.0, make_host(tmp_path, dma_device=False)))
    assert r.status is FAIL and "missing" in r.value
    deep = run_one(DmaLatencyCheck(cfg().loop.realtime, 1000.0, make_host(tmp_path / "a", idle_latency_us=(0, 2, 250))))
    assert deep.status is WARN and "250 us" in deep.value and "cpu_dma_latency_us: 0" in deep.remedy
    shallow = run_one(DmaLatencyCheck(cfg().loop.realtime, 1000.0, make_host(tmp_path / "b", idle_latency_us=(0, 2))))
    assert shallow.status is OK


# ---------------------------------------------------------------- timing
def test_wakeup_later_than_the_period_fails():
    fig = Figures()
    r = run_one(WakeupCheck(ScriptedWakeups(1500.0), RT, 1000.0, 1.0, fig))
    assert r.status is FAIL and "p99 1500 us" in r.value and fig.wakeup_us_p99 == 1500.0
    assert run_one(WakeupCheck(ScriptedWakeups(600.0), RT, 1000.0, 1.0, Figures())).status is WARN
    assert run_one(WakeupCheck(ScriptedWakeups(100.0), RT, 1000.0, 1.0, Figures())).status is OK


def test_the_bare_timer_loop_measures_this_machine():
    """The real timer thread: its figures are ordered and count every deadline (however late)."""
    w = TimerLoop(cfg().loop.realtime, 1000.0).measure(0.2)
    assert w.samples == 200 and w.policy == "SCHED_OTHER"
    assert 0 <= w.p50_us <= w.p99_us <= w.max_us and 0 <= w.late_share <= 1
    assert sys.getswitchinterval() == pytest.approx(0.005)  # the process setting is given back
    late = wakeups_of(np.array([10.0, 20.0, 2000.0, 30.0]), 1000.0, "x", "SCHED_OTHER")
    assert late.late_share == 0.25 and late.max_us == 2000.0


def _fake_exe(tmp_path: Path, name: str, script: str) -> str:
    exe = tmp_path / name
    exe.write_text("#!/bin/sh\n" + script)
    exe.chmod(0o755)
    return str(exe)


def test_cyclictest_missing_or_failing(tmp_path):
    rt = cfg().loop.realtime
    wake = WakeupCheck(ScriptedWakeups(50.0), rt, 1000.0, 0.2, Figures())
    missing = run_one(CyclictestCheck(Cyclictest(exe=None), wake, rt, 1000.0, 0.2))
    assert missing.status is OK and "not installed" in missing.value
    broken = _fake_exe(tmp_path, "cyclictest", "echo 'mlockall failed: Cannot allocate memory'\nexit 1\n")
    r = run_one(CyclictestCheck(Cyclictest(exe=broken), wake, rt, 1000.0, 0.2))
    assert r.status is WARN and "mlockall failed" in r.value


def test_cyclictest_where_installed():
    exe = shutil.which("cyclictest")
    if exe is None:
        if in_ci():
            pytest.fail("cyclictest (rt-tests, .ci/apt-packages.txt) missing in CI")
        pytest.skip("cyclictest not installed (apt-get install rt-tests)")
    w = Cyclictest(exe).measure(0.3, 1000, "SCHED_OTHER", None, None, default_system=True)
    assert w.samples == 300 and 0 <= w.p50_us <= w.p99_us and w.policy == "SCHED_OTHER"


def test_tick_cost_of_a_loop_that_does_not_run_fails():
    r = run_one(TickCostCheck(FailingLoop(), "sim", RT, 1000.0, 1.0, Figures()))
    assert r.status is FAIL and "the loop did not run" in r.value and "no heartbeat" in r.value


def test_tick_cost_judged_against_the_period():
    fig = Figures()
    r = run_one(TickCostCheck(ScriptedLoop(sim=summary(compute_p99=1200.0)), "sim", RT, 1000.0, 1.0, fig))
    assert r.status is FAIL and "p99 1200 us" in r.value and "a lower loop.rate_hz" in r.remedy
    assert fig.tick_us_p99 == 1200.0 and fig.log_bytes_per_s == pytest.approx(600_000 / 3.0)
    faulted = run_one(TickCostCheck(ScriptedLoop(sim=summary(final_state="fault", fault_cause="overruns: 50 in a row")),
                                    "sim", RT, 1000.0, 1.0, Figures()))
    assert faulted.status is FAIL and "the loop faulted: overruns: 50 in a row" in faulted.value
    never = run_one(TickCostCheck(ScriptedLoop(sim=summary(final_state="disarmed", armed_at=None)),
                                  "sim", RT, 1000.0, 1.0, Figures()))
    assert never.status is WARN and "never armed" in never.value
    assert run_one(TickCostCheck(ScriptedLoop(sim=summary()), "sim", RT, 1000.0, 1.0, Figures())).status is OK


def test_on_the_rig_the_loop_runs_disarmed_and_the_update_comes_from_the_model():
    probe = ScriptedLoop(socketcan=summary(compute_p99=30.0, final_state="disarmed", armed_at=None),
                         sim=summary(update_p99=12.0))
    fig = Figures()
    r = run_one(TickCostCheck(probe, "socketcan", RT, 1000.0, 1.0, fig))
    assert probe.calls == [("socketcan", ("loop.auto_arm=false",)), ("sim", ("loop.auto_arm=true",))]
    assert r.status is OK and fig.tick_us_p99 == 42.0 and "disarmed on the bus" in r.value


def test_overrun_share_counts_from_arming():
    early = [{"t_s": 0.01, "level": 3, "name": "overrun", "message": "tick 0 overran"}]
    late = [{"t_s": 1.0 + i * 0.01, "level": 3, "name": "overrun", "message": "x"} for i in range(10)]
    s = summary(overruns=11, ticks=1100, armed_at=0.1, events=early + late)
    assert overrun_share(s, 1000.0) == pytest.approx(10 / 1000)


@pytest.mark.parametrize("tick, wake, share, status", [
    (700.0, 400.0, 0.0, FAIL),      # the period cannot hold the tick and the wake-up
    (100.0, 100.0, 0.05, FAIL),     # margin, but the loop itself overran 5 % (the gate's 1 %)
    (500.0, 400.0, 0.0, WARN),      # 10 % headroom
    (100.0, 100.0, 0.002, WARN),    # some overruns
    (100.0, 100.0, 0.0, OK),
])
def test_rate_margin(tick, wake, share, status):
    r = run_one(RateCheck(RT, 1000.0, 100.0, Figures(wakeup_us_p99=wake, tick_us_p99=tick, overrun_share=share)))
    assert r.status is status, r
    assert r.figures["margin_us"] == pytest.approx(1000.0 - tick - wake)
    if tick + wake > 1000.0:
        assert "loop.rate_hz <= 727" in r.remedy  # (1 - 20 %) / 1100 us


def test_remedies_leave_out_what_the_config_already_sets():
    full = cfg("loop.realtime.sched_fifo_priority=80", "loop.realtime.cpu_affinity=[1]",
               "loop.realtime.cpu_dma_latency_us=0").loop.realtime
    r = run_one(RateCheck(full, 1000.0, 100.0, Figures(wakeup_us_p99=600.0, tick_us_p99=600.0, overrun_share=0.0)))
    assert r.status is FAIL and "sched_fifo_priority" not in r.remedy and "loop.rate_hz <= 667" in r.remedy
    assert "every real-time setting is in" in r.remedy
    none = run_one(RateCheck(RT, 1000.0, 100.0, Figures(wakeup_us_p99=600.0, tick_us_p99=600.0, overrun_share=0.0)))
    assert none.remedy.startswith("SCHED_FIFO: loop.realtime.sched_fifo_priority: 80; loop.rate_hz <= 667")


def test_rate_not_measured_fails():
    assert run_one(RateCheck(RT, 1000.0, 100.0, Figures(wakeup_us_p99=10.0))).status is FAIL
    assert MAX_OVERRUN_SHARE == 0.01


# ---------------------------------------------------------------- CAN: recorded ip output
def test_missing_interface_fails_with_the_command_that_makes_it():
    snap = LinkSnapshot(RecordedIp(), "can0")
    r = run_one(CanInterfaceCheck(snap, 1_000_000))
    assert r.status is FAIL and r.value == "can0 does not exist"
    assert r.remedy == ("connect the CAN adapter (its kernel driver makes the interface), then "
                             "ip link set can0 up type can bitrate 1000000")
    records = run_checks([CanInterfaceCheck(snap, 1_000_000), CanBitrateCheck(snap, 1_000_000), CanStateCheck(snap)])
    assert [r.result.value for r in records[1:]] == ["not measured"] * 2


@pytest.mark.parametrize("files, status, fragment", [
    (dict(vcan0="vcan0-down.json"), FAIL, "vcan0 (vcan) is down"),
    (dict(vcan0="vcan0-up.json"), OK, "vcan0 (vcan) up"),
])
def test_interface_up_or_down(files, status, fragment):
    r = run_one(CanInterfaceCheck(LinkSnapshot(RecordedIp(**files), "vcan0"), 1_000_000))
    assert r.status is status and fragment in r.value


def test_interface_without_ip_falls_back_to_sysfs(tmp_path):
    (tmp_path / "can0").mkdir()
    (tmp_path / "can0" / "flags").write_text("0x40\n")  # not up
    r = run_one(CanInterfaceCheck(LinkSnapshot(NoIp(), "can0"), 1_000_000, sys_class_net=str(tmp_path)))
    assert r.status is FAIL and "is down" in r.value
    (tmp_path / "can0" / "flags").write_text("0x41\n")
    r = run_one(CanInterfaceCheck(LinkSnapshot(NoIp(), "can0"), 1_000_000, sys_class_net=str(tmp_path)))
    assert r.status is WARN and "not installed" in r.value


def test_bitrate_mismatch_fails():
    r = run_one(CanBitrateCheck(LinkSnapshot(RecordedIp(can0="can0-500k.json"), "can0"), 1_000_000))
    assert r.status is FAIL and r.value.startswith("500000 bit/s") and "bitrate 1000000" in r.remedy
    ok = run_one(CanBitrateCheck(LinkSnapshot(RecordedIp(can0="can0-ok.json"), "can0"), 1_000_000))
    assert ok.status is OK and "sample point 0.875" in ok.value
    assert run_one(CanBitrateCheck(LinkSnapshot(RecordedIp(vcan0="vcan0-up.json"), "vcan0"), 1_000_000)).status is OK


@pytest.mark.parametrize("file, status, fragments", [
    ("can0-bus-off.json", FAIL, ("BUS-OFF (error counters tx 248, rx 0)", "bus off 1", "restart-ms 0")),
    ("can0-error-passive.json", FAIL, ("ERROR-PASSIVE (error counters tx 128", "error passive 1")),
    ("can0-down.json", FAIL, ("STOPPED",)),
    ("can0-ok.json", OK, ("ERROR-ACTIVE (error counters tx 0, rx 0), no errors since up",)),
    ("vcan0-up.json", OK, ("no controller state (vcan)",)),
])
def test_error_state_and_counters(file, status, fragments):
    name = file.split("-")[0]
    r = run_one(CanStateCheck(LinkSnapshot(RecordedIp(**{name: file}), name)))
    assert r.status is status, r
    for f in fragments:
        assert f in r.value, r.value
    if status is FAIL:
        assert "termination" in r.remedy


def test_short_transmit_queue_warns():
    r = run_one(CanTxQueueCheck(LinkSnapshot(RecordedIp(can0="can0-txqlen10.json"), "can0")))
    assert r.status is WARN and r.value.startswith("10 frames") and "txqueuelen 64" in r.remedy
    assert run_one(CanTxQueueCheck(LinkSnapshot(RecordedIp(can0="can0-ok.json"), "can0"))).status is OK


def test_the_real_ip_command():
    """iproute2 is in .ci/apt-packages.txt: its output for an interface that is not there, and for lo."""
    ip = IpCommand()
    if ip.exe is None:
        pytest.fail("ip (iproute2) not installed: .ci/apt-packages.txt lists it")
    assert ip.link("ewbdnone0") is None
    lo = ip.link("lo")
    assert lo["ifname"] == "lo" and "UP" in lo["flags"]
    with pytest.raises(IpUnavailable, match="/nonexistent/ip"):
        IpCommand(exe="/nonexistent/ip").link("lo")


# ---------------------------------------------------------------- the driver board (python-can's virtual bus)
def _driver_config(heartbeat_wait_s: float = 10.0):
    # the board's own timing is not what these tests judge: timeouts a loaded machine's threads meet
    return cfg(f"can.heartbeat_wait_s={heartbeat_wait_s}", "can.heartbeat_timeout_s=2.0",
               "can.telemetry_timeout_s=1.0")


def _opener(config, channel):
    def open_driver():
        d = SocketCanDriver(config, channel=channel, interface="virtual")
        d.open()
        return d
    return open_driver


class _Board:
    """The firmware-sim stepping in a thread on a virtual channel."""

    def __init__(self, config, channel, fault: str | None = None):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.sim = FirmwareSim(config, self.bus, 200.0)
        if fault:
            self.sim.latch(fault)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._pump, daemon=True)

    def _pump(self):
        t0 = time.monotonic()
        while not self.stop.is_set():
            self.sim.step(time.monotonic() - t0)
            time.sleep(self.sim.dt_s)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()
        self.bus.shutdown()


def test_a_driver_that_does_not_answer_fails():
    c = _driver_config(heartbeat_wait_s=0.5)
    chan = f"ewbcheck-{time.monotonic_ns()}"
    r = run_one(DriverCheck(_opener(c, chan), c.can, window_s=0.2))
    assert r.status is FAIL and "no heartbeat (DRV_Status)" in r.value and "ewbd firmware-sim" in r.remedy


def test_a_driver_that_answers():
    c = _driver_config()
    chan = f"ewbcheck-{time.monotonic_ns()}"
    with _Board(c, chan):
        r = run_one(DriverCheck(_opener(c, chan), c.can, window_s=0.3))
    assert r.status is OK, r
    assert r.figures["firmware_version"] is not None and r.figures["telemetry_frames"] > 0


def test_a_driver_with_a_latched_fault_fails_and_names_the_reset():
    c = _driver_config()
    chan = f"ewbcheck-{time.monotonic_ns()}"
    with _Board(c, chan, fault="CmdTimeout"):
        r = run_one(DriverCheck(_opener(c, chan), c.can, window_s=0.3))
    assert r.status is FAIL and "fault bits set: CmdTimeout" in r.value and "ewbctl reset" in r.remedy


# ---------------------------------------------------------------- logs
def test_unwritable_log_directory_fails(tmp_path):
    # sysfs refuses new files even to root (the suite runs as root in CI, where a chmod would not do)
    r = run_one(LogDirectoryCheck(Path("/sys/kernel/ewbd-check-logs")))
    assert r.status is FAIL and "not writable (nor can it be made in /sys/kernel)" in r.value
    (tmp_path / "afile").write_text("")
    r = run_one(LogDirectoryCheck(tmp_path / "afile" / "logs"))
    assert r.status is FAIL and "is not a directory" in r.value and "logging.directory" in r.remedy
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
        assert run_one(LogDirectoryCheck(ro)).status is FAIL
    assert run_one(LogDirectoryCheck(tmp_path)).status is OK
    made = run_one(LogDirectoryCheck(tmp_path / "new" / "logs"))
    assert made.status is OK and "does not exist yet" in made.value and not (tmp_path / "new").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"] + (["ro"] if os.geteuid() != 0 else [])


def _usage(free: float):
    return lambda path: (2 * 10**12, 2 * 10**12 - int(free), int(free))


def test_log_space(tmp_path):
    rate = 400_000.0  # bytes per second of run
    small = run_one(LogSpaceCheck(tmp_path, 20.0, Figures(log_bytes_per_s=rate), disk_usage=_usage(5e9)))
    assert small.status is FAIL and "3 h of logging" in small.value and "log_keep_gb" in small.remedy
    mid = run_one(LogSpaceCheck(tmp_path, 20.0, Figures(log_bytes_per_s=rate), disk_usage=_usage(15e9)))
    assert mid.status is WARN and "fills before" in mid.value
    unknown = run_one(LogSpaceCheck(tmp_path, 20.0, Figures(), disk_usage=_usage(5e9)))
    assert unknown.status is WARN and "not measured" in unknown.value
    assert run_one(LogSpaceCheck(tmp_path, 20.0, Figures(), disk_usage=_usage(25e9))).status is OK
    (tmp_path / "ewbd-20250101T000000Z.mcap").write_bytes(b"\0" * 1000)  # the service's own logs are room
    kept = run_one(LogSpaceCheck(tmp_path, 1e-6, Figures(), disk_usage=_usage(0)))
    assert kept.status is OK and kept.figures["ewbd_logs_bytes"] == 1000


# ---------------------------------------------------------------- the control socket
def test_a_running_service_blocks_the_bus_checks(tmp_path):
    path = str(tmp_path / "control.sock")
    assert run_one(ServiceRunningCheck(path, on_bus=True)).status is OK
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(path)
    srv.listen(1)
    try:
        r = run_one(ServiceRunningCheck(path, on_bus=True))
        assert r.status is FAIL and "systemctl stop ewbd" in r.remedy
        assert run_one(ServiceRunningCheck(path, on_bus=False)).status is WARN
    finally:
        srv.close()
    assert run_one(ServiceRunningCheck(path, on_bus=True)).status is OK  # a stale socket file: nobody answers


def test_control_socket_directory_and_group(tmp_path):
    r = run_one(ControlSocketCheck(str(tmp_path / "control.sock"), "ewbd-no-such-group"))
    assert r.status is FAIL and "group 'ewbd-no-such-group' does not exist" in r.value and "groupadd" in r.remedy
    missing = run_one(ControlSocketCheck(str(tmp_path / "run" / "control.sock"), None))
    assert missing.status is WARN and "does not exist" in missing.value and "mkdir -p" in missing.remedy
    (tmp_path / "afile").write_text("")
    assert run_one(ControlSocketCheck(str(tmp_path / "afile" / "control.sock"), None)).status is FAIL
    ok = run_one(ControlSocketCheck(str(tmp_path / "control.sock"), str(os.getgid())))
    assert ok.status is OK and "writable" in ok.value


# ---------------------------------------------------------------- end to end: `ewbd check` on this machine
def _check(args, cwd, timeout=600):
    p = subprocess.run(EWBD + ["check", *args, "--json"], capture_output=True, text=True, cwd=cwd, timeout=timeout)
    assert p.returncode in (0, 1), (p.returncode, p.stderr)
    records = json.loads(p.stdout)
    by = {r["name"]: r for r in records}
    assert p.returncode == (1 if any(r["status"] == "fail" for r in records) else 0)
    return p, by


def _rate_is_consistent(rate: dict) -> None:
    """The verdict follows from the figures the check measured, whatever this machine's speed."""
    f = rate["figures"]
    assert f["margin_us"] == pytest.approx(f["period_us"] - f["tick_us_p99"] - f["wakeup_us_p99"])
    failed = f["margin_us"] <= 0 or f["overrun_share"] > MAX_OVERRUN_SHARE
    assert (rate["status"] == "fail") == failed, rate


def test_ewbd_check_on_the_model(tmp_path):
    p, by = _check(["--seconds", "1", "--set", f"logging.directory={tmp_path / 'logs'}"], tmp_path)
    assert list(by)[:2] == ["config", "service.running"] and "can.interface" not in by
    for name in ("rt.priority", "rt.memlock", "cpu.governor", "cpu.isolation", "cpu.dma_latency", "timing.wakeup",
                 "timing.cyclictest", "timing.tick", "timing.rate", "log.directory", "log.space", "service.socket"):
        assert by[name]["status"] in ("ok", "warn", "fail") and by[name]["value"] and by[name]["limit"]
    tick = by["timing.tick"]["figures"]
    assert tick["ticks"] > 0 and tick["compute_us_p50"] <= tick["compute_us_p99"] and tick["log_bytes_per_s"] > 0
    assert by["timing.wakeup"]["figures"]["samples"] == 1000
    _rate_is_consistent(by["timing.rate"])
    assert by["log.directory"]["status"] == "ok" and not (tmp_path / "logs").exists()  # nothing left behind
    assert sorted(os.listdir(tmp_path)) == []


def test_an_impossible_rate_fails(tmp_path):
    """The top of the allowed range (config: loop.rate_hz <= 20 kHz, 50 us): a Python tick and its
    wake-up do not fit in it, and the loop itself overruns."""
    p, by = _check(["--seconds", "1", "--set", "loop.rate_hz=20000"], tmp_path)
    rate = by["timing.rate"]
    assert rate["status"] == "fail" and p.returncode == 1, rate
    _rate_is_consistent(rate)
    assert "SCHED_FIFO" in rate["remedy"]


def test_the_text_output(tmp_path):
    p = subprocess.run(EWBD + ["check", "--seconds", "0.3", "--backend", "vcan", "--channel", "ewbdnone0"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=600)
    lines = p.stdout.strip().splitlines()
    assert p.returncode == 1 and lines[0].startswith("ewbd check: backend vcan, loop.rate_hz 1000")
    iface = next(ln for ln in lines if " can.interface " in ln)
    assert iface.startswith("fail") and "ewbdnone0 does not exist" in iface and "[limit: exists and up]" in iface
    for name in ("can.bitrate", "can.state", "can.txqueuelen", "can.driver", "timing.tick"):
        assert any(ln.startswith("fail") and f" {name} " in ln and "not measured" in ln for ln in lines), name
    assert lines[-1].endswith("not ready (exit 1)")


# ---------------------------------------------------------------- over vcan (native, or the user-mode-Linux guest)
# the guest has one slow CPU: its rate and timeouts are test_vcan_e2e's (200 Hz, 0.25 s / 0.5 s), and
# only the CAN lines are judged there (its timing is the guest's, not a rig's)
GUEST_SETS = ["loop.rate_hz=200", "can.telemetry_timeout_s=0.5", "can.heartbeat_timeout_s=1.0"]


def test_ewbd_check_over_vcan(vcan_env, tmp_path):  # noqa: F811
    sets = " ".join(f"--set {s}" for s in GUEST_SETS)
    fw = f"{sys.executable} -m ewbd firmware-sim --channel vcan0 --rate 200 --set can.command_timeout_s=0.5"
    check = f"{sys.executable} -m ewbd check --backend vcan --channel vcan0 --seconds 0.5 --json {sets}"
    script = f"""
        cd {shlex.quote(str(tmp_path))}
        {check} --set can.heartbeat_wait_s=2 > no-board.json 2> no-board.err; echo "no-board=$?"
        {fw} 2> fw.err & FW=$!
        {check} --set can.heartbeat_wait_s=30 > board.json 2> board.err; echo "board=$?"
        kill -TERM $FW; wait $FW
        exit 0
    """
    cp = vcan_env.run_script(script, timeout_s=400, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    err = {n: (tmp_path / n).read_text() if (tmp_path / n).exists() else ""
           for n in ("no-board.err", "board.err", "fw.err")}
    print(f"\n[check/{vcan_env.kind}] {vcan_env.last_run_s:.1f} s; {cp.stdout.strip()}\n{err}")
    assert cp.returncode == 0, (cp.stdout, cp.stderr, err)
    status = dict(kv.split("=") for kv in cp.stdout.split() if "=" in kv)

    no_board = {r["name"]: r for r in json.loads((tmp_path / "no-board.json").read_text())}
    assert status["no-board"] == "1"
    assert no_board["can.interface"]["status"] == "ok" and "vcan0 (vcan) up" in no_board["can.interface"]["value"]
    assert no_board["can.driver"]["status"] == "fail" and "no heartbeat" in no_board["can.driver"]["value"]
    assert no_board["timing.tick"]["value"] == "not measured"

    board = {r["name"]: r for r in json.loads((tmp_path / "board.json").read_text())}
    assert board["can.interface"]["status"] == "ok" and board["can.bitrate"]["status"] == "ok"
    assert board["can.driver"]["status"] == "ok", board["can.driver"]
    assert board["timing.tick"]["value"] != "not measured" and board["timing.tick"]["figures"]["ticks"] > 0
    assert status["board"] == ("1" if any(r["status"] == "fail" for r in board.values()) else "0")
