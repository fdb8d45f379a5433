"""Speed of the closed-loop engine with every plant extension on (issue 23), in simulated seconds per
wall second, side by side with the extensions off and bench_engine's bare numpy+PID loop.

"Every extension": the screw's efficiency by direction, the pad's temperature with the disc at
50 rad/s, the low-speed sigmoid, a wet table and the air gap (the ``ON`` settings below), on the
reference programme (30.5 s simulated at 1 kHz). The rounds alternate (off, on, bare), medians of
``--repeats``. The target (>= 100x real time on the README's machine, where the bare loop takes
~62 ms) is judged by scaling with the bare loop's time here. ``--profile N`` prints the top N
functions of one run with the extensions on (cProfile, cumulative).

    .venv/bin/python bench/bench_plant_extensions.py [--repeats 7] [--profile 25]
"""
from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_engine import bare_numpy_loop  # noqa: E402  the one bare loop, bench_engine's

from ewbd.config import load_config  # noqa: E402
from ewbd.engine import simulate  # noqa: E402
from ewbd.profiles import programme  # noqa: E402

ON = ["plant.screw_efficiency_by_direction=true", "plant.pad_thermal_enabled=true", "rig.disc_speed_radps=50.0",
      "plant.mu_low_speed_radps=5.0", "plant.wet_table=[[0.0, 1.0], [10.0, 0.9], [20.0, 1.0]]",
      "plant.air_gap_enabled=true"]
README_BARE_S = 0.062   # the bare loop on the README's machine (README: Benchmarks)
TARGET_X = 100.0


def timed(config, prof) -> tuple[float, object]:
    t0 = time.perf_counter()
    r = simulate(config, prof)
    return time.perf_counter() - t0, r


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="cProfile one run with the extensions on")
    args = ap.parse_args()
    off, on = load_config()[0], load_config(None, ON)[0]
    prof = programme()
    n = int(prof.duration_s * off.loop.rate_hz) + 1
    simulate(off, prof, 0.1)
    simulate(on, prof, 0.1)  # warm up imports and the ZOH
    t_off, t_on, t_bare = [], [], []
    result = None
    load0 = os.getloadavg()
    for _ in range(args.repeats):
        t_off.append(timed(off, prof)[0])
        dt, result = timed(on, prof)
        t_on.append(dt)
        t_bare.append(bare_numpy_loop(off, n))
    load1 = os.getloadavg()
    e_off, e_on, b = (statistics.median(x) for x in (t_off, t_on, t_bare))
    scale = README_BARE_S / b
    print(f"engine, reference programme at {off.loop.rate_hz:g} Hz, {prof.duration_s:g} s simulated, median of "
          f"{args.repeats} (load average {load0[0]:.2f} at the start, {load1[0]:.2f} at the end):")
    for name, t in (("extensions off", e_off), ("every extension on", e_on), ("bare numpy+PID", b)):
        print(f"  {name:20s} {t * 1e3:8.1f} ms  {t / n * 1e6:6.2f} us/tick  {prof.duration_s / t:7.1f} x real time"
              f"  ({prof.duration_s / (t * scale):6.1f} x scaled to the README's machine)")
    print(f"  on / off time ratio: {e_on / e_off:.2f}; this machine's bare loop is {1 / scale:.2f}x the README's")
    verdict = "met" if prof.duration_s / (e_on * scale) >= TARGET_X else "missed"
    print(f"  target >= {TARGET_X:g}x real time with every extension on (scaled): {verdict}")
    switches = int(np.count_nonzero(np.diff(result.screw_back_driven.astype(int))))
    print(f"  the run with every extension on: {switches} screw mode switches, pad {result.pad_temp_c[-1]:.1f} C "
          f"at the end, plant mu {result.plant_mu.min():.4f} .. {result.plant_mu.max():.4f}, fault {result.fault}")
    if args.profile:
        pr = cProfile.Profile()
        pr.enable()
        simulate(on, prof)
        pr.disable()
        pstats.Stats(pr).sort_stats("tottime").print_stats(args.profile)


if __name__ == "__main__":
    main()
