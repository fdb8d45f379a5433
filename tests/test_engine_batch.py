"""The batched engine against the scalar one, sample by sample.

``simulate_batch`` steps N loops as numpy arrays; sample i must equal ``simulate`` of the config with
that sample's keys set through the schema (``--set``), on every recorded signal of every tick.
Tolerance: 1e-9 of the signal's range, the issue's bound (the two compute the same IEEE expressions
in the same order from the same matrices: on this case set they agree to the last bit). 24 seeded random cases cover both geometries,
saturation, each anti-windup mode, both derivative placements, each discretization method, the
air gap and sensor noise. The batched parts are tied to their scalar twins by name below
(``BatchPID`` to ``PID``, ``BatchPlant`` to ``Plant``, ``BatchSensors`` to ``Sensors``).
"""
import numpy as np
import pytest

from ewbd.config import load_config
from ewbd.controller import PID, BatchPID
from ewbd.engine import BATCH_SIGNALS, simulate, simulate_batch
from ewbd.profiles import Profile, parse_profile
from sim_backend.model import PlantValues
from sim_backend.plant import BatchPlant, Plant
from sim_backend.sensors import BatchSensors, Sensors

TOLERANCE = 1e-9
SAMPLES = 4
# apply, partial release, release: rising and falling steps, the air gap closing and opening
PROFILE = Profile("batch-cases", (0.0, 0.02, 0.02, 0.25, 0.25, 0.4, 0.4, 0.55),
                  (0.0, 0.0, 9000.0, 9000.0, 3000.0, 3000.0, 0.0, 0.0))
METHODS = ("forward_euler", "backward_euler", "tustin")


def _case(seed: int) -> tuple[list[str], dict[str, dict[str, list]]]:
    """(the case's shared --set list, its per-sample keys by section)."""
    rng = np.random.default_rng(seed)
    shared = [f"plant.air_gap_enabled={'true' if seed % 3 == 0 else 'false'}",
              f"controller.integral_method={METHODS[seed % 3]}",
              f"controller.derivative_method={METHODS[(seed // 3) % 3 if seed % 2 else 2]}",
              "controller.tf=0.004"]
    if seed % 4 == 1:
        shared += ["sensors.load_cell_noise_std_n=15", "sensors.current_noise_std_a=0.02"]
    per = {"plant": {"mu": list(rng.uniform(0.3, 0.44, SAMPLES)),
                     "geometry": list(rng.choice(["optimized", "normal"], SAMPLES)),
                     "motor_resistance_ohm": list(rng.uniform(0.9, 1.1, SAMPLES) * 0.3)},
           "controller": {"kp": list(rng.uniform(0.3, 2.0, SAMPLES) * 8.6e-4),
                          "ki": list(rng.uniform(0.3, 3.0, SAMPLES) * 2.45e-3),
                          "kd": list(rng.uniform(0.3, 2.0, SAMPLES) * 7e-5),
                          "setpoint_weight": list(rng.uniform(0.4, 1.2, SAMPLES)),
                          "anti_windup": list(rng.choice(["none", "clamping", "back_calculation"], SAMPLES)),
                          "derivative_on": list(rng.choice(["error", "measurement"], SAMPLES)),
                          "output_max_v": list(rng.choice([4.0, 8.0, 12.0], SAMPLES))},
           "sensors": {"noise_seed": list(rng.integers(0, 5, SAMPLES))}}
    return shared, per


def _sample_sets(per: dict, i: int) -> list[str]:
    return [f"{sec}.{k}={v[i].item() if hasattr(v[i], 'item') else v[i]}" for sec, keys in per.items()
            for k, v in keys.items()]


@pytest.mark.parametrize("seed", range(24))
def test_every_sample_equals_the_scalar_engine(seed):
    shared, per = _case(seed)
    config, _ = load_config(None, shared)
    profile = PROFILE
    batch = simulate_batch(config, profile, SAMPLES, signals=BATCH_SIGNALS,
                           **{sec: {k: np.array(v, dtype=object if isinstance(v[0], str) else None)
                                    for k, v in keys.items()} for sec, keys in per.items()})
    saturated = 0
    for i in range(SAMPLES):
        one = simulate(load_config(None, shared + _sample_sets(per, i))[0], profile)
        assert np.array_equal(batch.t_s, one.t_s) and np.array_equal(batch.setpoint_n, one.setpoint_n)
        for name in BATCH_SIGNALS[2:]:
            ref, got = getattr(one, name).astype(float), getattr(batch, name)[i].astype(float)
            span = max(float(np.ptp(ref)), 1e-12)
            assert np.max(np.abs(got - ref)) <= TOLERANCE * span, (seed, i, name)
        saturated += int(one.saturated.any())
    if seed % 6 == 0:
        assert saturated, "the case set must saturate somewhere"


