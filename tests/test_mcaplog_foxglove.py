"""The log opens with @mcap/core (Foxglove's MCAP library) and every message decodes with
Foxglove's ROS 2 decoder (@foxglove/rosmsg + @foxglove/rosmsg2-serialization) to the values
our own reader gives."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ewbd.mcaplog.reader import read_log

from tests.test_mcaplog import TOPIC_FIELDS, logger, make_tick

JS = Path(__file__).resolve().parent / "js"


def _node() -> str:
    node = shutil.which("node")
    have_modules = (JS / "node_modules" / "@mcap" / "core").is_dir()
    if (node is None or not have_modules) and not os.environ.get("CI"):
        pytest.skip("node or tests/js/node_modules missing (run: npm ci --prefix tests/js)")
    assert node is not None, "node is required in CI"
    assert have_modules, "tests/js/node_modules missing in CI (npm ci --prefix tests/js)"
    return node


def test_foxglove_reader_decodes_every_channel(tmp_path):
    node = _node()
    p = tmp_path / "fox.mcap"
    n = 4321
    lg = logger(p, chunk_size=64 * 1024)
    lg.start()
    for i in range(n):
        t = make_tick(i)
        if i == 10:
            t = t[:3] + (float("nan"),) + t[4:]
        lg.log_tick(t)
        if i % 1000 == 0:
            lg.log_event(t[1], 3, "loop", f"overrun at {i}")
    st = lg.close()
    assert st.writer_error is None
    out = subprocess.run([node, str(JS / "read_mcap.mjs"), str(p)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    summary = json.loads(out.stdout)
    assert summary["ok"], summary["errors"]
    assert summary["chunkCount"] > 1
    assert summary["metadata"] == ["config", "versions"] and summary["attachments"] == ["config.yaml"]
    topics = summary["topics"]
    assert set(topics) == set(TOPIC_FIELDS) | {"/ewb/events"}
    for topic, fields in TOPIC_FIELDS.items():
        assert topics[topic]["count"] == n
        assert topics[topic]["fields"] == fields
    assert topics["/ewb/events"]["count"] == 5
    assert topics["/ewb/events"]["schema"] == "foxglove_msgs/msg/Log"
    assert topics["/ewb/events"]["last"]["message"] == "overrun at 4000"
    assert summary["messageCount"] == 4 * n + 5
    # Foxglove's decoder gives the values ours does (sums of the finite values, count of the others)
    data = read_log(p)
    for topic in TOPIC_FIELDS:
        for f, col in data[topic].fields.items():
            finite = np.isfinite(col) if col.dtype.kind == "f" else np.ones(len(col), bool)
            assert topics[topic]["sums"][f] == pytest.approx(float(np.sum(col[finite], dtype=np.float64)),
                                                             rel=1e-12, abs=1e-6), (topic, f)
            assert topics[topic]["nonFinite"].get(f, 0) == int(np.count_nonzero(~finite)), (topic, f)
    assert topics["/ewb/telemetry"]["nonFinite"] == {"current_a": 1}  # the NaN of tick 10
