"""Issues 12 and 19's figures, side by side in one run: alternating pairs, medians (not timed tests).

    .venv/bin/python bench/bench_perf.py                       # everything, ~6 min
    .venv/bin/python bench/bench_perf.py --only fast report    # the fast path only
    .venv/bin/python bench/bench_perf.py --only tick --before /tmp/ewbd-before   # the tick in process, ~40 s
    .venv/bin/python bench/bench_perf.py --before /tmp/ewbd-before   # also the tree before, pair by pair
    .venv/bin/python bench/bench_perf.py --only rt --dma-latency-us 0   # also with a PM QoS request
    .venv/bin/python bench/bench_perf.py --only rt --cpu-hog 1     # with `stress-ng --cpu 1` beside
    .venv/bin/python bench/bench_perf.py --json out.json

Sections (each pair run one after the other, never at the same time; --pairs N, default 5):

* ``rt``: per rate (--rates, default 1000 2000) and policy, pairs of ``cyclictest -t 1 -m -i P
  -l N`` (helpers of bench/bench_loop.py: timer slack 1 ns like ewbd's loop thread,
  --default-system) and ``ewbd run --profile programme --duration S --rate R --log FILE
  --json`` (SCHED_FIFO: ``--set loop.realtime.sched_fifo_priority=80 --set
  loop.realtime.mlockall=true`` against ``cyclictest --policy=fifo -p 80``; SCHED_OTHER: the
  defaults against ``--policy=other``).  Per pair: lateness p99 of each (ewbd's from its summary,
  cyclictest's from its 1 us histogram), the ratio, ewbd's overrun rate (overruns per executed
  tick) beside the share of cyclictest's samples beyond one period, ewbd's compute p50 and p99, and the
  CPU the loop thread and the writer process used over the run (from /proc: schedstat of the
  loop thread -- the one whose timer slack is 1 ns, which it sets itself -- and of the writer child, sampled 1 s in and just before the end, as a
  share of one core; the loop's includes its spin).  Load average beside each pair.  Per phase
  the summary's own p50/p99: read, supervise + update (read's end to write's start), write.
  After and before alternate which runs first.  ``--dma-latency-us US``: each pair also runs
  cyclictest with its own /dev/cpu_dma_latency request (without --default-system) and ewbd with
  ``loop.realtime.cpu_dma_latency_us=US``.  ``--cpu-hog N``: ``stress-ng --cpu N`` runs beside
  the whole section (started before it, stopped after).
* ``fast``: pairs of whole processes, wall time around the subprocess as a user sees it:
  ``ewbd run --fast --profile programme --log FILE`` (30.5 s simulated), and the margin
  ``--duration 20.5`` minus ``--duration 0.5`` (20 s simulated per difference); the margin
  also in CPU seconds of the process and its writer (what a busy machine's waits leave out), and
  the loop's own: 20.5 s over the 20.5 s run's ``loop.wall_s`` (its summary; no start-up in it).
* ``startup``: ``ewbd run --duration 0.5 --log FILE --json`` in real time: from the launch to
  the first tick's log time (its deadline, on the wall clock), read back from the log.
* ``report``: ``ewbd report LOG`` of a 30.5 s log (the fast mode's programme log) as a whole
  process; and the same with the log cut in half (the decoding fallback of a truncated file).
* ``size``: MCAP bytes per second of the real-time runs (in the ``rt`` lines).
* ``tick``: the tick in process, one child process per tree and pair (no writer process, so no
  other work beside it): the ``--fast`` loop on the model backend and a simulated clock with
  each record packed as the writer's ``log_tick`` packs it (time per executed tick, and the
  run's own per-phase p50: compute, read, update, write), and the record's build alone
  (``timeit`` of the runner's log-one-tick call to a sink that keeps nothing, the best of 5).
  Both in CPU time of the child (``time.process_time``): on a busy machine wall time also
  counts the waits for a CPU.  And a third run with each phase method of the runner wrapped in a
  timer (``PHASES``: read, supervise, update + write, record, advance; ``rest`` is the loop's own
  work between them), the p50 of each, the timer's own cost subtracted.

With ``--before DIR`` (a checkout of the tree before, e.g. ``git archive REV | tar -x -C DIR``)
every pair gets a third run, of DIR's ewbd on the same machine right after (PYTHONPATH=DIR,
the same venv); in ``rt`` it is compared with the same cyclictest run.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
# after PYTHONPATH: a ``tick`` child imports ewbd from the tree it measures
sys.path.append(str(Path(__file__).resolve().parents[1]))

from bench_loop import run_cyclictest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def ewbd_cmd() -> list[str]:
    return [sys.executable, "-m", "ewbd"]


def env_for(tree: Path | None) -> dict:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


# ------------------------------------------------------------------ CPU of threads and children
def _stat_cpu_s(task_dir: str) -> float:
    """CPU time of one task from the scheduler's own clock (schedstat: ns on the CPU).  Not utime +
    stime: those are sampled at the timer tick, and a loop thread that wakes on the tick and runs
    for 50 us right after it is almost never the one running when the tick samples."""
    with open(f"{task_dir}/schedstat") as f:
        return int(f.read().split()[0]) / 1e9


def _comm(path: str) -> str:
    try:
        with open(path) as f:
            return f.read().strip()
    except OSError:
        return ""


def _cpu_snapshot(pid: int) -> dict[str, float]:
    """CPU seconds of the ewbd-loop thread, of the whole ewbd process, and of its child processes."""
    out = {"loop": 0.0, "process": 0.0, "writer": 0.0}
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            cpu = _stat_cpu_s(f"/proc/{pid}/task/{tid}")
            out["process"] += cpu
            # the loop thread is the one that set its timer slack to 1 ns (ewbd.loop.realtime), the others 50 us
            if _comm(f"/proc/{tid}/timerslack_ns") in ("0", "1"):  # 0: the kernel clears it for RT threads
                out["loop"] = cpu
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            for child in f.read().split():
                for tid in os.listdir(f"/proc/{child}/task"):
                    out["writer"] += _stat_cpu_s(f"/proc/{child}/task/{tid}")
    except (OSError, ValueError):
        pass
    return out


def run_ewbd_rt(fifo: bool, rate_hz: float, seconds: float, tmp: Path, tree: Path | None = None,
                sets: tuple[str, ...] = ()) -> dict:
    log = tmp / "rt.mcap"
    cmd = ewbd_cmd() + ["run", "--profile", "programme", "--duration", repr(seconds), "--rate", repr(rate_hz),
                        "--log", str(log), "--overwrite", "--json"]
    if fifo:
        cmd += ["--set", "loop.realtime.sched_fifo_priority=80", "--set", "loop.realtime.mlockall=true"]
    for kv in sets:
        cmd += ["--set", kv]
    snaps: list[tuple[float, dict]] = []
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp, env=env_for(tree))

    def sample() -> None:
        t0 = time.monotonic()
        for at in (1.0, seconds - 0.3):
            while time.monotonic() - t0 < at and proc.poll() is None:
                time.sleep(0.01)
            if proc.poll() is None:
                snaps.append((time.monotonic(), _cpu_snapshot(proc.pid)))

    s = threading.Thread(target=sample, daemon=True)
    s.start()
    out, err = proc.communicate()
    s.join(5)
    summ = json.loads(out)
    lp, lg = summ["loop"], summ.get("logger", {})
    cpu = {}
    if len(snaps) == 2:
        dt = snaps[1][0] - snaps[0][0]
        cpu = {k: (snaps[1][1][k] - snaps[0][1][k]) / dt * 100.0 for k in snaps[0][1]}
    log.unlink(missing_ok=True)
    return {"p99_us": lp["lateness_us_p99"], "p50_us": lp["lateness_us_p50"], "max_us": lp["lateness_us_max"],
            "overruns": lp["overruns"], "ticks_executed": lp["ticks_executed"],
            "overrun_rate": lp["overruns"] / max(1, lp["ticks_executed"]),
            "compute_p50_us": lp["compute_us_p50"], "compute_p99_us": lp["compute_us_p99"],
            # per phase (the summary's: update is supervise + update, from read's end to write's start)
            **{f"{ph}_{q}_us": lp[f"{ph}_us_{q}"] for ph in ("read", "update", "write") for q in ("p50", "p99")},
            "final_state": lp["final_state"],
            "bytes_per_s": (lg.get("bytes_written") or 0) / seconds, "ticks_dropped": lg.get("ticks_dropped"),
            "spin_pct": lp.get("spin_s", 0.0) / seconds * 100.0,  # of one core: the hybrid wait's spin
            "cpu_loop_pct": cpu.get("loop"), "cpu_writer_pct": cpu.get("writer"),
            "cpu_process_pct": cpu.get("process"), "warnings": summ.get("warnings", [])}


def section_rt(args, tmp: Path) -> dict:
    """Per rate and policy, pairs: cyclictest, then ewbd after and before (alternating which goes
    first), then with --dma-latency-us the same with the PM QoS request (cyclictest's own, ewbd's
    ``loop.realtime.cpu_dma_latency_us``)."""
    exe = shutil.which("cyclictest")
    if exe is None:
        raise SystemExit("cyclictest not found (Debian rt-tests)")
    res = {}
    before = Path(args.before).resolve() if args.before else None
    for rate in args.rates:
        interval_us = int(round(1e6 / rate))
        for policy in args.policies:
            fifo, pairs = policy == "fifo", []
            for i in range(args.pairs):
                la = load()
                ct = run_cyclictest(exe, policy, 80, interval_us, args.seconds, None, tmp, True)
                pair = {"load": la, "cyclictest_p99_us": ct["p99_us"],
                        "cyclictest_over_period": ct["over_1_period"] / ct["cycles"]}
                trees = [("ewbd", None)] + ([("before", before)] if before else [])
                for name, tree in (trees if i % 2 == 0 else trees[::-1]):  # alternate which tree goes first
                    run = run_ewbd_rt(fifo, rate, args.seconds, tmp, tree)
                    pair.update({f"{name}_{k}": v for k, v in run.items()})
                    pair["ratio" if name == "ewbd" else f"{name}_ratio"] = run["p99_us"] / max(ct["p99_us"], 1.0)
                if args.dma_latency_us is not None:  # the PM QoS request: cyclictest's own, then ewbd's
                    ctd = run_cyclictest(exe, policy, 80, interval_us, args.seconds, None, tmp, False)
                    run = run_ewbd_rt(fifo, rate, args.seconds, tmp, None,
                                      (f"loop.realtime.cpu_dma_latency_us={args.dma_latency_us}",))
                    pair.update({"dma_cyclictest_p99_us": ctd["p99_us"],
                                 "dma_cyclictest_over_period": ctd["over_1_period"] / ctd["cycles"],
                                 **{f"dma_{k}": v for k, v in run.items()}})
                pairs.append(pair)
                print(f"  rt {rate:g} Hz {policy:5s} pair {i + 1} (load {la}): cyclictest p99 "
                      f"{ct['p99_us']:.1f} us, >1 period {pair['cyclictest_over_period'] * 100:.3f} %", flush=True)
                for name in ("ewbd", "before", "dma"):
                    if f"{name}_p99_us" in pair:
                        print("    " + _rt_line(name if name != "ewbd" else "after", pair, name), flush=True)
            res[f"{rate:g}/{policy}"] = {"pairs": pairs, "median": _medians(pairs)}
    return res


@contextlib.contextmanager
def cpu_hog(n: int):
    """``stress-ng --cpu n`` (CPU-bound workers at SCHED_OTHER) while inside; nothing for n = 0."""
    if n <= 0:
        yield
        return
    exe = shutil.which("stress-ng")
    if exe is None:
        raise SystemExit("stress-ng not found (Debian stress-ng)")
    proc = subprocess.Popen([exe, "--cpu", str(n), "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        time.sleep(1.0)  # its workers running
        yield
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # its own session: the workers with it
        proc.wait(10)


def _rt_line(label: str, d: dict, key: str) -> str:
    """One run's figures (``key``: ewbd, before or dma) from a pair or from the medians."""
    g = lambda name: d[f"{key}_{name}"]  # noqa: E731
    ct = f" (cyclictest with it: p99 {d['dma_cyclictest_p99_us']:.1f} us, >1 period " \
         f"{d['dma_cyclictest_over_period'] * 100:.3f} %)" if key == "dma" else ""
    return (f"{label:6s} lateness p50/p99 {g('p50_us'):.1f}/{g('p99_us'):.1f} us  overruns "
            f"{g('overrun_rate') * 100:.3f} %  compute p50/p99 {g('compute_p50_us'):.1f}/{g('compute_p99_us'):.1f} us "
            f"(read {g('read_p50_us'):.1f}/{g('read_p99_us'):.1f}, supervise+update {g('update_p50_us'):.1f}/"
            f"{g('update_p99_us'):.1f}, write {g('write_p50_us'):.1f}/{g('write_p99_us'):.1f})  CPU loop "
            f"{_pct(d.get(f'{key}_cpu_loop_pct'))} (spin {g('spin_pct'):.1f} %) writer "
            f"{_pct(d.get(f'{key}_cpu_writer_pct'))}  {g('bytes_per_s') / 1000:.1f} kB/s{ct}")


