"""Benchmark of ewbd.mcaplog: log_tick cost in the caller, writer throughput, bytes per tick.

    .venv/bin/python bench/bench_mcap_writer.py [--ticks 300000] [--repeats 3] [--public-api]
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pytest  # noqa: E402

from ewbd.mcaplog import McapLogger  # noqa: E402
from tests import writer_faults  # noqa: E402


def ticks(n: int, t0: int):
    # realistic-ish: full-precision floats that change every tick
    out = []
    for i in range(n):
        lt = t0 + i * 1_000_000
        s = math.sin(i * 0.00731)
        c = math.cos(i * 0.0123)
        out.append((i, lt, lt - 4000, 2.0 * s + 0.01 * c, 50_000 + int(1000 * s), 0.7 * s, 1500.0 * s * s,
                    1500.0, 1500.0 * (1 - s * s), 11.7 * c, 0.8 * c, 0.3 * s, -0.01 * c, abs(c) > 0.99,
                    3.0 + (i % 17) * 0.37, 41.3 + s, i // 5000, i % 16, (i + 5) % 16, 1, 0, 120.0 * c, 1, True, 0.35, 1e-4 * s, 3e-3 * c, 25.0 * s, 400.0 * c,
                    2.0 * s, 1500.0 * s * s, 25.0 + 60.0 * s * s, 0.35 + 0.01 * s, c > 0.0))
    return out


def run(n: int, public: bool, blocking: bool = True):
    data = ticks(n, time.time_ns())
    with tempfile.TemporaryDirectory() as d, pytest.MonkeyPatch.context() as mp:
        if public:  # the test writer that finds no fast path (tests/writer_faults.py)
            writer_faults.inject(mp, {"public_api_only": True})
        p = Path(d) / "bench.mcap"
        lg = McapLogger(p, metadata={"config": {"bench": "1"}}, attachments=[], with_plant=True, blocking=blocking)
        lg.start()
        pc = time.perf_counter_ns
        costs = []
        t0 = time.perf_counter()
        for i, t in enumerate(data):
            if i % 50 == 7:  # sample the caller cost (timer overhead subtracted below)
                a = pc()
                lg.log_tick(t)
                costs.append(pc() - a)
            else:
                lg.log_tick(t)
        st = lg.close()
        dt = time.perf_counter() - t0
        size = p.stat().st_size
    timer = []
    for _ in range(2000):
        a = pc()
        timer.append(pc() - a)
    return st, dt, size, statistics.median(costs) - statistics.median(timer), statistics.quantiles(costs, n=100)[98]


def caller_only(n: int = 100_000):
    """log_tick cost with a non-blocking logger whose writer keeps up (no waiting)."""
    data = ticks(n, time.time_ns())
    with tempfile.TemporaryDirectory() as d:
        lg = McapLogger(Path(d) / "c.mcap", metadata={}, attachments=[], with_plant=True, blocking=False)
        lg.start()
        pc = time.perf_counter_ns
        costs = []
        for t in data:
            a = pc()
            lg.log_tick(t)
            costs.append(pc() - a)
            # ~1 kHz-like spacing is not needed for the cost; keep the writer from overflowing
        lg.close()
    return statistics.median(costs), statistics.quantiles(costs, n=100)[98], max(costs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=300_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--public-api", action="store_true", help="mcap Writer.add_message path only")
    a = ap.parse_args()
    rates, bpt = [], []
    for _ in range(a.repeats):
        st, dt, size, _c, _p99 = run(a.ticks, a.public_api)
        assert st.writer_error is None and st.ticks_logged == a.ticks and st.ticks_dropped == 0
        rates.append(a.ticks / dt)
        bpt.append(size / a.ticks)
    med, p99, mx = caller_only()
    path = "public Writer.add_message" if a.public_api else "fast chunk-builder path"
    print(f"writer path: {path}")
    print(f"blocking mode, {a.ticks} ticks x {a.repeats}: writer sustained median {statistics.median(rates):,.0f} ticks/s "
          f"(= {4 * statistics.median(rates):,.0f} msgs/s, 4 periodic topics), runs {[f'{r:,.0f}' for r in rates]}")
    print(f"MCAP bytes per tick (zstd, 4 topics): median {statistics.median(bpt):.1f}")
    print(f"log_tick cost in caller: median {med:.0f} ns, p99 {p99:.0f} ns, max {mx / 1000:.0f} us (incl. handover ticks)")


if __name__ == "__main__":
    main()
