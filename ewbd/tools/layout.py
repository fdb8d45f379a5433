"""The shipped Foxglove layout (``foxglove/ewbd-layout.json``), generated with foxglove-sdk's
``foxglove.layouts`` from the log's own topic table (``ewbd.mcaplog.schemas``): a panel can
only name a topic and field the writer logs (``_path`` refuses anything else), so the layout
and the log cannot drift apart. Regenerate after a change of panels or topics:

    .venv/bin/python -m ewbd.tools.layout foxglove/ewbd-layout.json

(``tests/test_layout.py`` regenerates it and compares with the checked-in file, and checks
every path against a daemon log read by the Foxglove-side reader, @mcap/core.)

The same layout serves a recorded file and the live view (``ewbd run --live``): both carry
the same channels. Its control strip (E-stop, arm, disarm, reset, a setpoint, the parameters)
works with ``ewbd serve``'s live view with service.live_control full (E-stop and disarm with
safe); a button names only a service the live view advertises (``_service`` refuses anything
else; ``tests/test_live_control_layout.py`` checks them against a running one).
"""
from __future__ import annotations

from collections.abc import Iterator

import json
import sys
from pathlib import Path

import foxglove.layouts as fl

from ewbd.mcaplog import schemas
from ewbd.service.console import SERVICES

LAYOUT_FILE = Path(__file__).resolve().parents[2] / "foxglove" / "ewbd-layout.json"

#: /ewb/control.loop_state codes (ewbd.mcaplog.records.LOOP_STATE_CODES) as indicator rules
_LOOP_STATE_RULES = ((0, "#9e9e9e", "DISARMED"), (1, "#2e7d32", "ARMED"), (2, "#c62828", "FAULT"))


def _fields() -> dict[str, tuple[str, ...]]:
    """Topic -> the fields the writer logs on it (the contract the layout is built on)."""
    return {spec.topic: spec.fields for spec in schemas.TICK_TOPICS}


def _path(topic: str, field: str) -> str:
    """A Foxglove message path, refused unless the log carries ``topic.field``."""
    if field not in _fields().get(topic, ()):
        raise ValueError(f"layout names {topic}.{field}, which the log does not carry")
    return f"{topic}.{field}"


def _series(topic: str, field: str, label: str, color: str, *, style: str | None = None,
            step: bool = False) -> fl.PlotSeries:
    return fl.PlotSeries(value=_path(topic, field), label=label, color=color, line_style=style,
                         line_interpolation="step" if step else None, timestamp_method="receiveTime")


def _plot(title: str, series: list[fl.PlotSeries], y_label: str, *, y_range: tuple[float, float] | None = None) -> fl.PlotPanel:
    lo, hi = y_range if y_range is not None else (None, None)
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=series, y_axis_label=y_label, min_y_value=lo, max_y_value=hi, show_legend=True,
        legend_display="floating", floating_legend_position="top-right", is_synced=True))


def _rule(value: str, color: str, label: str, operator: str = "=") -> fl.IndicatorRule:
    return fl.IndicatorRule(raw_value=value, operator=operator, color=color, label=label)


def _indicator(title: str, topic: str, field: str, rules: list[fl.IndicatorRule]) -> fl.IndicatorPanel:
    return fl.IndicatorPanel(title=title, config=fl.IndicatorConfig(
        path=_path(topic, field), style="background", rules=rules, fallback_color="#616161", fallback_label="NO DATA"))


def _service(name: str) -> str:
    """A service name, refused unless the live view's console serves it."""
    if name not in {s.name for s in SERVICES}:
        raise ValueError(f"layout names service {name}, which the live view does not serve")
    return name


#: a service call's timeout in the panels: above the daemon's own answer (service.request_timeout_s, 2 s)
_CALL_TIMEOUT_S = 5.0


def _button(title: str, service: str, text: str, color: str, tooltip: str) -> fl.ServiceCallPanel:
    """A one-click service call (no request to edit): ``{}``."""
    return fl.ServiceCallPanel(title=title, config=fl.ServiceCallConfig(
        service_name=_service(service), request_payload="{}", button_text=text, button_color=color,
        button_tooltip=tooltip, editing_mode=False, timeout_seconds=_CALL_TIMEOUT_S))


