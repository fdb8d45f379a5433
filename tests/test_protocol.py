"""Tests of the EWB CAN protocol: DBC, Python codec, E2E, bus load, generated C."""

from __future__ import annotations

import math
import random
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # plain `pytest` with a stale editable install
    sys.path.insert(0, str(REPO))

import firmware_protocol as fp  # noqa: E402
from firmware_protocol import (CounterChecker, CounterStatus, CrcError,  # noqa: E402
                               EncoderUnwrapper, LengthError, ProtocolEncodeError,
                               ProtocolError, UnknownFrameError, bus_load_report,
                               crc8_sae_j1850, e2e_crc, format_bus_load, get_protocol,
                               wrap_counts)

C_DIR = REPO / "firmware_protocol" / "c"
PROTO = get_protocol()

# Physical test values per message (exactly representable or far from rounding ties).
SAMPLES: dict[str, list[dict]] = {
    "PC_EStop": [{"PcEStop_Active": 1}, {"PcEStop_Active": 0}],
    "DRV_EStop": [{"DrvEStop_Active": 1}, {"DrvEStop_Active": 0}],
    "PC_FaultReset": [{"FltRst_Request": 1}, {"FltRst_Request": 0}],
    "PC_DriverCmd": [
        {"Cmd_Voltage": 0.0, "Cmd_OutputEnable": 0, "Cmd_Mode": 0},
        {"Cmd_Voltage": 12.0, "Cmd_OutputEnable": 1, "Cmd_Mode": 0},
        {"Cmd_Voltage": -12.0, "Cmd_OutputEnable": 1, "Cmd_Mode": 0},
        {"Cmd_Voltage": 16.0, "Cmd_OutputEnable": 1, "Cmd_Mode": 2},
        {"Cmd_Voltage": -16.0, "Cmd_OutputEnable": 0, "Cmd_Mode": 1},
        {"Cmd_Voltage": 3.2105, "Cmd_OutputEnable": 1, "Cmd_Mode": 0},
    ],
    "DRV_Telemetry": [
        {"Tlm_Current": 0.0, "Tlm_EncoderCounts": 0, "Tlm_ClampForce": 0.0,
         "Tlm_DriverState": 0, "Tlm_OutputEnabled": 0, "Tlm_FaultActive": 0},
        {"Tlm_Current": 30.0, "Tlm_EncoderCounts": 65535, "Tlm_ClampForce": 20000.0,
         "Tlm_DriverState": 1, "Tlm_OutputEnabled": 1, "Tlm_FaultActive": 0},
        {"Tlm_Current": -30.0, "Tlm_EncoderCounts": 12345, "Tlm_ClampForce": -2000.5,
         "Tlm_DriverState": 2, "Tlm_OutputEnabled": 0, "Tlm_FaultActive": 1},
        {"Tlm_Current": -40.96, "Tlm_EncoderCounts": 32768, "Tlm_ClampForce": -32768.0,
         "Tlm_DriverState": 1, "Tlm_OutputEnabled": 1, "Tlm_FaultActive": 1},
        {"Tlm_Current": 40.9575, "Tlm_EncoderCounts": 1, "Tlm_ClampForce": 32767.5,
         "Tlm_DriverState": 1, "Tlm_OutputEnabled": 1, "Tlm_FaultActive": 0},
        {"Tlm_Current": 12.3475, "Tlm_EncoderCounts": 4096, "Tlm_ClampForce": 10217.0,
         "Tlm_DriverState": 1, "Tlm_OutputEnabled": 1, "Tlm_FaultActive": 0},
    ],
    "DRV_Status": [
        {**{n: 0 for n in PROTO.fault_signals()}, "Sts_DriverState": 0, "Sts_OutputEnabled": 0,
         "Sts_FaultActive": 0, "Sts_SupplyVoltage": 12.0, "Sts_Temperature": 25,
         "Sts_ProtocolVersion": PROTO.version},
        {**{n: 1 for n in PROTO.fault_signals()}, "Sts_DriverState": 2, "Sts_OutputEnabled": 0,
         "Sts_FaultActive": 1, "Sts_SupplyVoltage": 40.95, "Sts_Temperature": 215,
         "Sts_ProtocolVersion": 255},
        {**{n: 0 for n in PROTO.fault_signals()}, "Sts_Flt_Overcurrent": 1,
         "Sts_DriverState": 1, "Sts_OutputEnabled": 1, "Sts_FaultActive": 1,
         "Sts_SupplyVoltage": 0.0, "Sts_Temperature": -40, "Sts_ProtocolVersion": 0},
    ],
}


