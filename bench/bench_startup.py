"""Start-up of whole processes (issue 21 item 5): launch to the first tick, and design/report whole.

    .venv/bin/python bench/bench_startup.py                               # this tree, 15 repeats
    .venv/bin/python bench/bench_startup.py --before /tmp/ewbd-before     # and the tree before, side by side

Each figure is the median of ``--repeats`` launches, as a user runs them (``python -m ewbd``, a
temporary working directory); the trees alternate launch by launch (``--before DIR``: a tree made
with ``git archive REV | tar -x -C DIR``, run with PYTHONPATH=DIR and the same interpreter).

* ``run``: ``ewbd run --duration 0.2 --log FILE --json`` on the model backend in real time: launch
  to the first tick's log time (its deadline on the wall clock, read back from the log), and the
  whole process.
* ``simulate``: ``ewbd simulate --duration 0 --json``: the whole process. Its one tick is the
  last thing before the summary; on a simulated clock nothing stamps it on the wall clock.
* ``design``: ``ewbd design``, ``report``: ``ewbd report LOG`` of a 1 s log (made by the tree
  itself: ``ewbd run --fast --duration 1``), both whole.
* ``imports``: for each command, a process that imports what the command imports, in its order
  (the top-level entries of one ``python -X importtime`` run of it; -X importtime is used for that
  list only, never timed), minus the interpreter alone (``python -c pass``): the import part of
  the figures above. ``interpreter`` is that bare start.

This machine's speed: ``bench/bench_engine.py``'s bare numpy+PID figure, before and after the launches,
against the README machine's 62 ms; the targets (0.4 s there) are scaled by their mean.

Bytecode: where PYTHONDONTWRITEBYTECODE is set (as on the team's machines) an editable checkout's
own modules have no .pyc, and every launch compiles them (~0.1 s here); the launches then get a
bytecode cache of their own (PYTHONPYCACHEPREFIX, in the temporary directory; the warm-up launches
fill it), as an installed package has. ``--no-bytecode-cache`` measures the environment as it is.
"""
from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README_ENGINE_MS = 62.0  # bench_engine.py's bare numpy+PID figure on the README's machine
TARGET_S = 0.4  # issue 21 item 5, on the README's machine
COMMANDS = ("run", "simulate", "design", "report")
HEAVY = ("scipy", "cantools", "can", "control", "matplotlib", "pydantic")  # the packages named in the issue, and more


#: where the launched interpreters keep their bytecode (None: as the environment says)
PYCACHE: Path | None = None


def env_for(tree: Path | None) -> dict:
    env = dict(os.environ)
    if PYCACHE is not None:  # compiled once (the warm-up launches), then read as an installed package's
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(PYCACHE)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def argv_of(command: str, tmp: Path, log_1s: Path) -> list[str]:
    ewbd = [sys.executable, "-m", "ewbd"]
    return {"run": ewbd + ["run", "--duration", "0.2", "--log", str(tmp / "first.mcap"), "--overwrite", "--json"],
            "simulate": ewbd + ["simulate", "--duration", "0", "--json"],
            "design": ewbd + ["design"],
            "report": ewbd + ["report", str(log_1s)]}[command]


def whole(cmd: list[str], tree: Path | None, tmp: Path, ok: tuple[int, ...] = (0,)) -> tuple[float, int]:
    """(wall seconds, launch time in ns since the epoch) of one process, its output discarded."""
    t0_ns, t0 = time.time_ns(), time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp, env=env_for(tree))
    wall = time.perf_counter() - t0
    if p.returncode not in ok:
        raise RuntimeError(f"{' '.join(cmd)}: exit {p.returncode}: {p.stderr.strip()[-500:]}")
    return wall, t0_ns


def first_tick_s(tree: Path | None, tmp: Path, log_1s: Path) -> tuple[float, float]:
    """(launch to the first tick, whole process) of ``ewbd run`` in real time."""
    # exit 4 (never armed: the arming gate found the loop late on a busy machine) still logged its first tick
    wall, t0_ns = whole(argv_of("run", tmp, log_1s), tree, tmp, ok=(0, 4))
    probe = ("import sys; from ewbd.mcaplog.reader import read_log; "
             "print(int(read_log(sys.argv[1])['/ewb/loop'].log_time[0]))")  # the tree's own reader
    out = subprocess.run([sys.executable, "-c", probe, str(tmp / "first.mcap")], capture_output=True, text=True,
                         cwd=tmp, env=env_for(tree), check=True).stdout
    return (int(out) - t0_ns) / 1e9, wall


def import_list(cmd: list[str], tree: Path | None, tmp: Path) -> tuple[list[str], list[str]]:
    """The modules the command imports: the top level of -X importtime's tree in its order, and all."""
    p = subprocess.run([cmd[0], "-X", "importtime", *cmd[1:]], capture_output=True, text=True, cwd=tmp,
                       env=env_for(tree))
    top, every = [], []
    for line in p.stderr.splitlines():
        m = re.match(r"import time:\s+\d+ \|\s+\d+ \|( *)(\S+)$", line)
        if m and not m.group(2).endswith("__main__"):
            every.append(m.group(2))
            if len(m.group(1)) == 1:  # depth 0: only the one space after "|"
                top.append(m.group(2))
    return top, every


def import_only_s(names: list[str], tree: Path | None, tmp: Path) -> float:
    code = "import importlib\nfor m in %r:\n    importlib.import_module(m)\n" % (names,)
    return whole([sys.executable, "-c", code], tree, tmp)[0]


