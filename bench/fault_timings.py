"""Fault timings for the README's fault table: the in-process fault rig (tests/faultrig.py).

For every fault of ``tests.test_faults.FAULTS`` (plus the stuck encoder, consecutive
overruns, log-writer failure and the unknown-ID flood) on the deterministic rig (1 kHz,
simulated clock, virtual bus, firmware-sim in process, a 2 kN step), injected at tick
``K_INJ``: the detection threshold (from the config), the fault kind, the ticks / ms from
the injection to the fault event and to the first 0 V / output-disabled PC_DriverCmd on
the bus, what the firmware latched meanwhile, and the recovery, verified: the cause is
removed, then ``reset`` (the loop's fault reset) alone, then, if the loop still cannot arm,
``reset + PC_FaultReset`` (the driver clears its latched faults); "re-armed" means the loop
armed again by itself (auto-arm) within 100 ticks and ran without a new fault.

    .venv/bin/python bench/fault_timings.py [--markdown]
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ewbd.loop.runner import NullSink  # noqa: E402
from ewbd.safety import LoopState  # noqa: E402
from tests import test_faults as tf  # noqa: E402
from tests.faultrig import FaultRig  # noqa: E402

K_INJ = tf.K_INJ
N_TICKS = tf.N_TICKS
RECOVERY_TICKS = 100
OUTAGE_S = 0.1  # interface down: how long before it is back up (recovery step)


def thresholds(c) -> dict[str, str]:
    s, can = c.safety, c.can
    return {
        "telemetry_stale": f"no valid telemetry for > {can.telemetry_timeout_s * 1e3:g} ms (can.telemetry_timeout_s)",
        "heartbeat_stale": f"no valid DRV_Status for > {can.heartbeat_timeout_s * 1e3:g} ms (can.heartbeat_timeout_s)",
        "e2e_errors": f">= {s.e2e_error_limit} CRC/counter errors within {s.e2e_error_window_s * 1e3:g} ms",
        "non_finite": "a non-finite force/current/angle or voltage: at once",
        "limit": f"|force| > {s.max_force_n:g} N, |current| > {s.max_current_a:g} A, travel, speed: at once",
        "driver_fault": "fault bits in the driver's telemetry/status: at once",
        "backend": "the driver's read/write raises: at once (the run ends)",
        "bus": "bus-off / error-passive / interface down: at once",
        "plausibility": (f"force vs the encoder's model force beyond {s.plausibility_band_n:g} N + "
                         f"{s.plausibility_band_fraction:g}*|F| for {s.plausibility_time_s * 1e3:g} ms"),
        "overruns": f"{s.max_consecutive_overruns} consecutive loop overruns",
        "log_writer": "the MCAP writer reports an error: at once (the run ends)",
    }


# ------------------------------------------------------------------ the extra cases
def _stuck_encoder_hook():
    tf._stuck_encoder.counts.clear()
    return tf._tap_from(50, tf._stuck_encoder)


def _slow_read(rig):
    real = rig.driver.read

    def slow(now_s):
        if rig.tick >= K_INJ:
            rig.clock.advance(1.5 * rig.dt)  # each tick now takes 1.5 periods
        return real(now_s)
    rig.driver.read = slow


class _FailingSink(NullSink):
    def __init__(self):
        self.n = 0

    def log_tick(self, values):
        self.n += 1

    @property
    def writer_error(self):
        return "No space left on device" if self.n > K_INJ else None


def _flood(rig, tick):
    for i in range(7 + (tick % 5 < 2)):  # ~7,400 frames/s at 1 kHz, as on a 1 Mbit/s bus
        import can
        rig.fw_bus.bus.send(can.Message(arbitration_id=0x7A0 + (i % 8), is_extended_id=False, data=bytes(8)))


# ------------------------------------------------------------------ undoing a cause
def _clear(rig, name):
    """Remove the fault's cause (what the operator fixes before the reset)."""
    rig.on_tick_hooks.clear()
    rig.fw_bus.hook = None
    for attr in ("read",):
        rig.driver.__dict__.pop(attr, None)  # instance patches of driver.read
    bus = rig.driver.bus
    if bus is not None:
        bus.__dict__.pop("send", None)
        bus.__dict__.pop("recv", None)
    if not rig.firmware_alive:  # the firmware restarted (power cycle)
        rig.firmware.reset()
        rig.firmware_alive = True
    if rig.firmware.hw_estop_active:
        rig.firmware.hardware_estop(False)
    if rig.runner.driver.sender.net_down:
        rig.runner.driver.sender.net_down = False
    if name == "CAN interface down":
        # the run ended at once; in reality the interface stays down a while and the firmware
        # keeps running without commands: OUTAGE_S of firmware periods before it comes back
        t = rig.clock.now()
        for _ in range(round(OUTAGE_S / rig.dt)):
            t += rig.dt
            rig.clock.t = t
            rig.firmware.step(t)
    if name == "log writer failure":
        rig.runner.sink = NullSink()


def _try_rearm(rig) -> bool:
    before = dict(rig.runner.safety.counts)
    rig.runner.auto_arm = True
    rig.run(RECOVERY_TICKS)
    return rig.runner.safety.state is LoopState.ARMED and rig.runner.safety.counts == before


