"""Real-time settings: the loop thread's and its process's, and the lower priority of the helper
processes that must never compete with it (the MCAP writer, the live view). Rule: each setting is
applied, or reported with why not; none raises."""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import os
import struct
import sys

MCL_CURRENT, MCL_FUTURE = 1, 2
#: how long another thread of the process may keep the GIL once the loop thread wants it (woken
#: from its sleep): CPython's default is 5 ms, five periods at 1 kHz.  The other threads (status
#: line, event printer, notify, control server) wake rarely and hold it briefly, so forcing a
#: switch this often costs them next to nothing.
SWITCH_INTERVAL_S = 100e-6


def _why(exc: OSError) -> str:
    if exc.errno == errno.EPERM:
        return "not permitted (needs root, CAP_SYS_NICE or an rtprio limit)"
    return exc.strerror or str(exc)


PR_SET_TIMERSLACK = 29


#: the loop thread's time slice under the fair scheduler (SCHED_OTHER).  Linux's EEVDF scheduler
#: (6.6+) gives a waking thread the CPU at once only if its virtual deadline -- vruntime plus its
#: slice -- is earlier than the running one's: with the default 2.8-3 ms slice a loop that wakes
#: on a busy CPU can wait a whole slice of another task (p99 lateness in ms).  A short slice
#: (sched_attr.sched_runtime, honoured since 6.12; the kernel clamps it to 0.1-100 ms) makes
#: the loop's deadline near, so it preempts on wake-up, without any privilege.
FAIR_SLICE_NS = 100_000
_SYS_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}
_SCHED_ATTR = struct.Struct("<IIqiIQQQ")  # size, policy, flags, nice, priority, runtime, deadline, period


def _set_fair_slice(libc, slice_ns: int) -> str | None:
    """The calling thread's fair-scheduler slice; why not, if it could not be set."""
    nr = _SYS_SCHED_SETATTR.get(os.uname().machine)
    if nr is None:
        return f"no sched_setattr number known for {os.uname().machine}"
    attr = ctypes.create_string_buffer(_SCHED_ATTR.pack(_SCHED_ATTR.size, os.SCHED_OTHER, 0, os.nice(0), 0,
                                                        slice_ns, 0, 0))
    if libc.syscall(nr, 0, attr, 0) != 0:
        return os.strerror(ctypes.get_errno())
    return None


def apply_thread_settings(rt) -> list[str]:
    """Apply SCHED_FIFO and CPU affinity to the calling thread. Returns one warning per setting not applied."""
    warnings = []
    # the default 50 us timer slack of a normal thread would add up to 50 us to every wake-up
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) != 0:
        warnings.append(f"realtime: timer slack not reduced: {os.strerror(ctypes.get_errno())}")
    if rt.sched_fifo_priority is not None:
        try:
            # pid 0 on Linux is the calling thread: the loop thread only, not the process
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt.sched_fifo_priority))
        except OSError as exc:
            warnings.append(f"realtime: SCHED_FIFO priority {rt.sched_fifo_priority} not applied: {_why(exc)}")
    if os.sched_getscheduler(0) == os.SCHED_OTHER:  # no SCHED_FIFO asked for, or not permitted
        why = _set_fair_slice(libc, FAIR_SLICE_NS)
        if why is not None:
            warnings.append(f"realtime: fair-scheduler slice {FAIR_SLICE_NS // 1000} us not applied: {why}")
    if rt.cpu_affinity is not None:
        try:
            os.sched_setaffinity(0, set(rt.cpu_affinity))
        except (OSError, ValueError) as exc:
            warnings.append(f"realtime: CPU affinity {rt.cpu_affinity} not applied: "
                            f"{_why(exc) if isinstance(exc, OSError) else exc}")
    return warnings


_held: list[int] = []  # file descriptors held open for the process's lifetime


def apply_process_settings(rt) -> list[str]:
    warnings = []
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    if rt.cpu_dma_latency_us is not None:
        try:
            fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(fd, int(rt.cpu_dma_latency_us).to_bytes(4, "little"))
            _held.append(fd)  # the PM QoS request lasts while the file is open
        except OSError as exc:
            warnings.append(f"realtime: cpu_dma_latency {rt.cpu_dma_latency_us} us not applied: {_why(exc)}")
    if rt.mlockall:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            err = ctypes.get_errno()
            why = "not permitted (needs CAP_IPC_LOCK or RLIMIT_MEMLOCK)" if err in (errno.EPERM, errno.ENOMEM) \
                else os.strerror(err)
            warnings.append(f"realtime: mlockall not applied: {why}")
    return warnings


#: the helper processes' nice value: a CFS weight ~1/10 of the loop's; see lower_priority
HELPER_NICE = 10


def lower_priority() -> str | None:
    """The calling process never competes with the loop: nice HELPER_NICE (any user may lower its own).

    At SCHED_OTHER a waking loop thread then preempts the helper at once, and at equal demand
    the helper gets about a tenth of the CPU the loop gets -- far more than the writer needs
    (under 1 % of a core at 1 kHz).  Not SCHED_IDLE: on a machine busy with other work an
    idle-class writer can starve for seconds, its ring fills and ticks are dropped, and no chunk
    is flushed (a killed run would lose more than its last 0.5 s).  Returns why not, if not applied."""
    try:
        os.nice(max(0, HELPER_NICE - os.nice(0)))
        return None
    except OSError as exc:
        return f"nice {HELPER_NICE} not applied ({exc})"


class GcGuard:
    """Freeze (or disable) the garbage collector around the loop, restore after."""

    def __init__(self, mode: str):
        self.mode = mode
        self._was_enabled = gc.isenabled()

    def __enter__(self) -> "GcGuard":
        if self.mode in ("freeze", "disable"):
            gc.collect()
            gc.freeze()  # everything alive now is never scanned again
        if self.mode == "disable":
            gc.disable()
        return self

    def __exit__(self, *exc) -> None:
        if self.mode == "disable" and self._was_enabled:
            gc.enable()
        if self.mode in ("freeze", "disable"):
            gc.unfreeze()
