"""The README's vcan commands for the project's harness, run exactly as written there
(section "Against vcan, and the simulated firmware"): the firmware-sim in the background,
then the daemon; the daemon must arm, run its step and end without a fault (exit 0)."""
from __future__ import annotations

import os
import re
import shlex
import sys
import textwrap
from pathlib import Path

from tests.harness.fixtures import vcan_env  # noqa: F401  (fixture)

ROOT = Path(__file__).resolve().parents[1]
MARKER = "(`tests/test_vcan_readme.py` runs them):"


def readme_guest_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    assert MARKER in text, "the README lost its guest commands"
    block = text.split(MARKER, 1)[1].lstrip("\n")
    lines = []
    for line in block.splitlines():
        if not line.startswith("    "):
            break
        lines.append(line.strip())
    return lines


def test_readme_guest_commands_work_as_written(vcan_env, tmp_path):  # noqa: F811
    fw, daemon = readme_guest_commands()
    assert fw.startswith("ewbd firmware-sim") and fw.endswith("&") and daemon.startswith("ewbd --backend vcan")
    bindir = shlex.quote(str(Path(sys.executable).parent))  # where `ewbd` is installed
    script = textwrap.dedent(f"""\
        export PATH={bindir}:$PATH
        cd {shlex.quote(str(tmp_path))}
        {fw[:-1].strip()} 2> fw.err & FW=$!
        {daemon} > daemon.out 2> daemon.err
        RC=$?
        kill -TERM $FW; wait $FW; FWRC=$?
        echo "daemon=$RC firmware=$FWRC"
    """)
    cp = vcan_env.run_script(script, timeout_s=120, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    out = {n: (tmp_path / n).read_text() if (tmp_path / n).exists() else "" for n in ("daemon.out", "daemon.err",
                                                                                     "fw.err")}
    assert cp.returncode == 0, cp.stderr
    assert "daemon=0 firmware=0" in cp.stdout, (cp.stdout, out)
    assert re.search(r"state at the end: armed\b", out["daemon.out"]), out
    assert "error" not in out["daemon.err"], out["daemon.err"]
