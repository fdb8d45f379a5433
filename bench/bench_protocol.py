"""Micro-benchmark of the EWB protocol codec (encode + decode per frame).

Run:  .venv/bin/python bench/bench_protocol.py [-n 20000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout

from firmware_protocol import get_protocol  # noqa: E402

SAMPLES = {
    "PC_DriverCmd": {"Cmd_Voltage": 3.25, "Cmd_OutputEnable": 1, "Cmd_Mode": 0},
    "DRV_Telemetry": {"Tlm_Current": -12.5, "Tlm_EncoderCounts": 40000, "Tlm_ClampForce": 10217.5,
                      "Tlm_DriverState": 1, "Tlm_OutputEnabled": 1, "Tlm_FaultActive": 0},
}


def bench(n: int) -> dict[str, tuple[float, float]]:
    proto = get_protocol()
    out = {}
    for name, sig in SAMPLES.items():
        fid, data = proto.encode(name, sig, 0)
        t0 = time.perf_counter()
        for i in range(n):
            proto.encode(name, sig, i & 15)
        t1 = time.perf_counter()
        for _ in range(n):
            proto.decode(fid, data)
        t2 = time.perf_counter()
        out[name] = ((t1 - t0) / n * 1e6, (t2 - t1) / n * 1e6)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("-n", type=int, default=20000)
    args = ap.parse_args()
    for name, (enc, dec) in bench(args.n).items():
        print(f"{name:<14} encode {enc:6.2f} us  decode {dec:6.2f} us  total {enc + dec:6.2f} us/frame")


if __name__ == "__main__":
    main()