def _item(content, proportion: float = 1.0) -> fl.SplitItem:
    return fl.SplitItem(proportion=proportion, content=content)


def build_layout() -> fl.Layout:
    """The brake engineer's view of a run: the time series on the left, the state of the loop and
    the driver, the events and the raw control message on the right."""
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[_item(_plots(), 2.6), _item(_side(), 1.0)]))


def _plots() -> fl.SplitContainer:
    """Force against setpoint, the voltage command with its limits and the PID terms, current,
    encoder angle and motor speed from the encoder (the model's true states dotted), the model's
    pad temperature and friction beside the gain scheduler's estimate, loop lateness and compute
    time."""
    from ewbd.config import load_config
    ctl = load_config()[0].controller  # the default limits (the axis of the voltage plot)
    T, C, L, P = (schemas.TELEMETRY.topic, schemas.CONTROL.topic, schemas.LOOP.topic, schemas.PLANT.topic)
    force = _plot("Clamping force vs setpoint", [
        _series(C, "setpoint_n", "setpoint", "#212121", style="dashed", step=True),
        _series(T, "force_n", "force (load cell)", "#1565c0"),
        _series(P, "clamp_force_n", "true force (model)", "#90caf9", style="dotted"),
    ], "N")
    margin = 0.1 * (ctl.output_max_v - ctl.output_min_v)
    voltage = _plot(f"Voltage command (limits {ctl.output_min_v:g} .. {ctl.output_max_v:g} V) and PID terms", [
        _series(C, "voltage_cmd_v", "command (after limits)", "#c62828"),
        _series(C, "p_term_v", "P", "#6a1b9a", style="dashed"),
        _series(C, "i_term_v", "I", "#2e7d32", style="dashed"),
        _series(C, "d_term_v", "D", "#ef6c00", style="dashed"),
    ], "V", y_range=(ctl.output_min_v - margin, ctl.output_max_v + margin))
    current = _plot("Motor current", [
        _series(T, "current_a", "current (measured)", "#00838f"),
        _series(P, "i_m_a", "true current (model)", "#80deea", style="dotted"),
    ], "A")
    angle = _plot("Encoder angle", [
        _series(T, "encoder_angle_rad", "encoder", "#4e342e"),
        _series(P, "theta_m_rad", "true angle (model)", "#bcaaa4", style="dotted"),
    ], "rad")
    speed = _plot("Motor speed", [
        _series(T, "motor_speed_radps", "from the encoder", "#5d4037"),
        _series(P, "omega_m_radps", "true speed (model)", "#bcaaa4", style="dotted"),
    ], "rad/s")
    pad = _plot("Pad temperature (model)", [
        _series(P, "pad_temp_c", "pad", "#d84315"),
    ], "°C")
    friction = _plot("Pad friction μ: the plant's and the gain scheduler's estimate", [
        _series(P, "plant_mu", "plant μ (model)", "#6d4c41"),
        _series(C, "mu_estimate", "μ estimate (scheduling)", "#00897b", style="dashed"),
    ], "μ")
    timing = _plot("Loop timing", [
        _series(L, "lateness_us", "lateness", "#283593"),
        _series(L, "compute_us", "compute", "#f9a825"),
    ], "µs")
    return fl.SplitContainer(direction="column", items=[
        _item(force, 1.4), _item(voltage, 1.2), _item(current),
        _item(fl.SplitContainer(direction="row", items=[_item(angle), _item(speed)])),
        _item(fl.SplitContainer(direction="row", items=[_item(pad), _item(friction)])),
        _item(timing, 0.8),
    ])


