"""The raw bus: on the SocketCAN backend every frame received and sent goes into the MCAP
(/ewb/can), and `ewbd can-export` writes them with python-can's writers. Over a real vcan0
(tests/harness/): the frames the daemon logged are the ones candump saw on the bus, in order,
with their data and timestamps; the exported candump .log, Vector ASC and BLF files read back
with python-can's readers frame for frame; the .log plays back with can-utils canplayer onto
vcan0 and candump sees the same frames. Bad input: one line, exit 2, nothing written."""
from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest

from ewbd.canlog import CAN_TOPIC
from ewbd.tools.can_export import frames_of
from ewbd.tools.report import load
from tests.harness.fixtures import vcan_env  # noqa: F401  (fixture)
from tests.test_vcan_e2e import RATE, TLM_TIMEOUT_S

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _candump_frames(path: Path) -> list[tuple[float, int, bytes]]:
    out = []
    for m in can.CanutilsLogReader(str(path)):
        out.append((m.timestamp, m.arbitration_id, bytes(m.data)))
    return out


@pytest.fixture(scope="module")
def bus_run(vcan_env, tmp_path_factory):  # noqa: F811
    d = tmp_path_factory.mktemp("canexport")
    script = textwrap.dedent(f"""\
        cd {shlex.quote(str(d))}
        candump -L vcan0 > bus.log 2> cd.err & CD=$!
        {PY} -m ewbd firmware-sim --channel vcan0 --rate {RATE} --set can.command_timeout_s=0.25 2> fw.err & FW=$!
        {PY} -m ewbd run --backend vcan --rate {RATE} --set loop.arm_gate.window_s=0 --profile step:3000@0.3 \\
            --duration 1.5 --log run.mcap --json --set can.telemetry_timeout_s={TLM_TIMEOUT_S} \\
            --set can.heartbeat_wait_s=20 --set can.heartbeat_timeout_s={TLM_TIMEOUT_S * 2:g} > summary.json 2> daemon.err
        echo daemon=$?
        kill -TERM $FW; wait $FW
        sleep 0.2; kill -INT $CD; wait $CD
        for f in log asc blf; do {PY} -m ewbd can-export run.mcap --format $f 2>> export.err; echo export_$f=$?; done
        candump -L vcan0 > play.log 2> cd2.err & CD2=$!
        sleep 0.3
        canplayer -I run.log vcan0=can0 2> canplayer.err; echo canplayer=$?
        sleep 0.3; kill -INT $CD2; wait $CD2
        exit 0
    """)
    cp = vcan_env.run_script(script, timeout_s=120, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    print(f"\n[can-export/{vcan_env.kind}] {cp.stdout.strip()}")
    for key in ("daemon=0", "export_log=0", "export_asc=0", "export_blf=0", "canplayer=0"):
        assert key in cp.stdout, (cp.stdout, (d / "daemon.err").read_text() if (d / "daemon.err").exists() else "",
                                  (d / "export.err").read_text() if (d / "export.err").exists() else "")
    return d


def test_the_log_holds_the_bus(bus_run):
    summary = json.loads((bus_run / "summary.json").read_text())
    lg = summary["logger"]
    assert lg["bus_frames_logged"] > 0 and lg["bus_frames_dropped"] == 0, lg
    log = load(bus_run / "run.mcap")
    frames = frames_of(log, "run.mcap")
    assert len(frames) == lg["bus_frames_logged"] == len(log[CAN_TOPIC])
    rx = {m.arbitration_id for m in frames if m.is_rx}
    tx = [m for m in frames if not m.is_rx]
    assert {0x180, 0x300} <= rx and {m.arbitration_id for m in tx} >= {0x100}
    # one PC_DriverCmd per tick the loop ran (each tick writes once; the exit's safe state adds its own)
    cmds = [m for m in tx if m.arbitration_id == 0x100]
    assert len(cmds) >= len(log["/ewb/control"]) - 1
    # every logged frame is on the bus as candump saw it, in order (each direction in its own order:
    # a sent frame's time is the send call's, after the kernel queued it): same id and data; received
    # frames with the kernel's receive time (the one timestamp every socket gets), sent frames within
    # 20 ms of their send call
    bus = _candump_frames(bus_run / "bus.log")
    sent_ids = {m.arbitration_id for m in tx}
    for direction, tol in ((True, 2e-6), (False, 0.02)):  # candump -L prints whole microseconds
        seen = [b for b in bus if (b[1] not in sent_ids) == direction]
        j = 0
        for m in (m for m in frames if m.is_rx == direction):
            while j < len(seen) and not (seen[j][1] == m.arbitration_id and seen[j][2] == bytes(m.data)
                                         and abs(seen[j][0] - m.timestamp) <= tol):
                j += 1
            assert j < len(seen), f"frame {m} not found on the bus (in order)"
            j += 1


def test_exports_read_back_frame_for_frame(bus_run):
    frames = frames_of(load(bus_run / "run.mcap"), "run.mcap")
    t0 = frames[0].timestamp
    for fmt, reader, tol in (("log", can.CanutilsLogReader, 1e-6), ("blf", can.BLFReader, 1e-6),
                             ("asc", can.ASCReader, 1e-6)):
        back = list(reader(str(bus_run / f"run.{fmt}")))
        assert len(back) == len(frames), fmt
        for a, b in zip(frames, back):
            assert (b.arbitration_id, bytes(b.data), b.dlc, b.is_extended_id) == \
                   (a.arbitration_id, bytes(a.data), a.dlc, a.is_extended_id), (fmt, a, b)
            assert b.is_rx == a.is_rx, (fmt, a, b)
            # ASC keeps the time since its start line (python-can's reader: relative by default)
            want = a.timestamp - t0 if fmt == "asc" else a.timestamp
            assert abs(b.timestamp - want) <= tol, (fmt, a.timestamp, b.timestamp)


def test_canplayer_plays_the_export_back(bus_run):
    exported = [(m.arbitration_id, bytes(m.data)) for m in can.CanutilsLogReader(str(bus_run / "run.log"))]
    played = [(i, d) for _t, i, d in _candump_frames(bus_run / "play.log")]
    assert played == exported and len(played) > 100


def _bad(args: list[str], needle: str, out: Path) -> None:
    cp = subprocess.run([PY, "-m", "ewbd", "can-export", *args], cwd=ROOT, capture_output=True, text=True,
                        timeout=60)
    assert cp.returncode == 2, (args, cp.stderr)
    lines = cp.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], (args, cp.stderr)
    assert not out.exists() and not out.with_name(out.name + ".part").exists()


