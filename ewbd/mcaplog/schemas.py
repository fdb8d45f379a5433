"""Topics, fields and their encoding: ROS 2 CDR messages with ``ros2msg`` schemas.

The log encoding is one decision for the whole product (the MCAP files, `ewbd report`, the
Foxglove layout, a live view over foxglove-sdk's WebSocket server, replay): **ROS 2 CDR**
(message encoding ``cdr``, schema encoding ``ros2msg``), both natively decoded by Foxglove.
Why CDR and not protobuf (the other Foxglove-native binary encoding):

* every periodic message here is a fixed set of numbers, and CDR lays such a message out as
  a fixed C struct (each primitive aligned to its size, after a 4-byte encapsulation
  header).  The writer encodes a whole batch as one numpy structured array and the reader
  decodes a channel with one ``np.frombuffer``; protobuf's tags and varints would need a
  per-field loop or generated code on both sides;
* the schema is a few lines of readable text (shown by Foxglove, diffable, written by this
  module) instead of a compiled FileDescriptorSet, and the decoders exist on both sides
  without generated code (@foxglove/rosmsg2-serialization in Foxglove, ``mcap-ros2-support``
  or :mod:`ewbd.mcaplog.cdr` in Python); foxglove-sdk's WebSocket server carries any
  schema/message encoding pair, CDR included;
* the size is the numbers themselves (no field names, no text): full logging at 1 kHz is
  ~186 B a tick after zstd instead of the ~237 B of JSON (bench/bench_perf.py), and a batch
  encodes in ~0.3 us a tick instead of ~8 us for the JSON text.

Field types: the physical values are ``float64`` (as the loop computes them: the step table
of `ewbd run` and `ewbd report` agree to the bit); the loop's own timing diagnostics
``lateness_us`` and ``compute_us`` are ``float32``, the precision the loop keeps them in for
its summary; counters and codes are the smallest integers that hold them.  NaN and inf stay
NaN and inf (CDR carries IEEE floats).  ``/ewb/events`` is ``foxglove_msgs/msg/Log``, which
Foxglove's Log panel reads.

Rule: the channels a log has, in their order, are declared here only
(:func:`register_log_channels`): the MCAP file and the live view register the same list.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

from .records import FIELD_INDEX

SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"

#: CDR type of every logged tick field (ros2msg primitive names)
FIELD_TYPES: dict[str, str] = {
    "current_a": "float64",
    "encoder_counts": "int64",
    "encoder_angle_rad": "float64",
    "force_n": "float64",
    "telemetry_alive_counter": "int8",
    "setpoint_n": "float64",
    "error_n": "float64",
    "voltage_cmd_v": "float64",
    "p_term_v": "float64",
    "i_term_v": "float64",
    "d_term_v": "float64",
    "saturated": "bool",
    "command_alive_counter": "int8",
    "loop_state": "uint8",
    "output_enabled": "bool",
    "mu_estimate": "float64",
    "driver_state": "uint8",
    "fault_bits": "uint16",
    "motor_speed_radps": "float64",
    "tick": "int64",
    "lateness_us": "float32",
    "compute_us": "float32",
    "overruns": "int64",
    "x_w_m": "float64",
    "v_w_mps": "float64",
    "theta_m_rad": "float64",
    "omega_m_radps": "float64",
    "i_m_a": "float64",
    "clamp_force_n": "float64",
    "pad_temp_c": "float64",
    "plant_mu": "float64",
    "screw_back_driven": "bool",
}

_UNITS = {
    "current_a": "motor current measured [A]",
    "encoder_counts": "encoder counts, unwrapped",
    "encoder_angle_rad": "encoder angle [rad]",
    "force_n": "measured clamp force [N]",
    "setpoint_n": "force setpoint [N]",
    "error_n": "setpoint - force [N]",
    "voltage_cmd_v": "commanded motor voltage [V]",
    "p_term_v": "PID proportional term [V]",
    "i_term_v": "PID integral term [V]",
    "d_term_v": "PID derivative term [V]",
    "saturated": "voltage command saturated",
    "tick": "loop tick number",
    "lateness_us": "tick start lateness [us]",
    "compute_us": "tick compute time [us]",
    "overruns": "cumulative overrun count",
    "telemetry_alive_counter": "E2E alive counter of the telemetry frame (-1: no bus)",
    "command_alive_counter": "E2E alive counter of the command frame sent (-1: no bus)",
    "loop_state": "loop state: 0 disarmed, 1 armed, 2 fault",
    "output_enabled": "driver output enabled by this command (false: the safe state)",
    "mu_estimate": "pad friction estimate (gain scheduling; NaN: none)",
    "driver_state": "the driver's own state (DBC value table DriverState: 0 disarmed, 1 armed, 2 fault)",
    "fault_bits": "the driver's latched fault bits (DRV_Status; 0: none)",
    "motor_speed_radps": "motor speed from the encoder: angle change over the samples' own times [rad/s]",
    "x_w_m": "true wedge position [m] (model backend)",
    "v_w_mps": "true wedge velocity [m/s] (model backend)",
    "theta_m_rad": "true motor angle [rad] (model backend)",
    "omega_m_radps": "true motor speed [rad/s] (model backend)",
    "i_m_a": "true motor current [A] (model backend)",
    "clamp_force_n": "true clamp force [N] (model backend)",
    "pad_temp_c": "pad temperature [C] (model backend; plant.ambient_temp_c without the thermal model)",
    "plant_mu": "the plant's pad friction coefficient (model backend; plant.mu or mu_table without the friction model)",
    "screw_back_driven": "screw back-driven (model backend; false: driving, always without efficiency by direction)",
}


@dataclass(frozen=True)
class TopicSpec:
    topic: str
    schema_name: str
    fields: tuple[str, ...]
    plant_only: bool = False

    @property
    def field_indexes(self) -> tuple[int, ...]:
        return tuple(FIELD_INDEX[f] for f in self.fields)


TELEMETRY = TopicSpec(
    "/ewb/telemetry", "ewb_msgs/msg/Telemetry",
    ("current_a", "encoder_counts", "encoder_angle_rad", "force_n", "telemetry_alive_counter", "driver_state",
     "fault_bits", "motor_speed_radps")
)
CONTROL = TopicSpec(
    "/ewb/control",
    "ewb_msgs/msg/Control",
    ("setpoint_n", "error_n", "voltage_cmd_v", "p_term_v", "i_term_v", "d_term_v", "saturated",
     "command_alive_counter", "loop_state", "output_enabled", "mu_estimate"),
)
LOOP = TopicSpec("/ewb/loop", "ewb_msgs/msg/Loop", ("tick", "lateness_us", "compute_us", "overruns"))
PLANT = TopicSpec(
    "/ewb/plant",
    "ewb_msgs/msg/Plant",
    ("x_w_m", "v_w_mps", "theta_m_rad", "omega_m_radps", "i_m_a", "clamp_force_n", "pad_temp_c", "plant_mu",
     "screw_back_driven"),
    plant_only=True,
)
EVENTS_TOPIC = "/ewb/events"
LOG_SCHEMA_NAME = "foxglove_msgs/msg/Log"

#: periodic topics in the order they are written for each tick
TICK_TOPICS: tuple[TopicSpec, ...] = (TELEMETRY, CONTROL, LOOP, PLANT)


def topics_for(with_plant: bool) -> tuple[TopicSpec, ...]:
    return tuple(t for t in TICK_TOPICS if with_plant or not t.plant_only)


def topic_schema(spec: TopicSpec) -> str:
    """The ros2msg definition of a periodic topic (one ``type name  # meaning`` line per field)."""
    return "".join(f"{FIELD_TYPES[f]} {f}  # {_UNITS.get(f, f)}\n" for f in spec.fields)


# foxglove_msgs/msg/Log as foxglove-sdk publishes it for ROS 2, with its one dependency.
LOG_SCHEMA = """\
# A log message
builtin_interfaces/Time timestamp  # Timestamp of log message
uint8 level  # Log level: 0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal
string message  # Log message
string name  # Process or node name
string file  # Filename
uint32 line  # Line number in the file
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def schema_bytes(schema: str) -> bytes:
    return schema.encode()


@dataclass(frozen=True)
class ChannelDecl:
    """One channel as the MCAP file and the live view both declare it."""
    topic: str
    schema_name: str
    schema_data: bytes
    message_encoding: str = MESSAGE_ENCODING
    schema_encoding: str = SCHEMA_ENCODING


Channel = TypeVar("Channel")


def register_log_channels(register: Callable[[ChannelDecl], Channel],
                          with_plant: bool) -> tuple[list[tuple[Channel, TopicSpec]], Channel]:
    """Each channel of a log registered with ``register`` (an MCAP writer's or a live server's), in
    the order of the file: the tick topics (with their TopicSpec, for the encoder), then the events."""
    ticks = [(register(ChannelDecl(spec.topic, spec.schema_name, schema_bytes(topic_schema(spec)))), spec)
             for spec in topics_for(with_plant)]
    return ticks, register(ChannelDecl(EVENTS_TOPIC, LOG_SCHEMA_NAME, schema_bytes(LOG_SCHEMA)))
