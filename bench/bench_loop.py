"""Timing of the ewbd real-time loop against cyclictest on this machine, and the speed of --fast.

    .venv/bin/python bench/bench_loop.py                 # full run, about 2.5 min
    .venv/bin/python bench/bench_loop.py --seconds 5     # smoke run, about 40 s
    .venv/bin/python bench/bench_loop.py --json out.json # also write every number as JSON

To measure another tree (e.g. a clean ``git archive HEAD`` copy while the work tree is
mid-edit), put it first on PYTHONPATH: the ewbd console script and its writer process
then import ewbd from there.

Needs root (SCHED_FIFO) and cyclictest (Debian rt-tests, listed in .ci/apt-packages.txt).
In one run, one after another (never at the same time), it measures:

1. Wake-up latency of the machine: ``cyclictest -t 1 -i <period> -l <N> -m -q -h 5000
   --histfile=/dev/null --json=FILE --default-system`` with ``--policy=fifo -p 80`` and
   with ``--policy=other`` (unless --no-other).
   p50/p99 come from cyclictest's 1 us histogram (nearest rank; samples past 5000 us
   count as overflow above it), max from cyclictest. The timer slack of cyclictest's
   threads is set to 1 ns through /proc/PID/timerslack_ns right after start, because
   ewbd's loop thread sets its own to 1 ns (``prctl(PR_SET_TIMERSLACK, 1)``): with the
   default 50 us slack a SCHED_OTHER cyclictest is ~50 us worse and the pair is not like
   for like (slack does not apply to SCHED_FIFO; it is set there too, harmlessly).
   Power management is like for like too: by default (``--pm as-ewbd``) cyclictest gets
   ``--default-system``, because ewbd does not write /dev/cpu_dma_latency and
   cyclictest otherwise holds it at 0 for itself (on a cpuidle-haltpoll guest that alone
   took cyclictest's p50 from 50-65 us to 29-38 us). ``--pm dma0`` instead holds /dev/cpu_dma_latency at 0
   through all four real-time runs (cyclictest then runs without --default-system).
2. The ewbd loop, same rate, same policy: ``ewbd run --profile programme --duration S
   --log FILE.mcap --json`` with ``--set loop.realtime.sched_fifo_priority=80`` (and
   without it, as the pair of cyclictest ``other``). From the JSON summary: lateness
   p50/p99/max (time.monotonic() at wake-up minus the deadline), overruns and skipped
   periods, compute p50/p99 (read -> safety -> update -> write only; packing the log
   record and the hand-over to the writer are not in it), MCAP bytes per second of run
   (bytes_written / S) and dropped ticks. About 2 s into the run the policy, priority
   and timer slack of every thread of the ewbd process are read from /proc, to show
   what the loop thread really ran with. A run that ends in a fault (on a machine that
   stalls, safety.max_consecutive_overruns = 10 trips) is reported with the time of the
   fault, read from the log's events: after it the loop runs disarmed (no PID update).
3. ``ewbd run --fast --profile programme --log FILE.mcap --json`` (30.5 s simulated,
   full logging), wall time around the subprocess, median of --fast-repeats (3):
   real-time factor = 30.5 s / wall. Also the same with the start-up cost taken out,
   start-up being the median wall time of ``ewbd run --fast --profile programme
   --duration 0 --log FILE.mcap --json`` (interpreter, imports, writer process start and
   finish, one tick). ``ewbd run --log`` also reads the whole log back for its step table
   before it exits; that cost is estimated as wall(``ewbd report`` of the 30.5 s log)
   minus wall(``ewbd report`` of the 1-tick log) and shown as a third, estimated factor.
4. Verdicts: ewbd lateness p99 / cyclictest p99 for the same policy (target <= 1.5),
   ewbd compute p99 under SCHED_FIFO (target < 100 us), fast factor with nothing
   subtracted (target >= 50x), each PASS or MISS and by how much.

The machine is shared: for every phase the table shows the CPU used by processes that are
not this benchmark's (from /proc/stat less this process and its children's rusage) and
the steal time, so a busy or stolen run can be told from a slow ewbd.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROGRAMME_S = 30.5
HIST_US = 5000
USER_HZ = os.sysconf("SC_CLK_TCK")
NCPU = os.cpu_count() or 1
POLICY_NAMES = {0: "OTHER", 1: "FIFO", 2: "RR", 3: "BATCH", 5: "IDLE", 6: "DEADLINE"}

TARGET_RATIO = 1.5
TARGET_COMPUTE_US = 100.0
TARGET_FAST = 50.0


# --------------------------------------------------------------------------- machine load
def _cpu_jiffies() -> tuple[int, int]:
    """(busy, steal) jiffies summed over all CPUs."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    user, nice, system, idle, iowait, irq, softirq, steal = (v + [0] * 8)[:8]
    return user + nice + system + irq + softirq, steal


