"""The plant's friction model and screw mode in ``/ewb/plant`` (issue 23): ``pad_temp_c``, ``plant_mu``
and ``screw_back_driven`` of an ``ewbd run --fast`` equal ``ewbd.engine.simulate``'s at every tick
(same config, bit for bit); with the extensions off they are ``plant.ambient_temp_c``, ``plant.mu``
and False; and a log of the earlier six-field ``/ewb/plant`` still reads, reports and replays."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from ewbd.config import load_config
from ewbd.engine import simulate
from ewbd.mcaplog.reader import read_log
from ewbd.mcaplog.schemas import PLANT, topic_schema
from ewbd.profiles import parse_profile

ROOT = Path(__file__).resolve().parents[1]
THERMAL = ("plant.pad_thermal_enabled=true", "rig.disc_speed_radps=50")
NEW_FIELDS = ("pad_temp_c", "plant_mu", "screw_back_driven")
OLD_PLANT_FIELDS = ("x_w_m", "v_w_mps", "theta_m_rad", "omega_m_radps", "i_m_a", "clamp_force_n")


def ewbd(*args: str) -> subprocess.CompletedProcess:
    cp = subprocess.run([sys.executable, "-m", "ewbd", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert cp.returncode == 0, (args, cp.stderr)
    return cp


def fast_run(log: Path, profile: str, sets: tuple[str, ...], duration_s: float | None = None):
    """/ewb/plant of ``ewbd run --fast`` and the engine's result for the same config and profile."""
    extra = ["--duration", str(duration_s)] if duration_s is not None else []
    ewbd("run", "--fast", "--profile", profile, "--log", str(log), "--json", *extra,
         *[a for s in sets for a in ("--set", s)])
    config, _ = load_config(overrides=sets)
    ref = simulate(config, parse_profile(profile), duration_s)
    plant = read_log(log)["/ewb/plant"]
    # every tick, then the exit's safe-state record (one period later)
    assert len(plant) == len(ref.t_s) + 1 and ref.fault is None
    return plant, ref, config


def test_a_heating_run_logs_the_rising_pad_temperature_and_mu_of_the_engine(tmp_path):
    plant, ref, config = fast_run(tmp_path / "hot.mcap", "step:8000", THERMAL, 2.0)
    n = len(ref.t_s)
    temp, mu = plant["pad_temp_c"][:n], plant["plant_mu"][:n]
    for name in NEW_FIELDS:  # the same code path: equal to the bit
        np.testing.assert_array_equal(plant[name][:n], getattr(ref, name), err_msg=name)
    p = config.plant
    # rising: the pad at ambient until contact, then heating all through the hold (measured: +5.4 K
    # and mu +0.0019 over 1.9 s at 8 kN and 50 rad/s, R C = 1000 s)
    assert temp[0] == p.ambient_temp_c and np.all(np.diff(temp) >= 0.0) and temp[-1] - temp[0] > 4.0
    assert mu[0] == p.mu and np.all(np.diff(mu) >= 0.0) and mu[-1] - mu[0] > 1e-3
    # by hand: the mu of tick k is f_T of the pad temperature of tick k-1 (the step's start)
    np.testing.assert_allclose(mu[1:], p.mu * (1.0 + p.mu_temp_coeff_per_k * (temp[:-1] - p.mu_ref_temp_c)),
                               rtol=1e-12)
    assert not plant["screw_back_driven"].any()  # one efficiency (by direction off): always driving


def test_the_screw_mode_is_logged_as_the_engine_has_it(tmp_path):
    prof = tmp_path / "apply_release.yaml"
    prof.write_text("points: [[0, 0], [0.1, 0], [0.1, 8000], [1.2, 8000], [1.2, 0], [2.0, 0]]\n")
    sets = THERMAL + ("plant.screw_efficiency_by_direction=true",)
    plant, ref, _ = fast_run(tmp_path / "screw.mcap", str(prof), sets)
    n = len(ref.t_s)
    back = plant["screw_back_driven"][:n]
    assert back.dtype == bool
    np.testing.assert_array_equal(back, ref.screw_back_driven)
    assert 0 < back.sum() < n  # both modes in the run (a release back-drives the screw)
    for name in ("pad_temp_c", "plant_mu"):
        np.testing.assert_array_equal(plant[name][:n], getattr(ref, name), err_msg=name)


def test_with_everything_off_the_pad_is_at_ambient_and_mu_is_plant_mu(tmp_path):
    plant, ref, config = fast_run(tmp_path / "off.mcap", "step:3000", (), 0.5)
    assert np.all(plant["pad_temp_c"] == config.plant.ambient_temp_c)
    assert np.all(plant["plant_mu"] == config.plant.mu)
    assert not plant["screw_back_driven"].any()
    np.testing.assert_array_equal(plant["clamp_force_n"][:len(ref.t_s)], ref.clamp_force_n)


def _with_old_plant_schema(src: Path, dst: Path) -> None:
    """The log as the writer wrote it before issue 23: /ewb/plant with its first six fields only
    (schema and bodies cut after clamp_force_n; test side only)."""
    old_schema = "".join(topic_schema(PLANT).splitlines(keepends=True)[:len(OLD_PLANT_FIELDS)])
    assert [line.split()[1] for line in old_schema.splitlines()] == list(OLD_PLANT_FIELDS)
    old_body = 4 + 8 * len(OLD_PLANT_FIELDS)  # the CDR header, six float64
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start(profile="", library="tests/test_plant_logging")
        schema_ids: dict[int, int] = {}
        chan_ids: dict[int, int] = {}
        for schema, ch, msg in r.iter_messages(log_time_order=False):
            plant = ch.topic == PLANT.topic
            if schema.id not in schema_ids:
                data = old_schema.encode() if plant else schema.data
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, data)
            if ch.id not in chan_ids:
                chan_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, schema_ids[schema.id],
                                                     dict(ch.metadata))
            body = msg.data[:old_body] if plant else msg.data
            w.add_message(chan_ids[ch.id], msg.log_time, body, msg.publish_time, msg.sequence)
        for m in r.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        for a in r.iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.finish()


def test_a_log_with_the_old_six_field_plant_topic_reads_reports_and_replays(tmp_path):
    new, old = tmp_path / "new.mcap", tmp_path / "old.mcap"
    ewbd("run", "--fast", "--profile", "step:5000", "--duration", "1.0", "--log", str(new), "--json")
    _with_old_plant_schema(new, old)
    got, want = read_log(old), read_log(new)
    assert tuple(got["/ewb/plant"].fields) == OLD_PLANT_FIELDS  # the new fields absent, not invented
    for name in OLD_PLANT_FIELDS:
        np.testing.assert_array_equal(got["/ewb/plant"][name], want["/ewb/plant"][name], err_msg=name)
    report_old, report_new = (json.loads(ewbd("report", str(p), "--json").stdout) for p in (old, new))
    assert report_old["steps"] == report_new["steps"] and len(report_old["steps"]) == 1
    replay = json.loads(ewbd("replay", str(old), "--json").stdout)
    assert replay["samples"] > 900 and replay["max_abs_diff_v"] == 0.0 and replay["bit_exact"]


@pytest.mark.parametrize("name", NEW_FIELDS)
def test_the_schema_describes_the_new_fields(name):
    line = next(ln for ln in topic_schema(PLANT).splitlines() if ln.split()[1] == name)
    assert line.split()[0] == ("bool" if name == "screw_back_driven" else "float64") and "#" in line
