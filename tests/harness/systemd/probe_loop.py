"""probe_loop.py PID OUT: every 0.1 s, one JSON line into OUT: the wall time, whether PID lives, and
the daemon's tick and state as its control socket answers (as root). Runs until killed; started
BEFORE the loop is made to stall, because a Python start in the guest takes longer than the
watchdog's 2 s leaves to look. A plain socket client (no ewbd import)."""
import json
import os
import sys
import time

from status_client import status

pid, out = int(sys.argv[1]), sys.argv[2]
with open(out, "a", buffering=1) as f:
    while True:
        row = {"t": time.time(), "alive": os.path.exists(f"/proc/{pid}")}
        try:
            st = status(timeout_s=0.5)
            row.update(tick=st.get("tick"), state=st.get("state"))
        except (OSError, ValueError) as exc:
            row["error"] = str(exc)
        f.write(json.dumps(row) + "\n")
        time.sleep(0.1)
