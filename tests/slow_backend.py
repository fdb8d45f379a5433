"""Slow model backends, run through ``python -c "import tests.slow_backend; ..."``: one that takes a
while to come up (for READY=1 ordering; it writes the time its open() returned), one whose every
read is slower than a period (a loop that is never on time)."""
import os
import time

from ewbd.drivers.base import register
from ewbd.drivers.model import ModelDriver


@register
class SlowModelDriver(ModelDriver):
    name = "slowsim"

    def open(self) -> None:
        time.sleep(float(os.environ.get("EWBD_SLOW_OPEN_S", "1.5")))
        super().open()
        with open(os.environ["EWBD_OPENED_FILE"], "w") as f:
            f.write(repr(time.time()))


@register
class SlowReadModelDriver(ModelDriver):
    """A model backend whose every read takes EWBD_SLOW_READ_S (default 2 ms): at 1 kHz each tick
    overruns, so the arming gate never opens (a run that never arms, whatever the machine)."""

    name = "slowreadsim"

    def read(self, now_s):
        time.sleep(float(os.environ.get("EWBD_SLOW_READ_S", "0.002")))
        return super().read(now_s)