def test_bad_input(tmp_path):
    model = tmp_path / "model.mcap"
    cp = subprocess.run([PY, "-m", "ewbd", "run", "--fast", "--duration", "0.2", "--log", str(model), "--json"],
                        cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert cp.returncode == 0, cp.stderr
    out = tmp_path / "out.log"
    _bad([str(model), "--format", "log", "-o", str(out)], "no /ewb/can frames", out)
    _bad([str(tmp_path / "missing.mcap"), "--format", "log", "-o", str(out)], "not found", out)
    (tmp_path / "junk.mcap").write_text("junk")
    _bad([str(tmp_path / "junk.mcap"), "--format", "log", "-o", str(out)], "not an MCAP file", out)
    (tmp_path / "cut.mcap").write_bytes(model.read_bytes()[:600])
    _bad([str(tmp_path / "cut.mcap"), "--format", "log", "-o", str(out)], "truncated before the first tick", out)
    _bad([str(model), "--format", "asc", "-o", str(tmp_path / "x.log")], "wants the extension .asc",
         tmp_path / "x.log")
    out.write_text("keep me\n")
    cp = subprocess.run([PY, "-m", "ewbd", "can-export", str(model), "--format", "log", "-o", str(out)], cwd=ROOT,
                        capture_output=True, text=True, timeout=60)
    assert cp.returncode == 2 and "exists" in cp.stderr and out.read_text() == "keep me\n"
