"""`ewbd report`: step metrics of a logged run (the engine's metric function) and plots."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ewbd.errors import EwbdError, LogPathError
from ewbd.metrics import StepMetrics, step_metrics


class LogReadError(EwbdError):
    exit_code = 2


def load(path: str | Path):
    from ewbd.mcaplog.reader import read_log
    p = Path(path)
    if not p.is_file():
        raise LogPathError(f"log file {path}: not found")
    try:
        log = read_log(p)
    except Exception as exc:  # any reader failure is a bad input file here
        raise LogReadError(f"log file {path}: not a readable ewbd MCAP ({exc})") from None
    for topic in ("/ewb/telemetry", "/ewb/control"):
        if topic not in log.topics or len(log.topics[topic]) == 0:
            raise LogReadError(f"log file {path}: no {topic} messages")
    return log


def signals(log) -> dict[str, np.ndarray]:
    """Time-aligned arrays from the log (every tick writes each topic once with the same log_time)."""
    tel, ctl = log["/ewb/telemetry"], log["/ewb/control"]
    n = min(len(tel), len(ctl))
    t_ns = ctl.log_time[:n].astype(np.int64)
    t = (t_ns - t_ns[0]) / 1e9
    out = {"t_s": t, "setpoint_n": ctl["setpoint_n"][:n], "force_n": tel["force_n"][:n],
           "voltage_cmd_v": ctl["voltage_cmd_v"][:n], "current_a": tel["current_a"][:n],
           "saturated": ctl["saturated"][:n], "encoder_angle_rad": tel["encoder_angle_rad"][:n]}
    plant = log.topics.get("/ewb/plant")
    if plant is not None and len(plant) >= n and np.all(np.isfinite(plant["omega_m_radps"][:n])):
        out["motor_speed_radps"] = plant["omega_m_radps"][:n]
        out["motor_speed_source"] = "model"
    else:  # no true state on a real driver: differentiate the encoder angle
        out["motor_speed_radps"] = np.gradient(out["encoder_angle_rad"], t) if n > 1 else np.zeros(n)
        out["motor_speed_source"] = "encoder"
    return out


def report_steps(log) -> list[StepMetrics]:
    s = signals(log)
    return step_metrics(s["t_s"], s["setpoint_n"], s["force_n"], s["voltage_cmd_v"], s["current_a"],
                        s["motor_speed_radps"], s["saturated"])


def plot(log, path: str | Path, title: str = "") -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = signals(log)
    t = s["t_s"]
    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(10, 9), constrained_layout=True)
    ax[0].plot(t, s["setpoint_n"], "k--", lw=1, label="setpoint")
    ax[0].plot(t, s["force_n"], lw=1.2, label="clamping force (load cell)")
    ax[0].set_ylabel("force [N]")
    ax[0].legend(loc="upper right")
    ax[1].plot(t, s["voltage_cmd_v"], lw=1)
    sat = np.asarray(s["saturated"], bool)
    if sat.any():
        ax[1].plot(t[sat], s["voltage_cmd_v"][sat], "r.", ms=3, label="at the limit")
        ax[1].legend(loc="upper right")
    ax[1].set_ylabel("voltage cmd [V]")
    ax[2].plot(t, s["current_a"], lw=1)
    ax[2].set_ylabel("current [A]")
    ax[3].plot(t, s["motor_speed_radps"], lw=1)
    ax[3].set_ylabel(f"motor speed [rad/s]\n({s['motor_speed_source']})")
    ax[3].set_xlabel("time since start [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
    meta = log.metadata.get("config", {})
    profile = meta.get("profile") or meta.get("mode", "")
    fig.suptitle(f"ewbd: {title}" + (f" ({meta.get('backend', '?')} backend, {profile})" if meta else ""))
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise LogPathError(f"plot file {path}: cannot write ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)
