"""A test writer process: the production writer (ewbd.mcaplog._proc) with faults injected
from outside, run through ``McapLogger(writer_module="tests.writer_faults")``. The faults come
from ``EWBD_TEST_WRITER_FAULTS`` (JSON, inherited by the writer process):

* ``fail_after_bytes``: the log file's writes raise ENOSPC after that many bytes (a full disk);
* ``stall_s``: the writer stalls that long once it has reported ready (a loop must not wait);
* ``slow_s_per_batch``: each record it takes from the ring costs that long (a slow disk).
"""
from __future__ import annotations

import errno
import json
import os
import time

from ewbd.mcaplog import _proc, _ring

ENV = "EWBD_TEST_WRITER_FAULTS"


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


def main() -> None:
    faults = json.loads(os.environ.get(ENV, "{}"))
    if "fail_after_bytes" in faults:
        limit = int(faults["fail_after_bytes"])

        def failing_open(path, mode="r", *args, **kwargs):
            f = open(path, mode, *args, **kwargs)
            return _FailingFile(f, limit) if "w" in mode else f
        _proc.open = failing_open  # the writer's module-level name, found before the builtin
    if "stall_s" in faults:
        stall_s, kept = float(faults["stall_s"]), _proc._KeptColumns

        class _StallFirst(kept):  # made right after the writer reported ready
            def __init__(self, *args, **kwargs):
                time.sleep(stall_s)
                super().__init__(*args, **kwargs)
        _proc._KeptColumns = _StallFirst
    if "slow_s_per_batch" in faults:
        slow_s, pop = float(faults["slow_s_per_batch"]), _ring.RingView.pop

        def slow_pop(self):
            time.sleep(slow_s)
            return pop(self)
        _ring.RingView.pop = slow_pop
    _proc.main()
