"""`ewbd motor-curve`: the motor's steady-state characteristic from the model parameters,
drawn as a datasheet draws it, against points read from the manufacturer's curve.

At a constant supply voltage V and a constant load torque T at the motor shaft, the
plant's motor rows (reference section 2) in steady state give

    K_t i = T + D_m w,    V = R_m i + K_e w
    =>  w = (V - R_m T / K_t) / (K_e + R_m D_m / K_t),   i = (T + D_m w) / K_t,

output power T w, electrical input V i, efficiency T w / (V i); at the gearbox output the
torque is T * N and the speed w / N (the model has no gear loss: the gear is lossless here,
which the error table then shows). No-load (T = 0) and stall (w = 0) are the ends of the
curve the model implies; the datasheet file gives measured points, each compared with the
model at the same output torque.
"""
from __future__ import annotations

import json
import math
from importlib.resources import files
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ewbd.errors import ConfigError
from ewbd.tools.outputs import add_output_arguments
from ewbd.tools.plotting import save_figure

RAD_S_PER_RPM = 2 * math.pi / 60
DEFAULT_DATASHEET = "ig420024x-datasheet.yaml"  # in ewbd/defaults/
QUANTITIES = ("speed_rpm", "current_a", "input_power_w", "output_power_w", "efficiency_pct")

_STRICT = ConfigDict(extra="forbid", frozen=True)


class DatasheetPoint(BaseModel):
    model_config = _STRICT
    label: str
    torque_nm: float = Field(ge=0, description="at the gearbox output")
    speed_rpm: float | None = None
    current_a: float | None = None
    input_power_w: float | None = None
    output_power_w: float | None = None
    efficiency_pct: float | None = None


class Datasheet(BaseModel):
    model_config = _STRICT
    name: str
    voltage_v: float = Field(gt=0)
    gear_ratio: float = Field(gt=0)
    points: list[DatasheetPoint] = Field(min_length=1)


def default_datasheet_path() -> Path:
    return Path(str(files("ewbd") / "defaults" / DEFAULT_DATASHEET))


def load_datasheet(path: str | Path) -> Datasheet:
    from ewbd.config import parse_yaml, read_config_file
    data = parse_yaml(read_config_file(path), str(path))
    try:
        return Datasheet.model_validate(data)
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(str(x) for x in e["loc"]) or "(top level)"
        raise ConfigError(f"datasheet {path}: {where}: {e['msg']}") from None


def operating_point(plant, voltage_v: float, motor_torque_nm: np.ndarray | float) -> dict[str, np.ndarray]:
    """Steady state at the motor shaft for a load torque (array or scalar), per the module doc."""
    R, Ke, Kt, D = (plant.motor_resistance_ohm, plant.motor_back_emf_v_s_per_rad,
                    plant.motor_torque_constant_nm_per_a, plant.motor_friction_nm_s_per_rad)
    T = np.asarray(motor_torque_nm, dtype=float)
    w = (voltage_v - R * T / Kt) / (Ke + R * D / Kt)
    i = (T + D * w) / Kt
    p_out = T * w
    p_in = voltage_v * i
    with np.errstate(divide="ignore", invalid="ignore"):
        eff = np.where(p_in > 0, 100.0 * p_out / p_in, np.nan)
    return {"torque_motor_nm": T, "speed_motor_radps": w, "current_a": i, "output_power_w": p_out,
            "input_power_w": p_in, "efficiency_pct": eff,
            "torque_output_nm": T * plant.gear_ratio, "speed_rpm": w / RAD_S_PER_RPM / plant.gear_ratio}


def stall_torque_motor_nm(plant, voltage_v: float) -> float:
    return voltage_v * plant.motor_torque_constant_nm_per_a / plant.motor_resistance_ohm