def measure(name, hook_or_setup, threshold_s, kind, *, inj=K_INJ, sink=None, expect_fault=True):
    rig = FaultRig(sink=sink)
    try:
        if callable(hook_or_setup) and getattr(hook_or_setup, "__name__", "") == "_slow_read":
            hook_or_setup(rig)
        else:
            rig.on_tick_hooks.append(hook_or_setup)
        rep = rig.run(N_TICKS)
        dt = rig.dt
        row = {"name": name, "kind": rig.runner.safety.fault_kind or "-", "expected": kind,
               "threshold": thresholds(rig.config).get(kind, "-") if kind else "-",
               "table_threshold_ms": None if threshold_s is None else threshold_s * 1e3}
        ev = rig.fault_events()
        if not expect_fault:
            row.update(fault_ticks=None, safe_ticks=None, fw_latched="-",
                       recovery=f"no fault (final state {rep.final_state}; unknown frames counted "
                                f"{rig.driver.link.unknown_frames})", ok=rep.final_state == "armed" and not ev)
            return row
        k_fault = round(ev[0][0] / dt) if ev else None
        k_safe = rig.safe_state_tick(inj)
        row["fault_ticks"] = None if k_fault is None else k_fault - inj
        row["safe_ticks"] = None if k_safe is None else k_safe - inj
        row["dt_ms"] = dt * 1e3
        fw = rig.firmware
        latched = [n for n, b in fw.bit.items() if fw.faults & b]
        row["fw_latched"] = ",".join(latched) or "-"
        # recovery
        _clear(rig, name)
        if name == "CAN interface down":
            latched = [n for n, b in fw.bit.items() if fw.faults & b]
            row["fw_latched"] = (",".join(latched) or "-") + f" (after {OUTAGE_S * 1e3:g} ms down)"
        steps = []
        rig.runner.reset_fault(rig.clock.now())
        steps.append("reset")
        if _try_rearm(rig):
            row["recovery"] = "reset: re-armed"
        else:
            rig.driver.reset_faults()  # PC_FaultReset
            steps.append("PC_FaultReset")
            rig.runner.reset_fault(rig.clock.now())
            row["recovery"] = ("reset + PC_FaultReset: re-armed" if _try_rearm(rig)
                               else f"NOT re-armed after {' + '.join(steps)}: the firmware's faults "
                                    f"{','.join(n for n, b in fw.bit.items() if fw.faults & b) or 'cleared'}, arming "
                                    f"refused: {rig.runner.safety.healthy_for_arming(rig.runner.cycle.sample, rig.driver.health(rig.clock.now()))}")
        row["ok"] = row["kind"] == kind and (k_safe is not None or kind == "backend")
        return row
    finally:
        rig.close()


def cases():
    for name, hook, threshold_s, kind in tf.FAULTS:
        yield dict(name=name, hook_or_setup=hook, threshold_s=threshold_s, kind=kind)
    yield dict(name="stuck encoder", hook_or_setup=_stuck_encoder_hook(), threshold_s=None, kind="plausibility", inj=50)
    yield dict(name="consecutive overruns", hook_or_setup=_slow_read, threshold_s=None, kind="overruns")
    yield dict(name="log writer failure", hook_or_setup=lambda rig, tick: None, threshold_s=0.0, kind="log_writer",
               sink=_FailingSink())
    yield dict(name="unknown-ID flood (7,400 frames/s)", hook_or_setup=_flood, threshold_s=None, kind=None,
               expect_fault=False)


def _fmt(ticks, dt_ms):
    return "-" if ticks is None else f"{ticks} ({ticks * dt_ms:g} ms)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--markdown", action="store_true", help="a markdown table (for the README)")
    args = ap.parse_args(argv)
    rows = []
    for c in cases():
        rows.append(measure(**c))
    hdr = ("fault", "kind", "detection threshold", "injection -> fault event", "-> safe state on the bus",
           "firmware latched", "recovery (verified)")
    out = [(r["name"], r["kind"], r["threshold"], _fmt(r.get("fault_ticks"), r.get("dt_ms", 1.0)),
            _fmt(r.get("safe_ticks"), r.get("dt_ms", 1.0)), r["fw_latched"], r["recovery"]) for r in rows]
    print(f"fault rig: 1 kHz loop on a simulated clock, 2 kN step, injection at tick {K_INJ} "
          f"(stuck encoder: tick 50); tick = 1 ms")
    if args.markdown:
        print("| " + " | ".join(hdr) + " |")
        print("|" + "---|" * len(hdr))
        for o in out:
            print("| " + " | ".join(v.replace("|", "\\|") for v in o) + " |")
    else:
        w = [max(len(h), *(len(o[i]) for o in out)) for i, h in enumerate(hdr)]
        print("  ".join(h.ljust(w[i]) for i, h in enumerate(hdr)))
        for o in out:
            print("  ".join(v.ljust(w[i]) for i, v in enumerate(o)))
    bad = [r["name"] for r in rows if not r["ok"]]
    if bad:
        print(f"UNEXPECTED: {bad}", file=sys.stderr)
    for r in rows:
        thr = r.get("table_threshold_ms")
        if thr is not None and r.get("fault_ticks") is not None and r["fault_ticks"] > math.ceil(thr) + 2:
            print(f"note: {r['name']}: fault {r['fault_ticks']} ticks after the injection, beyond the table's "
                  f"threshold {thr:g} ms + 2 ticks", file=sys.stderr)
        if "NOT re-armed" in r.get("recovery", ""):
            print(f"note: {r['name']}: the loop cannot be armed again after the documented recovery", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