def _side() -> fl.SplitContainer:
    """The loop state, the output, the limit, the driver's state and fault bits and the model's
    screw mode as indicators, the events log and the raw control message."""
    from firmware_protocol import DriverState  # the DBC's value table: the driver's own state
    T, C, P = schemas.TELEMETRY.topic, schemas.CONTROL.topic, schemas.PLANT.topic
    state = _indicator("Loop state", C, "loop_state",
                       [_rule(str(code), color, label) for code, color, label in _LOOP_STATE_RULES])
    output = _indicator("Driver output", C, "output_enabled",
                        [_rule("true", "#2e7d32", "OUTPUT ON"), _rule("false", "#9e9e9e", "SAFE (OFF)")])
    limit = _indicator("Voltage limit", C, "saturated",
                       [_rule("true", "#ef6c00", "AT THE LIMIT"), _rule("false", "#455a64", "within limits")])
    colors = {"DISARMED": "#9e9e9e", "ARMED": "#2e7d32", "FAULT": "#c62828"}
    driver = _indicator("Driver state", T, "driver_state",
                        [_rule(str(int(st)), colors.get(st.name, "#616161"), f"DRIVER {st.name}") for st in DriverState])
    faults = _indicator("Driver fault bits", T, "fault_bits",
                        [_rule("0", "#2e7d32", "no fault bits"), _rule("0", "#c62828", "FAULT BITS SET", operator=">")])
    screw = _indicator("Screw (model)", P, "screw_back_driven",
                       [_rule("true", "#ef6c00", "BACK-DRIVEN"), _rule("false", "#455a64", "driving")])
    events = fl.LogPanel(title="Events", config=fl.LogConfig(topic_to_render=schemas.EVENTS_TOPIC, show_level=True,
                                                              show_name=True, show_time=True))
    return fl.SplitContainer(direction="column", items=[
        _item(_controls(), 0.9),
        _item(fl.SplitContainer(direction="row", items=[_item(state), _item(output), _item(limit)]), 0.25),
        _item(fl.SplitContainer(direction="row", items=[_item(driver), _item(faults), _item(screw)]), 0.25),
        _item(fl.ParametersPanel(title="Parameters (service.settable)"), 0.9),
        _item(events, 1.1),
        _item(fl.RawMessagesPanel(title="Control message", config=fl.RawMessagesConfig(topic_path=C)), 0.6),
    ])


def _controls() -> fl.SplitContainer:
    """The operator's strip, top right: E-stop (red, the largest), arm, disarm and reset, and a
    setpoint with its request to edit (the control protocol's field: N)."""
    estop = _button("E-stop", "ewb/estop", "E-STOP", "#c62828",
                    "PC_EStop and the safe state at the next tick, latched until reset; never refused")
    buttons = fl.SplitContainer(direction="row", items=[
        _item(_button("Arm", "ewb/arm", "Arm", "#2e7d32", "arm (the setpoint is 0 N until one is sent)")),
        _item(_button("Disarm", "ewb/disarm", "Disarm", "#616161", "to the safe state: 0 V, output off")),
        _item(_button("Reset", "ewb/reset", "Reset fault", "#ef6c00", "clear a latched fault (disarmed after)"))])
    setpoint = fl.ServiceCallPanel(title="Setpoint (N)", config=fl.ServiceCallConfig(
        service_name=_service("ewb/setpoint"), request_payload=json.dumps({"value": 1000}), layout="horizontal",
        button_text="Send setpoint", button_color="#1565c0", button_tooltip="hold this force (armed only)",
        editing_mode=True, timeout_seconds=_CALL_TIMEOUT_S))
    return fl.SplitContainer(direction="column", items=[_item(estop, 1.2), _item(buttons, 0.8), _item(setpoint, 1.0)])


def layout_json() -> str:
    """The checked-in text: foxglove-sdk's JSON, indented (reviewable diffs), newline-terminated."""
    return json.dumps(json.loads(build_layout().to_json()), indent=2, ensure_ascii=False) + "\n"


def _panels(node) -> Iterator[dict]:
    """Every panel of a layout's JSON, depth first (the one walk the path and service checks share)."""
    if isinstance(node, dict):
        if node.get("type") == "panel":
            yield node
        for v in node.values():
            yield from _panels(v)
    elif isinstance(node, list):
        for v in node:
            yield from _panels(v)


def message_paths(layout: dict) -> list[str]:
    """Every topic or message path a layout's panels name (Plot series, Indicator, Log, Raw Messages)."""
    found: list[str] = []
    for panel in _panels(layout):
        cfg = panel.get("config", {})
        found += [s["value"] for s in cfg.get("paths", []) or []]
        found += [cfg[key] for key in ("path", "topicToRender", "topicPath") if key in cfg]
    return found


def service_names(layout: dict) -> list[str]:
    """Every service a layout's Service Call panels call."""
    return [p["config"]["serviceName"] for p in _panels(layout) if p.get("panelType") == "ServiceCall"]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else LAYOUT_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(layout_json())
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