def _approx_equal(spec, name, got, want):
    scale = spec.message.get_signal_by_name(name).scale
    return abs(got - want) <= scale / 2 + 1e-9


# ------------------------------------------------------------------ the DBC
def test_samples_cover_every_message():
    assert set(SAMPLES) == set(PROTO.frames)
    for name, samples in SAMPLES.items():
        for s in samples:
            assert set(s) == set(PROTO.spec(name).user_signals), name


def test_dbc_global_attributes_and_nodes():
    assert PROTO.bus_type == "CAN"
    assert PROTO.bitrate == 1_000_000
    assert PROTO.version >= 1
    assert set(PROTO.nodes) == {"BENCH_PC", "EWB_DRIVER"}
    for spec in PROTO.frames.values():
        assert not spec.message.is_extended_frame and spec.frame_id <= 0x7FF
        assert spec.dlc <= 8
        assert spec.send_type in ("Cyclic", "Event")
        if spec.send_type == "Cyclic":
            assert spec.cycle_time_ms and spec.cycle_time_ms > 0
        else:
            assert spec.cycle_time_ms is None and spec.delay_time_ms
        assert spec.message.comment
        for sig in spec.message.signals:
            assert sig.comment, f"{spec.name}.{sig.name} has no comment"


def test_every_frame_is_e2e_protected():
    """All frames are safety relevant: each has a 4-bit counter and a CRC-8 byte."""
    for spec in PROTO.frames.values():
        crc = spec.message.get_signal_by_name(spec.crc_signal)
        ctr = spec.message.get_signal_by_name(spec.counter_signal)
        assert crc.length == 8 and crc.start % 8 == 0
        assert ctr.length == 4
        # Profile 1 layout: CRC byte 0, counter low nibble of byte 1
        assert (spec.crc_byte, spec.counter_byte, spec.counter_shift) == (0, 1, 0)
        assert "Profile 1" in crc.comment


def test_frame_priorities_and_sizes():
    ids = {n: PROTO.frame_id(n) for n in PROTO.frames}
    estops = [n for n in ids if "EStop" in n]
    assert len(estops) == 2
    assert max(ids[n] for n in estops) < min(i for n, i in ids.items() if n not in estops)
    assert PROTO.spec("PC_DriverCmd").dlc <= 4
    assert PROTO.spec("DRV_Telemetry").dlc == 8
    tlm = PROTO.spec("DRV_Telemetry").message
    assert sum(s.length for s in tlm.signals) == 64      # tightly packed


def test_signal_ranges_cover_the_reference_design():
    def rng(m, s):
        return PROTO.signal_range(m, s)
    lo, hi = rng("PC_DriverCmd", "Cmd_Voltage")
    assert lo <= -12 * 1.2 and hi >= 12 * 1.2
    assert PROTO.spec("PC_DriverCmd").message.get_signal_by_name("Cmd_Voltage").scale <= 0.001
    lo, hi = rng("DRV_Telemetry", "Tlm_Current")
    assert lo <= -33 and hi >= 33
    lo, hi = rng("DRV_Telemetry", "Tlm_ClampForce")
    assert lo <= -20000 and hi >= 20000
    assert PROTO.spec("DRV_Telemetry").message.get_signal_by_name("Tlm_ClampForce").scale <= 0.5
    enc = PROTO.spec("DRV_Telemetry").message.get_signal_by_name("Tlm_EncoderCounts")
    assert enc.length == 16 and not enc.is_signed