def test_the_cases_cover_what_they_claim():
    cover = {"geometry": set(), "anti_windup": set(), "derivative_on": set()}
    for seed in range(24):
        _, per = _case(seed)
        for key in ("geometry",):
            cover[key] |= set(per["plant"][key])
        for key in ("anti_windup", "derivative_on"):
            cover[key] |= set(per["controller"][key])
    assert cover == {"geometry": {"optimized", "normal"}, "anti_windup": {"none", "clamping", "back_calculation"},
                     "derivative_on": {"error", "measurement"}}


def test_batch_pid_is_pid_on_every_branch():
    """BatchPID.update against PID.update for inputs that drive every branch (saturation both ways,
    conditional integration, back-calculation), each sample its own controller."""
    config, _ = load_config(None, ["controller.output_max_v=3", "controller.output_min_v=-3"])
    modes = ["none", "clamping", "back_calculation", "clamping", "back_calculation", "none"]
    kps = np.linspace(2e-4, 3e-3, len(modes))
    batch = BatchPID(config.controller, {"anti_windup": np.array(modes, dtype=object), "kp": kps}, len(modes), 1e-3)
    scalars = [PID(config.controller.updated({"anti_windup": m, "kp": float(k)}), 1e-3) for m, k in zip(modes, kps)]
    rng = np.random.default_rng(3)
    for k in range(400):
        r = 8000.0 if (k // 50) % 2 == 0 else -2000.0
        y = rng.uniform(-3000, 9000, len(modes))
        u = batch.update(r, y)
        for i, pid in enumerate(scalars):
            assert u[i] == pid.update(r, float(y[i]))
            assert (batch.i_term_v[i], batch.d_term_v[i], batch.saturated[i]) == (pid.i_term_v, pid.d_term_v,
                                                                                  pid.saturated)


def test_batch_plant_is_plant_for_the_same_voltages():
    config, _ = load_config(None, ["plant.air_gap_enabled=true"])
    mus = np.array([0.32, 0.38, 0.44])
    batch = BatchPlant(PlantValues(config.plant, {"mu": mus}, 3), 1e-3)
    plants = [Plant(config.plant.model_copy(update={"mu": float(m)}), 1e-3) for m in mus]
    for k in range(600):
        v = 12.0 if k < 300 else -12.0
        f = batch.step(np.full(3, v))
        for i, p in enumerate(plants):
            assert abs(f[i] - p.step(v)) <= 1e-9 * 15000
            assert np.allclose(batch.x[:, i], p.x, rtol=1e-9, atol=1e-15)


def test_batch_sensors_draw_each_seed_as_the_scalar_sensors():
    config, _ = load_config(None, ["sensors.load_cell_noise_std_n=5", "sensors.current_noise_std_a=0.1"])
    seeds = np.array([1, 2, 1])
    batch = BatchSensors(config.sensors, {"noise_seed": seeds}, 3, 50)
    scalars = [Sensors(config.sensors.model_copy(update={"noise_seed": int(s)})) for s in seeds]
    for k in range(50):
        cur, force = batch.read(k, np.full(3, 2.0), np.full(3, 1000.0))
        for i, s in enumerate(scalars):
            c, _, _, f = s.read(0.0, 2.0, 1000.0)
            assert (cur[i], force[i]) == (c, f)


def test_bad_batch_keys_are_named():
    config, _ = load_config(None, [])
    profile = parse_profile("step:1000")
    with pytest.raises(KeyError, match="motor_resistance"):
        simulate_batch(config, profile, 2, plant={"motor_resistance": [1, 2]})
    with pytest.raises(KeyError, match="no signal 'forse_n'"):
        simulate_batch(config, profile, 2, signals=("forse_n",))