def _pct(x) -> str:
    return "?" if x is None else f"{x:.1f} %"


def _medians(pairs: list[dict]) -> dict:
    keys = [k for k, v in pairs[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return {k: statistics.median(p[k] for p in pairs if p.get(k) is not None) for k in keys
            if any(p.get(k) is not None for p in pairs)}


# ------------------------------------------------------------------ whole processes
def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)  # waited-for descendants: ewbd and its writer process
    return ru.ru_utime + ru.ru_stime


def timed(cmd: list[str], tree: Path | None, cwd: Path) -> float:
    return timed_cpu(cmd, tree, cwd)[0]


def timed_cpu(cmd: list[str], tree: Path | None, cwd: Path) -> tuple[float, float]:
    """(wall, CPU) seconds of the process; CPU counts its writer process too."""
    return timed_out(cmd, tree, cwd)[:2]


def timed_out(cmd: list[str], tree: Path | None, cwd: Path) -> tuple[float, float, str]:
    """(wall, CPU) seconds of the process, and its stdout."""
    t0, c0 = time.perf_counter(), _children_cpu_s()
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd, env=env_for(tree))
    dt, dc = time.perf_counter() - t0, _children_cpu_s() - c0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {p.returncode}: {p.stderr[-2000:]}")
    return dt, dc, p.stdout