def _own_cpu_s() -> float:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime


class Phase:
    """Wall time, and the CPU that others used (in % of one CPU) and steal (% of all CPUs), over a phase."""

    def __enter__(self) -> "Phase":
        self.t0 = time.monotonic()
        self.j0, self.s0 = _cpu_jiffies()
        self.own0 = _own_cpu_s()
        self.load0 = os.getloadavg()[0]
        return self

    def __exit__(self, *exc) -> None:
        self.wall_s = time.monotonic() - self.t0
        j1, s1 = _cpu_jiffies()
        busy_s = (j1 - self.j0) / USER_HZ
        own_s = _own_cpu_s() - self.own0
        self.others_pct = max(0.0, (busy_s - own_s) / self.wall_s * 100.0)
        self.steal_pct = (s1 - self.s0) / USER_HZ / (self.wall_s * NCPU) * 100.0
        self.load1 = os.getloadavg()[0]

    def as_dict(self) -> dict:
        return {"wall_s": self.wall_s, "others_cpu_pct_of_one_cpu": self.others_pct,
                "steal_pct": self.steal_pct, "loadavg1_before": self.load0, "loadavg1_after": self.load1}


# --------------------------------------------------------------------------- threads of a process
def _thread_sched(pid: int) -> list[dict]:
    """Policy, RT priority and timer slack of each thread of ``pid`` (from /proc)."""
    out = []
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                st = f.read()
            fields = st[st.rindex(")") + 2:].split()
            # fields[0] is field 3 (state): rt_priority is field 40, policy field 41
            rtprio, policy = int(fields[37]), int(fields[38])
            with open(f"/proc/{tid}/timerslack_ns") as f:
                slack = int(f.read())
        except (OSError, ValueError, IndexError):
            continue
        out.append({"tid": int(tid), "policy": POLICY_NAMES.get(policy, str(policy)), "rt_priority": rtprio,
                    "timerslack_ns": slack})
    return out


def _set_slack_when_threads(proc: subprocess.Popen, min_threads: int, slack_ns: int) -> bool:
    """Set every thread's timer slack once the process has ``min_threads`` threads."""
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end and proc.poll() is None:
        try:
            tids = os.listdir(f"/proc/{proc.pid}/task")
        except OSError:
            return False
        if len(tids) >= min_threads:
            ok = True
            for tid in tids:
                try:
                    with open(f"/proc/{tid}/timerslack_ns", "w") as f:
                        f.write(str(slack_ns))
                except OSError:
                    ok = False
            return ok
        time.sleep(0.001)
    return False


# --------------------------------------------------------------------------- cyclictest
def hist_percentile(hist: dict[int, int], total: int, q: float) -> float:
    """Nearest-rank percentile of a 1 us histogram; samples not in it are overflows above HIST_US."""
    need = q / 100.0 * total
    c = 0
    for us in sorted(hist):
        c += hist[us]
        if c >= need:
            return float(us)
    return float("inf")


