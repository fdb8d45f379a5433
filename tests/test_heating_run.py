"""The heating run (docs/heating; issue 23, README: The heating run).

* the shipped files are what they say: the profile is 10 full applications (10,217 N) of 3 s,
  10 s apart; the hot overlay differs from the heating one in k_T alone; the heating schedule is
  the shipped one (docs/tuning/schedule-mu-0.35-0.45.yaml) but for its first set;
* the heating run under the heating schedule: no NaN, the plant's mu carried from 0.35 to above
  0.42, and every application that starts at a plant mu <= 0.43 within overshoot <= 8 % and
  2 % settling <= 1.0 s, with no fault;
* the hot variant: the self-locking guard trips (the run ends in fault self_locking) and the plant
  never reports plant_self_locked, while the same run without the guard ends in plant_self_locked,
  later than the trip (the lead time) and with the plant's mu below tan(alpha) at the trip.
Every run is a real `ewbd run --fast` subprocess (the daemon's loop, the scheduler and the safety
checks), run by docs/heating/gen_heating.py, the script of the README's tables: three runs of
125 s simulated, two at a time, about 10 s on the README's machine.
"""
from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from ewbd.metrics import find_steps
from ewbd.profiles import table_from_data

ROOT = Path(__file__).resolve().parents[1]
HEAT = ROOT / "docs" / "heating"
_spec = importlib.util.spec_from_file_location("gen_heating", HEAT / "gen_heating.py")
gen = importlib.util.module_from_spec(_spec)
sys.modules["gen_heating"] = gen  # its dataclasses look their module up
_spec.loader.exec_module(gen)

FULL_N = 10217.0


def test_the_shipped_files_are_what_they_say():
    prof = table_from_data(yaml.safe_load(gen.PROFILE.read_text()), "heating")
    t = np.arange(0.0, prof.duration_s, 1e-3)
    r = np.array([prof.value(x) for x in t])
    k = find_steps(r)
    assert len(k) == 20  # 10 applications, 10 releases
    ups, downs = t[k[0::2]], t[k[1::2]]
    assert np.all(r[k[0::2]] == FULL_N) and np.all(r[k[1::2]] == 0.0)
    assert np.allclose(downs - ups, 3.0, atol=1e-3)  # held 3 s
    assert np.allclose(ups[1:] - downs[:-1], 10.0, atol=1e-3)  # 10 s apart
    main, hot = (yaml.safe_load(p.read_text()) for p in (gen.CONFIG, gen.HOT))
    assert main["plant"].pop("mu_temp_coeff_per_k") < hot["plant"].pop("mu_temp_coeff_per_k")
    assert main == hot
    assert main["rig"]["disc_speed_radps"] == 50.0 and main["plant"]["pad_thermal_enabled"] is True
    shipped = yaml.safe_load(gen.SCHEDULE.read_text())["scheduling"]["sets"]
    assert main["scheduling"]["sets"][1:] == shipped[1:] and main["scheduling"]["sets"][0]["mu"] == shipped[0]["mu"]


@pytest.fixture(scope="module")
def runs():
    return gen.run_all(["heating", "hot", "hot, no guard"], jobs=2)


def test_the_heating_run_meets_its_criteria(runs):
    r = runs["heating"]
    assert r.finite()
    assert r.summary["loop"]["final_state"] == "armed" and not r.faults, r.faults
    apps = gen.applications(r)
    assert len(apps) == 10
    assert apps[0]["mu_step"] == pytest.approx(0.35, abs=1e-9) and apps[-1]["mu_end"] > 0.42  # 0.35 toward 0.45
    assert all(a["judged"] for a in apps)  # every one starts at mu <= 0.43
    for a in apps:
        assert a["overshoot_pct"] <= gen.CRITERIA.max_overshoot_pct, a
        assert a["settling_s"] is not None and a["settling_s"] <= gen.CRITERIA.max_settling_s, a


def test_the_hot_variant_trips_the_guard_before_the_plant_self_locks(runs):
    g = gen.guard_outcome(runs["hot"], runs["hot, no guard"])
    assert g["guarded_faults"] == ["self_locking"], g  # never plant_self_locked
    assert g["unguarded_faults"] == ["plant_self_locked"], g  # the pad would have self-locked
    assert runs["hot"].finite() and runs["hot, no guard"].finite()
    assert g["lead_s"] > 0.0 and g["mu_gap"] > 0.0, g
    assert g["max_mu_after_trip"] < gen.TAN_ALPHA, g  # the release outran the heating
    assert math.isclose(runs["hot"].summary["loop"]["simulated_s"], 125.001, abs_tol=1e-6)  # to the end, released
