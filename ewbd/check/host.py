"""Checks of the host for the loop's real-time settings (loop.realtime): what the kernel permits and
how the CPUs are set up. Each reads only the ``Host`` it is given (/proc, /sys, /dev, getrlimit),
never the running system directly, and changes nothing.
"""
from __future__ import annotations

import os
import resource
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ewbd.check.base import Check, Result, Status
from ewbd.config import RealtimeParams

CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23  # <linux/capability.h>
GRANTS_RTPRIO = "ewbd.service grants both: CAP_SYS_NICE, LimitRTPRIO=90"
GRANTS_MEMLOCK = "ewbd.service grants both: CAP_IPC_LOCK, LimitMEMLOCK=infinity"
#: an idle state whose exit takes longer than this share of the period is a wake-up delay that counts
IDLE_EXIT_SHARE = 0.1


@dataclass(frozen=True)
class Host:
    """Where the host checks look: the roots of /proc, /sys and /dev and the rlimit call."""

    proc: Path = Path("/proc")
    sys: Path = Path("/sys")
    dev: Path = Path("/dev")
    getrlimit: Callable[[int], tuple[int, int]] = field(default=resource.getrlimit)

    def read(self, path: Path) -> str | None:
        try:
            return path.read_text().strip()
        except OSError:
            return None

    def capability(self, bit: int) -> bool:
        """Whether this process has capability ``bit`` in effect (/proc/self/status CapEff)."""
        status = self.read(self.proc / "self" / "status") or ""
        for line in status.splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> bit & 1)
        return False

    def permission(self, rlimit: int, rlimit_name: str, cap_bit: int, cap_name: str) -> tuple[int, bool, str]:
        """(the rlimit's soft value, whether the capability is in effect, both as text)."""
        soft, _hard = self.getrlimit(rlimit)
        cap = self.capability(cap_bit)
        return soft, cap, f"{rlimit_name} {_limit_text(soft)}, {cap_name} {'yes' if cap else 'no'}"

    @property
    def cpu_dir(self) -> Path:
        return self.sys / "devices" / "system" / "cpu"


def _limit_text(v: int) -> str:
    return "unlimited" if v == resource.RLIM_INFINITY else str(v)


def parse_cpu_list(text: str) -> set[int]:
    """A kernel CPU list ("0-2,5") as a set; empty text, empty set."""
    cpus: set[int] = set()
    for part in text.replace("\n", ",").split(","):
        part = part.strip()
        if not part:
            continue
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


class RtPriorityCheck(Check):
    """SCHED_FIFO for the loop thread: configured, and permitted (CAP_SYS_NICE or RLIMIT_RTPRIO)."""

    name = "rt.priority"

    def __init__(self, rt: RealtimeParams, host: Host):
        self.rt, self.host = rt, host

    def run(self) -> Result:
        soft, cap, have = self.host.permission(resource.RLIMIT_RTPRIO, "RLIMIT_RTPRIO", CAP_SYS_NICE, "CAP_SYS_NICE")
        figures = {"rlimit_rtprio": soft, "cap_sys_nice": cap, "sched_fifo_priority": self.rt.sched_fifo_priority}
        prio = self.rt.sched_fifo_priority
        if prio is None:
            return Result(Status.WARN, f"SCHED_OTHER: no real-time priority configured ({have})",
                          "SCHED_FIFO for the loop thread on a rig",
                          "set loop.realtime.sched_fifo_priority: 80 (needs CAP_SYS_NICE or an rtprio limit "
                          f">= 80; {GRANTS_RTPRIO})", figures)
        if cap or soft == resource.RLIM_INFINITY or soft >= prio:
            return Result(Status.OK, f"SCHED_FIFO {prio} permitted ({have})", f"rtprio >= {prio} or CAP_SYS_NICE",
                          figures=figures)
        return Result(Status.FAIL, f"SCHED_FIFO {prio} not permitted ({have}): the loop would run SCHED_OTHER",
                      f"rtprio >= {prio} or CAP_SYS_NICE",
                      f"run it as the service ({GRANTS_RTPRIO}), or raise the limit: `ulimit -r {prio}` / "
                      f"'USER - rtprio {prio}' in /etc/security/limits.d/", figures)


