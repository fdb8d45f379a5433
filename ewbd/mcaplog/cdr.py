"""ROS 2 CDR (XCDR1, as rmw/Fast DDS write it) from a ``ros2msg`` schema, both directions.

A message of fixed-size primitives is a C struct in CDR: each primitive aligned to its size
(at most 8) relative to the end of the 4-byte encapsulation header.  :func:`fixed_dtype`
turns such a schema into a numpy structured dtype with those offsets, so a batch of bodies
decodes with one ``np.frombuffer`` and encodes with one structured-array assignment.
:class:`Decoder` is the general path (strings, nested types) for the few other messages
(``/ewb/events``) and for any schema that is not a fixed struct.
"""
from __future__ import annotations

import struct

import numpy as np

#: primitive -> (struct code, size); ``byte``/``char`` as in ROS 2
PRIMITIVES: dict[str, tuple[str, int]] = {
    "bool": ("?", 1), "byte": ("B", 1), "char": ("B", 1), "int8": ("b", 1), "uint8": ("B", 1),
    "int16": ("h", 2), "uint16": ("H", 2), "int32": ("i", 4), "uint32": ("I", 4),
    "int64": ("q", 8), "uint64": ("Q", 8), "float32": ("f", 4), "float64": ("d", 8),
}
_NP = {"?": "?", "B": "u1", "b": "i1", "h": "i2", "H": "u2", "i": "i4", "I": "u4", "q": "i8", "Q": "u8",
       "f": "f4", "d": "f8"}
ENCAPSULATION_HEADER = 4
CDR_BE, CDR_LE = b"\x00\x00", b"\x00\x01"  # encapsulation kinds (plain CDR)
CDR_LE_HEADER = CDR_LE + b"\x00\x00"


class SchemaError(ValueError):
    pass


def parse_ros2msg(text: str, name: str = "") -> dict[str, list[tuple[str, str]]]:
    """{type name: [(field type, field name), ...]} of the main type ("") and its ``MSG:`` sections.

    Constants (``TYPE NAME=VALUE``) and comments are skipped; arrays and bounded strings are
    refused (no ewbd message has them)."""
    types: dict[str, list[tuple[str, str]]] = {"": []}
    cur = ""
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line or line.startswith("====="):
            continue
        if line.startswith("MSG:"):
            cur = line[4:].strip()
            types[cur] = []
            continue
        parts = line.split()
        if len(parts) < 2:
            raise SchemaError(f"schema {name}: cannot parse line {raw!r}")
        ftype, fname = parts[0], parts[1]
        if "=" in fname or (len(parts) > 2 and parts[2].startswith("=")):
            continue  # a constant
        if "[" in ftype or "<=" in ftype:
            raise SchemaError(f"schema {name}: arrays and bounded types are not supported ({raw.strip()})")
        types[cur].append((ftype, fname))
    return types


def _resolve(types: dict, ftype: str) -> str:
    if ftype in PRIMITIVES or ftype in ("string", "wstring"):
        return ftype
    for cand in (ftype, ftype.replace("/", "/msg/", 1) if "/msg/" not in ftype else ftype.replace("/msg/", "/")):
        if cand in types:
            return cand
    short = ftype.split("/")[-1]
    matches = [t for t in types if t and t.split("/")[-1] == short]
    if len(matches) == 1:
        return matches[0]
    raise SchemaError(f"type {ftype}: not defined in the schema")


def fixed_dtype(text: str, big_endian: bool = False) -> np.dtype | None:
    """The body dtype (offsets from the start of the message, header included) of a schema made of
    primitives only (nested types flattened as ``outer.inner``); None if it has strings."""
    types = parse_ros2msg(text)
    names, formats, offsets = [], [], []
    order = ">" if big_endian else "<"

    def walk(tname: str, prefix: str, off: int) -> int | None:
        for ftype, fname in types[tname]:
            r = _resolve(types, ftype)
            if r in ("string", "wstring"):
                return None
            if r in PRIMITIVES:
                code, size = PRIMITIVES[r]
                off = (off + size - 1) // size * size
                names.append(prefix + fname)
                formats.append(order + _NP[code] if size > 1 else _NP[code])
                offsets.append(ENCAPSULATION_HEADER + off)
                off += size
            else:
                off = walk(r, prefix + fname + ".", off)
                if off is None:
                    return None
        return off

    end = walk("", "", 0)
    if end is None:
        return None
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": ENCAPSULATION_HEADER + end})


class Decoder:
    """General CDR decoding of one schema into a dict (nested types as dicts)."""

    def __init__(self, text: str, name: str = ""):
        self.types = parse_ros2msg(text, name)
        self.name = name

    def decode(self, data: bytes | memoryview) -> dict:
        kind = bytes(data[:2])
        if kind not in (CDR_LE, CDR_BE):
            raise SchemaError(f"{self.name}: encapsulation {kind.hex()} is not plain CDR")
        self._end = "<" if kind == CDR_LE else ">"
        self._buf = memoryview(data)[ENCAPSULATION_HEADER:]
        self._off = 0
        return self._read_type("")

    def _align(self, size: int) -> None:
        self._off = (self._off + size - 1) // size * size

    def _read_type(self, tname: str) -> dict:
        out = {}
        for ftype, fname in self.types[tname]:
            r = _resolve(self.types, ftype)
            if r in PRIMITIVES:
                code, size = PRIMITIVES[r]
                self._align(size)
                out[fname] = struct.unpack_from(self._end + code, self._buf, self._off)[0]
                self._off += size
            elif r == "string":
                self._align(4)
                (n,) = struct.unpack_from(self._end + "I", self._buf, self._off)
                self._off += 4
                raw = bytes(self._buf[self._off:self._off + n])
                out[fname] = raw[:-1].decode("utf-8", "replace") if n else ""  # n counts the NUL
                self._off += n
            elif r == "wstring":
                raise SchemaError(f"{self.name}: wstring not supported")
            else:
                out[fname] = self._read_type(r)
        return out


def _cdr_string(s: str, off: int) -> tuple[bytes, int]:
    """Aligned (to 4) length-prefixed NUL-terminated UTF-8 at body offset ``off``."""
    b = s.encode("utf-8", "replace") + b"\x00"
    pad = (-off) % 4
    return b"\x00" * pad + struct.pack("<I", len(b)) + b, off + pad + 4 + len(b)


def encode_log(log_time_ns: int, level: int, name: str, message: str, file: str = "", line: int = 0) -> bytes:
    """A ``foxglove_msgs/msg/Log`` body (schemas.LOG_SCHEMA), little-endian CDR."""
    sec, nsec = divmod(int(log_time_ns), 1_000_000_000)
    body = struct.pack("<iIB", sec, nsec, int(level) & 0xFF)
    off = len(body)
    for s in (message, name, file):
        b, off = _cdr_string(s, off)
        body += b
    pad = (-off) % 4
    body += b"\x00" * pad + struct.pack("<I", int(line))
    return CDR_LE_HEADER + body
