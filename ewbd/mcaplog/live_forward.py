"""The writer process's sender to the live view (ewbd/live.py): each tick batch and event it
writes to the file, also as Unix datagrams.

Rule: a send never waits -- a full socket buffer or an absent live view drops the datagram and
counts it. The datagram format (one kind byte, then the payload) is declared here, for both ends.
"""
from __future__ import annotations

import errno
import socket

KIND_TICKS, KIND_EVENT = b"T", b"E"
#: the largest datagram sent: whole ticks up to this many bytes (Unix datagrams must fit the buffer)
MAX_DATAGRAM = 32 * 1024
#: what counts as the live view being busy or gone (a dropped datagram), not as a failure
_DROPPED = (errno.EAGAIN, errno.ENOBUFS, errno.ENOENT, errno.ECONNREFUSED, errno.EMSGSIZE)


class LiveForward:
    """The writer process's side: each batch and event as datagrams, never waiting."""

    def __init__(self, path: str | None):
        self.path = path
        self.sent = 0
        self.dropped = 0
        self._sock = None
        if path:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.setblocking(False)

    def _send(self, kind: bytes, payload: bytes | memoryview) -> None:
        try:
            self._sock.sendto(kind + bytes(payload), self.path)
            self.sent += 1
        except OSError as exc:  # full (EAGAIN/ENOBUFS), no live process (ENOENT/ECONNREFUSED), ...
            if exc.errno not in _DROPPED:
                raise
            self.dropped += 1

    def ticks(self, blob: bytes | memoryview, tick_size: int) -> None:
        if self._sock is None:
            return
        step = max(tick_size, MAX_DATAGRAM // tick_size * tick_size)
        mv = memoryview(blob)
        for off in range(0, len(mv), step):
            self._send(KIND_TICKS, mv[off:off + step])

    def event(self, payload: bytes) -> None:
        if self._sock is not None:
            self._send(KIND_EVENT, payload)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