def _vm_size_bytes(host: Host) -> int | None:
    for line in (host.read(host.proc / "self" / "status") or "").splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return None


class MemlockCheck(Check):
    """loop.realtime.mlockall against RLIMIT_MEMLOCK / CAP_IPC_LOCK: mlockall locks every mapped
    page, so the limit must cover the process's whole address space (VmSize of this one, which
    has imported what the daemon imports, as a lower bound)."""

    name = "rt.memlock"

    def __init__(self, rt: RealtimeParams, host: Host):
        self.rt, self.host = rt, host

    def run(self) -> Result:
        soft, cap, have = self.host.permission(resource.RLIMIT_MEMLOCK, "RLIMIT_MEMLOCK", CAP_IPC_LOCK, "CAP_IPC_LOCK")
        vm = _vm_size_bytes(self.host)
        figures = {"rlimit_memlock_bytes": soft, "cap_ipc_lock": cap, "vm_size_bytes": vm,
                   "mlockall": self.rt.mlockall}
        if not self.rt.mlockall:
            return Result(Status.WARN, f"mlockall off ({have}): a page fault can stall a tick",
                          "memory locked for the loop on a rig",
                          "set loop.realtime.mlockall: true (needs CAP_IPC_LOCK or RLIMIT_MEMLOCK unlimited; "
                          f"{GRANTS_MEMLOCK})", figures)
        need = "unlimited or CAP_IPC_LOCK" + (f" (the process maps {vm / 2**20:.0f} MiB)" if vm else "")
        if cap or soft == resource.RLIM_INFINITY:
            return Result(Status.OK, f"mlockall permitted ({have})", need, figures=figures)
        if vm is not None and soft >= vm:
            return Result(Status.WARN, f"mlockall fits today ({have}, {vm / 2**20:.0f} MiB mapped)", need,
                          "with MCL_FUTURE an allocation past the limit fails: make RLIMIT_MEMLOCK unlimited "
                          "(LimitMEMLOCK=infinity)", figures)
        return Result(Status.FAIL, f"mlockall would fail ({have}): the loop runs with memory unlocked", need,
                      f"run it as the service ({GRANTS_MEMLOCK}), or `ulimit -l unlimited`", figures)


class GovernorCheck(Check):
    """The CPU frequency governor (cpufreq): anything but performance lets the clock drop between
    ticks, and each wake-up then runs slow."""

    name = "cpu.governor"

    def __init__(self, host: Host):
        self.host = host

    def run(self) -> Result:
        governors: dict[int, str] = {}
        for d in sorted(self.host.cpu_dir.glob("cpu[0-9]*")):
            g = self.host.read(d / "cpufreq" / "scaling_governor")
            if g is not None:
                governors[int(d.name[3:])] = g
        figures = {"governors": {str(k): v for k, v in governors.items()}}
        if not governors:
            return Result(Status.OK, "no cpufreq governor exposed (fixed clock, or a VM)", "performance",
                          figures=figures)
        slow = sorted(c for c, g in governors.items() if g != "performance")
        if not slow:
            return Result(Status.OK, f"performance on all {len(governors)} CPUs", "performance", figures=figures)
        names = ", ".join(sorted({governors[c] for c in slow}))
        return Result(Status.WARN, f"{names} on CPU {','.join(map(str, slow))}", "performance",
                      "`cpupower frequency-set -g performance` (or write performance to "
                      "/sys/devices/system/cpu/cpu*/cpufreq/scaling_governor)", figures)


