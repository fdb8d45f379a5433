"""The gain scheduler's mu estimate with the screw efficiency by direction: its error on holds
reached by applying and by releasing (README: Gain scheduling, issue 23).

Each run is a real `ewbd run --fast` (the daemon's loop with the scheduler) on a profile that
steps up to two holds and down to two lower ones, at several mu, with the extension on. The
log's samples are then read back through ``FrictionEstimator`` itself (the loop's estimator,
the same inputs), which gives both readings of every hold: ``mu_driving`` (the driving
relation alone, what the estimator did before) and ``mu`` (the relation of the mode the encoder
shows). The replayed ``mu`` equals the logged ``/ewb/control.mu_estimate`` (checked). Per hold:
the estimate at its end minus the plant's mu, and the plant's screw mode at its end.

    .venv/bin/python docs/heating/gen_mu_estimate.py [--gains reference|schedule]
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from ewbd.config import load_config  # noqa: E402
from ewbd.loop.scheduling import FrictionEstimator  # noqa: E402
from ewbd.mcaplog.reader import read_log  # noqa: E402

SCHEDULE = REPO / "docs" / "tuning" / "schedule-mu-0.35-0.45.yaml"
MUS = (0.35, 0.38, 0.40, 0.42, 0.44, 0.45)
#: (from, to, held s): up to 5000 and 10217 N (applying), down to 5000 and 2000 N (releasing)
HOLDS = ((0.0, 5000.0, 3.0), (5000.0, 10217.0, 2.5), (10217.0, 5000.0, 3.0), (5000.0, 2000.0, 3.0))
T0_S = 0.1


def profile() -> dict:
    pts, t = [[0.0, 0.0], [T0_S, 0.0]], T0_S
    for f0, f1, held in HOLDS:
        pts += [[t, f0], [t, f1], [t + held, f1]]
        t += held
    return {"points": pts}


class _Sample:
    __slots__ = ("time_s", "current_a", "force_n", "encoder_angle_rad")


def run(mu: float, gains: str, work: Path) -> dict:
    log = work / f"mu-{mu}-{gains}.mcap"
    cfg = ["--config", str(SCHEDULE)] if gains == "schedule" else ["--set", "scheduling.enabled=true"]
    # the margin at its smallest: the holds are measured, not cut by the check (reported apart)
    argv = [sys.executable, "-m", "ewbd", "run", "--fast", "--json", "--log", str(log), "--overwrite",
            "--profile", str(work / "profile.json"), "--set", f"plant.mu={mu}",
            "--set", "plant.screw_efficiency_by_direction=true", "--set", "scheduling.self_lock_margin_mu=1e-9"] + cfg
    p = subprocess.run(argv, capture_output=True, text=True, cwd=REPO)
    if p.returncode != 0:
        raise RuntimeError(f"mu {mu}: {p.stderr.strip()}")
    data = read_log(log)
    tel, ctl, plant = data["/ewb/telemetry"], data["/ewb/control"], data["/ewb/plant"]
    config, _ = load_config(overrides=[f"plant.mu={mu}", "plant.screw_efficiency_by_direction=true"])
    sc = config.scheduling
    est = FrictionEstimator(config.plant, config.dt_s, sc.estimator_time_constant_s, sc.estimator_min_force_n,
                            sc.estimator_max_motor_speed_radps)
    n = len(ctl) - 1  # the exit's safe-state record ran no tick
    t = (ctl.log_time[:n] - ctl.log_time[0]) / 1e9
    mu_mode, mu_drv, eta = (np.full(n, np.nan) for _ in range(3))
    s = _Sample()
    for k in range(n):
        s.time_s, s.current_a, s.force_n = float(t[k]), float(tel["current_a"][k]), float(tel["force_n"][k])
        s.encoder_angle_rad = float(tel["encoder_angle_rad"][k])
        est.update(s, float(ctl["setpoint_n"][k]))
        mu_mode[k], mu_drv[k], eta[k] = est.mu, est.mu_driving, est.eta
    logged = ctl["mu_estimate"][:n]
    both = ~np.isnan(logged)
    replay_dev = float(np.max(np.abs(mu_mode[both] - logged[both]))) if both.any() else 0.0
    rows, t_hold = [], T0_S
    for f0, f1, held in HOLDS:
        k = int(np.searchsorted(t, t_hold + held - 1e-6)) - 1  # the hold's last tick
        made = (t >= t_hold) & (t <= t[k])
        fresh = lambda x: bool(np.any(np.diff(x[made]) != 0))  # noqa: E731  an estimate made in this hold
        true_mu = float(plant["plant_mu"][k])
        rows.append({"hold": f"{'apply' if f1 > f0 else 'release'} {f0:.0f} -> {f1:.0f} N",
                     "back_driven": bool(plant["screw_back_driven"][k]), "mu": true_mu,
                     "driving_err": mu_drv[k] - true_mu if fresh(mu_drv) else math.nan,
                     "mode_err": mu_mode[k] - true_mu if fresh(mu_mode) else math.nan, "eta": float(eta[k])})
        t_hold += held
    return {"mu": mu, "rows": rows, "replay_dev": replay_dev}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", choices=("reference", "schedule"), default="schedule")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        (work / "profile.json").write_text(json.dumps(profile()))
        with ThreadPoolExecutor(2) as ex:
            results = list(ex.map(lambda mu: run(mu, args.gains, work), MUS))
    limit = math.tan(math.radians(load_config()[0].plant.alpha_deg)) - load_config()[0].scheduling.self_lock_margin_mu
    print(f"gains: {args.gains}; error = estimate at the hold's end - plant mu ('-': no estimate made in the hold)")
    print("| mu | hold | screw at the end | driving relation only | by the mode (eta) |")
    print("|---|---|---|---|---|")
    for r in results:
        for row in r["rows"]:
            d, m = row["driving_err"], row["mode_err"]
            trip = " (trips)" if not math.isnan(d) and row["mu"] + d >= limit else ""
            print(f"| {r['mu']:.2f} | {row['hold']} | {'back-driven' if row['back_driven'] else 'driving'} | "
                  + ("-" if math.isnan(d) else f"{d:+.4f}{trip}") + " | "
                  + ("-" if math.isnan(m) else f"{m:+.4f} ({row['eta']:.3f})") + " |")
    print(f"replayed estimate vs the logged one: max |difference| {max(r['replay_dev'] for r in results):.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
