"""EWB CAN protocol: DBC (``ewb.dbc``) + Python codec + generated C (``c/``).

See :mod:`firmware_protocol.codec` for the API and :mod:`firmware_protocol.e2e`
for the E2E protection (AUTOSAR E2E Profile 1 style: CRC-8 SAE J1850 over the
CAN ID and payload, 4-bit alive counter mod 16).

Rule: the names below are imported on first use, so that what does not use the bus (the model
backend: `ewbd run`, `ewbd simulate`) does not import cantools for ``DriverState`` -- the
driver's own state, from the DBC's value table of ``Tlm_DriverState`` (firmware_protocol.value_tables).
"""
from importlib import import_module

_EXPORTS = {
    **dict.fromkeys(("bus_load_report", "format_bus_load", "worst_case_frame_bits"), ".busload"),
    **dict.fromkeys(("DRIVER_NODE", "PC_NODE", "DecodedFrame", "FrameSpec", "Protocol", "cycle_time_s", "decode",
                     "encode", "frame_id", "get_protocol", "rx_ids"), ".codec"),
    **dict.fromkeys(("CounterChecker", "CounterResult", "CounterStatus", "crc8_sae_j1850", "e2e_crc",
                     "next_counter"), ".e2e"),
    **dict.fromkeys(("EncoderUnwrapper", "wrap_counts"), ".encoder"),
    **dict.fromkeys(("CrcError", "DecodeError", "LengthError", "ProtocolDefinitionError", "ProtocolEncodeError",
                     "ProtocolError", "UnknownFrameError"), ".errors"),
    **dict.fromkeys(("DBC_PATH", "DriverState"), ".value_tables"),
}

__all__ = [
    "DBC_PATH", "DriverState", "DRIVER_NODE", "PC_NODE", "DecodedFrame", "FrameSpec", "Protocol",
    "cycle_time_s", "decode", "encode", "frame_id", "get_protocol", "rx_ids",
    "bus_load_report", "format_bus_load", "worst_case_frame_bits",
    "CounterChecker", "CounterResult", "CounterStatus", "crc8_sae_j1850", "e2e_crc",
    "next_counter", "EncoderUnwrapper", "wrap_counts",
    "CrcError", "DecodeError", "LengthError", "ProtocolDefinitionError",
    "ProtocolEncodeError", "ProtocolError", "UnknownFrameError",
]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name], __name__), name)
        globals()[name] = value  # looked up once
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
