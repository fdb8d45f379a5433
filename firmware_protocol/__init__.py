"""EWB CAN protocol: DBC (``ewb.dbc``) + Python codec + generated C (``c/``).

See :mod:`firmware_protocol.codec` for the API and :mod:`firmware_protocol.e2e`
for the E2E protection (AUTOSAR E2E Profile 1 style: CRC-8 SAE J1850 over the
CAN ID and payload, 4-bit alive counter mod 16).
"""

from .busload import bus_load_report, format_bus_load, worst_case_frame_bits
from .codec import (DBC_PATH, DRIVER_NODE, PC_NODE, DecodedFrame, FrameSpec,
                    Protocol, cycle_time_s, decode, encode, frame_id, get_protocol,
                    rx_ids)
from .e2e import (CounterChecker, CounterResult, CounterStatus, crc8_sae_j1850,
                  e2e_crc, next_counter)
from .encoder import EncoderUnwrapper, wrap_counts
from .errors import (CrcError, DecodeError, LengthError, ProtocolDefinitionError,
                     ProtocolEncodeError, ProtocolError, UnknownFrameError)

#: The driver's own state (DISARMED, ARMED, FAULT), from the DBC's value table of
#: ``Tlm_DriverState`` (``Sts_DriverState`` has the same table; tests/test_protocol.py checks it)
DriverState = get_protocol().enum_named("DriverState", "DRV_Telemetry", "Tlm_DriverState")

__all__ = [
    "DBC_PATH", "DriverState", "DRIVER_NODE", "PC_NODE", "DecodedFrame", "FrameSpec", "Protocol",
    "cycle_time_s", "decode", "encode", "frame_id", "get_protocol", "rx_ids",
    "bus_load_report", "format_bus_load", "worst_case_frame_bits",
    "CounterChecker", "CounterResult", "CounterStatus", "crc8_sae_j1850", "e2e_crc",
    "next_counter", "EncoderUnwrapper", "wrap_counts",
    "CrcError", "DecodeError", "LengthError", "ProtocolDefinitionError",
    "ProtocolEncodeError", "ProtocolError", "UnknownFrameError",
]
