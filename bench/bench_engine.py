"""Speed of the closed-loop engine at 1 kHz without logging, in simulated seconds per wall second.

Side by side in one run: the engine on the reference programme (30.5 s simulated), and
a bare baseline (numpy 5x5 step + a minimal PID, nothing else) to show what sensors,
profile and recording add. Medians of REPEATS runs.

    .venv/bin/python bench/bench_engine.py [--repeats 7]
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from ewbd.config import load_config
from ewbd.engine import simulate
from ewbd.profiles import programme
from sim_backend.plant import Plant


def bare_numpy_loop(config, n: int) -> float:
    ad, bd = Plant(config.plant, config.dt_s).discrete_matrices()
    bd = bd[:, 0]
    c0 = config.plant.caliper_stiffness_n_per_m * np.tan(np.radians(config.plant.alpha_deg))
    kp, ki, dt = config.controller.kp, config.controller.ki, config.dt_s
    x = np.zeros(5)
    integ = 0.0
    t0 = time.perf_counter()
    for _ in range(n):
        e = 1000.0 - c0 * x[0]
        integ += ki * dt * e
        u = min(12.0, max(-12.0, kp * e + integ))
        x = ad @ x + bd * u
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    config, _ = load_config()
    prof = programme()
    n = int(prof.duration_s * config.loop.rate_hz) + 1
    simulate(config, prof, 0.1)  # warm up imports and the ZOH
    engine, bare = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        simulate(config, prof)
        engine.append(time.perf_counter() - t0)
        bare.append(bare_numpy_loop(config, n))
    e, b = statistics.median(engine), statistics.median(bare)
    print(f"engine, reference programme at {config.loop.rate_hz:g} Hz, {prof.duration_s:g} s simulated, "
          f"median of {args.repeats}:")
    print(f"  engine:          {e * 1e3:8.1f} ms  {e / n * 1e6:6.2f} us/tick  {prof.duration_s / e:7.1f} x real time")
    print(f"  bare numpy+PID:  {b * 1e3:8.1f} ms  {b / n * 1e6:6.2f} us/tick  {prof.duration_s / b:7.1f} x real time")
    print(f"  engine / bare time ratio: {e / b:.2f}")


if __name__ == "__main__":
    main()