def test_value_tables_and_enums():
    st = PROTO.enum("DRV_Status", "Sts_DriverState")
    assert (st.DISARMED, st.ARMED, st.FAULT) == (0, 1, 2)
    assert PROTO.choices("DRV_Telemetry", "Tlm_DriverState") == PROTO.choices("DRV_Status", "Sts_DriverState")
    assert PROTO.choices("PC_DriverCmd", "Cmd_Mode")["VOLTAGE"] == 0


def test_ids_and_receive_filters():
    pc_rx = PROTO.rx_ids("BENCH_PC")
    drv_rx = PROTO.rx_ids("EWB_DRIVER")
    assert pc_rx == sorted(PROTO.frame_id(n) for n in ("DRV_EStop", "DRV_Telemetry", "DRV_Status"))
    assert drv_rx == sorted(PROTO.frame_id(n) for n in ("PC_EStop", "PC_FaultReset", "PC_DriverCmd"))
    assert PROTO.tx_ids("BENCH_PC") == drv_rx and PROTO.tx_ids("EWB_DRIVER") == pc_rx
    f = PROTO.can_filters("BENCH_PC")
    assert [x["can_id"] for x in f] == pc_rx and all(x["can_mask"] == 0x7FF for x in f)
    assert PROTO.frame_name(PROTO.frame_id("DRV_Status")) == "DRV_Status"
    with pytest.raises(UnknownFrameError):
        PROTO.frame_id("NoSuchFrame")
    with pytest.raises(ValueError):
        PROTO.rx_ids("NOBODY")
    assert fp.rx_ids("BENCH_PC") == pc_rx


def test_cycle_times_scale_with_rate():
    assert PROTO.cycle_time_s("PC_DriverCmd", 1000.0) == pytest.approx(0.001)
    assert PROTO.cycle_time_s("DRV_Telemetry", 1000.0) == pytest.approx(0.001)
    assert PROTO.cycle_time_s("PC_DriverCmd", 200.0) == pytest.approx(0.005)
    assert PROTO.cycle_time_s("DRV_Telemetry", 200.0) == pytest.approx(0.005)
    assert PROTO.cycle_time_s("DRV_Status", 1000.0) == pytest.approx(0.010)
    assert PROTO.cycle_time_s("DRV_Status", 200.0) == pytest.approx(0.010)   # absolute
    assert PROTO.cycle_time_s("PC_EStop", 1000.0) is None
    with pytest.raises(ValueError):
        PROTO.cycle_time_s("PC_DriverCmd", 0)


# ------------------------------------------------------------- the codec
@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip_every_message(name):
    spec = PROTO.spec(name)
    for i, sig in enumerate(SAMPLES[name]):
        for counter in range(16):
            fid, data = PROTO.encode(name, sig, counter)
            assert fid == spec.frame_id and len(data) == spec.dlc
            frame = PROTO.decode(fid, data)
            assert frame.name == name and frame.counter == counter and frame.frame_id == fid
            assert frame.signals[spec.counter_signal] == counter
            assert frame.signals[spec.crc_signal] == data[spec.crc_byte]
            for k, v in sig.items():
                assert _approx_equal(spec, k, frame.signals[k], v), (name, i, k)


def test_round_trip_random_values():
    rnd = random.Random(1)
    for spec in PROTO.frames.values():
        for _ in range(200):
            sig = {}
            for n in spec.user_signals:
                lo, hi = spec.signals[n].minimum, spec.signals[n].maximum
                sig[n] = rnd.uniform(lo, hi) if spec.signals[n].is_float else rnd.randint(int(lo), int(hi))
            c = rnd.randrange(16)
            frame = PROTO.decode(*PROTO.encode(spec.name, sig, c))
            assert frame.counter == c
            for k, v in sig.items():
                assert _approx_equal(spec, k, frame.signals[k], v)