def engine_ms() -> float:
    """This machine's bench_engine.py bare numpy+PID figure (this tree), in ms."""
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "bench_engine.py"), "--repeats", "5"],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout
    return float(re.search(r"bare numpy\+PID:\s+([\d.]+) ms", out).group(1))


def measure(trees: dict[str, Path | None], repeats: int, tmp: Path) -> dict:
    logs, imports = {}, {}
    for name, tree in trees.items():
        logs[name] = tmp / f"one-second-{name}.mcap"  # each tree reads its own log
        whole([sys.executable, "-m", "ewbd", "run", "--fast", "--duration", "1", "--log", str(logs[name]),
               "--overwrite"], tree, tmp)
        imports[name] = {c: import_list(argv_of(c, tmp, logs[name]), tree, tmp) for c in COMMANDS}  # (top, all)
    rows: dict[tuple[str, str], list[float]] = {}

    def add(key: str, name: str, v: float) -> None:
        rows.setdefault((key, name), []).append(v)

    for i in range(repeats):
        line = [f"{i + 1:2d} (load {os.getloadavg()[0]:.2f})"]
        order = list(trees.items())
        for name, tree in order if i % 2 == 0 else order[::-1]:  # neither tree always first
            tick, run_whole = first_tick_s(tree, tmp, logs[name])
            add("run: launch to first tick", name, tick)
            add("run: whole (0.2 s run)", name, run_whole)
            for c in ("simulate", "design", "report"):
                add(f"{c}: whole", name, whole(argv_of(c, tmp, logs[name]), tree, tmp)[0])
            add("interpreter (python -c pass)", name, whole([sys.executable, "-c", "pass"], tree, tmp)[0])
            for c in COMMANDS:
                add(f"{c}: imports", name, import_only_s(imports[name][c][0], tree, tmp))
            line.append(f"{name}: first tick {tick:.3f} s, simulate {rows[('simulate: whole', name)][-1]:.3f} s")
        print("  " + "  ".join(line), flush=True)
    med = {k: statistics.median(v) for k, v in rows.items()}
    for name in trees:  # the import part: the import-only process less the bare interpreter
        for c in COMMANDS:
            med[(f"{c}: imports", name)] -= med[("interpreter (python -c pass)", name)]
    return {"median": med, "imports": imports}


def print_table(med: dict, names: list[str], scale: float, repeats: int) -> None:
    keys = list(dict.fromkeys(k for k, _ in med))
    target = TARGET_S * scale
    print(f"\nmedians of {repeats} launches (s); target {TARGET_S:g} s on the README's machine = {target:.3f} s here")
    print(f"  {'':34s}" + "".join(f"{n:>10s}" for n in names) + ("     after/before" if len(names) > 1 else ""))
    for k in keys:
        vals = [med[(k, n)] for n in names]
        ratio = f"{vals[0] / vals[1]:17.2f}" if len(names) > 1 and vals[1] > 0 else ""
        print(f"  {k:34s}" + "".join(f"{v:10.3f}" for v in vals) + ratio)
    print("  targeted figures on the README's machine (this machine's / scale):")
    for k in ("run: launch to first tick", "simulate: whole", "design: whole", "report: whole"):
        print(f"    {k:32s}" + "".join(f"{med[(k, n)] / scale:10.3f}" for n in names)
              + f"   (target {TARGET_S:g})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--before", metavar="DIR", help="also the tree in DIR, launch by launch")
    ap.add_argument("--no-bytecode-cache", action="store_true",
                    help="keep the environment's PYTHONDONTWRITEBYTECODE: every launch compiles the sources "
                         "that have no .pyc (an editable checkout's own modules)")
    args = ap.parse_args()
    global PYCACHE
    trees: dict[str, Path | None] = {"after": None}
    if args.before:
        trees["before"] = Path(args.before).resolve()
    e_ms = [engine_ms()]
    print(f"this machine: bench_engine.py bare numpy+PID {e_ms[0]:.1f} ms (README's machine {README_ENGINE_MS:g} ms)",
          flush=True)
    with tempfile.TemporaryDirectory(prefix="ewbd-startup-") as d:
        as_environment = args.no_bytecode_cache or not os.environ.get("PYTHONDONTWRITEBYTECODE")
        PYCACHE = None if as_environment else Path(d) / "pycache"
        print("bytecode: " + ("as the environment has it" if PYCACHE is None else
                              f"cached in {PYCACHE} (PYTHONDONTWRITEBYTECODE is set here: without a cache "
                              "each launch would compile ewbd's own sources)"), flush=True)
        res = measure(trees, args.repeats, Path(d))
    e_ms.append(engine_ms())
    scale = statistics.mean(e_ms) / README_ENGINE_MS  # the machine's speed before and after the launches
    print(f"\nthis machine: bench_engine.py bare numpy+PID {e_ms[0]:.1f} ms before the launches, {e_ms[1]:.1f} ms after: "
          f"scale {scale:.2f} (their mean over the README machine's {README_ENGINE_MS:g} ms)")
    print_table(res["median"], list(trees), scale, args.repeats)
    for name in trees:
        for c in COMMANDS:
            top, every = res["imports"][name][c]
            heavy = sorted({m.split(".")[0] for m in every} & set(HEAVY))
            print(f"  {name} {c}: {len(every)} modules imported; of the heavy ones: {', '.join(heavy) or 'none'}")


if __name__ == "__main__":
    main()
