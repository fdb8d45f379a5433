"""McapLogger: the control loop's handle on the MCAP writer process.

Rule (threading contract): ``log_tick``, ``log_frames`` and ``flush_pending`` are called from the
control-loop thread only; ``log_event``, ``dropped_ticks`` and ``writer_error`` may be called from
any thread.  The loop side only copies into the shared-memory ring (ring.py); the writer process
(_proc.py) does all the encoding and writing.
"""
from __future__ import annotations

import atexit
import mmap
import os
import subprocess
import tempfile
import threading
import time
import weakref
from multiprocessing.connection import Connection
from pathlib import Path

from ewbd.canlog import FRAME_SIZE
from ewbd.loop.sink import LoggerStats, LogSink

from . import _spawn
from .errors import LogPathError
from .records import TICK_SIZE, TICK_STRUCT
from .ring import (COUNT, ERROR_FLAG_AT, FLAG, HEADER, KIND_EVENT, KIND_FRAMES, KIND_TICKS, READ_COUNT_AT, SLOT_HEADER,
                   WRITE_COUNT_AT, pack_event, shm_size)

BATCH_MAX_AGE_NS = 50_000_000  # hand a batch over after ~50 ms even if not full


def check_log_path(path: Path, *, overwrite: bool = True) -> None:
    """Refuse an unwritable log path without creating anything (callers check before they start).

    ``overwrite=False``: an existing file is refused too (`ewbd run` without --overwrite)."""
    if path.is_dir():
        raise LogPathError(f"log file {path}: is a directory")
    if not overwrite and (path.exists() or path.is_symlink()):
        raise LogPathError(f"log file {path}: exists (not overwritten; give --overwrite to replace it)")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise LogPathError(f"log file {path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise LogPathError(f"log file {path}: not writable")


class McapLogger(LogSink):
    def __init__(
        self,
        path: str | Path,
        *,
        metadata: dict[str, dict[str, str]],
        attachments: list[tuple[str, str, bytes]],
        with_plant: bool,
        blocking: bool,
        batch_ticks: int = 100,
        max_queued_batches: int = 64,
        flush_interval_s: float = 0.5,
        chunk_size: int = 1024 * 1024,
        keep_columns: bool = False,
        live_socket: str | None = None,
        with_bus: bool = False,
    ):
        if batch_ticks < 1 or max_queued_batches < 1:
            raise ValueError("batch_ticks and max_queued_batches must be >= 1")
        if not 0 < flush_interval_s <= 1.0:
            raise ValueError("flush_interval_s must be in (0, 1]")
        self.path = Path(path)
        self.metadata = metadata
        self.attachments = attachments
        self.with_plant = with_plant
        self.blocking = blocking
        self.batch_ticks = batch_ticks
        self.n_slots = max_queued_batches
        self.flush_interval_s = flush_interval_s
        self.chunk_size = chunk_size
        self.keep_columns = keep_columns  # the writer hands back what it wrote (`ewbd run`'s step table)
        self.live_socket = live_socket
        self.with_bus = with_bus  # a bus backend: the raw frames go to /ewb/can
        self._frames = bytearray()  # the raw frames of the current batch
        self._frames_dropped = 0
        self.slot_size = max(SLOT_HEADER.size + batch_ticks * TICK_SIZE, 8192)
        self._buf = bytearray(batch_ticks * TICK_SIZE)
        self._polls = 0
        self._n = 0
        self._off = 0
        self._deadline = 0
        self._w = 0  # slots written
        self._lock = threading.Lock()
        self._started = False
        self._closed = False
        self._stats: LoggerStats | None = None
        self._ticks_dropped = 0
        self._batches_dropped = 0
        self._events_dropped = 0
        self._error: str | None = None
        self.fast_path = False

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        if self._started:
            raise RuntimeError("already started")
        path = self.path
        check_log_path(path)
        try:
            existed = path.exists()
            with open(path, "ab"):
                pass
        except OSError as e:
            raise LogPathError(f"cannot write log file {path}: {e.strerror or e}") from e
        if not os.access(path, os.W_OK):
            if not existed:
                path.unlink(missing_ok=True)
            raise LogPathError(f"cannot write log file {path}: permission denied")
        try:
            self._spawn()
        except BaseException:
            if not existed:
                try:
                    path.unlink()
                except OSError:
                    pass
            raise
        self._started = True
        self._deadline = time.monotonic_ns() + BATCH_MAX_AGE_NS
        atexit.register(_atexit_hook, weakref.ref(self))

    def _spawn(self) -> None:
        """The shared-memory ring, then the writer process (ewbd.mcaplog._spawn) configured with it."""
        shm_path = self._map_ring()
        try:
            try:
                wp = _spawn.take()
            except BaseException:
                self._unmap_ring()
                raise
            self._proc, self._db_fd = wp.proc, wp.doorbell_w
            self._status = Connection(wp.status_r, writable=False)
            ready = self._configure(wp, self._writer_config(shm_path))
        finally:
            os.unlink(shm_path)  # both sides have it mapped by now (or it is not needed)
        self.fast_path = bool(ready.get("fast_path"))

    def _map_ring(self) -> str:
        """The ring's shared memory, mapped here; its file's path (for the writer to map it too)."""
        size = shm_size(self.n_slots, self.slot_size)
        shm_dir = "/dev/shm" if os.path.isdir("/dev/shm") else None
        fd, shm_path = tempfile.mkstemp(prefix="ewbd-mcaplog-", dir=shm_dir)
        try:
            os.ftruncate(fd, size)
            self._mm = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        self._mv = memoryview(self._mm)
        return shm_path

    def _unmap_ring(self) -> None:
        self._mv.release()
        self._mm.close()

    def _writer_config(self, shm_path: str) -> dict:
        return {
            "path": str(self.path.absolute()),  # a writer started ahead may have started in another directory
            "shm_path": shm_path,
            "shm_size": len(self._mm),
            "n_slots": self.n_slots,
            "slot_size": self.slot_size,
            "metadata": self.metadata,
            "attachments": self.attachments,
            "with_plant": self.with_plant,
            "flush_interval_s": self.flush_interval_s,
            "chunk_size": self.chunk_size,
            "keep_columns": self.keep_columns,
            "lower_priority": not self.blocking,  # blocking = --fast: nothing to protect, the loop waits
            "live_socket": self.live_socket,  # the live view's datagram socket (ewbd/live.py), or None
            "with_bus": self.with_bus,
        }

    def _configure(self, wp: _spawn.WriterProcess, cfg: dict) -> dict:
        """Send the writer its configuration and wait for its ready report (else end it, LogPathError)."""
        proc = wp.proc
        try:
            wp.configure(cfg)
            if not self._status.poll(60.0):
                raise LogPathError("MCAP writer process did not start")
            try:
                msg = self._status.recv()
            except EOFError:
                proc.wait(5)
                msg = ("start_failed", f"writer process exited (code {proc.returncode})")
            if msg[0] != "ready":
                proc.wait(5)
                raise LogPathError(f"cannot start MCAP writer for {self.path}: {msg[1]}")
            return msg[1]
        except BaseException:
            os.close(self._db_fd)
            self._status.close()
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
            self._unmap_ring()
            raise

    # ------------------------------------------------------------------ hot path
    def log_tick(self, values: tuple) -> None:
        """Pack one tick (order = TICK_FIELDS) into the local batch. Loop thread only."""
        TICK_STRUCT.pack_into(self._buf, self._off, *values)
        self._off += TICK_SIZE
        self._n += 1
        if self._n >= self.batch_ticks or time.monotonic_ns() >= self._deadline:
            self._handover()

    def flush_pending(self) -> None:
        """Hand the partial batch over now (e.g. when the loop pauses). Loop thread only."""
        if self._n:
            self._handover()

    def log_frames(self, frames: bytes) -> None:
        """Raw bus frames (packed FRAME_STRUCT records), handed over with the tick batch. Loop thread only."""
        self._frames += frames

    def _handover_frames(self) -> None:
        """The batch's frames first (the writer keeps them before the ticks), in slots of whole frames."""
        data, step = bytes(self._frames), (self.slot_size - SLOT_HEADER.size) // FRAME_SIZE * FRAME_SIZE
        self._frames.clear()
        for off in range(0, len(data), step):
            part = data[off:off + step]
            if not self._publish(KIND_FRAMES, part):
                self._frames_dropped += len(part) // FRAME_SIZE

    def _handover(self) -> None:
        if self._frames:
            self._handover_frames()
        n, off = self._n, self._off
        self._n = 0
        self._off = 0
        self._deadline = time.monotonic_ns() + BATCH_MAX_AGE_NS
        if not self._publish(KIND_TICKS, memoryview(self._buf)[:off]):
            self._ticks_dropped += n
            self._batches_dropped += 1

    def _publish(self, kind: int, payload) -> bool:
        """Copy payload into a free slot and ring the doorbell. False = dropped."""
        if self._closed or not self._started:
            return False
        with self._lock:
            mm = self._mm
            while self._w - COUNT.unpack_from(mm, READ_COUNT_AT)[0] >= self.n_slots:
                if not self.blocking or self._writer_gone():
                    return False
                time.sleep(0.0002)
            off = HEADER + (self._w % self.n_slots) * self.slot_size
            ln = len(payload)
            SLOT_HEADER.pack_into(mm, off, kind, ln)
            start = off + SLOT_HEADER.size
            self._mv[start : start + ln] = payload
            self._w += 1
            COUNT.pack_into(mm, WRITE_COUNT_AT, self._w)
            try:
                os.write(self._db_fd, b"\x01")
            except OSError:  # writer died: nothing will consume it
                self._w -= 1
                return False
            return True

    def _writer_gone(self) -> bool:
        return self._proc.poll() is not None

    # ------------------------------------------------------------------ events / status
    def log_event(self, log_time_ns: int, level: int, name: str, message: str) -> None:
        payload = pack_event(log_time_ns, level, name, message, self.slot_size - SLOT_HEADER.size)
        if not self._publish(KIND_EVENT, payload):
            self._events_dropped += 1

    @property
    def dropped_ticks(self) -> int:
        return self._ticks_dropped

    @property
    def dropped_batches(self) -> int:
        return self._batches_dropped

    @property
    def writer_error(self) -> str | None:
        """Non-blocking: the writer's error message, or None while it is healthy."""
        if self._error is None and self._started:
            # the shared-memory error flag every call; whether the process still lives (a
            # waitpid system call) only every 64th: this is asked once per loop tick
            self._polls += 1
            if FLAG.unpack_from(self._mm, ERROR_FLAG_AT)[0] or ((self._polls & 63) == 0 and self._proc.poll() is not None):
                self._drain_status(0)
                if self._error is None and self._proc.poll() is not None and not self._closed:
                    self._error = f"writer process died (exit code {self._proc.returncode})"
        return self._error

    def _drain_status(self, timeout: float) -> dict | None:
        done = None
        try:
            while self._status.poll(timeout):
                msg = self._status.recv()
                if msg[0] == "error" and self._error is None:
                    self._error = msg[1]
                elif msg[0] == "done":
                    done = msg[1]
                    if msg[1].get("writer_error") and self._error is None:
                        self._error = msg[1]["writer_error"]
                    break
        except (EOFError, OSError):
            pass
        return done

    # ------------------------------------------------------------------ close
    def close(self, timeout: float = 60.0) -> LoggerStats:
        if self._stats is not None:
            return self._stats
        if not self._started:
            self._stats = LoggerStats()
            return self._stats
        self.flush_pending()
        with self._lock:
            self._closed = True
            os.close(self._db_fd)  # EOF -> writer drains the ring, finishes the file
        done = self._drain_status(timeout)
        try:
            self._proc.wait(timeout if done is not None else 1.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(5)
            if self._error is None:
                self._error = "writer process did not finish in time (killed)"
        if done is None and self._error is None:
            self._error = f"writer process ended without a report (exit code {self._proc.returncode})"
        done = done or {}
        self._status.close()
        self._mv.release()
        self._mm.close()
        self._stats = LoggerStats(
            ticks_logged=done.get("ticks_logged", 0),
            ticks_dropped=self._ticks_dropped + done.get("ticks_discarded", 0),
            batches_dropped=self._batches_dropped,
            events_logged=done.get("events_logged", 0),
            events_dropped=self._events_dropped + done.get("events_discarded", 0),
            bytes_written=done.get("bytes_written", 0),
            writer_error=self._error,
            fast_path=self.fast_path,
            live_dropped=done.get("live_dropped", 0),
            frames_logged=done.get("frames_logged", 0),
            frames_dropped=self._frames_dropped + done.get("frames_discarded", 0),
            log=self._kept_log(done.get("kept")),
        )
        return self._stats

    def _kept_log(self, kept: dict | None):
        if kept is None or self._error is not None:
            return None
        from .reader import log_from_columns
        return log_from_columns(kept["columns"], kept["events"], self.metadata, self.attachments, self.with_plant)

    def _atexit_close(self) -> None:
        if self._started and self._stats is None:
            try:
                self.close(timeout=10.0)
            except Exception:  # noqa: BLE001
                pass

    def __enter__(self) -> "McapLogger":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _atexit_hook(ref) -> None:
    obj = ref()
    if obj is not None:
        obj._atexit_close()
