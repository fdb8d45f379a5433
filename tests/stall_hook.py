"""Test entry hook: ``import tests.stall_hook`` before ``ewbd.cli.main`` gives ``ewbd serve`` a
test-only control request, ``{"cmd": "test_stall", "seconds": S}``, that stalls the loop
thread for S seconds once (the next tick's read). Production code carries no such hook:
this wraps ``Service.handle`` and substitutes the cycle's driver for one read.
"""
from __future__ import annotations

import time

from ewbd.service import serve

_handle = serve.Service.handle


class _StallOnce:
    """The driver, except that the next read sleeps first (then it puts the real one back)."""

    def __init__(self, cycle, seconds: float):
        self._cycle, self._real, self._seconds = cycle, cycle.driver, seconds

    def read(self, now_s):
        self._cycle.driver = self._real
        time.sleep(self._seconds)
        return self._real.read(now_s)

    def __getattr__(self, name):
        return getattr(self._real, name)


def _handle_with_stall(self, req):
    if isinstance(req, dict) and req.get("cmd") == "test_stall":
        seconds = float(req.get("seconds", 1.0))

        def stall(runner, now_s):
            runner.cycle.driver = _StallOnce(runner.cycle, seconds)
            return {"ok": True}
        return self._submit(stall)
    return _handle(self, req)


serve.Service.handle = _handle_with_stall
