"""Bus load of the EWB protocol, computed from the DBC.

Worst-case bit stuffing for a classic CAN data frame with an 11-bit ID and n data
bytes: ``bits = 47 + 8n + floor((34 + 8n - 1) / 4)`` (n = 8 -> 135 bits;
includes interframe space).

Cyclic frames count at their cycle time at the given control rate (see
``Protocol.cycle_time_s``).  Event frames (E-stop, fault reset) do not load the
bus in normal operation; ``worst_load_percent`` adds every event frame at its
maximum repetition rate (1 / GenMsgDelayTime) as a worst case.
"""

from __future__ import annotations

from typing import Any

from .codec import NOMINAL_RATE_HZ, Protocol, get_protocol

#: The design target for the cyclic load (README: <= 30 %): headroom for event frames, error
#: frames and retransmissions; above 100 % the frames cannot all be sent.
TARGET_LOAD_PERCENT = 30.0


def worst_case_frame_bits(dlc: int) -> int:
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC 0..8, got {dlc}")
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def bus_load_report(rate_hz: float = NOMINAL_RATE_HZ, bitrate: int = 1_000_000,
                    protocol: Protocol | None = None) -> dict[str, Any]:
    """Per-frame and total bus load at control rate ``rate_hz`` and ``bitrate`` bit/s."""
    proto = protocol or get_protocol()
    if not bitrate > 0:
        raise ValueError(f"bitrate must be > 0, got {bitrate}")
    frames = []
    total = 0.0
    worst_extra = 0.0
    for spec in sorted(proto.frames.values(), key=lambda s: s.frame_id):
        bits = worst_case_frame_bits(spec.dlc)
        period = proto.cycle_time_s(spec.name, rate_hz)
        fps = 1.0 / period if period else 0.0
        event_fps = (1000.0 / spec.delay_time_ms) if (period is None and spec.delay_time_ms) else 0.0
        bps = bits * fps
        total += bps
        worst_extra += bits * event_fps
        frames.append({
            "name": spec.name,
            "id": spec.frame_id,
            "dlc": spec.dlc,
            "send_type": spec.send_type,
            "cycle_time_s": period,
            "worst_case_bits": bits,
            "frames_per_s": fps,
            "bits_per_s": bps,
            "load_percent": 100.0 * bps / bitrate,
            "event_max_frames_per_s": event_fps,
            "senders": list(spec.senders),
        })
    load = 100.0 * total / bitrate
    worst = 100.0 * (total + worst_extra) / bitrate
    return {
        "warnings": load_warnings(load, worst, rate_hz, bitrate),
        "rate_hz": float(rate_hz),
        "bitrate": int(bitrate),
        "frames": frames,
        "total_bits_per_s": total,
        "load_percent": load,
        "worst_bits_per_s": total + worst_extra,
        "worst_load_percent": worst,
    }


def load_warnings(load_percent: float, worst_percent: float, rate_hz: float, bitrate: int) -> list[str]:
    """What is wrong with a load: beyond the bus capacity, or beyond the design target."""
    at = f"at {rate_hz:g} Hz on {bitrate / 1e6:g} Mbit/s"
    if load_percent > 100.0:
        return [f"bus load {load_percent:.2f} % {at} exceeds the bus capacity (100 %): the cyclic frames "
                "cannot all be sent; lower the rate"]
    if worst_percent > 100.0:
        return [f"worst-case bus load {worst_percent:.2f} % {at} (with the event frames) exceeds the bus capacity"]
    if load_percent > TARGET_LOAD_PERCENT:
        return [f"bus load {load_percent:.2f} % {at} is above the {TARGET_LOAD_PERCENT:g} % target"]
    return []


def format_bus_load(report: dict[str, Any]) -> str:
    """Human-readable table of a bus_load_report()."""
    lines = [f"CAN bus load at {report['rate_hz']:g} Hz control rate, "
             f"{report['bitrate'] / 1e6:g} Mbit/s (worst-case bit stuffing)",
             f"{'frame':<16} {'id':>6} {'dlc':>3} {'type':<7} {'cycle':>9} {'bits':>5} "
             f"{'frames/s':>9} {'bits/s':>9} {'load':>7}"]
    for f in report["frames"]:
        cyc = f"{f['cycle_time_s'] * 1e3:g} ms" if f["cycle_time_s"] else "event"
        lines.append(f"{f['name']:<16} 0x{f['id']:03X} {f['dlc']:>4} {f['send_type']:<7} {cyc:>9} "
                     f"{f['worst_case_bits']:>5} {f['frames_per_s']:>9.1f} {f['bits_per_s']:>9.0f} "
                     f"{f['load_percent']:>6.2f}%")
    lines.append(f"{'total (cyclic)':<16} {'':>6} {'':>3} {'':<7} {'':>9} {'':>5} {'':>9} "
                 f"{report['total_bits_per_s']:>9.0f} {report['load_percent']:>6.2f}%")
    lines.append(f"{'worst (+ event frames at 1/GenMsgDelayTime)':<68} "
                 f"{report['worst_bits_per_s']:>9.0f} {report['worst_load_percent']:>6.2f}%")
    return "\n".join(lines)
