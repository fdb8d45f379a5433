"""Gain scheduling over pad friction (ewbd/loop/scheduling.py).

* the estimator's map (static motor current per newton of clamping force against mu) equals
  python-control's DC gains of the same model, built independently, to 1e-9 relative;
* on the model at a constant mu the estimate converges within 0.002 (the self-lock margin);
* on a ``plant.mu_table`` ramp from 0.35 to 0.45 the scheduled controller (the shipped sets)
  meets the robust targets on every full step (overshoot <= 5 %, 2 % settling <= 0.8 s,
  rise <= 0.2 s, command within +-12 V), switches sets as mu rises, and switches without a
  bump (the command's tick-to-tick change at a switch no larger than the loop's own under
  either set);
* an estimate near tan(alpha) latches the self_locking fault;
* with the screw efficiency by direction (plant.screw_efficiency_by_direction): the back-driven
  relation is the driving one times eta_f eta_b at every mu (python-control's DC gains of
  ``continuous_model(..., eta=1/eta_b)``, to 1e-9); the screw's mode as the encoder shows it; a
  hold reached by releasing, back-driven, estimated within 0.002 by its mode's relation where the
  driving relation alone reads 0.07 too high; and the self-locking check on the driving relation's
  reading (an upper bound), which trips in a back-driven hold at mu 0.45 and says both readings.
Every run is a real `ewbd run --fast` subprocess (the daemon's loop on a simulated clock).
"""
from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import control
import numpy as np
import pytest

from ewbd.config import load_config
from ewbd.loop.scheduling import MODE_WINDOW_S, FrictionEstimator, ScrewModeObserver, current_per_force
from ewbd.mcaplog.reader import read_log
from sim_backend.model import continuous_model

ROOT = Path(__file__).resolve().parents[1]
EWBD = [sys.executable, "-m", "ewbd"]
SCHEDULE = ROOT / "docs" / "tuning" / "schedule-mu-0.35-0.45.yaml"
FULL_N = 10217.0


def _run(args, tmp_path, name="run.mcap"):
    log = tmp_path / name
    p = subprocess.run(EWBD + ["run", "--fast", "--json", "--log", str(log)] + args, capture_output=True,
                       text=True, timeout=300, cwd=ROOT)
    return p, log


def test_the_estimators_map_equals_python_controls_dc_gains():
    config, _ = load_config()
    mus = np.array([0.30, 0.35, 0.40, 0.43, 0.45])
    ours = current_per_force(config.plant, mus)
    for mu, r in zip(mus, ours):
        m = continuous_model(config.plant, float(mu))
        force = control.ss(m.A, m.B, np.atleast_2d(m.C), 0.0)
        current = control.ss(m.A, m.B, np.eye(5)[4:5], 0.0)
        ref = float(control.dcgain(current)) / float(control.dcgain(force))
        assert r == pytest.approx(ref, rel=1e-9)
    assert np.all(np.diff(ours) < 0)  # monotonic: invertible


@pytest.mark.parametrize("mu", [0.35, 0.40, 0.45])
def test_the_estimate_converges_at_a_constant_mu(tmp_path, mu):
    p, log = _run(["--profile", "step:5000", "--duration", "3", "--set", f"plant.mu={mu}",
                   "--set", "scheduling.enabled=true"], tmp_path)
    assert p.returncode == 0, p.stderr
    est = read_log(log)["/ewb/control"]["mu_estimate"][:-1]
    made = est[~np.isnan(est)]
    assert made.size > 500  # estimated over the hold
    assert np.all(np.abs(made - mu) <= 0.002), (made.min(), made.max())


def _ramp_profile(path: Path) -> Path:
    pts = [[0.0, 0.0]]
    for k in range(5):  # five full steps, each held 2.5 s then released for 1.5 s
        t0 = 0.1 + 4.0 * k
        pts += [[t0, 0.0], [t0, FULL_N], [t0 + 2.5, FULL_N], [t0 + 2.5, 0.0]]
    pts.append([20.0, 0.0])
    path.write_text(json.dumps({"points": pts}))
    return path


