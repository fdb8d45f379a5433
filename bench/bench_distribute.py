"""When Dask pays off (issue 21 item 4): the fixed and per-task costs of ewbd.tools.distribute's
three ways to run chunks, and the chunk size at which Dask beats one process, for a chunk function
of known cost.

    .venv/bin/python bench/bench_distribute.py [--workers 2] [--repeats 5] [--sample-ms 2] [--samples 600]

Every figure is the median of --repeats runs of ``map_chunks`` (the same call ``ewbd robustness
--monte-carlo`` makes):

* start + stop: one trivial chunk. In-process; a process pool of --workers; ``dask="local"`` (a
  LocalCluster of --workers processes started and closed by the call).
* per task: tiny chunks (a function that returns at once), wall time per chunk from the difference
  between 50 and 500 chunks, so that start and stop cancel. Dask here is a running LocalCluster
  reached by its address (``dask="tcp://..."``), the case of a cluster that outlives the sweep;
  ``dask="local"`` pays the start + stop above on top.
* chunk size: --samples samples of a numpy loop calibrated to --sample-ms per sample in this
  process (5-state matrix-vector steps, the engine's kind of work), split into chunks of 1 to
  samples/workers; wall time per mode and its speed-up over in-process. "pays off": the chunk size
  from which on the mode is faster than in-process (for dask="local", start + stop added), and the
  sweep length (in one process) from which dask="local" is faster at the best chunk size.
"""
from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from ewbd.tools.distribute import map_chunks, sample_chunks  # noqa: E402


def tiny_chunk(chunk: tuple[int, int]) -> int:
    return chunk[1] - chunk[0]


def loop_sample(i: int, steps: int) -> float:
    """A numpy loop of `steps` 5-state matrix-vector steps, seeded by the sample index."""
    rng = np.random.default_rng([7, i])
    a = rng.standard_normal((5, 5)) * 0.4
    x = rng.standard_normal(5)
    for _ in range(steps):
        x = np.tanh(a @ x)
    return float(x.sum())


def loop_chunk(chunk: tuple[int, int], steps: int) -> list[float]:
    return [loop_sample(i, steps) for i in range(*chunk)]


def medians_s(repeats: int, calls: dict) -> dict:
    """The median wall time of each call; the calls take turns within each repeat, so that a change
    in the machine's load (other processes) falls on all of them alike."""
    times: dict = {k: [] for k in calls}
    for _ in range(repeats):
        for k, call in calls.items():
            t0 = time.perf_counter()
            call()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def calibrate_steps(sample_ms: float) -> int:
    probe = 2000
    per_step_s = medians_s(7, {"probe": lambda: loop_sample(0, probe)})["probe"] / probe
    return max(1, round(sample_ms * 1e-3 / per_step_s))


def fixed_costs(workers: int, repeats: int) -> dict[str, float]:
    one = [(0, 1)]
    return medians_s(repeats, {"in-process": lambda: map_chunks(tiny_chunk, one, workers=1),
                               "pool": lambda: map_chunks(tiny_chunk, one, workers=workers),
                               "dask local": lambda: map_chunks(tiny_chunk, one, workers=workers, dask="local")})


def per_task(modes: dict[str, dict], repeats: int) -> dict[str, float]:
    calls = {(name, m): functools.partial(map_chunks, tiny_chunk, sample_chunks(m, 1), **kw)
             for name, kw in modes.items() for m in (50, 500)}
    t = medians_s(repeats, calls)
    return {name: (t[name, 500] - t[name, 50]) / 450 for name in modes}


def chunk_sizes(modes: dict[str, dict], args, steps: int) -> tuple[list[int], dict[str, list[float]]]:
    fn = functools.partial(loop_chunk, steps=steps)
    sizes = sorted({s for s in (1, 3, 10, 30, 100, args.samples // args.workers) if s <= args.samples})
    calls = {(name, s): functools.partial(map_chunks, fn, sample_chunks(args.samples, s), **kw)
             for s in sizes for name, kw in modes.items()}
    t = medians_s(args.repeats, calls)
    return sizes, {name: [t[name, s] for s in sizes] for name in modes}


def report(args, steps: int, fixed: dict, tiny: dict, sizes: list[int], walls: dict) -> None:
    load = " ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"machine: {os.cpu_count()} CPUs, load average {load} at the end; --workers {args.workers}; "
          f"medians of {args.repeats}")
    print("start + stop (one trivial chunk):")
    for name, s in fixed.items():
        print(f"  {name:12s} {s * 1e3:9.1f} ms")
    print("per tiny task (wall, 500 - 50 chunks):")
    for name, s in tiny.items():
        print(f"  {name:12s} {s * 1e6:9.1f} us")
    serial = walls["in-process"]
    print(f"{args.samples} samples of {args.sample_ms:g} ms ({steps} numpy steps each); wall s by chunk size "
          f"(speed-up over in-process):")
    print("  chunk   " + "".join(f"{name:>22s}" for name in walls) + f"{'dask local (+start)':>22s}")
    local = [w + fixed["dask local"] for w in walls["dask running"]]
    for k, s in enumerate(sizes):
        cells = [(walls[n][k], serial[k]) for n in walls] + [(local[k], serial[k])]
        print(f"  {s:5d}   " + "".join(f"{w:12.3f} ({b / w:5.2f}x)" for w, b in cells))
    for name, col in list(walls.items())[1:] + [("dask local (+start)", local)]:
        k = _first_of_the_winning_tail(col, serial)
        print(f"pays off ({name}): " + (f"from chunk size {sizes[k]} on (= {sizes[k] * args.sample_ms:g} ms a chunk)"
                                         if k is not None else "at no chunk size measured"))
    best = max(b / w for w, b in zip(walls["dask running"], serial))
    if best > 1.0:  # T / best + start = T: the serial length from which dask="local" is faster
        print(f"dask local pays off for sweeps longer than {fixed['dask local'] / (1 - 1 / best):.1f} s "
              f"in one process (start + stop {fixed['dask local']:.2f} s, best speed-up {best:.2f}x)")


def _first_of_the_winning_tail(walls: list[float], serial: list[float]) -> int | None:
    """The first index from which every larger chunk size is faster than in-process."""
    k = len(walls)
    while k > 0 and walls[k - 1] < serial[k - 1]:
        k -= 1
    return k if k < len(walls) else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sample-ms", type=float, default=2.0)
    ap.add_argument("--samples", type=int, default=600)
    args = ap.parse_args()
    from distributed import LocalCluster
    steps = calibrate_steps(args.sample_ms)
    fixed = fixed_costs(args.workers, args.repeats)
    with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        modes = {"in-process": {"workers": 1}, "pool": {"workers": args.workers},
                 "dask running": {"workers": args.workers, "dask": cluster.scheduler_address}}
        tiny = per_task(modes, args.repeats)
        sizes, walls = chunk_sizes(modes, args, steps)
    print("command: .venv/bin/python bench/bench_distribute.py " + " ".join(sys.argv[1:]))
    report(args, steps, fixed, tiny, sizes, walls)


if __name__ == "__main__":  # Dask's workers start by spawn and import this file: nothing may run then
    main()