def fast_run(tree, tmp: Path, duration: float | None, log: Path) -> tuple[float, float]:
    """(wall, CPU) seconds of ``ewbd run --fast``."""
    return fast_run_loop(tree, tmp, duration, log)[:2]


def fast_run_loop(tree, tmp: Path, duration: float | None, log: Path) -> tuple[float, float, float]:
    """(wall, CPU, the loop's own wall) seconds of ``ewbd run --fast --json``: the last from its
    summary (``loop.wall_s``: the run's ticks with full logging, the writer beside it, without the
    process's start-up and exit)."""
    cmd = ewbd_cmd() + ["run", "--fast", "--profile", "programme", "--log", str(log), "--overwrite", "--json"]
    if duration is not None:
        cmd += ["--duration", repr(duration)]
    wall, cpu, out = timed_out(cmd, tree, tmp)
    return wall, cpu, json.loads(out)["loop"]["wall_s"]


def startup_s(tree, tmp: Path) -> float:
    """Launch to the first tick (its log time is its deadline on the wall clock)."""
    log = tmp / "startup.mcap"
    t0_ns = time.time_ns()
    p = subprocess.run(ewbd_cmd() + ["run", "--duration", "0.5", "--log", str(log), "--overwrite", "--json"],
                       capture_output=True, text=True, cwd=tmp, env=env_for(tree))
    if p.returncode != 0 and not log.exists():  # a run that never armed (the gate) still logged its first tick
        raise RuntimeError(p.stderr)
    from ewbd.mcaplog.reader import read_log  # this tree's reader reads both encodings
    first_ns = int(read_log(log)["/ewb/loop"].log_time[0])
    return (first_ns - t0_ns) / 1e9


