"""Starting the writer process, possibly ahead of time.

The writer is a plain subprocess (not multiprocessing "spawn"/"fork": no fork of a threaded
parent, no re-import of the caller's __main__).  Its interpreter and imports (numpy, mcap)
take a good part of `ewbd run`'s start-up, so `ewbd run` starts one first thing
(:func:`start_ahead`): it imports while the parent loads its config and opens the backend,
then waits on its stdin for its configuration, which :meth:`McapLogger.start` sends.  A writer
started ahead and never configured (the run refused) reads EOF and exits, having created
nothing.  Rule: standard library only -- importing this must cost nothing.
"""
from __future__ import annotations

import atexit
import os
import pickle
import subprocess
import sys
from pathlib import Path

# SIGINT/SIGTERM are the parent's to handle (it finalizes the file): ignored from the first
# line on, so that a Ctrl-C on the terminal during start-up cannot kill the writer
_BOOT = ("import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
         "signal.signal(signal.SIGTERM, signal.SIG_IGN); from {module} import main; main()")
#: the module whose main() the writer process runs, read when a writer starts
WRITER_MODULE = "ewbd.mcaplog._proc"


class WriterProcess:
    """A started writer process waiting for its configuration, with its doorbell and status pipes."""

    def __init__(self):
        self.module = module = WRITER_MODULE
        db_r, db_w = os.pipe()
        st_r, st_w = os.pipe()
        os.set_inheritable(db_r, True)
        os.set_inheritable(st_w, True)
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            self.proc = subprocess.Popen([sys.executable, "-P", "-c", _BOOT.format(module=module)],  # -P: not the cwd first on sys.path
                                         stdin=subprocess.PIPE, pass_fds=(db_r, st_w), env=env, close_fds=True)
        except BaseException:
            for fd in (db_r, db_w, st_r, st_w):
                os.close(fd)
            raise
        os.close(db_r)
        os.close(st_w)
        self.child_fds = {"doorbell_fd": db_r, "status_fd": st_w}  # their numbers in the child (pass_fds keeps them)
        self.doorbell_w, self.status_r = db_w, st_r

    def configure(self, cfg: dict) -> None:
        """Send the configuration: the writer creates its file and reports ready (or why not)."""
        self.proc.stdin.write(pickle.dumps({**cfg, **self.child_fds}))
        self.proc.stdin.close()

    def discard(self) -> None:
        """End a writer that was never configured (it reads EOF and exits, creating nothing)."""
        for fd in (self.doorbell_w, self.status_r):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            self.proc.stdin.close()
            self.proc.wait(5)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait(5)


_ahead: WriterProcess | None = None


def start_ahead() -> None:
    """Start a writer process now; the next McapLogger.start takes it (else it ends at exit)."""
    global _ahead
    if _ahead is None:
        _ahead = WriterProcess()
        atexit.register(_discard_ahead)


def take() -> WriterProcess:
    """The writer started ahead (if it still runs, and runs WRITER_MODULE), else a new one."""
    global _ahead
    wp, _ahead = _ahead, None
    if wp is not None and wp.proc.poll() is None and wp.module == WRITER_MODULE:
        return wp
    if wp is not None:
        wp.discard()
    return WriterProcess()


def _discard_ahead() -> None:
    global _ahead
    if _ahead is not None:
        _ahead.discard()
        _ahead = None
