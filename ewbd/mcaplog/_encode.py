"""Writer-side encoding of packed tick batches into MCAP Message records.

Why not ``json.dumps`` + ``Writer.add_message``: measured on this machine that path costs
~35 us per tick (4 topics), i.e. < 30k ticks/s.  Here a whole batch is encoded with
vectorised numpy work plus one precompiled %-format template per tick:

* floats are written as ``<mantissa>e<exponent>`` with a 16-significant-digit integer
  mantissa computed by numpy (``%d`` is ~3x cheaper than ``repr(float)``); the JSON number
  is valid and round-trips to within ~1e-15 relative (1-3 ulp);
* non-finite floats (NaN, +-inf), which JSON cannot carry, are encoded as ``null``
  (the schema says ``"type": ["number", "null"]``);
* booleans are written as 0/1 and rewritten to ``false``/``true`` once per batch;
* the MCAP Message record headers are built as a numpy structured array and interleaved
  with the JSON bodies by a vectorised scatter, so a batch becomes one ``bytes`` blob.
"""
from __future__ import annotations

import json
import math
from itertools import chain

import numpy as np

from .records import BOOL_FIELDS, INT_FIELDS, TICK_DTYPE
from .schemas import TELEMETRY, TopicSpec

MESSAGE_OPCODE = 0x05
_HDR_DTYPE = np.dtype(
    [("op", "u1"), ("len", "<u8"), ("chan", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")]
)
MSG_HEADER_SIZE = _HDR_DTYPE.itemsize  # 31
_SEP = "\x1f"  # unit separator: never produced by %d or the field names
_SEP_B = _SEP.encode()
MANTISSA_DIGITS = 16


def _json_value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class EncodedBatch:
    __slots__ = ("records", "log_t", "pub_t", "chans", "rel", "n_ticks", "n_topics", "bodies")

    def __init__(self, records, log_t, pub_t, chans, rel, n_ticks, n_topics, bodies):
        self.records = records
        self.log_t = log_t
        self.pub_t = pub_t
        self.chans = chans
        self.rel = rel
        self.n_ticks = n_ticks
        self.n_topics = n_topics
        self.bodies = bodies


class TickEncoder:
    """Encodes batches of packed ticks for a fixed list of (channel_id, TopicSpec)."""

    def __init__(self, channels: list[tuple[int, TopicSpec]]):
        self.channels = channels
        self.n_topics = len(channels)
        pieces: list[str] = []
        cols: list[tuple[str, str]] = []  # (field, kind) kind in int/bool/mant/exp
        self._bool_fields: list[str] = []
        for _cid, spec in channels:
            parts = []
            for f in spec.fields:
                if f in INT_FIELDS:
                    parts.append(f'"{f}":%d')
                    cols.append((f, "int"))
                elif f in BOOL_FIELDS:
                    parts.append(f'"{f}":%d')
                    cols.append((f, "bool"))
                    self._bool_fields.append(f)
                else:
                    parts.append(f'"{f}":%de%d')
                    cols.append((f, "mant"))
                    cols.append((f, "exp"))
            pieces.append("{" + ",".join(parts) + "}")
        self.template = _SEP.join(pieces) + _SEP
        self.cols = cols
        self.float_fields = sorted({f for f, k in cols if k == "mant"}, key=[c[0] for c in cols].index)
        self._row_dtype = np.dtype([(f"c{i}", "<i8") for i in range(len(cols))])
        self.chan_ids = np.array([c for c, _s in channels], dtype=np.uint16)
        self._telemetry_pos = [j for j, (_c, s) in enumerate(channels) if s.topic == TELEMETRY.topic]

    def _arg_matrix(self, batch: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(batch)
        mat = np.empty((n, len(self.cols)), dtype=np.int64)
        bad = np.zeros(n, dtype=bool)
        if self.float_fields:
            fl = np.empty((n, len(self.float_fields)), dtype=np.float64)
            for j, f in enumerate(self.float_fields):
                fl[:, j] = batch[f]
            finite = np.isfinite(fl)
            if not finite.all():
                fl[~finite] = 0.0
            ab = np.abs(fl)
            # tiny (incl. subnormal) magnitudes: 10**e would underflow -> exact slow path
            odd = ~finite | ((ab < 1e-280) & (ab > 0))
            if odd.any():
                bad = odd.any(axis=1)
                ab[odd] = 0.0
                fl[odd] = 0.0
            with np.errstate(divide="ignore"):
                e = np.floor(np.log10(ab))
            e[ab == 0] = MANTISSA_DIGITS - 1
            e -= MANTISSA_DIGITS - 1
            m = np.rint(fl / np.power(10.0, e))
            # rounding can carry to 10**16: still < 2**63 and the decimal value is right
            m_i = m.astype(np.int64)
            e_i = e.astype(np.int64)
            fpos = {f: j for j, f in enumerate(self.float_fields)}
        for i, (f, kind) in enumerate(self.cols):
            if kind == "int":
                mat[:, i] = batch[f]
            elif kind == "bool":
                mat[:, i] = batch[f]
            elif kind == "mant":
                mat[:, i] = m_i[:, fpos[f]]
            else:
                mat[:, i] = e_i[:, fpos[f]]
        return mat, bad

    def json_text(self, batch: np.ndarray) -> tuple[bytes, np.ndarray]:
        """JSON bodies of the batch, each followed by the separator byte."""
        mat, bad = self._arg_matrix(batch)
        rows = mat.view(self._row_dtype).ravel().tolist()  # list of tuples
        tmpl = self.template
        text = "".join([tmpl % r for r in rows])
        for f in self._bool_fields:
            text = text.replace(f'"{f}":0', f'"{f}":false').replace(f'"{f}":1', f'"{f}":true')
        if bad.any():
            text = self._patch_nonfinite(text, batch, bad)
        return text.encode(), bad

    def _patch_nonfinite(self, text: str, batch: np.ndarray, bad: np.ndarray) -> str:
        parts = text.split(_SEP)
        k = self.n_topics
        for i in np.flatnonzero(bad):
            row = batch[i]
            for j, (_cid, spec) in enumerate(self.channels):
                parts[i * k + j] = self.slow_body(spec, row)
        return _SEP.join(parts)

    @staticmethod
    def slow_body(spec: TopicSpec, row) -> str:
        """json.dumps path for rows with non-finite (-> null) or tiny floats (exact repr)."""
        d = {}
        for f in spec.fields:
            v = row[f].item() if hasattr(row[f], "item") else row[f]
            d[f] = _json_value(v)
        return json.dumps(d, separators=(",", ":"), allow_nan=False)

    def encode(self, blob: bytes | memoryview) -> EncodedBatch:
        batch = np.frombuffer(blob, dtype=TICK_DTYPE)
        n = len(batch)
        k = self.n_topics
        text_b, _bad = self.json_text(batch)
        sep_pos = np.flatnonzero(np.frombuffer(text_b, dtype=np.uint8) == 0x1F)
        lens = np.diff(sep_pos, prepend=-1) - 1
        log_t = np.repeat(batch["log_time_ns"], k)
        pub_t = log_t.copy()
        for j in self._telemetry_pos:
            pub_t[j::k] = batch["sample_time_ns"]
        chans = np.tile(self.chan_ids, n)
        H = MSG_HEADER_SIZE
        hdr = np.empty(n * k, dtype=_HDR_DTYPE)
        hdr["op"] = MESSAGE_OPCODE
        hdr["len"] = lens + 22
        hdr["chan"] = chans
        hdr["seq"] = np.repeat(batch["tick"] & 0xFFFFFFFF, k)
        hdr["log"] = log_t
        hdr["pub"] = pub_t
        sizes = lens + H
        rel = np.zeros(n * k, dtype=np.int64)
        np.cumsum(sizes[:-1], out=rel[1:])
        hb = memoryview(hdr.tobytes())
        parts = text_b.split(_SEP_B)
        parts.pop()
        records = b"".join(chain.from_iterable(zip([hb[o : o + H] for o in range(0, n * k * H, H)], parts)))
        return EncodedBatch(records, log_t, pub_t, chans, rel, n, k, parts)

    def bodies(self, enc: EncodedBatch) -> list[bytes]:
        return enc.bodies


def log_event_json(log_time_ns: int, level: int, name: str, message: str, file: str = "", line: int = 0) -> bytes:
    sec, nsec = divmod(int(log_time_ns), 1_000_000_000)
    return json.dumps(
        {
            "timestamp": {"sec": sec, "nsec": nsec},
            "level": int(level),
            "message": message,
            "name": name,
            "file": file,
            "line": int(line),
        },
        separators=(",", ":"),
    ).encode()