def run_cyclictest(exe: str, policy: str, prio: int, interval_us: int, seconds: float, cpu: int | None,
                   tmp: Path, default_system: bool) -> dict:
    loops = max(1, int(round(seconds * 1e6 / interval_us)))
    jf = tmp / f"cyclictest-{policy}.json"
    cmd = [exe, f"--policy={policy}", "-t", "1", "-i", str(interval_us), "-l", str(loops), "-m", "-q",
           "-h", str(HIST_US), "--histfile=/dev/null", f"--json={jf}"]
    if policy in ("fifo", "rr"):
        cmd[2:2] = ["-p", str(prio)]
    if cpu is not None:
        cmd += ["-a", str(cpu)]
    if default_system:
        cmd.append("--default-system")
    with Phase() as ph:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        slack_ok = _set_slack_when_threads(proc, 2, 1)
        out, _ = proc.communicate()
    if proc.returncode != 0 or not jf.exists():
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {proc.returncode}):\n{out}")
    d = json.loads(jf.read_text())
    th = d["thread"]["0"]
    hist = {int(k): int(v) for k, v in th["histogram"].items()}
    total = int(th["cycles"])
    return {"cmd": " ".join(cmd), "policy": policy, "cycles": total, "slack_1ns_set": slack_ok,
            "p50_us": hist_percentile(hist, total, 50), "p99_us": hist_percentile(hist, total, 99),
            "max_us": float(th["max"]), "avg_us": float(th["avg"]), "over_1_period": sum(
                v for k, v in hist.items() if k >= interval_us) + (total - sum(hist.values())),
            "overflows": total - sum(hist.values()), "phase": ph.as_dict(),
            "kernel_realtime": d.get("sysinfo", {}).get("realtime"), "stdout": out.strip()}


# --------------------------------------------------------------------------- ewbd
def _ewbd_cmd(exe: str, args: list[str]) -> list[str]:
    return [exe, "run", *args]


def run_ewbd_rt(exe: str, rt: bool, prio: int, rate_hz: float, seconds: float, cpu: int | None, tmp: Path) -> dict:
    log = tmp / f"ewbd-{'fifo' if rt else 'other'}.mcap"
    args = ["--profile", "programme", "--duration", repr(seconds), "--rate", repr(rate_hz), "--log", str(log),
            "--json"]
    if rt:
        args += ["--set", f"loop.realtime.sched_fifo_priority={prio}"]
    if cpu is not None:
        args += ["--set", f"loop.realtime.cpu_affinity=[{cpu}]"]
    cmd = _ewbd_cmd(exe, args)
    threads: list[dict] = []
    with Phase() as ph:
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp)

        def sample() -> None:  # until the loop thread shows (RT policy, or the 1 ns slack it sets itself)
            while proc.poll() is None:
                ts = _thread_sched(proc.pid)
                if any(t["policy"] != "OTHER" or t["timerslack_ns"] == 1 for t in ts):
                    threads.extend(ts)
                    return
                time.sleep(0.2)

        s = threading.Thread(target=sample, daemon=True)
        s.start()
        out, err = proc.communicate()
        wall = time.monotonic() - t0
        s.join(5)
    try:  # a run that ended in a fault (e.g. safety's consecutive-overrun limit) still prints its summary
        summ = json.loads(out)
    except ValueError:
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {proc.returncode}):\n{err}") from None
    lp, lg = summ["loop"], summ.get("logger", {})
    fault_at_s = None
    if lp["final_state"] == "fault":  # when: the numbers after it are those of the disarmed loop
        try:
            from ewbd.mcaplog.reader import read_log
            ev = read_log(log).events
            t_start = ev[0].log_time_ns if ev else 0
            fault_at_s = next(((e.log_time_ns - t_start) / 1e9 for e in ev if e.name == "fault"), None)
        except Exception:  # noqa: BLE001  (informative only)
            pass
    log.unlink(missing_ok=True)
    return {"cmd": " ".join(cmd), "rt": rt, "wall_s": wall, "warnings": summ.get("warnings", []),
            "stderr": err.strip(), "threads": threads,
            "ticks_index": lp["ticks"], "ticks_logged": lg.get("ticks_logged"),
            "p50_us": lp["lateness_us_p50"], "p99_us": lp["lateness_us_p99"], "max_us": lp["lateness_us_max"],
            "overruns": lp["overruns"], "skipped_periods": lp["skipped_periods"],
            "compute_p50_us": lp["compute_us_p50"], "compute_p99_us": lp["compute_us_p99"],
            "read_p50_us": lp.get("read_us_p50"),
            "bytes_written": lg.get("bytes_written"),
            "mcap_bytes_per_s": (lg.get("bytes_written") or 0) / seconds if seconds else float("nan"),
            "ticks_dropped": lg.get("ticks_dropped"), "batches_dropped": lg.get("batches_dropped"),
            "writer_error": lg.get("writer_error"), "final_state": lp["final_state"],
            "fault_cause": lp.get("fault_cause"), "fault_at_s": fault_at_s, "exit_code": proc.returncode, "phase": ph.as_dict()}