class IsolationCheck(Check):
    """A CPU of the loop's own: isolcpus / nohz_full (the kernel command line, /sys .../isolated,
    .../nohz_full) against loop.realtime.cpu_affinity."""

    name = "cpu.isolation"

    def __init__(self, rt: RealtimeParams, host: Host):
        self.rt, self.host = rt, host

    def run(self) -> Result:
        cpu = self.host.cpu_dir
        isolated = parse_cpu_list(self.host.read(cpu / "isolated") or "")
        nohz = parse_cpu_list(self.host.read(cpu / "nohz_full") or "")
        cmdline = (self.host.read(self.host.proc / "cmdline") or "").split()
        kernel = " ".join(a for a in cmdline if a.split("=")[0] in ("isolcpus", "nohz_full", "rcu_nocbs")) or "none"
        pinned = set(self.rt.cpu_affinity or ())
        figures = {"isolated": sorted(isolated), "nohz_full": sorted(nohz), "cpu_affinity": sorted(pinned),
                   "kernel_args": kernel}
        have = f"isolated {_cpus(isolated)}, nohz_full {_cpus(nohz)} (kernel: {kernel})"
        if not pinned:
            remedy = (f"pin the loop to an isolated CPU: loop.realtime.cpu_affinity: [{min(isolated)}]" if isolated
                      else "give the loop a CPU of its own: isolcpus=1 nohz_full=1 on the kernel command line, "
                           "then loop.realtime.cpu_affinity: [1]")
            return Result(Status.WARN, f"loop not pinned; {have}", "the loop on an isolated CPU", remedy, figures)
        if pinned <= isolated:
            status = Status.OK if pinned <= nohz else Status.WARN
            return Result(status, f"loop on CPU {_cpus(pinned)}; {have}", "the loop on an isolated CPU",
                          "" if status is Status.OK else f"add nohz_full={_cpus(pinned)} (no timer tick on it)",
                          figures)
        return Result(Status.WARN, f"loop on CPU {_cpus(pinned)}, not isolated; {have}",
                      "the loop on an isolated CPU",
                      f"isolcpus={_cpus(pinned)} nohz_full={_cpus(pinned)} on the kernel command line", figures)


def _cpus(cpus: set[int]) -> str:
    return ",".join(map(str, sorted(cpus))) or "none"


class DmaLatencyCheck(Check):
    """Deep CPU idle states against the period: /dev/cpu_dma_latency (PM QoS) is what
    loop.realtime.cpu_dma_latency_us writes; the idle states' exit latencies say what it saves."""

    name = "cpu.dma_latency"

    def __init__(self, rt: RealtimeParams, rate_hz: float, host: Host):
        self.rt, self.period_us, self.host = rt, 1e6 / rate_hz, host

    def _deepest_exit_us(self) -> int | None:
        lat = [int(v) for p in self.host.cpu_dir.glob("cpu[0-9]*/cpuidle/state*/latency")
               if (v := self.host.read(p)) is not None and v.isdigit()]
        return max(lat) if lat else None

    def run(self) -> Result:
        dev = self.host.dev / "cpu_dma_latency"
        writable = dev.exists() and os.access(dev, os.W_OK)
        deepest = self._deepest_exit_us()
        want = self.rt.cpu_dma_latency_us
        figures = {"configured_us": want, "device_writable": writable, "deepest_idle_exit_us": deepest,
                   "period_us": self.period_us}
        idle = f"deepest idle state exits in {deepest} us" if deepest is not None else "no cpuidle states exposed"
        limit = f"idle exit <= {IDLE_EXIT_SHARE:.0%} of the period ({self.period_us * IDLE_EXIT_SHARE:g} us)"
        if want is not None:
            if writable:
                return Result(Status.OK, f"{want} us requested, {dev} writable; {idle}", limit, figures=figures)
            return Result(Status.FAIL, f"{want} us requested, but {dev} is "
                          + ("not writable" if dev.exists() else "missing") + f"; {idle}", limit,
                          "run as root or the service (or drop loop.realtime.cpu_dma_latency_us)", figures)
        if deepest is not None and deepest > self.period_us * IDLE_EXIT_SHARE:
            return Result(Status.WARN, f"not requested; {idle}", limit,
                          "set loop.realtime.cpu_dma_latency_us: 0 (no deep idle states while the loop runs)",
                          figures)
        return Result(Status.OK, f"not requested; {idle}", limit, figures=figures)
