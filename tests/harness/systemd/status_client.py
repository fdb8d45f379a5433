"""The guest helpers' one status request to `ewbd serve`: a plain socket client (no ewbd
import: a Python start in the guest is slow), used by poll_status.py and probe_loop.py."""
import json
import socket

SOCKET = "/run/ewbd/control.sock"


def status(path: str = SOCKET, timeout_s: float = 5.0) -> dict:
    """The daemon's status reply; OSError/ValueError when it cannot be had."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        s.sendall(b'{"cmd": "status"}\n')
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)
