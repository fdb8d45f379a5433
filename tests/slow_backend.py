"""A model backend that takes a while to come up (for READY=1 ordering); run through
``python -c "import tests.slow_backend; ..."``. It writes the time its open() returned."""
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