def test_encode_accepts_choice_names_and_enums():
    mode = PROTO.enum("PC_DriverCmd", "Cmd_Mode")
    a = PROTO.encode("PC_DriverCmd", {"Cmd_Voltage": 1.0, "Cmd_OutputEnable": True, "Cmd_Mode": "BRAKE"}, 3)
    b = PROTO.encode("PC_DriverCmd", {"Cmd_Voltage": 1.0, "Cmd_OutputEnable": 1, "Cmd_Mode": mode.BRAKE}, 3)
    assert a == b and PROTO.decode(*a).signals["Cmd_Mode"] == 2


def _out_of_range_cases():
    for spec in PROTO.frames.values():
        base = SAMPLES[spec.name][0]
        for n in spec.user_signals:
            lo, hi = spec.signals[n].minimum, spec.signals[n].maximum
            step = spec.message.get_signal_by_name(n).scale
            yield spec.name, base, n, lo - step
            yield spec.name, base, n, hi + step


@pytest.mark.parametrize("name,base,signal,value", list(_out_of_range_cases()))
def test_out_of_range_refused(name, base, signal, value):
    with pytest.raises(ProtocolEncodeError) as ei:
        PROTO.encode(name, {**base, signal: value}, 0)
    err = ei.value
    assert err.signal == signal and err.message_name == name
    assert (err.minimum, err.maximum) == PROTO.signal_range(name, signal)
    assert signal in str(err) and "range" in str(err)


def test_specific_encode_errors():
    cmd = {"Cmd_Voltage": 0.0, "Cmd_OutputEnable": 1, "Cmd_Mode": 0}
    with pytest.raises(ProtocolEncodeError, match=r"Cmd_Voltage.*\[-16, 16\]"):
        PROTO.encode("PC_DriverCmd", {**cmd, "Cmd_Voltage": 16.5}, 0)
    with pytest.raises(ProtocolEncodeError, match="Cmd_Voltage"):
        PROTO.encode("PC_DriverCmd", {**cmd, "Cmd_Voltage": math.nan}, 0)
    with pytest.raises(ProtocolEncodeError, match="Cmd_Mode"):
        PROTO.encode("PC_DriverCmd", {**cmd, "Cmd_Mode": 3}, 0)            # no such mode
    with pytest.raises(ProtocolEncodeError, match="Cmd_Mode"):
        PROTO.encode("PC_DriverCmd", {**cmd, "Cmd_Mode": "TURBO"}, 0)
    with pytest.raises(ProtocolEncodeError, match="Cmd_Mode"):
        PROTO.encode("PC_DriverCmd", {**cmd, "Cmd_Mode": 0.5}, 0)
    with pytest.raises(ProtocolEncodeError, match="Cmd_Voltage"):
        PROTO.encode("PC_DriverCmd", {**cmd, "Cmd_Voltage": "1.0"}, 0)
    with pytest.raises(ProtocolEncodeError, match="missing"):
        PROTO.encode("PC_DriverCmd", {"Cmd_Voltage": 1.0}, 0)
    with pytest.raises(ProtocolEncodeError, match="unknown signal"):
        PROTO.encode("PC_DriverCmd", {**cmd, "Bogus": 1}, 0)
    with pytest.raises(ProtocolEncodeError, match="counter"):
        PROTO.encode("PC_DriverCmd", cmd, 16)
    with pytest.raises(ProtocolEncodeError, match="filled by the codec"):
        PROTO.encode("PC_DriverCmd", {**cmd, "Cmd_Counter": 1}, 0)
    with pytest.raises(UnknownFrameError):
        PROTO.encode("Nope", {}, 0)
    assert issubclass(ProtocolEncodeError, ProtocolError)


def test_bad_crc_detected_for_every_bit_flip():
    for name, samples in SAMPLES.items():
        fid, data = PROTO.encode(name, samples[0], 7)
        for byte in range(len(data)):
            for bit in range(8):
                bad = bytearray(data)
                bad[byte] ^= 1 << bit
                with pytest.raises(CrcError) as ei:
                    PROTO.decode(fid, bytes(bad))
                assert ei.value.frame_id == fid and isinstance(ei.value, ProtocolError)


