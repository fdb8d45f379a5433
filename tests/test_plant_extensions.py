"""The plant's extensions (issue 23) checked by hand calculation, and the linear model unchanged.

Each expected number is derived here, independently of sim_backend/friction.py: the pad's
exponential from its differential equation, eta_b from a closed form of the screw's geometry,
tanh as literals, the screw's power from the state by the force balance, the motor row from
the reference's entries. Tolerances are stated at each assertion.

With every extension off, the engine's signals must equal those of the code before issue 23 to
the bit: tests/data/pre-extension-digests.json holds the sha256 of each signal's float64 bytes,
made from a checkout of e57711f (how: its "made_with").
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ewbd.cli import main
from ewbd.config import load_config
from ewbd.engine import simulate
from ewbd.errors import ConfigError
from ewbd.mcaplog.reader import read_log
from ewbd.profiles import programme
from ewbd.programmes import parse_programme
from sim_backend.friction import BACK_DRIVEN, DRIVING, PadThermal, speed_factor
from sim_backend.model import continuous_model, zoh
from sim_backend.plant import Plant

ROOT = Path(__file__).resolve().parents[1]
DIGESTS = Path(__file__).with_name("data") / "pre-extension-digests.json"
DIRECTION = "plant.screw_efficiency_by_direction=true"


def config(*sets: str):
    return load_config(None, list(sets))[0]


def tan_alpha(p) -> float:
    return math.tan(math.radians(p.alpha_deg))


# ---------------------------------------------------------------- the pad's temperature
def test_pad_thermal_steady_temperature_and_time_constant_with_the_power_prescribed():
    # C dT/dt = s P - (T - T_amb)/R with P held: T = T_amb + s P R (1 - exp(-t / (R C))) from rest.
    # C = 5 J/K, R = 2 K/W, s = 0.05, P = 1000 W: T_inf = 25 + 0.05 * 1000 * 2 = 125 C, R C = 10 s.
    dt = 1e-3
    pad = PadThermal(5.0, 2.0, 0.05, 25.0, dt)
    temps = np.array([pad.step(1000.0) for _ in range(60_000)])     # 60 s = 6 R C
    t = np.arange(1, len(temps) + 1) * dt
    exact = 125.0 - 100.0 * np.exp(-t / 10.0)
    assert np.max(np.abs(temps - exact)) < 1e-9                    # stepped exactly for a held P
    k63 = int(np.argmax(temps >= 25.0 + 100.0 * (1.0 - math.exp(-1.0))))  # the 63.2 % point
    assert abs(t[k63] - 10.0) <= 2 * dt                             # at R C, within 2 steps
    for _ in range(240):                                            # 30 R C more, in 1 s steps
        for _ in range(1000):
            pad.step(1000.0)
    assert pad.temp_c == pytest.approx(125.0, abs=1e-9)             # 100 K e^-30 = 9e-12 K
    cool = [pad.step(0.0) for _ in range(10_000)]                   # off the disc: back towards T_amb
    assert cool[-1] == pytest.approx(25.0 + 100.0 * math.exp(-1.0), abs=1e-6)


def test_plant_pad_heats_at_a_constant_clamp_force_and_disc_speed():
    # mu held (k_T = 0: f_T = 1), F_c held at 1000 N (the plant set to the static equilibrium of a
    # held voltage), the disc at 10 rad/s: P = 2 * 0.35 * 1000 N * 10 rad/s * 0.11 m = 770 W,
    # T_inf = 25 + 0.05 * 770 * 2 = 102 C; R C = 2 K/W * 1 J/K = 2 s.
    c = config("plant.pad_thermal_enabled=true", "plant.mu_temp_coeff_per_k=0.0",
               "plant.pad_heat_capacity_j_per_k=1.0", "rig.disc_speed_radps=10.0")
    p = c.plant
    m = continuous_model(p)
    u = 1000.0 / m.dc_gain_n_per_v()
    x_eq = -np.linalg.solve(m.A, m.B[:, 0] * u)                     # set-up only: the held state
    plant = Plant(p, c.dt_s, c.rig)
    plant.reset(list(x_eq))
    temps, forces = [], []
    for _ in range(30_000):                                         # 30 s = 15 R C
        forces.append(plant.step(u))
        temps.append(plant.pad_temp_c)
    assert np.ptp(forces) < 1e-6 and forces[0] == pytest.approx(1000.0, abs=1e-6)   # F_c held
    assert plant.mu == pytest.approx(0.35, abs=1e-15)
    temps = np.array(temps)
    t = np.arange(1, len(temps) + 1) * c.dt_s
    assert np.max(np.abs(temps - (102.0 - 77.0 * np.exp(-t / 2.0)))) < 1e-6   # F_c within 1e-6 N
    k63 = int(np.argmax(temps >= 25.0 + 77.0 * (1.0 - math.exp(-1.0))))
    assert abs(t[k63] - 2.0) <= 2 * c.dt_s                          # the 63.2 % point at R C
    assert temps[-1] == pytest.approx(102.0, abs=1e-4)              # 77 K e^-15 = 2.4e-5 K


# ---------------------------------------------------------------- the screw's efficiency by direction
def eta_b_by_hand(eta_f: float, lead_m: float, d_m: float) -> float:
    """eta_b without a single angle: with t = tan(lambda) = lead / (pi d_m) and u = tan(phi),
    eta_f = tan(lambda) / tan(lambda + phi) = t (1 - t u) / (t + u) gives u = t (1 - eta_f) / (eta_f + t^2),
    and eta_b = tan(lambda - phi) / tan(lambda) = (t - u) / (t (1 + t u))
              = (2 eta_f - 1 + t^2) / (eta_f + t^2 (2 - eta_f))."""
    t2 = (lead_m / (math.pi * d_m)) ** 2
    return (2 * eta_f - 1 + t2) / (eta_f + t2 * (2 - eta_f))


def test_back_driven_efficiency_from_the_screw_geometry():
    p = config(DIRECTION).plant
    assert (p.screw_efficiency, p.lead_m, p.screw_mean_diameter_m) == (0.63, 0.003, 0.010)   # the defaults
    t2 = (0.003 / (math.pi * 0.010)) ** 2                          # tan^2(lambda) = 0.0091189
    hand = eta_b_by_hand(0.63, 0.003, 0.010)
    assert hand == pytest.approx(0.4188667, abs=1e-7)
    assert p.back_driven_efficiency == pytest.approx(hand, abs=1e-12)
    # small angles: eta_b ~ 2 - 1/eta_f = 0.41270, the closed form's error below its first-order
    # term 2 (1 - eta_f)^2 / eta_f^2 tan^2(lambda) = 0.00629 (0.00617 here)
    small = 2 - 1 / 0.63
    assert 0.0 < p.back_driven_efficiency - small <= 2 * (1 - 0.63) ** 2 / 0.63 ** 2 * t2
    assert small == pytest.approx(0.42, abs=0.01) and p.back_driven_efficiency == pytest.approx(0.42, abs=0.002)
    plant = Plant(p, 1e-3)
    assert plant.etas == (0.63, pytest.approx(1 / hand, rel=1e-12))  # the divisors per mode
    for eta_f, lead, d in ((0.5, 0.003, 0.010), (0.9, 0.005, 0.008), (0.7, 0.003, 0.030)):
        q = config(DIRECTION, f"plant.screw_efficiency={eta_f}", f"plant.lead_m={lead}",
                   f"plant.screw_mean_diameter_m={d}").plant
        assert q.back_driven_efficiency == pytest.approx(eta_b_by_hand(eta_f, lead, d), abs=1e-12)


@pytest.mark.parametrize("eta_f", [0.45, 0.49])   # eta_b = -0.196, -0.022: 2 eta_f - 1 + tan^2 < 0
def test_a_self_locking_screw_is_refused_at_load_naming_the_keys(eta_f, tmp_path):
    with pytest.raises(ConfigError) as err:
        config(DIRECTION, f"plant.screw_efficiency={eta_f}")
    msg = str(err.value)
    assert "\n" not in msg and "self-locks" in msg
    assert all(k in msg for k in ("screw_efficiency", "lead_m", "screw_mean_diameter_m"))
    # eta_f = 0.5 at the default geometry: eta_b = t^2 / (0.5 + 1.5 t^2) = 0.0179 > 0, accepted
    assert config(DIRECTION, "plant.screw_efficiency=0.5").plant.back_driven_efficiency == pytest.approx(
        0.0091189 / (0.5 + 1.5 * 0.0091189), abs=1e-6)
    p = subprocess.run([sys.executable, "-m", "ewbd", "run", "--fast", "--duration", "0.5", "--log", "none",
                        "--set", DIRECTION, "--set", f"plant.screw_efficiency={eta_f}"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert all(k in lines[0] for k in ("screw_efficiency", "lead_m", "screw_mean_diameter_m"))


def motor_row_by_hand(p) -> dict[int, float]:
    """The screw's terms of the motor row (A[3, 0..3], reference section 2) for eta = 1:
    K_a a3 / (J_m a4), D_a a3 / (J_m a4), -K_a a3^2 / J_m, -D_a a3^2 / J_m (the last without the
    motor's own friction), a3 = L_a / (2 pi N), a4 = cos(alpha) for the optimized wedge."""
    a3 = p.lead_m / (2 * math.pi * p.gear_ratio)
    a4 = math.cos(math.radians(p.alpha_deg))
    jm, ka, da = p.motor_inertia_kg_m2, p.screw_stiffness_n_per_m, p.screw_damping_n_s_per_m
    return {0: ka * a3 / (jm * a4), 1: da * a3 / (jm * a4), 2: -ka * a3 ** 2 / jm, 3: -da * a3 ** 2 / jm}


def test_the_motor_row_per_mode_divides_by_eta_f_driving_and_multiplies_by_eta_b_back_driven():
    p = config(DIRECTION).plant
    eta_f, eta_b = 0.63, eta_b_by_hand(0.63, p.lead_m, p.screw_mean_diameter_m)
    plant = Plant(p, 1e-3)
    hand = motor_row_by_hand(p)
    friction = -p.motor_friction_nm_s_per_rad / p.motor_inertia_kg_m2
    base = continuous_model(p)
    for mode, factor in ((DRIVING, 1 / eta_f), (BACK_DRIVEN, eta_b)):
        a = continuous_model(p, eta=plant.etas[mode]).A
        for j, v in hand.items():
            got = a[3, 3] - friction if j == 3 else a[3, j]
            assert got == pytest.approx(v * factor, rel=1e-12), (mode, j)
        assert a[3, 4] == base.A[3, 4] and np.array_equal(np.delete(a, 3, axis=0), np.delete(base.A, 3, axis=0))
    # the plant steps on those matrices in each mode: one step from a loaded state, by hand
    x0 = [2.0e-4, 1.0e-3, 1.2, 5.0, 0.3]
    for mode in (DRIVING, BACK_DRIVEN):
        plant.reset(x0)
        plant.screw_mode = mode
        plant.step(2.0)
        ad, bd = zoh(continuous_model(p, eta=plant.etas[mode]), 1e-3)
        expected = ad @ np.array(x0) + bd[:, 0] * 2.0
        assert np.allclose(plant.x, expected, rtol=1e-12, atol=0.0), mode


def screw_power_w(p, r) -> np.ndarray:
    """The power the motor passes into the screw, from the true state: the screw force
    F_m = K_a (a3 theta_m - x_w / a4) + D_a (a3 omega_m - v_w / a4) times the nut's speed a3 omega_m
    (> 0: the motor drives the screw, < 0: the wedge drives the motor back)."""
    a3 = p.lead_m / (2 * math.pi * p.gear_ratio)
    a4 = math.cos(math.radians(p.alpha_deg)) if p.geometry == "optimized" else 1.0
    theta = r.theta_m_rad  # + theta_rest_rad: 0 without the air gap
    force = (p.screw_stiffness_n_per_m * (a3 * theta - r.x_w_m / a4)
             + p.screw_damping_n_s_per_m * (a3 * r.omega_m_radps - r.v_w_mps / a4))
    return force * a3 * r.omega_m_radps


def modes_by_the_rule(power: np.ndarray, omega: np.ndarray, ticks: int, speed: float) -> np.ndarray:
    """The mode rule replayed on the recorded rows (row k: the state after step k, the mode for step
    k + 1): the mode is kept until the power has had the other sign ``ticks`` rows in a row and
    |omega_m| > ``speed``."""
    mode, run, out = DRIVING, 0, [DRIVING]
    for k in range(1, len(power)):
        against = power[k] < 0.0 if mode == DRIVING else power[k] > 0.0
        run = run + 1 if against else 0
        if against and run >= ticks and abs(omega[k]) > speed:
            mode, run = 1 - mode, 0
        out.append(mode)
    return np.array(out)


# ticks, speed: the bound on the mode switches on the reference programme (measured 529 and 1428) and
# on the energy that flows against the mode as a share of the mode's own (measured: driving 2.3 %,
# back-driven 3.7 %; and 0.8 %, 1.2 %): all of it within the rule's windows (replayed below)
MODE_RULES = [(3, 1.0, 600, 0.05), (2, 0.3, 1600, 0.02)]


@pytest.mark.parametrize("ticks, speed, max_switches, max_against", MODE_RULES)
def test_power_flow_sign_per_mode_and_the_switches_on_the_reference_programme(ticks, speed, max_switches,
                                                                               max_against):
    c = config(DIRECTION, f"plant.screw_mode_switch_ticks={ticks}", f"plant.screw_mode_switch_speed_radps={speed}")
    r = simulate(c, programme())
    assert r.fault is None
    power = screw_power_w(c.plant, r)
    mode = r.screw_back_driven.astype(int)
    # every row follows the documented rule, so the mode disagrees with the power's sign only within
    # the rule's windows (fewer than `ticks` rows, or |omega_m| at most `speed`)
    assert np.array_equal(modes_by_the_rule(power, r.omega_m_radps, ticks, speed), mode)
    used = mode[:-1]                                                # the mode of the step from row k to k + 1
    fwd = (np.maximum(power[:-1], 0) + np.maximum(power[1:], 0)) / 2 * c.dt_s   # trapezoid per step, J
    back = (np.maximum(-power[:-1], 0) + np.maximum(-power[1:], 0)) / 2 * c.dt_s
    drv_back, drv_fwd = back[used == DRIVING].sum(), fwd[used == DRIVING].sum()
    bk_fwd, bk_back = fwd[used == BACK_DRIVEN].sum(), back[used == BACK_DRIVEN].sum()
    switches = int(np.count_nonzero(np.diff(mode)))
    print(f"\nticks {ticks}, {speed} rad/s: {switches} switches; driving passes back {drv_back:.4f} J of "
          f"{drv_fwd:.4f} J, back-driven passes forward {bk_fwd:.4f} J of {bk_back:.4f} J")
    assert drv_fwd > 0.5 and bk_back > 0.5                          # both modes carry the applications' energy
    assert drv_back <= max_against * drv_fwd and bk_fwd <= max_against * bk_back
    assert 12 <= switches <= max_switches                           # at least one there and back per step


def test_mode_switches_at_the_shipped_defaults_reported_and_bounded():
    c = config(DIRECTION)
    r = simulate(c, programme())
    switches = int(np.count_nonzero(np.diff(r.screw_back_driven.astype(int))))
    p = c.plant
    print(f"\nshipped mode rule: {p.screw_mode_switch_ticks} ticks, {p.screw_mode_switch_speed_radps} rad/s: "
          f"{switches} switches on the reference programme")
    # at most one switch per `ticks` rows (the rule needs that many rows against the mode)
    assert 12 <= switches <= len(r.t_s) / p.screw_mode_switch_ticks
    assert switches <= 2000      # the hunting bounded: 529 at 3 ticks, 1 rad/s; 1428 at 2 ticks, 0.3 rad/s


# ---------------------------------------------------------------- the pad's low-speed friction
def test_speed_factor_at_zero_omega_s_and_three_omega_s():
    assert speed_factor(0.0, 4.0) == 0.0
    assert speed_factor(4.0, 4.0) == pytest.approx(0.7615941559557649, abs=1e-15)    # tanh 1
    assert speed_factor(12.0, 4.0) == pytest.approx(0.9950547536867305, abs=1e-15)   # tanh 3
    assert speed_factor(0.0, None) == speed_factor(50.0, None) == 1.0                 # off: s = 1
    for omega, s in ((0.0, 0.0), (4.0, 0.7615941559557649), (12.0, 0.9950547536867305)):
        c = config("plant.mu_low_speed_radps=4.0", f"rig.disc_speed_radps={omega}")
        plant = Plant(c.plant, c.dt_s, c.rig)
        assert plant.mu == pytest.approx(0.35 * s, abs=1e-15)      # mu = mu_base s(omega)
        plant.step(1.0)
        assert math.isfinite(plant.force_n)


# ---------------------------------------------------------------- the plant self-locks
HOT = ("plant.pad_thermal_enabled=true", "plant.mu_temp_coeff_per_k=0.01", "plant.pad_heat_capacity_j_per_k=50.0",
       "rig.disc_speed_radps=50.0")


@pytest.mark.parametrize("sets, profile, locks_s", [
    # f_wet from 1 to 1.5 over 10 s: mu = 0.35 f_wet reaches tan(24.5 deg) = 0.45573 at f_wet 1.30208, t = 6.042 s
    (("plant.wet_table=[[0.0, 1.0], [10.0, 1.5]]",), "programme", (6.04, 6.05)),
    # a hot pad: f_T = 1 + 0.01 (T - 25) reaches 1.30208 at 55.2 C; ~39 kW of which 5 % into 50 J/K at full force
    (HOT, "step:10217@0.1", (0.3, 2.0)),
])
def test_a_plant_whose_mu_reaches_tan_alpha_ends_the_run_as_plant_self_locked(sets, profile, locks_s):
    c = config(*sets)
    r = simulate(c, parse_programme(profile), 10.0)
    assert r.fault == "plant_self_locked"
    assert locks_s[0] <= r.t_s[-1] <= locks_s[1], r.t_s[-1]
    for name, v in vars(r).items():
        if isinstance(v, np.ndarray):
            assert np.all(np.isfinite(v)), name                   # never a NaN
    assert r.plant_mu.max() < tan_alpha(c.plant) and r.plant_mu[-1] > tan_alpha(c.plant) - 2e-3


def test_ewbd_run_fast_ends_in_the_plant_self_locked_fault(tmp_path):
    log = tmp_path / "hot.mcap"
    p = subprocess.run([sys.executable, "-m", "ewbd", "run", "--fast", "--profile", "step:10217@0.1", "--duration", "5",
                        "--log", str(log), "--json", *sum((["--set", s] for s in HOT), [])],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert p.returncode == 1, (p.stdout[-2000:], p.stderr[-2000:])
    assert "plant_self_locked" in p.stderr and "Traceback" not in p.stderr
    assert "plant_self_locked" in p.stdout                         # the summary names the fault
    assert "plant_self_locked" in json.dumps(read_log(log).events, default=str)


# ---------------------------------------------------------------- every extension off: unchanged
def signal_digests(r) -> dict[str, str]:
    """sha256 of each signal's float64 bytes (bools and counts cast to float64), as the data file's
    ``made_with`` made them."""
    return {k: hashlib.sha256(np.ascontiguousarray(v, dtype=np.float64).tobytes()).hexdigest()
            for k, v in vars(r).items() if isinstance(v, np.ndarray)}


BEFORE = json.loads(DIGESTS.read_text())


@pytest.mark.parametrize("case", sorted(BEFORE["cases"]))
def test_with_every_extension_off_the_signals_equal_the_code_before_the_extensions(case):
    want = BEFORE["cases"][case]
    c = config(*want["sets"])
    r = simulate(c, programme())
    got = signal_digests(r)
    assert len(r.t_s) == want["ticks"] and r.fault is None
    assert {k: got[k] for k in want["signals"]} == want["signals"]  # every signal of then, to the bit
    # the new signals: the pad at ambient, the screw driving, mu as the linear model has it (the step's own)
    assert np.all(r.pad_temp_c == c.plant.ambient_temp_c) and not r.screw_back_driven.any()
    mu_of_step = [c.plant.mu_at(0.0)] + [c.plant.mu_at((k - 1) * c.dt_s) for k in range(1, len(r.t_s))]
    assert np.array_equal(r.plant_mu, mu_of_step)


def test_the_readme_programme_table_is_what_ewbd_simulate_prints():
    text = (ROOT / "README.md").read_text().splitlines()
    start = next(i for i, line in enumerate(text) if "Produced by `ewbd simulate --profile programme`" in line)
    block = []
    for line in text[start + 2:]:
        if not line.startswith("    "):
            break
        block.append(line[4:])
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        assert main(["simulate", "--profile", "programme"]) == 0
    printed = out.getvalue().splitlines()
    shown = [line for line in block if line.strip() != "..."]
    assert len(shown) >= 11 and shown[0] == "apply steps:"
    at = 0
    for line in shown:                                             # every row exactly, in order
        assert line in printed[at:], line
        at = printed.index(line, at) + 1


def test_with_every_extension_off_the_logged_trajectories_equal_the_code_before_the_extensions(tmp_path):
    want = BEFORE["log"]
    log = tmp_path / "programme.mcap"
    p = subprocess.run([sys.executable, "-m", "ewbd", *want["argv"], "--log", str(log)], capture_output=True, text=True,
                       cwd=tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    topics = read_log(log).topics
    got = {}
    for name in want["fields"]:
        topic, field = name.rsplit(".", 1)
        v = np.ascontiguousarray(topics[topic].fields[field], dtype=np.float64)
        got[name] = hashlib.sha256(v.tobytes()).hexdigest()
    assert got == want["fields"]                                   # every logged field of then, to the bit