def test_scheduled_gains_over_a_mu_ramp_meet_the_robust_targets_without_a_bump(tmp_path):
    prof = _ramp_profile(tmp_path / "steps.yaml")
    p, log = _run(["--profile", str(prof), "--config", str(SCHEDULE),
                   "--set", "plant.mu_table=[[0, 0.35], [18, 0.45]]"], tmp_path)
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout)
    apply = [s for s in summary["steps"] if s["direction"] == "apply"]
    assert len(apply) == 5
    for s in apply:
        assert s["overshoot_pct"] <= 5.0 and s["rise_time_s"] <= 0.2 and s["settling_time_s"] <= 0.8, s
        assert s["peak_voltage_v"] <= 12.0 + 1e-9, s
    data = read_log(log)
    switches = [e for e in data.events if e.name == "gains"]
    assert len(switches) >= 2, [e.message for e in data.events]  # mu rose through the sets
    ctl = data["/ewb/control"]
    t, u = ctl.log_time, ctl["voltage_cmd_v"]
    du = np.abs(np.diff(u))
    for e in switches:
        k = int(np.searchsorted(t, e.log_time_ns))
        # the loop's own tick-to-tick changes in the held state, under the old set and the new
        own = max(du[k - 300:k - 2].max(), du[k + 3:k + 300].max())
        assert du[k - 2:k + 3].max() <= own + 1e-3, (e.message, du[k - 2:k + 3], own)
    est = ctl["mu_estimate"][:-1]
    assert np.nanmax(est) < math.tan(math.radians(24.5)) - 0.002  # never near self-locking


def test_an_estimate_near_self_locking_latches_a_fault(tmp_path):
    # mu 0.45 is 0.0057 below tan(alpha): a margin of 0.01 puts the estimate inside it
    p, log = _run(["--profile", "step:5000", "--duration", "3", "--set", "plant.mu=0.45",
                   "--set", "scheduling.enabled=true", "--set", "scheduling.self_lock_margin_mu=0.01"], tmp_path)
    assert p.returncode == 1, p.stderr
    summary = json.loads(p.stdout)
    assert summary["faults"]["self_locking"] == 1 and "tan(alpha)" in summary["loop"]["fault_cause"]
    ctl = read_log(log)["/ewb/control"]
    assert ctl["voltage_cmd_v"][-1] == 0.0 and not ctl["output_enabled"][-1]


def test_bad_schedules_are_refused(tmp_path):
    for body, fragment in (("scheduling:\n  sets: [{mu: 0.4, controller: {}}, {mu: 0.35, controller: {}}]\n",
                            "increase"),
                           ("scheduling:\n  sets: [{mu: 0.5, controller: {}}]\n", "self-locking"),
                           ("scheduling:\n  sets: [{mu: 0.4, controller: {kq: 1.0}}]\n", "kq"),
                           ("scheduling:\n  sets: [{mu: 0.4, controller: {output_min_v: 15.0}}]\n", "output_min_v")):
        cfg = tmp_path / "bad.yaml"
        cfg.write_text(body)
        p = subprocess.run(EWBD + ["run", "--fast", "--log", "none", "--config", str(cfg)], capture_output=True,
                           text=True, timeout=60, cwd=ROOT)
        assert p.returncode == 2, (body, p.stderr)
        [line] = p.stderr.strip().splitlines()
        assert fragment in line, (body, line)


BY_DIRECTION = ["--set", "plant.screw_efficiency_by_direction=true", "--set", "scheduling.enabled=true"]


def test_the_back_driven_relation_is_the_driving_one_scaled():
    config, _ = load_config(overrides=["plant.screw_efficiency_by_direction=true"])
    p = config.plant
    eta_b = p.back_driven_efficiency
    mus = np.array([0.30, 0.35, 0.40, 0.43, 0.45])
    back = current_per_force(p, mus, eta=1.0 / eta_b)
    for mu, r in zip(mus, back):
        m = continuous_model(p, float(mu), eta=1.0 / eta_b)
        force = control.ss(m.A, m.B, np.atleast_2d(m.C), 0.0)
        current = control.ss(m.A, m.B, np.eye(5)[4:5], 0.0)
        assert r == pytest.approx(float(control.dcgain(current)) / float(control.dcgain(force)), rel=1e-9)
    # at standstill eta enters the motor row alone: one factor at every mu
    assert back / current_per_force(p, mus) == pytest.approx(p.screw_efficiency * eta_b, rel=1e-9)


class _Sample:
    __slots__ = ("time_s", "current_a", "force_n", "encoder_angle_rad")


