"""probe_loop.py PID OUT: every 0.1 s, one JSON line into OUT: the wall time, whether PID lives, and
the daemon's tick and state as its control socket answers (as root). Runs until killed; started
BEFORE the loop is made to stall, because a Python start in the guest takes longer than the
watchdog's 2 s leaves to look. A plain socket client (no ewbd import)."""
import json
import os
import socket
import sys
import time

pid, out = int(sys.argv[1]), sys.argv[2]
with open(out, "a", buffering=1) as f:
    while True:
        row = {"t": time.time(), "alive": os.path.exists(f"/proc/{pid}")}
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(0.5)
                s.connect("/run/ewbd/control.sock")
                s.sendall(b'{"cmd": "status"}\n')
                buf = b""
                while not buf.endswith(b"\n"):
                    chunk = s.recv(65536)
                    if not chunk:
                        break
                    buf += chunk
            st = json.loads(buf)
            row.update(tick=st.get("tick"), state=st.get("state"))
        except (OSError, ValueError) as exc:
            row["error"] = str(exc)
        f.write(json.dumps(row) + "\n")
        time.sleep(0.1)