def _timed(cmd: list[str], cwd: Path) -> tuple[float, str]:
    t0 = time.monotonic()
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd)
    wall = time.monotonic() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed (exit {p.returncode}):\n{p.stderr}")
    return wall, p.stdout


def run_fast(exe: str, repeats: int, tmp: Path) -> dict:
    big, tiny = tmp / "fast.mcap", tmp / "fast0.mcap"
    full_cmd = _ewbd_cmd(exe, ["--fast", "--profile", "programme", "--log", str(big), "--json"])
    zero_cmd = _ewbd_cmd(exe, ["--fast", "--profile", "programme", "--duration", "0", "--log", str(tiny), "--json"])
    rep_big, rep_tiny = [exe, "report", str(big), "--json"], [exe, "report", str(tiny), "--json"]
    walls, zeros, rbig, rtiny, summaries = [], [], [], [], []
    with Phase() as ph:
        for _ in range(repeats):
            w, out = _timed(full_cmd, tmp)
            walls.append(w)
            summaries.append(json.loads(out))
            zeros.append(_timed(zero_cmd, tmp)[0])
            rbig.append(_timed(rep_big, tmp)[0])
            rtiny.append(_timed(rep_tiny, tmp)[0])
    wall, zero = statistics.median(walls), statistics.median(zeros)
    report_cost = max(0.0, statistics.median(rbig) - statistics.median(rtiny))
    s = summaries[len(summaries) // 2]
    lg = s.get("logger", {})
    big.unlink(missing_ok=True)
    tiny.unlink(missing_ok=True)
    net = wall - zero
    net2 = net - report_cost
    return {"cmd": " ".join(full_cmd), "startup_cmd": " ".join(zero_cmd), "repeats": repeats, "walls_s": walls,
            "wall_s": wall, "startup_walls_s": zeros, "startup_s": zero, "report_walls_s": rbig,
            "report_tiny_walls_s": rtiny, "report_cost_s": report_cost,
            "factor": PROGRAMME_S / wall, "factor_ex_startup": PROGRAMME_S / net if net > 0 else float("inf"),
            "factor_ex_startup_and_report": PROGRAMME_S / net2 if net2 > 0 else float("inf"),
            "ticks_logged": lg.get("ticks_logged"), "ticks_dropped": lg.get("ticks_dropped"),
            "bytes_written": lg.get("bytes_written"), "compute_p50_us": s["loop"]["compute_us_p50"],
            "compute_p99_us": s["loop"]["compute_us_p99"], "phase": ph.as_dict(),
            # the daemon's own measure: simulated time over the loop's wall time (writer included)
            "loop_factors": [x["loop"]["realtime_factor"] for x in summaries],
            "loop_factor": statistics.median(x["loop"]["realtime_factor"] for x in summaries)}


# --------------------------------------------------------------------------- output
def _f(x, fmt="{:.1f}") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and x == float("inf"):
        return f">{HIST_US}"
    return fmt.format(x)


def verdict_le(value: float, target: float, unit: str) -> str:
    if value <= target:
        return f"PASS  ({_f(target - value, '{:.2f}')}{unit} under the target)"
    return f"MISS  ({_f(value - target, '{:.2f}')}{unit} over, {value / target:.2f}x the target)"


def verdict_lt(value: float, target: float, unit: str) -> str:
    if value < target:
        return f"PASS  ({target - value:.1f}{unit} margin, {value / target * 100:.0f} % of the target)"
    return f"MISS  ({value - target:.1f}{unit} over, {value / target:.2f}x the target)"


def verdict_ge(value: float, target: float) -> str:
    if value >= target:
        return f"PASS  ({value / target:.2f}x the target)"
    return f"MISS  ({target - value:.1f}x short: {value / target * 100:.0f} % of the target, needs {target / value:.1f}x faster)"


def print_report(res: dict) -> None:
    env = res["env"]
    print(f"ewbd loop benchmark  {env['date']}  {env['platform']}  {env['ncpu']} CPUs  python {env['python']}")
    print(f"  kernel {env['kernel_version']}  (cyclictest: realtime kernel = {env.get('kernel_realtime')})"
          f"  virtualization: {env['virt']}")
    print(f"  loop: {res['rate_hz']:g} Hz ({res['interval_us']} us), {res['seconds']:g} s per real-time run, "
          f"SCHED_FIFO priority {res['prio']}, CPU affinity {res['cpu'] if res['cpu'] is not None else 'none'}")
    print(f"  power management: {res['pm']} ("
          + ("/dev/cpu_dma_latency held at 0 for all real-time runs" if res["pm"] == "dma0" else
             "cyclictest --default-system: neither program touches /dev/cpu_dma_latency") + ")"
          + f"; cpuidle driver {env['cpuidle']}")
    print()
    print("wake-up lateness (us)                     p50      p99      max   >=1 period  overruns/skipped  "
          "others' CPU  steal")
    for key, label in (("ct_fifo", "cyclictest fifo"), ("ewbd_fifo", "ewbd       fifo"),
                       ("ct_other", "cyclictest other"), ("ewbd_other", "ewbd       other")):
        r = res.get(key)
        if r is None:
            continue
        ph = r["phase"]
        if key.startswith("ct"):
            extra = f"{r['over_1_period']:>10d}  {'-':>16}"
        else:
            extra = f"{'-':>10}  {r['overruns']:>7d}/{r['skipped_periods']:<8d}"
        print(f"  {label:<37} {_f(r['p50_us']):>7}  {_f(r['p99_us']):>7}  {_f(r['max_us']):>7}  {extra}  "
              f"{ph['others_cpu_pct_of_one_cpu']:>9.1f} %  {ph['steal_pct']:>4.1f} %")
    print("  (cyclictest: nearest rank of its 1 us histogram; ewbd: numpy percentile of executed ticks; both skip "
          "missed periods)")
    print()
    print("ewbd real-time runs                      fifo        other")
    rows = [("compute p50 (us)", "compute_p50_us", "{:.1f}"), ("compute p99 (us)", "compute_p99_us", "{:.1f}"),
            ("read p50 (us)", "read_p50_us", "{:.1f}"),
            ("ticks executed / deadlines", None, None), ("MCAP bytes/s of run", "mcap_bytes_per_s", "{:,.0f}"),
            ("ticks dropped by logger", "ticks_dropped", "{}"), ("wall time of the process (s)", "wall_s", "{:.2f}"),
            ("loop thread (from /proc)", None, None)]
    for label, key, fmt in rows:
        cells = []
        for k in ("ewbd_fifo", "ewbd_other"):
            r = res.get(k)
            if r is None:
                cells.append("-")
            elif label.startswith("ticks executed"):
                cells.append(f"{r['ticks_logged']}/{r['ticks_index']}")
            elif label.startswith("loop thread"):
                rt = [t for t in r["threads"] if t["policy"] != "OTHER"]
                t = rt[0] if rt else next((t for t in r["threads"] if t["timerslack_ns"] == 1), None)
                cells.append(f"{t['policy']}/{t['rt_priority']} slack {t['timerslack_ns']} ns" if t else "?")
            else:
                cells.append(_f(r[key], fmt))
        print(f"  {label:<32} {cells[0]:>12}  {cells[1]:>12}")
    for k in ("ewbd_fifo", "ewbd_other"):
        r = res.get(k)
        if r and (r["warnings"] or r["writer_error"] or r["final_state"] == "fault"):
            print(f"  {k}: warnings {r['warnings']} writer_error {r['writer_error']} state {r['final_state']}"
                  f" ({r['fault_cause']}"
                  + (f", at {r['fault_at_s']:.2f} s of {res['seconds']:g} s: later ticks ran disarmed, no PID update"
                     if r.get("fault_at_s") is not None else "") + f"), exit {r['exit_code']}")
    print()
    fa = res["fast"]
    print(f"ewbd --fast, programme ({PROGRAMME_S:g} s simulated), full logging, median of {fa['repeats']}")
    print(f"  wall time                       {fa['wall_s']:6.2f} s  ({', '.join(f'{w:.2f}' for w in fa['walls_s'])})"
          f"   factor {fa['factor']:6.1f}x")
    print(f"  start-up (--duration 0)         {fa['startup_s']:6.2f} s"
          f"                      factor excl. start-up {fa['factor_ex_startup']:6.1f}x")
    print(f"  log read-back for the step table {fa['report_cost_s']:5.2f} s (est.)"
          f"               factor excl. both     {fa['factor_ex_startup_and_report']:6.1f}x")
    print(f"  loop (start to log closed)      factor {fa['loop_factor']:6.1f}x  "
          f"({', '.join(f'{x:.1f}' for x in fa['loop_factors'])})  <- the simulation's own speed")
    print(f"  ticks logged {fa['ticks_logged']}, dropped {fa['ticks_dropped']}, {fa['bytes_written']:,} bytes; "
          f"compute p50 {fa['compute_p50_us']:.1f} us p99 {fa['compute_p99_us']:.1f} us (simulated clock); "
          f"others' CPU {fa['phase']['others_cpu_pct_of_one_cpu']:.1f} %")
    print()
    print("targets")
    for v in res["verdicts"]:
        print(f"  {v['name']:<44} {v['value']:>9}   target {v['target']:<8} {v['verdict']}")
    busy = [k for k in ("ct_fifo", "ewbd_fifo", "ct_other", "ewbd_other", "fast")
            if res.get(k) and (res[k]["phase"]["others_cpu_pct_of_one_cpu"] > 10 or res[k]["phase"]["steal_pct"] > 2)]
    if busy:
        print(f"\nnote: the machine was busy or stolen during {', '.join(busy)} (others' CPU > 10 % of one CPU "
              f"or steal > 2 %): those numbers are pessimistic")
    print(f"\ntotal benchmark time {res['total_s']:.0f} s")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0, help="length of each real-time run (default 30)")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate in Hz (default 1000)")
    ap.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (default 80)")
    ap.add_argument("--cpu", type=int, default=None, help="pin cyclictest and the ewbd loop thread to this CPU")
    ap.add_argument("--no-other", action="store_true", help="skip the SCHED_OTHER pair")
    ap.add_argument("--pm", choices=("as-ewbd", "dma0"), default="as-ewbd",
                    help="as-ewbd: cyclictest --default-system, like ewbd (default); "
                         "dma0: hold /dev/cpu_dma_latency at 0 through all real-time runs")
    ap.add_argument("--fast-repeats", type=int, default=3)
    ap.add_argument("--ewbd", default=str(ROOT / ".venv" / "bin" / "ewbd"))
    ap.add_argument("--cyclictest", default=shutil.which("cyclictest") or "cyclictest")
    ap.add_argument("--json", metavar="FILE", help="also write all results to FILE ('-': stdout, after the table)")
    args = ap.parse_args()

    if not Path(args.cyclictest).exists() and shutil.which(args.cyclictest) is None:
        print("bench_loop: cyclictest not found (apt-get install -y rt-tests)", file=sys.stderr)
        return 2
    if os.geteuid() != 0:
        print("bench_loop: warning: not root: SCHED_FIFO will not be applied", file=sys.stderr)
    interval_us = int(round(1e6 / args.rate))
    t_start = time.monotonic()
    virt = subprocess.run(["systemd-detect-virt"], capture_output=True, text=True).stdout.strip() \
        if shutil.which("systemd-detect-virt") else "?"
    try:
        cpuidle = Path("/sys/devices/system/cpu/cpuidle/current_driver").read_text().strip()
    except OSError:
        cpuidle = "?"
    res: dict = {"rate_hz": args.rate, "interval_us": interval_us, "seconds": args.seconds, "prio": args.priority,
                 "cpu": args.cpu, "pm": args.pm,
                 "env": {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "platform": platform.platform(),
                         "kernel_version": platform.version(), "ncpu": NCPU, "python": platform.python_version(),
                         "virt": virt or "none detected", "loadavg": os.getloadavg(),
                         "cpuidle": cpuidle}}
    with tempfile.TemporaryDirectory(prefix="bench-loop-") as td:
        tmp = Path(td)
        pairs = [("fifo", True)] + ([] if args.no_other else [("other", False)])
        dma_fd = None
        if args.pm == "dma0":
            dma_fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)  # the request holds while the fd is open
            os.write(dma_fd, (0).to_bytes(4, sys.byteorder, signed=True))
        for policy, rt in pairs:
            print(f"[bench] cyclictest --policy={policy}, {args.seconds:g} s ...", file=sys.stderr, flush=True)
            res[f"ct_{policy}"] = run_cyclictest(args.cyclictest, policy, args.priority, interval_us, args.seconds,
                                                 args.cpu, tmp, default_system=args.pm == "as-ewbd")
            res["env"]["kernel_realtime"] = res[f"ct_{policy}"]["kernel_realtime"]
            print(f"[bench] ewbd run ({policy}), {args.seconds:g} s ...", file=sys.stderr, flush=True)
            res[f"ewbd_{policy}"] = run_ewbd_rt(args.ewbd, rt, args.priority, args.rate, args.seconds, args.cpu, tmp)
        if dma_fd is not None:
            os.close(dma_fd)
        print(f"[bench] ewbd --fast x{args.fast_repeats} ...", file=sys.stderr, flush=True)
        res["fast"] = run_fast(args.ewbd, args.fast_repeats, tmp)

    verdicts = []
    for policy in ("fifo", "other"):
        e, c = res.get(f"ewbd_{policy}"), res.get(f"ct_{policy}")
        if e is None or c is None:
            continue
        ratio = e["p99_us"] / c["p99_us"] if c["p99_us"] not in (0, float("inf")) else float("nan")
        verdicts.append({"name": f"lateness p99 ewbd/cyclictest ({policy})", "value": f"{ratio:.2f}x",
                         "ratio": ratio, "target": f"<= {TARGET_RATIO}x",
                         "verdict": verdict_le(ratio, TARGET_RATIO, "x")
                         + f"  [{e['p99_us']:.1f} vs {_f(c['p99_us'])} us]"})
    cp = res["ewbd_fifo"]["compute_p99_us"]
    verdicts.append({"name": "compute p99, SCHED_FIFO run", "value": f"{cp:.1f} us", "target": f"< {TARGET_COMPUTE_US:g} us",
                     "verdict": verdict_lt(cp, TARGET_COMPUTE_US, " us")})
    lf = res["fast"]["loop_factor"]
    verdicts.append({"name": "fast real-time factor, loop with full logging", "value": f"{lf:.1f}x",
                     "target": f">= {TARGET_FAST:g}x", "verdict": verdict_ge(lf, TARGET_FAST)})
    ff = res["fast"]["factor"]
    verdicts.append({"name": "fast factor, whole process (start-up, read-back)", "value": f"{ff:.1f}x",
                     "target": "-", "verdict": "(process start-up ~0.7 s and the log read-back dominate)"})
    res["verdicts"] = verdicts
    res["total_s"] = time.monotonic() - t_start
    print_report(res)
    if args.json:
        text = json.dumps(res, indent=2, default=str)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