def test_crc_covers_the_data_id():
    """Same payload under another ID of the same length must fail (masquerade)."""
    fid, data = PROTO.encode("PC_EStop", {"PcEStop_Active": 1}, 1)
    with pytest.raises(CrcError):
        PROTO.decode(PROTO.frame_id("DRV_EStop"), data)
    with pytest.raises(CrcError):
        PROTO.decode(PROTO.frame_id("PC_FaultReset"), data)


def test_unknown_id_and_length_errors():
    fid, data = PROTO.encode("DRV_Telemetry", SAMPLES["DRV_Telemetry"][1], 0)
    with pytest.raises(UnknownFrameError):
        PROTO.decode(0x7FF, data)
    with pytest.raises(LengthError):
        PROTO.decode(fid, data[:7])
    with pytest.raises(LengthError):
        PROTO.decode(fid, data + b"\x00")
    with pytest.raises(LengthError):
        PROTO.decode(fid, b"")
    assert issubclass(UnknownFrameError, ProtocolError) and issubclass(LengthError, ProtocolError)


def test_decode_accepts_bytearray_and_returns_ints_for_enums():
    fid, data = PROTO.encode("DRV_Status", SAMPLES["DRV_Status"][2], 9)
    frame = PROTO.decode(fid, bytearray(data))
    assert frame.signals["Sts_DriverState"] == 1 and type(frame.signals["Sts_DriverState"]) is int
    assert PROTO.active_faults(frame.signals) == ["Overcurrent"]
    assert PROTO.fault_mask(frame.signals) == 1 << 3


def test_fault_bits_in_order():
    names = [n.split("_Flt_")[1] for n in PROTO.fault_signals()]
    assert names == ["CmdTimeout", "BadCrc", "CounterError", "Overcurrent", "Overvoltage",
                     "Undervoltage", "Overtemperature", "EStop", "Internal"]


# ------------------------------------------------------------------- E2E
def test_crc8_sae_j1850_check_value():
    assert crc8_sae_j1850(b"123456789") == 0x4B
    assert e2e_crc(0x0100, b"\x01\x02\x03") == crc8_sae_j1850(b"\x00\x01\x01\x02\x03")


def test_counter_checker_cases():
    c = CounterChecker()
    r = c.check(3)
    assert r.status is CounterStatus.INITIAL and r.ok
    r = c.check(4)
    assert r.status is CounterStatus.OK and r.lost == 0 and r.ok
    r = c.check(4)
    assert r.status is CounterStatus.REPEATED and not r.ok
    assert c.check(5).status is CounterStatus.OK          # reference kept after a repeat
    r = c.check(8)
    assert r.status is CounterStatus.JUMP and r.lost == 2 and not r.ok
    assert c.tolerated(c.check(10))                       # 1 lost, max_lost=1
    assert not c.tolerated(c.check(13))                   # 2 lost
    assert c.check(14).status is CounterStatus.OK
    assert c.check(15).status is CounterStatus.OK
    assert c.check(0).status is CounterStatus.OK          # wrap 15 -> 0
    r = c.check(2)                                        # 0 -> 2
    assert r.status is CounterStatus.JUMP and r.lost == 1
    c2 = CounterChecker()
    c2.check(14)
    r = c2.check(1)                                       # jump across the wrap
    assert r.status is CounterStatus.JUMP and r.lost == 2
    r = c2.check(0)                                       # one step back = 14 "lost" (ambiguous)
    assert r.status is CounterStatus.JUMP and r.lost == 14
    c2.reset()
    assert c2.check(9).status is CounterStatus.INITIAL
    with pytest.raises(ValueError):
        c2.check(16)
    assert set(PROTO.counter_checkers("BENCH_PC")) == {"DRV_EStop", "DRV_Telemetry", "DRV_Status"}


def test_counter_checker_full_cycle():
    c = CounterChecker()
    results = [c.check(i % 16).status for i in range(100)]
    assert results[0] is CounterStatus.INITIAL
    assert all(s is CounterStatus.OK for s in results[1:])


