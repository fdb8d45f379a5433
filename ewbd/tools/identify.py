"""`ewbd identify`: the motor (and, in contact, the stiffness) from a logged open-loop experiment.

Data: the applied voltage (``/ewb/control.voltage_cmd_v``, held over each period), the
measured current and encoder angle (``/ewb/telemetry``), and for ``--model full`` the
load-cell force, over the armed part of an ``ident-*`` experiment (ewbd/experiments.py),
read with the project's one log reader (``ewbd.tools.report.load``).

The parts, each a module with its own rule: the log on the plant's period grid
(``identify_record``), the discretized model (``identify_sim``), ``--model motor`` and the
vocabulary of a model kind (``identify_motor``), the output-error fit and its statistics
(``identify_fit``), ``--model full`` with the load springs and mu and eta (``identify_full``).

One rule here: this module only names the model kinds, joins the parts and presents the result
(the text report, the config snippet, the plot, the command line); it computes nothing itself.
"""
from __future__ import annotations

import json

from ewbd.tools.identify_fit import FIT_FRACTION, IDENTIFIABLE_REL_STDERR, OutputError, fit_kind
from ewbd.tools.identify_full import NULL_INFORMATION, FullModel, geometry_of, screw_friction
from ewbd.tools.identify_motor import (KEYS, MAX_FREE_FORCE_N, MotorModel, Parameter, ParameterVector, Quantities,
                                       ScrewFriction, reference_plant)
from ewbd.tools.identify_record import (MIN_ACTIVE_S, MIN_SAMPLES, MIN_VOLTAGE_STD_V, IdentifyError, Record,
                                        read_record)
from ewbd.tools.identify_sim import continuous_ab as _cont  # noqa: F401  (tests/test_identify.py checks it)
from ewbd.tools.identify_sim import simulate
from ewbd.tools.outputs import add_output_arguments, check_write_path, write_text
from ewbd.tools.plotting import save_figure

__all__ = ["FIT_FRACTION", "IDENTIFIABLE_REL_STDERR", "KEYS", "MAX_FREE_FORCE_N", "MIN_ACTIVE_S", "MIN_SAMPLES",
           "MIN_VOLTAGE_STD_V", "MODELS", "NULL_INFORMATION", "FullModel", "IdentifyError", "MotorModel",
           "OutputError", "Parameter", "ParameterVector", "Quantities", "Record", "ScrewFriction", "add_parsers",
           "cmd_identify", "extract", "fit", "format_result", "geometry_of", "identify_log", "plot",
           "screw_friction", "simulate", "snippet"]


MODELS: dict[str, MotorModel] = {"motor": MotorModel(), "full": FullModel()}


def extract(log, path: str, model: str) -> Record:
    """The armed experiment of ``log`` as a Record for ``--model model``, or IdentifyError naming what is missing."""
    return read_record(log, path, MODELS[model])


def fit(rec: Record, model: str = "motor", geometry: dict | None = None) -> dict:
    """Estimates (config keys), standard errors, identifiability, VAF on the held-out segment."""
    geometry = geometry or geometry_of(reference_plant())
    return {"model": model, **fit_kind(MODELS[model].for_record(rec, geometry), rec, geometry)}


def format_result(res: dict) -> str:
    lines = [f"identify ({res['model']} model) from {res['profile']} on {res['backend']}, {res['rate_hz']:g} Hz, "
             f"{res['samples']} samples ({res['fit_samples']} fit, {res['validation_samples']} validation)"]
    for key, e in res["estimates"].items():
        rel = 100 * e["stderr"] / e["value"] if e["value"] else float("nan")
        lines.append(f"  {key:<40} {e['value']:12.5g}  +- {e['stderr']:.3g}  ({rel:.2f} %)")
    for key in res["not_identifiable"]:
        lines.append(f"  {key:<40} {'not identifiable':>12}  (the data cannot determine it)")
    for c in res.get("confounded", []):
        lines.append(f"  {' and '.join(c['keys'])}: confounded, only {c['combination']} = {c['value']:.5g} "
                     f"+- {c['stderr']:.3g} ({100 * c['stderr'] / c['value']:.2f} %) is determined "
                     f"(tan(alpha) = {c['tan_alpha']:.4f}; the fit's best-determined direction has eta to the power "
                     f"{c['exponent_of_eta']:.4f})")
        given = c["if_mu_as_configured"]
        lines.append(f"    {c['why']}; with plant.mu = {given['plant.mu']:g} as configured, plant.screw_efficiency "
                     f"would be {given['plant.screw_efficiency']:.4g} (an assumption, not an estimate)")
    by = ", ".join(f"{k} {v:.2f} %" if v is not None else f"{k} -" for k, v in res["vaf_pct_by_channel"].items())
    vaf = f"{res['vaf_pct']:.2f} %" if res["vaf_pct"] is not None else "-"
    lines.append(f"  VAF on the validation segment: {vaf} ({by}); input delay "
                 f"{res['delay_s'] * 1e3:.2f} ms, current offset {res['current_offset_a'] * 1e3:.1f} mA")
    lines += [f"  assumption: {a}" for a in res["assumptions"]]
    return "\n".join(lines)


