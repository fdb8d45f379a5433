"""Per-tick cost of SocketCanDriver.read() on python-can's virtual bus (native, in-process).

    .venv/bin/python bench/bench_can_read.py [--rate 1000] [--seconds 3] [--flood 7400]

Cases, each a simulated loop at --rate (one read per tick; frames are queued by the
benchmark between ticks, so the time measured is read() alone):

* idle:      nothing waiting (one empty recv)
* telemetry: one DRV_Telemetry per tick, DRV_Status every 10 ms (the protocol's load)
* flood:     the same plus unknown IDs at --flood frames/s (~7.4 per tick at 1 kHz),
             each counted and dropped by read() (on a real socketcan bus the kernel
             filter would drop them before they reach the process)

Prints median / p99 in microseconds, and the flood's extra cost per unknown frame.
The virtual bus's per-frame cost (a Queue.get + deepcopy at send) is not the kernel's:
this measures the Python side of the drain; on vcan add ~2 syscalls per frame.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from ewbd.config import load_config  # noqa: E402
from ewbd.drivers.socketcan import SocketCanDriver  # noqa: E402
from firmware_protocol import get_protocol  # noqa: E402


def _pct(v, q):
    v = sorted(v)
    return v[min(len(v) - 1, int(q / 100 * len(v)))]


def bench(rate_hz: float, seconds: float, flood_per_s: float) -> dict:
    P = get_protocol()
    cfg = load_config(None, [f"loop.rate_hz={rate_hz!r}", "can.heartbeat_wait_s=1"])[0]
    ch = f"bench-{time.monotonic_ns()}"
    fw = can.Bus(interface="virtual", channel=ch)
    drv = SocketCanDriver(cfg, channel=ch, interface="virtual")
    # open() waits for a heartbeat: a thread sends them until it returns
    import threading
    stop = threading.Event()
    sts_c = [0]

    def hb():
        while not stop.is_set():
            sig = {n: 0 for n in P.fault_signals()}
            sig.update(Sts_DriverState=0, Sts_OutputEnabled=0, Sts_FaultActive=0, Sts_SupplyVoltage=24.0,
                       Sts_Temperature=25, Sts_ProtocolVersion=P.version)
            fid, d = P.encode("DRV_Status", sig, sts_c[0])
            sts_c[0] = (sts_c[0] + 1) % 16
            fw.send(can.Message(arbitration_id=fid, data=d, is_extended_id=False))
            time.sleep(0.002)
    th = threading.Thread(target=hb)
    th.start()
    drv.open()
    stop.set()
    th.join()
    drv.read(time.monotonic())

    tlm_c = [0]
    n_ticks = int(seconds * rate_hz)
    status_every = max(1, int(round(P.cycle_time_s("DRV_Status", rate_hz) * rate_hz)))

    def tlm_msg(k):
        fid, d = P.encode("DRV_Telemetry", {"Tlm_DriverState": 1, "Tlm_OutputEnabled": 1, "Tlm_FaultActive": 0,
                                            "Tlm_EncoderCounts": (k * 7) & 0xFFFF, "Tlm_Current": 1.5,
                                            "Tlm_ClampForce": 1000.0 + k % 100}, tlm_c[0])
        tlm_c[0] = (tlm_c[0] + 1) % 16
        return can.Message(arbitration_id=fid, data=d, is_extended_id=False)

    def sts_msg():
        sig = {n: 0 for n in P.fault_signals()}
        sig.update(Sts_DriverState=1, Sts_OutputEnabled=1, Sts_FaultActive=0, Sts_SupplyVoltage=24.0,
                   Sts_Temperature=25, Sts_ProtocolVersion=P.version)
        fid, d = P.encode("DRV_Status", sig, sts_c[0])
        sts_c[0] = (sts_c[0] + 1) % 16
        return can.Message(arbitration_id=fid, data=d, is_extended_id=False)

    unknown = can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False)
    out = {}
    for case in ("idle", "telemetry", "flood"):
        times = []
        acc = 0.0
        u0 = drv.link.unknown_frames
        for k in range(n_ticks):
            if case != "idle":
                if case == "flood":
                    acc += flood_per_s / rate_hz
                    while acc >= 1.0:
                        fw.send(unknown)
                        acc -= 1.0
                fw.send(tlm_msg(k))
                if k % status_every == 0:
                    fw.send(sts_msg())
            t0 = time.perf_counter()
            drv.read(time.monotonic())
            times.append((time.perf_counter() - t0) * 1e6)
        out[case] = {"median_us": statistics.median(times), "p99_us": _pct(times, 99),
                     "unknown_per_tick": (drv.link.unknown_frames - u0) / n_ticks}
    assert drv.link.crc_errors == drv.link.counter_repeats == drv.link.counter_jumps == 0
    extra = out["flood"]["median_us"] - out["telemetry"]["median_us"]
    out["flood_extra_us_per_unknown_frame"] = extra / max(out["flood"]["unknown_per_tick"], 1e-9)
    drv.close()
    fw.shutdown()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--flood", type=float, default=7400.0, help="unknown frames per second")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    r = bench(a.rate, a.seconds, a.flood)
    if a.json:
        print(json.dumps(r, indent=2))
    else:
        print(f"SocketCanDriver.read() on the virtual bus, {a.rate:g} Hz ticks, {a.seconds:g} s per case")
        for case in ("idle", "telemetry", "flood"):
            c = r[case]
            print(f"  {case:<9} median {c['median_us']:7.1f} us   p99 {c['p99_us']:7.1f} us   "
                  f"unknown frames/tick {c['unknown_per_tick']:.2f}")
        print(f"  flood: +{r['flood_extra_us_per_unknown_frame']:.2f} us per unknown frame drained")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
