"""The control socket's client side: one connection, one request line out, one reply line in
(``ewbctl`` and the live view's console use it). Every failure to talk to the daemon is one
``ClientError`` line; what the daemon answers is the caller's to judge.
"""
from __future__ import annotations

import json
import socket

__all__ = ["ClientError", "ControlClient", "request"]

MAX_REPLY_BYTES = 16 << 20


class ClientError(Exception):
    """Cannot talk to the daemon (connect, send, receive); ``str()`` is the one-line message."""


def _hint(exc: OSError) -> str:
    if isinstance(exc, (FileNotFoundError, ConnectionRefusedError)):
        return " (is ewbd serve running?)"
    if isinstance(exc, PermissionError):
        return " (are you in the socket's group?)"
    return ""


class ControlClient:
    """One connection; ``call(req)`` sends one request line and returns the reply object."""

    def __init__(self, path: str, timeout_s: float = 5.0):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout_s)
        try:
            self.sock.connect(path)
        except OSError as exc:
            self.sock.close()
            raise ClientError(f"cannot connect to {path}: {exc.strerror or exc}{_hint(exc)}") from None
        self._buf = bytearray()

    def send(self, req: dict) -> None:
        try:
            self.sock.sendall((json.dumps(req, allow_nan=False) + "\n").encode())
        except (OSError, ValueError) as exc:
            raise ClientError(f"{self.path}: cannot send: {getattr(exc, 'strerror', None) or exc}") from None

    def recv(self) -> dict:
        while b"\n" not in self._buf:
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                raise ClientError(f"{self.path}: no reply (timed out)") from None
            except OSError as exc:
                raise ClientError(f"{self.path}: cannot receive: {exc.strerror or exc}") from None
            if not data:
                raise ClientError(f"{self.path}: the daemon closed the connection without a reply")
            self._buf += data
            if len(self._buf) > MAX_REPLY_BYTES:
                raise ClientError(f"{self.path}: reply too long")
        nl = self._buf.index(b"\n")
        line = bytes(self._buf[:nl])
        del self._buf[: nl + 1]
        try:
            rep = json.loads(line)
        except ValueError:
            raise ClientError(f"{self.path}: reply is not JSON: {line[:80]!r}") from None
        if not isinstance(rep, dict):
            raise ClientError(f"{self.path}: reply is not a JSON object")
        return rep

    def call(self, req: dict) -> dict:
        self.send(req)
        return self.recv()

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "ControlClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def request(path: str, req: dict, timeout_s: float = 5.0) -> dict:
    """One request on a fresh connection; the reply object. Raises ClientError."""
    with ControlClient(path, timeout_s) as c:
        return c.call(req)