# --------------------------------------------------------------- encoder
def test_encoder_unwrap_forward_across_wrap():
    u = EncoderUnwrapper()
    assert u.update(32000) == 32000
    assert u.update(32767) == 32767
    assert u.update(32768) == 32768   # past the signed range: unwrapped, not wrapped
    assert u.update(65535) == 65535
    assert u.update(0) == 65536
    assert u.update(464) == 66000
    assert wrap_counts(u.total) == 464


def test_encoder_first_sample_is_signed():
    """The driver counts from the brake's rest: a count below it at start is -1, not +100.5 rad."""
    u = EncoderUnwrapper()
    assert u.update(65535) == -1
    assert u.update(0) == 0
    u.reset()
    assert u.update(32768) == -32768 and u.update(32767) == -32769


def test_encoder_unwrap_backward_across_wrap():
    u = EncoderUnwrapper()
    assert u.update(300) == 300
    assert u.update(0) == 0
    assert u.update(65535) == -1
    assert u.update(65036) == -500
    assert wrap_counts(-500) == 65036


def test_encoder_unwrap_random_walk_is_inverse_of_wrap():
    rnd = random.Random(7)
    total = -123_456
    u = EncoderUnwrapper()
    u.update(wrap_counts(total))
    start = u.total
    for _ in range(20_000):
        total += rnd.randint(-2500, 2500)       # 733 rad/s at 200 Hz: < 2500 counts/tick
        got = u.update(wrap_counts(total))
        assert got - start == total - (-123_456)
        assert wrap_counts(got) == wrap_counts(total)
    u.reset()
    assert u.update(5) == 5
    u.reset()
    assert u.update(65000) == -536
    with pytest.raises(ValueError):
        u.update(65536)


def test_encoder_motion_per_tick_fits_16_bits():
    counts_per_ms = 733.0 / (2 * math.pi) * 4096 / 1000
    assert counts_per_ms < 500
    assert counts_per_ms * 5 < 2 ** 15


# -------------------------------------------------------------- bus load
def test_bus_load_at_1khz():
    rep = bus_load_report(1000.0, 1_000_000)
    by = {f["name"]: f for f in rep["frames"]}
    assert by["DRV_Telemetry"]["worst_case_bits"] == 135
    assert by["PC_DriverCmd"]["worst_case_bits"] == 47 + 32 + (34 + 32 - 1) // 4
    assert by["PC_DriverCmd"]["frames_per_s"] == pytest.approx(1000)
    assert rep["load_percent"] <= 30.0
    assert rep["worst_load_percent"] <= 30.0
    assert rep["load_percent"] == pytest.approx(24.35)
    assert set(by) == set(PROTO.frames)
    assert {"id", "dlc", "worst_case_bits", "frames_per_s", "bits_per_s"} <= set(by["DRV_Status"])
    text = format_bus_load(rep)
    for n in PROTO.frames:
        assert n in text
    assert "24.35%" in text


def test_bus_load_scales_with_rate_and_bitrate():
    r200 = bus_load_report(200.0)
    assert r200["load_percent"] < bus_load_report(1000.0)["load_percent"]
    r500k = bus_load_report(1000.0, 500_000)
    assert r500k["load_percent"] == pytest.approx(2 * bus_load_report(1000.0)["load_percent"])
    assert fp.worst_case_frame_bits(8) == 135


# -------------------------------------------------------- C vs Python
def _c_compiler():
    for cc in ("cc", "gcc", "clang"):
        path = shutil.which(cc)
        if path:
            return path
    return None


@pytest.fixture(scope="module")
def vector_exe(tmp_path_factory):
    cc = _c_compiler()
    if cc is None:
        pytest.skip("no C compiler (cc/gcc/clang) found: cannot check C against Python")
    out = tmp_path_factory.mktemp("ewbc") / "vector_main"
    srcs = [C_DIR / "ewb.c", C_DIR / "ewb_e2e.c", C_DIR / "vector_main.c"]
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", "-I", str(C_DIR),
                    "-o", str(out), *map(str, srcs), "-lm"], check=True, capture_output=True, text=True)
    return out


