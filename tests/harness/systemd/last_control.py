"""last_control.py MCAP...: per file, one JSON object per line: whether ewbd's own reader
(ewbd.mcaplog.reader, of the installed venv: the code that wrote the file) reads it to the end,
the last /ewb/control message (by log time) with a summary of the run, and the loop's start in it
(the "loop started" event's log time: the first tick's deadline, ns since the epoch). Runs in the
guest, so the file is judged by the same ewbd version that wrote it."""
import json
import sys
from pathlib import Path

import numpy as np

from ewbd.mcaplog.reader import read_log

for path in sys.argv[1:]:
    log = read_log(path)
    row = {"file": Path(path).name, "truncated": bool(log.truncated), "truncation_error": log.truncation_error}
    started = [e.log_time_ns for e in log.events if e.name == "state" and e.message.endswith("loop started")]
    row["loop_started_ns"] = min(started) if started else None
    c = log.topics.get("/ewb/control")
    if c is not None and len(c):
        i = int(np.argmax(c.log_time))
        row["last"] = {k: c[k][i].item() for k in ("voltage_cmd_v", "output_enabled", "loop_state", "setpoint_n")}
        row["messages"] = len(c)
        row["armed_messages"] = int(np.sum(c["loop_state"] == 1))
        row["max_setpoint_n"] = float(np.max(c["setpoint_n"]))
    print(json.dumps(row))