def curve(plant, voltage_v: float, datasheet: Datasheet | None = None, n: int = 101) -> dict:
    """The characteristic, its no-load and stall points, and the datasheet comparison."""
    stall = stall_torque_motor_nm(plant, voltage_v)
    torques = np.linspace(0.0, stall, n)
    op = operating_point(plant, voltage_v, torques)

    def point(T: float) -> dict[str, float]:
        o = operating_point(plant, voltage_v, T)
        return {k: float(v) for k, v in o.items()}

    out = {"voltage_v": voltage_v, "gear_ratio": plant.gear_ratio,
           "no_load": {**point(0.0), "source": "model"}, "stall": {**point(stall), "source": "model"},
           "max_efficiency": None, "curve": {k: v.tolist() for k, v in op.items()}, "datasheet": None}
    k = int(np.nanargmax(op["efficiency_pct"]))
    out["max_efficiency"] = {k2: float(v[k]) for k2, v in op.items()}
    if datasheet is not None:
        rows = []
        for p in datasheet.points:
            m = point(p.torque_nm / plant.gear_ratio)
            measured = {q: getattr(p, q) for q in QUANTITIES if getattr(p, q) is not None}
            if "output_power_w" not in measured and p.speed_rpm is not None and p.torque_nm > 0:
                measured["output_power_w"] = p.torque_nm * p.speed_rpm * RAD_S_PER_RPM  # T w at the output
            if "efficiency_pct" not in measured and "output_power_w" in measured and p.input_power_w:
                measured["efficiency_pct"] = 100.0 * measured["output_power_w"] / p.input_power_w
            errs = {q: {"datasheet": v, "model": m[q],
                        "error_pct": (100.0 * (m[q] - v) / v) if v else float("nan")} for q, v in measured.items()}
            rows.append({"label": p.label, "torque_nm": p.torque_nm, "quantities": errs})
        out["datasheet"] = {"name": datasheet.name, "voltage_v": datasheet.voltage_v, "points": rows}
    return out


def format_curve(c: dict) -> str:
    nl, st, me = c["no_load"], c["stall"], c["max_efficiency"]
    lines = [f"motor characteristic at {c['voltage_v']:g} V (model parameters; gearbox {c['gear_ratio']:g}:1, "
             "lossless in the model)",
             f"  no-load (model): {nl['speed_motor_radps']:.1f} rad/s at the motor, {nl['speed_rpm']:.1f} rpm at the "
             f"output, {nl['current_a']:.3f} A",
             f"  stall (model):   {st['torque_motor_nm']:.4f} N m at the motor, {st['torque_output_nm']:.3f} N m at "
             f"the output, {st['current_a']:.2f} A",
             f"  max efficiency:  {me['efficiency_pct']:.1f} % at {me['torque_output_nm']:.3f} N m output, "
             f"{me['speed_rpm']:.1f} rpm"]
    ds = c["datasheet"]
    if ds:
        lines.append(f"datasheet {ds['name']} ({ds['voltage_v']:g} V):")
        lines.append(f"  {'point':<10} {'torque N m':>10} {'quantity':<16} {'datasheet':>10} {'model':>10} {'error':>8}")
        for r in ds["points"]:
            for q, e in r["quantities"].items():
                lines.append(f"  {r['label']:<10} {r['torque_nm']:>10.3f} {q:<16} {e['datasheet']:>10.2f} "
                             f"{e['model']:>10.2f} {e['error_pct']:>7.2f}%")
    return "\n".join(lines)