def _shared_vectors():
    vecs = []
    for name, samples in SAMPLES.items():
        for i, s in enumerate(samples):
            vecs.append((name, (i * 5 + 3) % 16, s))
    rnd = random.Random(42)
    for spec in PROTO.frames.values():
        for _ in range(50):
            sig = {}
            for n in spec.user_signals:
                sdef = spec.message.get_signal_by_name(n)
                lo, hi = spec.signals[n].minimum, spec.signals[n].maximum
                rlo = math.ceil(round((lo - sdef.offset) / sdef.scale, 6))
                rhi = math.floor(round((hi - sdef.offset) / sdef.scale, 6))
                sig[n] = rnd.randint(rlo, rhi) * sdef.scale + sdef.offset
            vecs.append((spec.name, rnd.randrange(16), sig))
    return vecs


def test_c_and_python_agree_byte_for_byte(vector_exe):
    vecs = _shared_vectors()
    lines = [f"{n} {c} " + " ".join(f"{k}={float(v)!r}" for k, v in s.items()) for n, c, s in vecs]
    res = subprocess.run([str(vector_exe)], input="\n".join(lines) + "\n", capture_output=True,
                         text=True, check=True)
    out = res.stdout.splitlines()
    assert len(out) == len(vecs)
    for (name, counter, sig), got in zip(vecs, out):
        fid, data = PROTO.encode(name, sig, counter)
        assert got == f"{fid:03X} {data.hex()}", (name, counter, sig)
        PROTO.decode(fid, bytes.fromhex(got.split()[1]))   # C frames pass the Python checks


def test_c_counter_checker_agrees(vector_exe):
    seq = [3, 4, 4, 5, 8, 10, 13, 14, 15, 0, 2, 2, 1, 0]
    res = subprocess.run([str(vector_exe)], input="COUNTERS " + " ".join(map(str, seq)) + "\n",
                         capture_output=True, text=True, check=True)
    c = CounterChecker()
    want = " ".join(f"{r.status.name}:{r.lost}" for r in map(c.check, seq))
    assert res.stdout.strip() == want


# ----------------------------------------------- generated code is current
def _strip_stamp(text: str) -> str:
    return "\n".join(ln for ln in text.splitlines() if "generated by cantools version" not in ln)


def test_generated_c_is_up_to_date(tmp_path):
    subprocess.run([sys.executable, "-m", "cantools", "generate_c_source", "--use-round",
                    str(REPO / "firmware_protocol" / "ewb.dbc"), "-o", str(tmp_path)],
                   check=True, capture_output=True)
    from firmware_protocol.gen_c_extras import generate
    generate(tmp_path)
    for f in ("ewb.h", "ewb.c", "ewb_protocol.h", "vector_main.c"):
        assert _strip_stamp((tmp_path / f).read_text()) == _strip_stamp((C_DIR / f).read_text()), \
            f"firmware_protocol/c/{f} is stale: run firmware_protocol/regenerate.sh"
    script = (REPO / "firmware_protocol" / "regenerate.sh").read_text()
    assert "generate_c_source --use-round firmware_protocol/ewb.dbc -o firmware_protocol/c" in script


def test_c_protocol_header_matches_dbc():
    text = (C_DIR / "ewb_protocol.h").read_text()
    m = re.search(r"#define EWB_PROTOCOL_VERSION \((\d+)u\)", text)
    assert m and int(m.group(1)) == PROTO.version
    h = (C_DIR / "ewb.h").read_text()
    for spec in PROTO.frames.values():
        assert f"(0x{spec.frame_id:02x}u)" in h


def test_driver_state_is_the_dbc_value_table():
    from firmware_protocol import DriverState
    proto = get_protocol()
    table = proto.choices("DRV_Telemetry", "Tlm_DriverState")
    assert table == proto.choices("DRV_Status", "Sts_DriverState")  # one state machine, one table
    assert {s.name: s.value for s in DriverState} == table == {"DISARMED": 0, "ARMED": 1, "FAULT": 2}