def section_processes(args, tmp: Path, which: list[str]) -> dict:
    trees = {"after": None}
    if args.before:
        trees["before"] = Path(args.before).resolve()
    rows: dict[str, dict[str, list[float]]] = {}

    def add(name: str, tree_name: str, v: float) -> None:
        rows.setdefault(name, {}).setdefault(tree_name, []).append(v)

    logs = {}
    for tree_name, tree in trees.items():  # the 30.5 s logs the report section reads (each tree its own encoding)
        logs[tree_name] = tmp / f"programme-{tree_name}.mcap"
        fast_run(tree, tmp, None, logs[tree_name])
        raw = logs[tree_name].read_bytes()
        (tmp / f"cut-{tree_name}.mcap").write_bytes(raw[: len(raw) // 2])
    for i in range(args.pairs):
        la = load()
        line = [f"pair {i + 1} (load {la}):"]
        for tree_name, tree in trees.items():
            if "fast" in which:
                whole, _ = fast_run(tree, tmp, None, tmp / "f.mcap")
                short, short_cpu = fast_run(tree, tmp, 0.5, tmp / "f.mcap")
                long_, long_cpu, loop_s = fast_run_loop(tree, tmp, 20.5, tmp / "f.mcap")
                margin = 20.0 / max(long_ - short, 1e-9)
                # per CPU second of the process and its writer: on a busy machine wall time also counts the waits
                margin_cpu = 20.0 / max(long_cpu - short_cpu, 1e-9)
                margin_loop = 20.5 / loop_s  # the loop's own run (no start-up noise), the writer beside it
                add("fast programme whole (s)", tree_name, whole)
                add("fast margin (x real time)", tree_name, margin)
                add("fast margin, CPU (sim s per CPU s)", tree_name, margin_cpu)
                add("fast loop, 20.5 s run (x real time)", tree_name, margin_loop)
                line.append(f"{tree_name}: fast {whole:.3f} s, margin {margin:.0f}x (CPU {margin_cpu:.0f}x, "
                            f"loop {margin_loop:.0f}x)")
            if "startup" in which:
                st = startup_s(tree, tmp)
                add("start-up to the first tick (s)", tree_name, st)
                line.append(f"start-up {st:.3f} s")
            if "report" in which:
                rep = timed(ewbd_cmd() + ["report", str(logs[tree_name])], tree, tmp)
                cut = timed(ewbd_cmd() + ["report", str(tmp / f"cut-{tree_name}.mcap")], tree, tmp)
                add("report 30.5 s log (s)", tree_name, rep)
                add("report, log cut in half (s)", tree_name, cut)
                line.append(f"report {rep:.3f} s (cut {cut:.3f} s)")
        print("  " + "  ".join(line), flush=True)
    sizes = {t: logs[t].stat().st_size / 30.5 for t in trees}
    return {"rows": {k: {t: {"runs": v, "median": statistics.median(v)} for t, v in d.items()} for k, d in rows.items()},
            "fast_log_bytes_per_s": sizes}


# ------------------------------------------------------------------ the tick, in process
def tick_child(n_ticks: int, record_calls: int) -> dict:
    """Run in a child whose PYTHONPATH is the tree measured (see ``section_tick``)."""
    import timeit

    import numpy as np

    from ewbd.config import load_config
    from ewbd.controller import PID
    from ewbd.drivers.model import ModelDriver
    from ewbd.loop.clock import SimulatedClock
    from ewbd.loop.cycle import ControlCycle
    from ewbd.loop.runner import LoopRunner
    from ewbd.loop.sink import LogSink
    from ewbd.mcaplog.records import TICK_SIZE, TICK_STRUCT
    from ewbd.profiles import programme
    from ewbd.safety import Safety

    class PackingSink(LogSink):
        """Packs each record as ``McapLogger.log_tick`` does, into one slot (no hand-over)."""

        def __init__(self) -> None:
            self.buf = bytearray(TICK_SIZE)

        def log_tick(self, values: tuple) -> None:
            TICK_STRUCT.pack_into(self.buf, 0, *values)

    def runner(n: int, sink: LogSink) -> LoopRunner:
        config, _ = load_config()
        driver = ModelDriver(config)
        driver.open()
        return LoopRunner(cycle=ControlCycle(driver, PID(config.controller, config.dt_s), lambda t: 0.0),
                          safety=Safety(config, on_bus=False), clock=SimulatedClock(), rate_hz=config.loop.rate_hz,
                          n_ticks=n, sink=sink, epoch_offset_ns=0, auto_arm=True, with_plant=True,
                          stop=threading.Event(), programme=programme())

    r = runner(n_ticks, PackingSink())
    t0 = time.process_time()  # CPU time: on a shared machine, wall time also counts the waits for a CPU
    rep = r.run()
    whole_ns = (time.process_time() - t0) / rep.ticks_executed * 1e9
    phases = phase_p50_ns(runner(n_ticks, PackingSink()))
    r = runner(200, LogSink())
    r.run()  # armed, with a sample: the record of an armed tick
    s = r.cycle.sample
    log_one = getattr(r, "_log_tick", None) or r._record  # the same arguments in both trees
    record_ns = min(timeit.repeat(lambda: log_one(5, 123, s, 1.0, True, 3.0, 20.0, 0), timer=time.process_time,
                                  number=record_calls // 5, repeat=5)) / (record_calls // 5) * 1e9
    p50 = {name: float(np.median(np.asarray(getattr(rep, f"{name}_us"), dtype=float)))
           for name in ("compute", "read", "update", "write")}
    return {"tick_whole_ns": whole_ns, "record_build_ns": record_ns,
            **{f"{name}_p50_ns": v * 1e3 for name, v in p50.items()},
            **{f"phase_{name}_p50_ns": v for name, v in phases.items()}}


#: the tick's phases as LoopRunner.run calls them (docs/architecture.md, "The tick"): method, name
PHASES = (("_read", "read"), ("_supervise", "supervise"), ("_update_and_write", "update+write"),
          ("_record", "record"), ("_advance", "advance"))


def phase_p50_ns(r) -> dict[str, float]:
    """Each phase's p50 in ns, from a run whose phase methods are wrapped in a timer (the run fetches
    them from the instance), the timer's own cost around a no-op subtracted; ``rest`` is the loop's
    own work between them (wait, flags, the perf_counter calls), from the whole tick's p50.  Wall time
    per tick (perf_counter), so a median: the ticks a busy machine preempts fall in the tail."""
    import numpy as np
    pc = time.perf_counter
    laps: dict[str, list[float]] = {}

    def timed(fn, lap):
        def phase(*args):
            t = pc()
            v = fn(*args)
            lap(pc() - t)
            return v
        return phase

    for method, name in PHASES:
        setattr(r, method, timed(getattr(r, method), laps.setdefault(name, []).append))
    ends: list[float] = []
    advance = r._advance  # the last phase: a tick ends with it

    def tick_end(*args):
        advance(*args)
        ends.append(pc())
    r._advance = tick_end
    r.run()
    noop: list[float] = []
    f = timed(lambda *a: None, noop.append)
    for _ in range(20_000):
        f(1, 2, 3, 4)
    cost = float(np.median(noop))  # one timer around a call: paid by each phase, and by the tick once more
    out = {name: max(0.0, float(np.median(v)) - cost) * 1e9 for name, v in laps.items()}
    out["tick"] = (float(np.median(np.diff(ends))) - (len(PHASES) + 1) * cost) * 1e9
    out["rest"] = max(0.0, out["tick"] - sum(out[name] for _, name in PHASES))
    return out


def section_tick(args) -> dict:
    trees = {"after": None}
    if args.before:
        trees["before"] = Path(args.before).resolve()
    runs: dict[str, list[dict]] = {t: [] for t in trees}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--tick-child", "--tick-ticks", str(args.tick_ticks)]
    for i in range(args.pairs):
        line = [f"pair {i + 1} (load {load()}):"]
        for tree_name, tree in trees.items():
            p = subprocess.run(cmd, capture_output=True, text=True, env=env_for(tree), check=True)
            r = json.loads(p.stdout)
            runs[tree_name].append(r)
            line.append(f"{tree_name}: tick {r['tick_whole_ns'] / 1e3:.2f} us CPU, record build "
                        f"{r['record_build_ns']:.0f} ns")
        print("  " + "  ".join(line), flush=True)
    return {t: {"runs": v, "median": _medians(v)} for t, v in runs.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=6.0, help="length of each real-time run")
    ap.add_argument("--rates", type=float, nargs="+", default=[1000.0, 2000.0])
    ap.add_argument("--policies", nargs="+", choices=["fifo", "other"], default=["fifo", "other"])
    ap.add_argument("--only", nargs="+", choices=["rt", "fast", "startup", "report", "tick"],
                    default=["rt", "fast", "startup", "report", "tick"])
    ap.add_argument("--before", metavar="DIR", help="also run the tree in DIR (before), pair by pair")
    ap.add_argument("--dma-latency-us", type=int, metavar="US",
                    help="rt: each pair also runs cyclictest with its own /dev/cpu_dma_latency request and ewbd "
                         "with loop.realtime.cpu_dma_latency_us=US")
    ap.add_argument("--cpu-hog", type=int, default=0, metavar="N",
                    help="rt: `stress-ng --cpu N` beside every run of the section (stopped after it)")
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--tick-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--tick-ticks", type=int, default=30_000, help="ticks of each in-process loop run (tick)")
    args = ap.parse_args()
    if args.tick_child:
        print(json.dumps(tick_child(args.tick_ticks, 200_000)))
        return 0
    res: dict = {"load_at_start": load(), "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        procs = [w for w in args.only if w not in ("rt", "tick")]
        if procs:
            print("whole processes (fast / start-up / report):", flush=True)
            res["processes"] = section_processes(args, tmp, procs)
        if "tick" in args.only:
            print(f"the tick in process ({args.tick_ticks} ticks of --fast, no writer process):", flush=True)
            res["tick"] = section_tick(args)
        if "rt" in args.only:
            hog = f", `stress-ng --cpu {args.cpu_hog}` beside" if args.cpu_hog else ""
            print(f"real time, {args.seconds:g} s runs, full logging{hog}:", flush=True)
            with cpu_hog(args.cpu_hog):
                res["rt"] = section_rt(args, tmp)
            res["rt_cpu_hog"] = args.cpu_hog
    res["load_at_end"] = load()
    print_summary(res)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=str))
    return 0


def print_summary(res: dict) -> None:
    print(f"\nmedians (load at start {res['load_at_start']}, at end {res['load_at_end']}):")
    pr = res.get("processes")
    if pr:
        for name, d in pr["rows"].items():
            ratio = f"  after/before {d['after']['median'] / d['before']['median']:.3f}" if "before" in d else ""
            print(f"  {name:34s} " + "  ".join(f"{t} {v['median']:.3f}" for t, v in d.items()) + ratio)
        print("  fast-mode log, bytes per second of run: " +
              "  ".join(f"{t} {v:,.0f}" for t, v in pr["fast_log_bytes_per_s"].items()))
    tick = res.get("tick")
    if tick:
        rows = [("tick_whole_ns", "tick in process, CPU (ns)"), ("record_build_ns", "record build alone (ns)"),
                ("compute_p50_ns", "compute p50 (ns)"), ("read_p50_ns", "read p50 (ns)"),
                ("update_p50_ns", "update p50 (ns)"), ("write_p50_ns", "write p50 (ns)")]
        rows += [(f"phase_{name}_p50_ns", f"phase {name} p50 (ns)") for name in [n for _, n in PHASES] + ["rest", "tick"]]
        for key, name in rows:
            vals = {t: d["median"][key] for t, d in tick.items() if key in d["median"]}
            ratio = f"  after/before {vals['after'] / vals['before']:.3f}" if "before" in vals and vals["before"] else ""
            print(f"  {name:34s} " + "  ".join(f"{t} {v:.0f}" for t, v in vals.items()) + ratio)
    for key, d in res.get("rt", {}).items():
        m = d["median"]
        print(f"  rt {key:12s} (medians of the pairs) cyclictest p99 {m['cyclictest_p99_us']:.1f} us, >1 period "
              f"{m['cyclictest_over_period'] * 100:.3f} %; ewbd p99 ratio {m['ratio']:.2f}"
              + (f" (before {m['before_ratio']:.2f})" if "before_ratio" in m else ""))
        for name in ("ewbd", "before", "dma"):
            if f"{name}_p99_us" in m:
                print("      " + _rt_line(name if name != "ewbd" else "after", m, name))

if __name__ == "__main__":
    raise SystemExit(main())
