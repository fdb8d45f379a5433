"""Loop lateness with the live view: no live view, live view without a client, one Foxglove
client, one stalled client -- side by side in one run, with cyclictest's own p99 alongside.

    .venv/bin/python bench/bench_live.py                # 3 rounds x 4 modes x 8 s, about 2.5 min
    .venv/bin/python bench/bench_live.py --rounds 1 --seconds 4   # smoke run

Each round runs, one after another, ``cyclictest --policy=fifo -p 80`` at the loop's period
(bench_loop.run_cyclictest, --default-system as ewbd) and the four modes of
``ewbd run --rate 1000 --profile programme --duration S --log FILE --json --set
loop.realtime.sched_fifo_priority=80`` (the rig's real-time setting): ``off`` (no --live),
``idle`` (--live, nobody connected), ``client`` (tests/js/live_client.mjs subscribed to
/ewb/telemetry and /ewb/control, reading), ``stalled`` (the same client subscribed to every
topic with --stall: it stops reading right after subscribing). The modes rotate their order
from round to round. Reported per mode: the medians over the rounds of lateness p50/p99/max
(from each run's summary), overruns, ticks dropped by the logger and batches dropped by the
live view; and the machine's load average before and after (the machine is shared).
Needs root (SCHED_FIFO), cyclictest, node and tests/js/node_modules (npm ci --prefix tests/js).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_loop import run_cyclictest  # noqa: E402  (the same cyclictest measurement as bench_loop)

MODES = ("off", "idle", "client", "stalled")
ALL_TOPICS = ("/ewb/telemetry", "/ewb/control", "/ewb/loop", "/ewb/plant")


def run_mode(mode: str, seconds: float, rate: float, prio: int, tmp: Path, node: str) -> dict:
    log = tmp / f"{mode}.mcap"
    cmd = [sys.executable, "-m", "ewbd", "run", "--rate", f"{rate:g}", "--profile", "programme", "--duration",
           f"{seconds:g}", "--log", str(log), "--overwrite", "--json",
           "--set", f"loop.realtime.sched_fifo_priority={prio}"]
    if mode != "off":
        cmd += ["--live", "--live-port", "0"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = None
    if mode != "off":
        while True:
            line = proc.stderr.readline()
            if "live view on " in line:
                url = line.split("live view on ", 1)[1].strip()
                break
            if not line:
                raise RuntimeError(f"{mode}: no live view URL")
        if mode in ("client", "stalled"):
            js = [node, str(ROOT / "tests" / "js" / "live_client.mjs")]
            args = ([url, f"{seconds - 1.5:g}", "/ewb/telemetry", "/ewb/control"] if mode == "client"
                    else ["--stall", url, f"{seconds:g}", *ALL_TOPICS])
            client = subprocess.Popen(js + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = proc.communicate(timeout=seconds + 120)
    if proc.returncode != 0:
        raise RuntimeError(f"{mode}: ewbd exit {proc.returncode}: {err[-500:]}")
    got = None
    if client is not None:
        cout, _ = client.communicate(timeout=60)
        got = json.loads(cout) if cout.strip().startswith("{") else None
    s = json.loads(out)
    lp = s["loop"]
    return {"mode": mode, "p50_us": lp["lateness_us_p50"], "p99_us": lp["lateness_us_p99"],
            "max_us": lp["lateness_us_max"], "overruns": lp["overruns"], "skipped": lp["skipped_periods"],
            "ticks_dropped": s["logger"]["ticks_dropped"], "live_dropped": (s.get("live") or {}).get("dropped"),
            "client_received": None if got is None else sum(t["received"] for t in got["topics"].values())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--priority", type=int, default=80)
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args()
    node = shutil.which("node")
    ct = shutil.which("cyclictest")
    if node is None or ct is None or not (ROOT / "tests" / "js" / "node_modules" / "ws").is_dir():
        print("bench_live: needs node, cyclictest and tests/js/node_modules (npm ci --prefix tests/js)",
              file=sys.stderr)
        return 2
    load0 = os.getloadavg()
    runs: dict[str, list[dict]] = {m: [] for m in MODES}
    cts: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench-live-") as td:
        tmp = Path(td)
        for r in range(a.rounds):
            order = MODES[r % len(MODES):] + MODES[:r % len(MODES)]
            print(f"[bench_live] round {r + 1}/{a.rounds}: cyclictest, then {', '.join(order)}", file=sys.stderr,
                  flush=True)
            cts.append(run_cyclictest(ct, "fifo", a.priority, int(round(1e6 / a.rate)), a.seconds, None, tmp,
                                      default_system=True))
            for m in order:
                runs[m].append(run_mode(m, a.seconds, a.rate, a.priority, tmp, node))
                time.sleep(0.5)
    load1 = os.getloadavg()

    def med(xs):
        xs = [x for x in xs if x is not None]
        return statistics.median(xs) if xs else None

    table = {m: {k: med([x[k] for x in runs[m]]) for k in ("p50_us", "p99_us", "max_us", "overruns", "skipped",
                                                           "ticks_dropped", "live_dropped", "client_received")}
             for m in MODES}
    ct_p99 = med([c["p99_us"] for c in cts])
    ct_p50 = med([c["p50_us"] for c in cts])
    print(f"ewbd loop lateness at {a.rate:g} Hz, SCHED_FIFO {a.priority}, {a.rounds} round(s) x {a.seconds:g} s, "
          f"medians over the rounds")
    print(f"load average before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, after {load1[0]:.2f} {load1[1]:.2f} "
          f"{load1[2]:.2f} ({os.cpu_count()} CPUs); cyclictest fifo {a.priority}: p50 {ct_p50:.0f} us, "
          f"p99 {ct_p99:.0f} us")
    print(f"{'':<22}" + "".join(f"{m:>12}" for m in MODES))
    rows = (("lateness p50 us", "p50_us", "{:12.1f}"), ("lateness p99 us", "p99_us", "{:12.1f}"),
            ("lateness max us", "max_us", "{:12.0f}"), ("overruns", "overruns", "{:12.0f}"),
            ("skipped periods", "skipped", "{:12.0f}"), ("log ticks dropped", "ticks_dropped", "{:12.0f}"),
            ("live batches dropped", "live_dropped", "{:12.0f}"), ("client msgs received", "client_received", "{:12.0f}"))
    for label, key, fmt in rows:
        print(f"{label:<22}" + "".join(fmt.format(table[m][key]) if table[m][key] is not None else f"{'-':>12}"
                                       for m in MODES))
    if a.json:
        Path(a.json).write_text(json.dumps({"runs": runs, "cyclictest": cts, "medians": table,
                                            "load": [load0, load1]}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
