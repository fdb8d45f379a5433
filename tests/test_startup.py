"""Start-up: what the commands that need neither the bus nor scipy import, and the pieces that let them.

Each command runs in a fresh interpreter (``ewbd.cli.main``), which then lists the heavy packages
it ended up with: none of scipy (the ZOH is sim_backend.expm), cantools and python-can (the
driver's state comes from the DBC's value tables without cantools), python-control, matplotlib.
`ewbd report` reads a log without the config schema: no pydantic either. The timing itself is
bench/bench_startup.py's (no timing here).
"""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_protocol import DriverState
from firmware_protocol.codec import get_protocol
from firmware_protocol.value_tables import value_tables

HEAVY = ("scipy", "cantools", "can", "control", "matplotlib", "pydantic")

_CHILD = """
import json, sys
from ewbd.cli import main
code = main(sys.argv[2:])
heavy = sorted({m.split(".")[0] for m in sys.modules} & set(%r))
with open(sys.argv[1], "w") as f:
    json.dump({"code": code, "heavy": heavy}, f)
""" % (HEAVY,)


def _imports_of(tmp_path: Path, *argv: str) -> dict:
    out = tmp_path / "imports.json"
    subprocess.run([sys.executable, "-c", _CHILD, str(out), *argv], cwd=tmp_path, check=True,
                   capture_output=True, text=True)
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def one_second_log(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("startup")
    log = d / "one.mcap"
    subprocess.run([sys.executable, "-m", "ewbd", "run", "--fast", "--duration", "1", "--log", str(log)],
                   cwd=d, check=True, capture_output=True)
    return log


@pytest.mark.parametrize("argv", [
    ("simulate", "--duration", "0.05"),
    ("run", "--fast", "--duration", "0.2", "--log", "none"),
    ("design",),
], ids=["simulate", "run-model", "design"])
def test_model_commands_import_no_bus_no_scipy(tmp_path, argv):
    got = _imports_of(tmp_path, *argv)
    assert got == {"code": 0, "heavy": ["pydantic"]}  # the config schema: all that is heavy


def test_logged_run_and_report_import_no_bus_no_scipy(tmp_path, one_second_log):
    got = _imports_of(tmp_path, "run", "--fast", "--duration", "0.2", "--log", str(tmp_path / "r.mcap"))
    assert got == {"code": 0, "heavy": ["pydantic"]}
    got = _imports_of(tmp_path, "report", str(one_second_log))
    assert got == {"code": 0, "heavy": []}


def test_value_tables_equal_cantools():
    """Every VAL_ table read without cantools is cantools' own reading of the same DBC."""
    proto = get_protocol()
    tables = value_tables()
    assert ("DRV_Telemetry", "Tlm_DriverState") in tables
    with_choices = {(name, sig): proto.choices(name, sig) for name in proto.frames
                    for sig in proto.spec(name).signals if proto.choices(name, sig)}
    assert tables == with_choices


def test_driver_state_is_the_dbc_table():
    from_cantools = get_protocol().enum_named("DriverState", "DRV_Telemetry", "Tlm_DriverState")
    assert [(m.name, m.value) for m in DriverState] == [(m.name, m.value) for m in from_cantools]
    assert DriverState.__name__ == "DriverState"


def test_backends_listed_before_imported(tmp_path):
    """The CAN backends are listed (and accepted by name) before their module is imported; a
    lookup imports it."""
    code = """if True:
        import json, sys
        from ewbd.drivers import BACKENDS
        seen = {"names": sorted(BACKENDS), "vcan": "vcan" in BACKENDS, "nope": "nope" in BACKENDS,
                "imported": "ewbd.drivers.socketcan" in sys.modules}
        seen["class"] = BACKENDS["vcan"].__name__
        seen["imported after"] = "ewbd.drivers.socketcan" in sys.modules
        print(json.dumps(seen))"""
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, check=True, capture_output=True, text=True)
    assert json.loads(out.stdout) == {"names": ["sim", "socketcan", "vcan"], "vcan": True, "nope": False,
                                      "imported": False, "class": "VcanDriver", "imported after": True}
