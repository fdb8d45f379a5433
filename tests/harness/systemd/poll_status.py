"""poll_status.py TIMEOUT_S EXPR [SOCKET]: ask `ewbd serve` for its status until EXPR holds.

Runs in the systemd guest as root. EXPR is a Python expression over the status reply's keys
(e.g. "state == 'armed' and abs(force_n - 2000) < 40"). Prints the last reply as JSON; exit 0 when
EXPR held, 1 when TIMEOUT_S ran out. A plain socket client (no ewbd import: fast in the guest).
"""
import json
import sys
import time

from status_client import SOCKET, status

timeout_s, expr = float(sys.argv[1]), sys.argv[2]
path = sys.argv[3] if len(sys.argv) > 3 else SOCKET
end = time.monotonic() + timeout_s
last = None
while True:
    try:
        last = status(path, 5.0)
        if eval(expr, {"abs": abs}, dict(last)):  # noqa: S307  (the test's own expression)
            print(json.dumps(last))
            sys.exit(0)
    except (OSError, ValueError, TypeError, NameError) as exc:
        last = {"poll_error": str(exc), "previous": last}
    if time.monotonic() > end:
        print(json.dumps(last))
        sys.exit(1)
    time.sleep(0.5)  # each request takes the daemon's GIL: the guest has one CPU