def test_the_screw_mode_follows_the_encoder():
    obs = ScrewModeObserver(switch_speed_radps=1.0)
    dt, angle, t = 1e-3, 10.0, 0.0
    window = round(MODE_WINDOW_S / dt)

    def move(speed_radps, ticks):
        nonlocal angle, t
        out = None
        for _ in range(ticks):
            angle += speed_radps * dt
            t += dt
            out = obs.update(angle, t)
        return out
    assert move(0.0, 20) is False  # from rest: driving
    assert move(-10.0, window + 2) is True  # releasing: back-driven
    assert move(0.3, 50) is True  # a creep under half the switch speed changes nothing
    assert move(1.0, window + 2) is None  # at the switch speed: either mode, unknown
    assert move(0.0, 50) is None  # still unknown at rest ...
    assert move(3.0, window + 2) is False  # ... until a clear motion: applying drives it


def _replay(log, config) -> FrictionEstimator:
    """The loop's estimator over the logged samples, up to the end of the log."""
    sc = config.scheduling
    est = FrictionEstimator(config.plant, config.dt_s, sc.estimator_time_constant_s, sc.estimator_min_force_n,
                            sc.estimator_max_motor_speed_radps)
    tel, ctl = log["/ewb/telemetry"], log["/ewb/control"]
    t = (ctl.log_time - ctl.log_time[0]) / 1e9
    s = _Sample()
    for k in range(len(ctl) - 1):  # the exit's safe-state record ran no tick
        s.time_s, s.current_a, s.force_n = float(t[k]), float(tel["current_a"][k]), float(tel["force_n"][k])
        s.encoder_angle_rad = float(tel["encoder_angle_rad"][k])
        est.update(s, float(ctl["setpoint_n"][k]))
    return est


def test_a_hold_reached_by_releasing_inverts_the_back_driven_relation(tmp_path):
    mu = 0.35
    prof = tmp_path / "down.json"
    # up to 5000 N, to full force, back to 5000 N (docs/heating/gen_mu_estimate.py's profile, its first three holds)
    prof.write_text(json.dumps({"points": [[0, 0], [0.1, 0], [0.1, 5000], [3.1, 5000], [3.1, FULL_N], [5.6, FULL_N],
                                           [5.6, 5000], [8.6, 5000]]}))
    p, log = _run(["--profile", str(prof), "--set", f"plant.mu={mu}"] + BY_DIRECTION, tmp_path)
    assert p.returncode == 0, p.stderr
    data = read_log(log)
    assert data["/ewb/plant"]["screw_back_driven"][-2]  # the hold is back-driven
    est = data["/ewb/control"]["mu_estimate"][-2]
    assert abs(est - mu) <= 0.002, est  # by the back-driven relation
    config, _ = load_config(overrides=[f"plant.mu={mu}", "plant.screw_efficiency_by_direction=true"])
    replayed = _replay(data, config)
    assert replayed.back_driven and replayed.eta == pytest.approx(config.plant.back_driven_efficiency)
    assert replayed.mu == pytest.approx(est, abs=1e-5)  # the replay is the loop's estimator
    assert replayed.mu_driving - mu > 0.07  # the driving relation alone: 0.078 too high


def test_the_self_locking_check_reads_the_driving_relation_an_upper_bound(tmp_path):
    # mu 0.45, held at 5000 N after the overshoot's retreat: back-driven; the driving relation reads
    # 0.4543 there, inside the 0.002 margin, while the back-driven one reads 0.45: the check trips, conservatively
    p, log = _run(["--profile", "step:5000", "--duration", "3", "--set", "plant.mu=0.45"] + BY_DIRECTION, tmp_path)
    assert p.returncode == 1, p.stderr
    cause = json.loads(p.stdout)["loop"]["fault_cause"]
    assert "upper bound" in cause and "eta 0.63" in cause, cause
    driving = float(re.search(r"estimate mu (0\.\d+)", cause).group(1))
    by_mode = float(re.search(r"last read (0\.\d+)", cause).group(1))
    limit = math.tan(math.radians(24.5)) - 0.002
    assert driving >= limit - 5e-5, cause  # (printed to 4 places)
    assert abs(by_mode - 0.45) <= 0.003 and by_mode < limit, cause  # still settling at the trip: 0.4481
