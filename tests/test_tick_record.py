"""The tick record is built by name: every field of TICK_FIELDS has a source in the runner
(``TICK_SOURCES``), a field without one is refused, and what a run logs under each name is
what the tick had."""
from __future__ import annotations

import math
import threading

import pytest

from ewbd.config import load_config
from ewbd.controller import PID
from ewbd.drivers.model import ModelDriver
from ewbd.loop.clock import SimulatedClock
from ewbd.loop.cycle import ControlCycle
from ewbd.loop.runner import TICK_SOURCES, LoopRunner
from ewbd.loop.sink import LogSink
from ewbd.mcaplog.records import LOOP_STATE_CODES, TICK_FIELDS, TICK_STRUCT, tick_builder
from ewbd.profiles import step
from ewbd.safety import Safety
from sim_backend.plant import PlantState


def test_every_field_of_the_record_has_a_source_and_every_source_a_field():
    assert sorted(TICK_SOURCES) == sorted(TICK_FIELDS)


def test_a_field_without_a_source_is_refused():
    with pytest.raises(ValueError, match="fields without a source: new_field_n"):
        tick_builder(TICK_SOURCES, args=(), fields=TICK_FIELDS + ("new_field_n",))
    with pytest.raises(ValueError, match="sources of no field: stale_n"):
        tick_builder({**TICK_SOURCES, "stale_n": "0.0"}, args=())


def test_the_builder_puts_each_value_under_its_name():
    build = tick_builder({"b": "y * 2", "a": "x", "c": "z"}, args=("x", "y"), prelude={"z": "x + y"},
                         fields=("a", "b", "c"))
    assert build(1, 10) == (1, 20, 11)


class _Capture(LogSink):
    """Keeps each record by name, with what the driver and the loop had when it was logged."""

    def __init__(self):
        self.records: list[dict] = []
        self.runner: LoopRunner | None = None

    def log_tick(self, values: tuple) -> None:
        TICK_STRUCT.pack(*values)  # the writer's layout takes it as it is
        r = self.runner
        self.records.append({"values": dict(zip(TICK_FIELDS, values, strict=True)),
                             "plant": r.driver.plant_state(), "setpoint_n": r.cycle.setpoint_n,
                             "state": r.safety.state.value, "sample": r.cycle.sample})


def _run(with_plant: bool, n_ticks: int = 300) -> list[dict]:
    config, _ = load_config()
    driver = ModelDriver(config)
    driver.open()
    sink = _Capture()
    runner = LoopRunner(cycle=ControlCycle(driver, PID(config.controller, config.dt_s), step(1000.0, 0.05).value),
                        safety=Safety(config, on_bus=False), clock=SimulatedClock(), rate_hz=config.loop.rate_hz,
                        n_ticks=n_ticks, sink=sink, epoch_offset_ns=7_000_000_000, auto_arm=True,
                        with_plant=with_plant, stop=threading.Event())
    sink.runner = runner
    runner.run()
    return sink.records


@pytest.mark.parametrize("with_plant", [True, False])
def test_what_a_run_logs_under_each_name_is_what_the_tick_had(with_plant):
    records = _run(with_plant)
    plant = load_config()[0].plant
    ticks = records[:-1]  # the last one is the exit's safe-state record
    for k, rec in enumerate(ticks):
        v, s = rec["values"], rec["sample"]
        assert v["tick"] == k
        assert v["log_time_ns"] == 7_000_000_000 + round(k * 1e-3 * 1e9)
        assert v["sample_time_ns"] == 7_000_000_000 + round(s.time_s * 1e9)
        assert (v["current_a"], v["encoder_counts"], v["encoder_angle_rad"], v["force_n"], v["fault_bits"]) == \
            (s.current_a, s.encoder_counts, s.encoder_angle_rad, s.force_n, s.fault_bits)
        assert v["driver_state"] == int(s.driver_state)
        assert v["setpoint_n"] == rec["setpoint_n"] and v["error_n"] == rec["setpoint_n"] - s.force_n
        assert v["loop_state"] == LOOP_STATE_CODES[rec["state"]]
        assert v["output_enabled"] is (rec["state"] == "armed")
        assert (v["telemetry_alive_counter"], v["command_alive_counter"]) == (-1, -1)  # no bus
        assert math.isnan(v["mu_estimate"])  # no gain scheduling
        assert v["lateness_us"] == 0.0 and v["overruns"] == 0  # a simulated clock is on time
        for name in PlantState._fields:
            got = v[name]
            if with_plant:
                assert got == getattr(rec["plant"], name)
            elif name == "screw_back_driven":  # a bool: no NaN (no /ewb/plant is written without a plant)
                assert got is False
            else:
                assert math.isnan(got)
        if with_plant:  # everything off: the pad at ambient, mu the configured one, the screw driving
            assert (v["pad_temp_c"], v["plant_mu"], v["screw_back_driven"]) == (plant.ambient_temp_c, plant.mu, False)
    armed = [r["values"] for r in ticks if r["values"]["output_enabled"]]
    assert armed and any(v["voltage_cmd_v"] != 0.0 for v in armed)
    assert all(v["p_term_v"] + v["i_term_v"] + v["d_term_v"] == pytest.approx(v["voltage_cmd_v"])
               for v in armed if not v["saturated"])
    exit_rec = records[-1]["values"]
    assert exit_rec["voltage_cmd_v"] == 0.0 and exit_rec["output_enabled"] is False
    assert math.isnan(exit_rec["lateness_us"]) and math.isnan(exit_rec["compute_us"])
