"""A test writer process: the production writer (ewbd.mcaplog._proc) with faults injected from
outside. ``inject(monkeypatch, faults)`` makes every writer started from then on run this module
(it substitutes ``ewbd.mcaplog._spawn.WRITER_MODULE``); the faults travel in
``EWBD_TEST_WRITER_FAULTS`` (JSON, inherited by the writer process):

* ``fail_after_bytes``: the log file's writes raise ENOSPC after that many bytes (a full disk);
* ``stall_s``: the writer stalls that long once it has reported ready (a loop must not wait);
* ``slow_s_per_batch``: each record it takes from the ring costs that long (a slow disk);
* ``public_api_only``: the fast path finds mcap's internals not as it knows them, so the writer
  takes mcap's public ``Writer.add_message`` (the production fallback).
"""
from __future__ import annotations

import errno
import json
import os
import time

from ewbd.mcaplog import _proc, _spawn, ring

ENV = "EWBD_TEST_WRITER_FAULTS"


def inject(monkeypatch, faults: dict) -> None:
    """Every writer process started from now on (until the monkeypatch is undone) has ``faults``."""
    monkeypatch.setenv(ENV, json.dumps(faults))
    monkeypatch.setattr(_spawn, "WRITER_MODULE", __name__)


class _FailingFile:
    def __init__(self, f, limit: int):
        self._f, self._left = f, limit

    def write(self, b):
        if len(b) > self._left:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self._left -= len(b)
        return self._f.write(b)

    def __getattr__(self, name):
        return getattr(self._f, name)


class _UnknownMcapInternals:
    def __init__(self, *args, **kwargs):
        raise AttributeError("unexpected mcap ChunkBuilder")


def main() -> None:
    faults = json.loads(os.environ.get(ENV, "{}"))
    if "fail_after_bytes" in faults:
        limit = int(faults["fail_after_bytes"])

        def failing_open(path, mode="r", *args, **kwargs):
            f = open(path, mode, *args, **kwargs)
            return _FailingFile(f, limit) if "w" in mode else f
        _proc.open = failing_open  # the writer's module-level name, found before the builtin
    if "stall_s" in faults:
        stall_s, drain = float(faults["stall_s"]), _proc._Writer.drain

        def stalled_drain(self, *args, **kwargs):  # its loop starts right after it reported ready
            time.sleep(stall_s)
            return drain(self, *args, **kwargs)
        _proc._Writer.drain = stalled_drain
    if "slow_s_per_batch" in faults:
        slow_s, pop = float(faults["slow_s_per_batch"]), ring.RingView.pop

        def slow_pop(self):
            time.sleep(slow_s)
            return pop(self)
        ring.RingView.pop = slow_pop
    if faults.get("public_api_only"):
        _proc.FastPath = _UnknownMcapInternals
    _proc.main()
