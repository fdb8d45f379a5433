"""The byte layout of the MCAP records that ewbd encodes and reads by hand (MCAP specification,
little endian), declared once.

Rule: a byte offset into an MCAP record is computed from the field layouts below, never written
as a number; the tick encoder (encode.py) and the reader (reader.py) both take them from here.
"""
from __future__ import annotations

import struct

import numpy as np

MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 0x09, 0x0C, 0x0F

#: every record starts with its opcode and the length of what follows
RECORD_PREFIX = struct.Struct("<BQ")

_MESSAGE_FIELDS = [("op", "u1"), ("len", "<u8"), ("chan", "<u2"), ("seq", "<u4"), ("log", "<u8"), ("pub", "<u8")]
#: a Message record up to its body: the record prefix, channel id, sequence, log and publish time
MESSAGE_HEADER = np.dtype(_MESSAGE_FIELDS)
MESSAGE_HEADER_SIZE = MESSAGE_HEADER.itemsize
#: what a Message record's length counts before the body (channel id, sequence and the two times)
MESSAGE_LENGTH_BEFORE_BODY = MESSAGE_HEADER_SIZE - RECORD_PREFIX.size
#: the start of a Message header that tells one tick topic's records from the others': opcode, length, channel
MESSAGE_KEY = np.dtype(_MESSAGE_FIELDS[:3])
assert (MESSAGE_HEADER_SIZE, RECORD_PREFIX.size, MESSAGE_KEY.itemsize) == (31, 9, 11)

#: a Chunk record's fixed fields: message start and end time, uncompressed size and CRC (then the compression)
CHUNK_HEAD = struct.Struct("<QQQI")
#: an Attachment record's fixed fields: log and create time (then the name)
ATTACHMENT_HEAD = struct.Struct("<QQ")
#: a Channel record's fixed fields: channel id, schema id (then the topic)
CHANNEL_HEAD = struct.Struct("<HH")
#: a Schema record's fixed field: schema id (then the name)
SCHEMA_HEAD = struct.Struct("<H")
