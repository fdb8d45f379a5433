"""The Monte Carlo sweep's cost per sample with the plant's extensions on (issue 23), in this process.

With no extension on, a sample runs on the batched engine (the linear model, N loops as numpy arrays);
with one on, ``simulate_batch`` refuses it and each sample runs on the scalar engine (``simulate``).
Both through ``montecarlo.run_chunk``, the function the sweep's workers run: the four tolerances of
the README's sweep, the robust gains of docs/tuning, the full 10,217 N step (2.1 s at 1 kHz). The
batched figure is one chunk of --samples; each scalar figure the first --scalar-samples samples.

    .venv/bin/python bench/bench_sweeps_extensions.py [--samples 1000] [--scalar-samples 50]
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GAINS = ROOT / "docs" / "tuning" / "robust-mu-0.35-0.45.yaml"
TOLERANCES = ["plant.motor_resistance_ohm=±10%", "plant.mu=uniform:0.35,0.45",
              "plant.caliper_stiffness_n_per_m=normal:5%", "plant.motor_torque_constant_nm_per_a=±5%"]
CASES = {
    "batched (no extension)": [],
    "scalar: pad heating at 50 rad/s": ["plant.pad_thermal_enabled=true", "rig.disc_speed_radps=50"],
    "scalar: screw by direction": ["plant.screw_efficiency_by_direction=true"],
    "scalar: every extension": ["plant.pad_thermal_enabled=true", "rig.disc_speed_radps=50",
                                "plant.screw_efficiency_by_direction=true", "plant.mu_low_speed_radps=5.0",
                                "plant.wet_table=[[0, 1.0], [1, 0.9]]"],
}


def per_sample_ms(sets: list[str], n: int) -> float:
    from ewbd.config import load_config
    from ewbd.tools import montecarlo
    from ewbd.tools.robustness import tuning_step
    from ewbd.tools.tolerances import parse_tolerance
    config, _ = load_config(GAINS, sets)
    sweep = montecarlo.Sweep(config, tuning_step(config.tuning), tuple(parse_tolerance(t, config) for t in TOLERANCES), 1)
    t0 = time.perf_counter()
    montecarlo.run_chunk(sweep, (0, n))
    return (time.perf_counter() - t0) / n * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=1000, help="batched: samples in its one chunk")
    ap.add_argument("--scalar-samples", type=int, default=50, help="scalar: samples per case")
    args = ap.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs)")
    base = None
    for name, sets in CASES.items():
        ms = per_sample_ms(sets, args.samples if not sets else args.scalar_samples)
        base = base or ms
        print(f"{name:<34} {ms:7.2f} ms per sample  ({ms / base:5.1f} x the batched engine)")


if __name__ == "__main__":
    main()
