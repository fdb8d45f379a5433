"""Sweeps at scale (issue 21): the Monte Carlo sweep and `ewbd tune`, as whole processes, side by side.

1. `ewbd robustness --monte-carlo N` (the full 10,217 N step, 2.1 s at 1 kHz, four tolerances, the
   robust gains): wall time of the whole process and the peak RSS of it and its worker processes
   together (sampled from /proc), median of --repeats;
2. the scalar engine on the same samples, in this process (`simulate` + `metrics_of_result` per
   sample, the values the sweep drew): its time, and that its metrics equal the sweep's (1e-9);
   by default on every sample (--scalar-samples K: the first K, the time then scaled to N and
   said so);
3. `ewbd tune --json` (the robust tuning of docs/tuning) of this checkout against a checkout of
   --before REF (a `git worktree`), whole processes, alternating, median of --tune-repeats;
4. this machine's `bench/bench_engine.py` bare numpy+PID figure (the README's machine: ~62 ms).

    .venv/bin/python bench/bench_sweeps.py [--samples 10000] [--before 805d23e] [--repeats 3]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TOLERANCES = ["plant.motor_resistance_ohm=±10%", "plant.mu=uniform:0.35,0.45",
              "plant.caliper_stiffness_n_per_m=normal:5%", "plant.motor_torque_constant_nm_per_a=±5%"]
GAINS = ROOT / "docs" / "tuning" / "robust-mu-0.35-0.45.yaml"


def _tree_rss_mb(root: int) -> float:
    """Resident memory of a process and all its descendants, from /proc (MB)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            children.setdefault(int(fields[1]), []).append(int(d.name))
            rss[int(d.name)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError):
            continue
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0)
        todo += children.get(pid, [])
    return total / 2 ** 20


def timed(cmd: list[str], cwd: Path, env: dict | None = None) -> tuple[float, float, str]:
    """(wall s, peak RSS MB of the process and its workers together, sampled every 20 ms, stdout)."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=err, text=True)
        peak = 0.0
        while proc.poll() is None:
            peak = max(peak, _tree_rss_mb(proc.pid))
            time.sleep(0.02)
        wall = time.perf_counter() - t0
        out.seek(0)
        err.seek(0)
        if proc.returncode != 0:
            sys.exit(f"bench: {' '.join(cmd)} failed: {err.read().strip().splitlines()[-1:]}")
        return wall, peak, out.read()


def monte_carlo(samples: int, repeats: int) -> dict:
    cmd = [str(ROOT / ".venv" / "bin" / "ewbd"), "robustness", "--config", str(GAINS), "--monte-carlo", str(samples),
           "--json"]
    for t in TOLERANCES:
        cmd += ["--tolerance", t]
    runs = [timed(cmd, ROOT) for _ in range(repeats)]
    rep = json.loads(runs[-1][2])
    return {"wall_s": statistics.median(r[0] for r in runs), "walls_s": [r[0] for r in runs],
            "peak_rss_mb": max(r[1] for r in runs), "report": rep}


def scalar(samples: int, k: int) -> dict:
    """The scalar engine on the sweep's first k samples (the values drawn as the sweep draws them)."""
    from ewbd.config import load_config
    from ewbd.engine import simulate
    from ewbd.metrics import metrics_of_result
    from ewbd.tools import montecarlo
    from ewbd.tools.robustness import tuning_step
    from ewbd.tools.tolerances import draw, parse_tolerance
    config, _ = load_config(GAINS, [])
    tols = [parse_tolerance(t, config) for t in TOLERANCES]
    values = draw(tols, 1, 0, k)
    batch = montecarlo.run_chunk(montecarlo.Sweep(config, tuning_step(config.tuning), tuple(tols), 1), (0, k))
    profile = tuning_step(config.tuning)
    worst = 0.0
    t0 = time.perf_counter()
    for i in range(k):
        sets = [f"{t.key}={float(values[t.key][i])!r}" for t in tols]
        [m] = [s for s in metrics_of_result(simulate(load_config(GAINS, sets)[0], profile)) if s.direction == "apply"][:1]
        for name in ("overshoot_pct", "rise_time_s", "settling_time_s", "peak_current_a"):
            a, b = getattr(m, name), batch[name][i]
            if a is not None:
                worst = max(worst, abs(a - b) / max(abs(a), 1e-12))
    elapsed = time.perf_counter() - t0
    return {"samples": k, "elapsed_s": elapsed, "scaled_to_n_s": elapsed * samples / k, "max_rel_diff": worst}


def tune(before: str | None, repeats: int) -> dict:
    out = {"now": []}
    tree = None
    if before:
        tree = Path(tempfile.mkdtemp(prefix="ewbd-before-")) / "tree"
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), before], cwd=ROOT, check=True,
                       capture_output=True)
        out["before"] = []
    try:
        for _ in range(repeats):
            for which, cwd in (("now", ROOT), ("before", tree)):
                if cwd is None:
                    continue
                env = {**os.environ, "PYTHONPATH": str(cwd)}
                wall, rss, stdout = timed([sys.executable, "-m", "ewbd", "tune", "--json"], cwd, env)
                res = json.loads(stdout)
                out[which].append({"wall_s": wall, "elapsed_s": res["elapsed_s"], "itae": res["objective_value"]["tuned"],
                                   "gains": res["gains"], "worst": res["worst"]["tuned"]})
    finally:
        if tree is not None:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT, capture_output=True)
    return out


def bare_engine_ms() -> float:
    cp = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_engine.py"), "--repeats", "5"], cwd=ROOT,
                        capture_output=True, text=True, check=True)
    line = [ln for ln in cp.stdout.splitlines() if "bare numpy+PID" in ln][0]
    return float(line.split(":")[1].split("ms")[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=10000)
    ap.add_argument("--scalar-samples", type=int, help="the scalar engine on the first K samples only")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--before", help="git ref whose `ewbd tune` to time beside this one's (e.g. 805d23e)")
    ap.add_argument("--tune-repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f}; bench_engine bare numpy+PID {bare_engine_ms():.0f} ms "
          "(README machine ~62 ms)")
    mc = monte_carlo(args.samples, args.repeats)
    y = mc["report"]["yield"]
    print(f"monte carlo N={args.samples}: {mc['wall_s']:.2f} s whole process (median of {mc['walls_s']}), "
          f"peak RSS {mc['peak_rss_mb']:.0f} MB; yield {y['share'] * 100:.2f} % {y['interval']}")
    sc = scalar(args.samples, args.scalar_samples or args.samples)
    note = "" if sc["samples"] == args.samples else f" ({sc['samples']} samples measured, scaled to {args.samples})"
    print(f"scalar engine, same samples: {sc['scaled_to_n_s']:.1f} s{note}; ratio {sc['scaled_to_n_s'] / mc['wall_s']:.1f}x; "
          f"metrics max relative difference {sc['max_rel_diff']:.2g}")
    t = tune(args.before, args.tune_repeats)
    for which, runs in t.items():
        if runs:
            print(f"tune ({which}): {statistics.median(r['wall_s'] for r in runs):.1f} s whole process "
                  f"(elapsed {statistics.median(r['elapsed_s'] for r in runs):.1f} s), worst-case ITAE {runs[0]['itae']:.6f}, "
                  f"overshoot {runs[0]['worst']['overshoot_pct']:.3f} %, settling {runs[0]['worst']['settling_time_s'] * 1e3:.1f} ms")
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
