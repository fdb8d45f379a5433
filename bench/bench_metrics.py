"""Speed of the batched step metrics (issue 21): ``step_metrics_batch`` on N loops sharing one
setpoint, against the scalar ``step_metrics`` called once per loop.

The N responses are one engine run of the default step (T = 2101 samples at 1 kHz, one step)
with its deviation from the setpoint scaled per loop by 0.5 .. 1.5 (different rise,
overshoot, settling and limit per row). Medians of REPEATS calls; the peak of memory allocated
during one call (numpy's allocations, tracemalloc) beside it, in units of one (N, T) float array.

    .venv/bin/python bench/bench_metrics.py [--loops 10000] [--repeats 7] [--scalar-loops 1000]
"""
from __future__ import annotations

import argparse
import statistics
import time
import tracemalloc

import numpy as np

from ewbd.config import load_config
from ewbd.engine import simulate
from ewbd.metrics import step_metrics, step_metrics_batch, time_at_limit_batch, tracking_integrals_batch
from ewbd.profiles import step


def batch_signals(n: int):
    config, _ = load_config()
    res = simulate(config, step(10217.0))
    a = np.linspace(0.5, 1.5, n)[:, None]
    y = res.setpoint_n + (res.force_n - res.setpoint_n) * a
    v, cur, w = res.voltage_cmd_v * a, res.current_a * a, res.omega_m_radps * a
    return res.t_s, res.setpoint_n, y, v, cur, w, np.abs(v) >= 12.0 - 1e-9, config.dt_s


def timed(fn, repeats: int) -> tuple[float, int]:
    """Median seconds of ``repeats`` calls, and the peak bytes allocated during one."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return statistics.median(times), peak


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--loops", type=int, default=10_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--scalar-loops", type=int, default=1000, help="loops measured one by one (extrapolated)")
    args = ap.parse_args()
    t, r, y, v, cur, w, sat, dt = batch_signals(args.loops)
    n, n_t = y.shape
    one_array = y.nbytes
    [b] = step_metrics_batch(t, r, y, v, cur, w, sat)   # warm up; one step
    batch_s, batch_peak = timed(lambda: step_metrics_batch(t, r, y, v, cur, w, sat), args.repeats)
    integ_s, integ_peak = timed(lambda: (tracking_integrals_batch(t, r, y, b.t_step_s, b.to_n - b.from_n, dt),
                                         time_at_limit_batch(sat, dt)), args.repeats)
    m = min(args.scalar_loops, n)
    t0 = time.perf_counter()
    for i in range(m):
        step_metrics(t, r, y[i], v[i], cur[i], w[i], sat[i])
    scalar_s = (time.perf_counter() - t0) / m * n
    print(f"step metrics, N = {n} loops x T = {n_t} samples, one step, median of {args.repeats}:")
    print(f"  step_metrics_batch:             {batch_s * 1e3:8.1f} ms  {batch_s / n * 1e6:6.2f} us/loop  "
          f"peak alloc {batch_peak / one_array:4.2f} x (N, T) float")
    print(f"  tracking_integrals + at limit:  {integ_s * 1e3:8.1f} ms  {integ_s / n * 1e6:6.2f} us/loop  "
          f"peak alloc {integ_peak / one_array:4.2f} x (N, T) float")
    print(f"  step_metrics one loop at a time:{scalar_s * 1e3:8.1f} ms  {scalar_s / n * 1e6:6.2f} us/loop  "
          f"(measured on {m} loops)")
    print(f"  batch speed-up: {scalar_s / batch_s:.1f}x")


if __name__ == "__main__":
    main()