def snippet(res: dict) -> str:
    """A config snippet with the identified values (merge it with --config)."""
    vaf = f"{res['vaf_pct']:.2f} %" if res["vaf_pct"] is not None else "-"
    lines = [f"# ewbd identify ({res['model']} model) from {res['profile']}: VAF {vaf}",
             "# not identifiable (kept from the base config): " + (", ".join(res["not_identifiable"]) or "none")]
    for c in res.get("confounded", []):
        lines.append(f"# confounded (kept from the base config): {', '.join(c['keys'])}; only "
                     f"{c['combination']} = {c['value']:.6g} +- {c['stderr']:.2g} is determined")
    lines.append("plant:")
    for key, e in res["estimates"].items():
        lines.append(f"  {key.split('.', 1)[1]}: {e['value']:.6g}   # +- {e['stderr']:.2g}")
    return "\n".join(lines) + "\n"


def plot(res: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    s = res["_signals"]
    fig, ax = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    ax[0].plot(s["t_s"], s["u_v"], color="k", lw=0.8)
    ax[0].set_ylabel("voltage V")
    ax[1].plot(s["t_s"], s["i_meas"], lw=0.6, label="measured")
    ax[1].plot(s["t_s"], s["i_sim"], lw=0.9, label="simulated (identified)")
    ax[1].set_ylabel("current A")
    ax[2].plot(s["t_s"], s["w_meas"], lw=0.6, label="measured (encoder)")
    ax[2].plot(s["t_s"], s["w_sim"], lw=0.9, label="simulated (identified)")
    ax[2].set_ylabel("speed rad/s")
    ax[2].set_xlabel("time since arming s")
    for a in ax:
        a.axvline(s["split_s"], color="grey", ls="--", lw=0.8)
        a.grid(alpha=0.3)
    ax[1].legend(loc="upper right")
    ax[0].set_title(f"ewbd identify: fit | validation (VAF {res['vaf_pct'] or float('nan'):.1f} %)")
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def identify_log(path: str, model: str = "motor", config_plant=None) -> dict:
    """Read and identify; ``config_plant`` gives the known geometry for --model full (default: reference)."""
    from ewbd.tools.report import load
    log = load(path)
    return fit(extract(log, path, model), model, geometry_of(config_plant or reference_plant()))


def cmd_identify(args) -> int:
    from ewbd.tools.plotting import check_plot_path
    if args.plot:
        check_plot_path(args.plot)
    if args.write:
        check_write_path(args.write, args.force)
    plant = None
    if args.config:
        from ewbd.config import load_config
        plant = load_config(args.config)[0].plant
    res = identify_log(args.log, args.model, plant)
    if args.plot:
        plot(res, args.plot)
    if args.write:
        write_text(args.write, snippet(res), args.force)
    out = {k: v for k, v in res.items() if not k.startswith("_")}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(format_result(out))
    return 0


def add_parsers(sub) -> None:
    """`ewbd identify` and `ewbd motor-curve`."""
    p = sub.add_parser("identify", help="motor (and stiffness) parameters from a logged ident-* experiment")
    p.add_argument("log", metavar="LOG.mcap")
    p.add_argument("--model", choices=("motor", "full"), default="motor",
                   help="motor: R, L, K_e, K_t, J, D (wedge off the disc); full: also the stiffness in contact")
    p.add_argument("--config", metavar="FILE", help="the rig's config (its geometry, for --model full)")
    add_output_arguments(p, json="one JSON object: estimates, not_identifiable, ...",
                         plot="measured vs simulated current and speed",
                         write="a config snippet with the identified values")
    p.set_defaults(func=cmd_identify)
    from ewbd.tools import motor_curve
    motor_curve.add_parser(sub)