def plot(c: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cv = {k: np.asarray(v) for k, v in c["curve"].items()}
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    for ax, where in zip(axes, ("motor", "output")):
        T = cv["torque_motor_nm"] if where == "motor" else cv["torque_output_nm"]
        speed = cv["speed_motor_radps"] / RAD_S_PER_RPM if where == "motor" else cv["speed_rpm"]
        ax.plot(T, speed, "b", label="speed rpm")
        ax.set_xlabel(f"load torque at the {'motor shaft' if where == 'motor' else 'gearbox output'} N m")
        ax.set_ylabel("speed rpm", color="b")
        ax2 = ax.twinx()
        ax2.plot(T, cv["current_a"], "r", label="current A")
        ax2.plot(T, cv["input_power_w"], color="orange", label="input power W")
        ax2.plot(T, cv["output_power_w"], "g", label="output power W")
        ax2.plot(T, cv["efficiency_pct"], "m", label="efficiency %")
        ax2.set_ylabel("current A, power W, efficiency %")
        for key, mk in (("no_load", "o"), ("stall", "s")):
            p = c[key]
            x = p["torque_motor_nm"] if where == "motor" else p["torque_output_nm"]
            y = p["speed_motor_radps"] / RAD_S_PER_RPM if where == "motor" else p["speed_rpm"]
            ax.plot([x], [y], mk, mfc="none", mec="k", ms=9, label=f"{key.replace('_', '-')} (model)")
        ds = c["datasheet"]
        if ds and where == "output":
            for r in ds["points"]:
                q = r["quantities"]
                if "speed_rpm" in q:
                    ax.plot([r["torque_nm"]], [q["speed_rpm"]["datasheet"]], "kx", ms=10, mew=2)
                    ax.annotate(f"{r['label']} (datasheet) {q['speed_rpm']['error_pct']:+.1f} %",
                                (r["torque_nm"], q["speed_rpm"]["datasheet"]), textcoords="offset points",
                                xytext=(6, 6), fontsize=8)
                for qq, col in (("input_power_w", "orange"), ("efficiency_pct", "m"), ("output_power_w", "g"),
                                ("current_a", "r")):
                    if qq in q:
                        ax2.plot([r["torque_nm"]], [q[qq]["datasheet"]], "x", color=col, ms=9, mew=2)
                        ax2.annotate(f"{qq} {q[qq]['error_pct']:+.1f} %", (r["torque_nm"], q[qq]["datasheet"]),
                                     textcoords="offset points", xytext=(6, -10), fontsize=7, color=col)
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
        ax.set_title(f"at the {where} ({c['voltage_v']:g} V)")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def cmd_motor_curve(args) -> int:
    from ewbd.config import load_config
    from ewbd.tools.plotting import check_plot_path
    if args.plot:
        check_plot_path(args.plot)
    config, _ = load_config(args.config, list(args.overrides))
    ds = load_datasheet(args.datasheet) if args.datasheet else None
    if args.voltage is not None:
        v = args.voltage
    else:
        v = ds.voltage_v if ds else config.controller.output_max_v
    if not (math.isfinite(v) and v > 0):
        raise ConfigError(f"--voltage {v:g}: must be a finite voltage > 0")
    if ds is not None and abs(ds.gear_ratio - config.plant.gear_ratio) > 1e-9:
        raise ConfigError(f"datasheet {args.datasheet}: gear_ratio {ds.gear_ratio:g} differs from the config's "
                          f"plant.gear_ratio {config.plant.gear_ratio:g}")
    c = curve(config.plant, v, ds)
    if args.plot:
        plot(c, args.plot)
    if args.json:
        print(json.dumps(c))
    else:
        print(format_curve(c))
    return 0


def add_parser(sub) -> None:
    from ewbd.config import add_config_arguments
    p = sub.add_parser("motor-curve", help="the motor's characteristic from the model, against a datasheet")
    add_config_arguments(p, "plant.motor_resistance_ohm=0.6")
    p.add_argument("--datasheet", metavar="FILE.yaml",
                   help=f"points read from the manufacturer's curve (shipped: ewbd/defaults/{DEFAULT_DATASHEET})")
    p.add_argument("--voltage", type=float, metavar="V", help="supply voltage (default: the datasheet's, else "
                   "controller.output_max_v)")
    add_output_arguments(p, plot=None, json=None)
    p.set_defaults(func=cmd_motor_curve)
