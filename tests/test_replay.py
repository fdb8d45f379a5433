"""`ewbd replay`: recorded telemetry and setpoints through the loop's own controller and control
cycle, offline. With the log's own config the recomputed commands equal the recorded ones bit
for bit (max difference exactly 0.0): a `--fast` model log, a log whose batches were lost (a gap),
the files of an `ewbd serve` run rotated mid-run with run-time gain changes and overruns, and the
checked-in regression log; another config differs; bad input is one line, exit 2, nothing written."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

ROOT = Path(__file__).resolve().parents[1]
REGRESSION_LOG = ROOT / "tests" / "data" / "replay-regression.mcap"


def ewbd(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    cp = subprocess.run([sys.executable, "-m", "ewbd", *args], cwd=ROOT, capture_output=True, text=True, timeout=120)
    if check:
        assert cp.returncode == 0, (args, cp.stderr)
    return cp


def replay_json(log: Path, *args: str) -> dict:
    return json.loads(ewbd("replay", str(log), "--json", *args).stdout)


@pytest.fixture(scope="module")
def model_log(tmp_path_factory) -> Path:
    """A --fast model run with a non-default controller (the replay must take the log's config):
    back-calculation anti-windup, derivative on measurement, backward-Euler integral, a 2 V
    limit that the full step reaches; then a release."""
    d = tmp_path_factory.mktemp("replay")
    prof = d / "prof.yaml"
    prof.write_text("points: [[0, 0], [0.1, 0], [0.1, 10217], [1.0, 10217], [1.0, 2000], [1.6, 2000]]\n")
    log = d / "model.mcap"
    ewbd("run", "--fast", "--profile", str(prof), "--log", str(log), "--json",
         "--set", "controller.anti_windup=back_calculation", "--set", "controller.derivative_on=measurement",
         "--set", "controller.integral_method=backward_euler", "--set", "controller.output_max_v=2.0")
    return log


def _rewrite(src: Path, dst: Path, *, keep_message=lambda ch, msg: True, keep_metadata=lambda name: True) -> None:
    """Copy an MCAP record by record, leaving out messages/metadata (a damaged log, test side only)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start(profile="", library="tests/test_replay")
        schema_ids: dict[int, int] = {}
        chan_ids: dict[int, int] = {}
        for schema, ch, msg in r.iter_messages(log_time_order=False):
            if schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if ch.id not in chan_ids:
                chan_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, schema_ids[schema.id],
                                                     dict(ch.metadata))
            if keep_message(ch, msg):
                w.add_message(chan_ids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        for m in r.iter_metadata():
            if keep_metadata(m.name):
                w.add_metadata(m.name, dict(m.metadata))
        w.finish()


def test_model_log_replays_bit_for_bit(model_log):
    s = replay_json(model_log)
    assert s["samples"] == s["ticks"] > 1500 and s["samples_armed"] > 1500
    assert s["seeds"] == 0 and s["gaps"] == []
    assert s["max_abs_diff_v"] == 0.0 and s["bit_exact"]
    assert s["terms_max_abs_diff_v"] == {"p": 0.0, "i": 0.0, "d": 0.0}
    # the run really used the limit and the anti-windup (the replay covers them)
    from ewbd.mcaplog.reader import read_log
    assert np.any(read_log(model_log)["/ewb/control"]["saturated"])


def test_replay_with_the_defaults_instead_differs(model_log, tmp_path):
    """Another config: new gains, another discretization, the default controller structure."""
    kp = replay_json(model_log, "--set", "controller.kp=3e-4")
    assert kp["max_abs_diff_v"] > 1e-3 and kp["ticks_differing"] > 1000 and kp["terms_max_abs_diff_v"]["p"] > 0
    assert kp["terms_max_abs_diff_v"]["d"] == 0.0  # derivative on measurement: kp leaves D alone
    cfg = tmp_path / "tustin.yaml"
    cfg.write_text("controller:\n  integral_method: tustin\n")
    png = tmp_path / "replay.png"
    cp = ewbd("replay", str(model_log), "--config", str(cfg), "--plot", str(png))
    assert "max |recomputed - recorded|" in cp.stdout and png.stat().st_size > 10_000
    tu = replay_json(model_log, "--config", str(cfg))
    assert tu["max_abs_diff_v"] > 0 and tu["terms_max_abs_diff_v"]["i"] > 0 and tu["terms_max_abs_diff_v"]["p"] == 0


def test_lost_batches_restart_exactly(model_log, tmp_path):
    """Ticks 400..599 lost on every topic (as a dropped batch loses them): the first tick after the
    gap seeds the controller from its record, every later one is recomputed exactly."""
    from ewbd.mcaplog.reader import read_log
    t_ns = read_log(model_log)["/ewb/control"].log_time
    lo, hi = int(t_ns[400]), int(t_ns[600])
    gapped = tmp_path / "gapped.mcap"
    _rewrite(model_log, gapped, keep_message=lambda ch, m: not (ch.topic != "/ewb/events" and lo <= m.log_time < hi))
    s = replay_json(gapped)
    assert s["ticks"] == len(t_ns) - 200
    assert s["gaps"] == [{"after_tick": 399, "before_tick": 600}] and s["seeds"] == 1
    assert s["samples"] == s["ticks"] - 1 and s["max_abs_diff_v"] == 0.0 and s["bit_exact"]


def test_serve_rotated_files_with_run_time_changes(tmp_path):
    """`ewbd serve` in real time: arm, setpoints, `set controller.kp/ki` and `gains` (exact floats, applied
    bumplessly while armed), a stalled tick (overrun, skipped periods), `log rotate` mid-run: each file
    alone replays to 0.0."""
    from tests.test_serve import _start, _stop, arm, call
    proc, listener, sock = _start(tmp_path, "loop:\n  rate_hz: 500\n  arm_gate:\n    window_s: 0\n")
    try:
        assert arm(sock)["ok"]
        assert call(sock, cmd="setpoint", value=3000.0)["ok"]
        time.sleep(0.4)
        assert call(sock, cmd="set", key="controller.kp", value=0.00031234567890123)["ok"]
        time.sleep(0.2)
        assert call(sock, cmd="test_stall", seconds=0.03)["ok"]
        time.sleep(0.2)
        assert call(sock, cmd="log_rotate")["ok"]
        deadline = time.monotonic() + 10
        while len(list((tmp_path / "logs").glob("*.mcap"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
        assert call(sock, cmd="setpoint", value=6000.0)["ok"]
        time.sleep(0.3)
        assert call(sock, cmd="set", key="controller.ki", value=0.00071)["ok"]
        time.sleep(0.3)
        assert call(sock, cmd="gains", controller={"kd": 3.1e-5, "anti_windup": "clamping"})["ok"]
        time.sleep(0.3)
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    files = sorted((tmp_path / "logs").glob("ewbd-*.mcap"))
    assert len(files) == 2, files
    first, second = (replay_json(f) for f in files)
    for s in (first, second):
        assert s["samples_armed"] > 100 and s["max_abs_diff_v"] == 0.0 and s["bit_exact"], s
    assert [c["applied"] for c in first["run_time_changes"]] == [{"kp": 0.00031234567890123}]
    assert first["seeds"] == 0  # the first file starts at tick 0, disarmed
    # the rotated file starts armed mid-run: its first tick seeds the controller, with the parameters
    # the loop had (its "controller" event), then ki changes
    assert second["seeds"] == 1
    applied = [c["applied"] for c in second["run_time_changes"]]
    assert applied[0]["kp"] == 0.00031234567890123 and applied[-2:] == [{"ki": 0.00071},
                                                                        {"kd": 3.1e-5, "anti_windup": "clamping"}]
    # the stall overran: periods were skipped, which is not a gap
    assert first["gaps"] == [] and second["gaps"] == []


def test_checked_in_regression_log_replays_to_zero():
    """The controller's regression test: a change to the controller code that alters a command
    by one ulp on this run recorded over vcan with the firmware-sim fails here (tests/data/README.md)."""
    s = replay_json(REGRESSION_LOG)
    assert s["ticks"] == s["samples"] == 530 and s["samples_armed"] == 508, s
    assert s["max_abs_diff_v"] == 0.0 and s["bit_exact"], s
    from ewbd.mcaplog.reader import read_log
    log = read_log(REGRESSION_LOG)
    assert log.metadata["config"]["backend"] == "vcan" and not log.truncated
    # and the log is a real test of the controller: the gains matter on it
    assert replay_json(REGRESSION_LOG, "--set", "controller.kd=0")["max_abs_diff_v"] > 0.1


def _bad(args: list[str], needle: str, tmp_path: Path) -> None:
    png = tmp_path / "out.png"
    cp = ewbd("replay", *args, "--plot", str(png), check=False)
    assert cp.returncode == 2, (args, cp.stdout, cp.stderr)
    lines = cp.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], (args, cp.stderr)
    assert cp.stdout == "" and not png.exists()


def test_bad_input(model_log, tmp_path):
    _bad([str(tmp_path / "missing.mcap")], "not found", tmp_path)
    (tmp_path / "text.mcap").write_text("hello\n")
    _bad([str(tmp_path / "text.mcap")], "not an MCAP file", tmp_path)
    data = model_log.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:600])
    _bad([str(tmp_path / "cut.mcap")], "truncated before the first tick", tmp_path)
    _rewrite(model_log, tmp_path / "nometa.mcap", keep_metadata=lambda name: name != "config")
    _bad([str(tmp_path / "nometa.mcap")], "no 'config' metadata", tmp_path)
    _rewrite(model_log, tmp_path / "noloop.mcap", keep_message=lambda ch, m: ch.topic != "/ewb/loop")
    _bad([str(tmp_path / "noloop.mcap")], "no /ewb/loop messages", tmp_path)
    _bad([str(model_log), "--set", "controller.kp=-1"], "controller.kp", tmp_path)
    _bad([str(model_log), "--set", "controller.nope=1"], "unknown key", tmp_path)
    cp = ewbd("replay", str(model_log), "--plot", str(tmp_path / "x.nope"), check=False)
    assert cp.returncode == 2 and "unknown extension" in cp.stderr and not (tmp_path / "x.nope").exists()


def test_a_truncated_log_replays_up_to_its_last_chunk(model_log, tmp_path):
    """A killed run (no footer, no summary): what the file holds replays, marked truncated."""
    data = model_log.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    s = replay_json(cut)
    assert s["truncated"] and s["samples"] > 0 and s["max_abs_diff_v"] == 0.0


def test_gain_scheduled_run_replays_bit_for_bit(tmp_path):
    """Gain scheduling over a mu ramp: the set the loop arms with (its "controller" event) and every
    scheduled switch (a "gains" event with the values) are applied as the loop applied them."""
    from tests.test_scheduling import SCHEDULE, _ramp_profile
    prof = _ramp_profile(tmp_path / "steps.yaml")
    log = tmp_path / "sched.mcap"
    ewbd("run", "--fast", "--profile", str(prof), "--config", str(SCHEDULE), "--log", str(log), "--json",
         "--set", "plant.mu_table=[[0, 0.35], [18, 0.45]]")
    s = replay_json(log)
    kinds = [c["change"].split(":")[0] for c in s["run_time_changes"]]
    assert any(k.startswith("scheduled set") for k in kinds) and s["unreplayable_changes"] == []
    assert s["samples_armed"] > 15_000 and s["max_abs_diff_v"] == 0.0 and s["bit_exact"], s


def test_a_log_recorded_below_100_hz_replays(tmp_path):
    """A slow rate needs a longer command watchdog (config's allowed range); replay takes the
    log's can.command_timeout_s with its rate, so the log replays as recorded, bit for bit."""
    log = tmp_path / "slow.mcap"
    ewbd("run", "--fast", "--rate", "60", "--set", "can.command_timeout_s=0.5", "--profile", "step:3000@0.1",
         "--duration", "1.5", "--log", str(log))
    s = replay_json(log)
    assert s["samples_armed"] > 60 and s["bit_exact"] and s["max_abs_diff_v"] == 0.0
