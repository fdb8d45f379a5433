"""Binary layout of one control-loop tick as handed from the loop to the log writer.

The loop calls :func:`pack_tick` (or ``TICK_STRUCT.pack_into``) with a tuple whose order is
:data:`TICK_FIELDS`; it builds that tuple by name, with :func:`tick_builder`.  The writer
process unpacks whole batches at once with :data:`TICK_DTYPE` (a numpy structured dtype with
exactly the same packed layout).
"""
from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence

import numpy as np

#: Field order of one tick record (the tuple passed to ``McapLogger.log_tick``).
TICK_FIELDS: tuple[str, ...] = (
    "tick",
    "log_time_ns",
    "sample_time_ns",
    "current_a",
    "encoder_counts",
    "encoder_angle_rad",
    "force_n",
    "setpoint_n",
    "error_n",
    "voltage_cmd_v",
    "p_term_v",
    "i_term_v",
    "d_term_v",
    "saturated",
    "lateness_us",
    "compute_us",
    "overruns",
    "telemetry_alive_counter",
    "command_alive_counter",
    "driver_state",
    "fault_bits",
    "motor_speed_radps",
    "loop_state",
    "output_enabled",
    "mu_estimate",
    "x_w_m",
    "v_w_mps",
    "theta_m_rad",
    "omega_m_radps",
    "i_m_a",
    "clamp_force_n",
    "pad_temp_c",
    "plant_mu",
    "screw_back_driven",
)

INT_FIELDS = frozenset({"tick", "log_time_ns", "sample_time_ns", "encoder_counts", "overruns",
                        "telemetry_alive_counter", "command_alive_counter", "loop_state", "driver_state",
                        "fault_bits"})
BOOL_FIELDS = frozenset({"saturated", "output_enabled", "screw_back_driven"})
FLOAT_FIELDS = tuple(f for f in TICK_FIELDS if f not in INT_FIELDS and f not in BOOL_FIELDS)


def _code(name: str) -> str:
    if name in INT_FIELDS:
        return "q"
    if name in BOOL_FIELDS:
        return "?"
    return "d"


#: struct format: little endian, no padding.
TICK_FORMAT = "<" + "".join(_code(f) for f in TICK_FIELDS)
TICK_STRUCT = struct.Struct(TICK_FORMAT)
TICK_SIZE = TICK_STRUCT.size  # 251 bytes

_NP_CODE = {"q": "<i8", "?": "?", "d": "<f8"}
#: numpy dtype with the same packed layout as TICK_STRUCT.
TICK_DTYPE = np.dtype([(f, _NP_CODE[_code(f)]) for f in TICK_FIELDS])
assert TICK_DTYPE.itemsize == TICK_SIZE

FIELD_INDEX = {f: i for i, f in enumerate(TICK_FIELDS)}

#: ``loop_state`` codes (an integer, so that Foxglove can plot it); the names are ``LoopState``'s values
LOOP_STATE_CODES = {"disarmed": 0, "armed": 1, "fault": 2}

pack_tick = TICK_STRUCT.pack
pack_tick_into = TICK_STRUCT.pack_into
unpack_tick = TICK_STRUCT.unpack
iter_unpack_ticks = TICK_STRUCT.iter_unpack


def unpack_batch(data: bytes | memoryview) -> np.ndarray:
    """View a blob of packed ticks as a structured numpy array (no copy)."""
    return np.frombuffer(data, dtype=TICK_DTYPE)


def tick_builder(sources: Mapping[str, str], *, args: Sequence[str], prelude: Mapping[str, str] | None = None,
                 namespace: Mapping[str, object] | None = None,
                 fields: Sequence[str] = TICK_FIELDS) -> Callable[..., tuple]:
    """A function of ``args`` that returns one tick record: the values in ``fields`` order, each
    from the expression ``sources`` gives for its name (over ``args``, the names of ``prelude``,
    computed first and in order, and ``namespace``).

    Every field must have a source and every source a field: otherwise a ValueError naming them,
    here, when the loop's module is imported.  The function is generated once (as
    ``collections.namedtuple`` generates its methods) so that a tick costs what one tuple display
    costs: no dict and no call per field."""
    missing = [f for f in fields if f not in sources]
    unknown = [f for f in sources if f not in fields]
    if missing or unknown:
        raise ValueError("tick record: " + "; ".join(
            f"{what}: {', '.join(names)}" for what, names in (("fields without a source", missing),
                                                             ("sources of no field", unknown)) if names))
    lines = [f"def tick_record({', '.join(args)}):"]
    lines += [f"    {name} = {expr}" for name, expr in (prelude or {}).items()]
    lines.append("    return (" + ", ".join(f"({sources[f]})" for f in fields) + ",)")
    scope = dict(namespace or {})
    exec(compile("\n".join(lines), "<tick record>", "exec"), scope)  # noqa: S102  our own expressions
    return scope["tick_record"]
