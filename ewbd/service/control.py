"""The control socket: a Unix stream socket served by one thread running asyncio.

Line-delimited JSON: one request object per line in, one reply object per line out, in
order (an empty line too gets an error reply). asyncio's stream server gives the line
limit, the buffering and the timeouts; what is ewbd's own is the protocol, the handler
and the request budget that protects the control loop:

* the handler (the daemon's: validate, hand to the loop through a bounded queue) runs in
  the server thread and never blocks: it returns the reply, or a
  ``concurrent.futures.Future`` of it that another thread (the loop) resolves; a reply not
  resolved within ``reply_timeout_s`` is answered with an error. So a stalled loop never
  stalls the server: an E-stop from another client is read and flagged at once;
* input is bounded: a line longer than ``max_line_bytes`` gets an error reply, then the
  connection is closed;
* output is bounded: a client whose unsent replies exceed ``max_reply_backlog_bytes``
  (it sends but never reads) is dropped;
* all clients together get at most ``max_requests_per_s`` requests handled (a token
  bucket): a flood costs the loop thread a bounded share of the GIL; each client's lines
  are handled in order, the clients take turns. The ``urgent`` commands (E-stop, disarm)
  take from a bucket of their own, of the same size: a flood of other requests never
  makes them wait;
* a connection idle for ``client_timeout_s`` is closed; beyond ``max_clients`` a new
  connection gets one error line and is closed.

Creating the socket: a stale socket file (nobody accepting) is removed, a live one or a
non-socket at the path is an error. The socket is bound under a temporary name, given its
mode and group, put in the listening state, then renamed onto the path: it never exists
at the path with other permissions.
"""
from __future__ import annotations

import asyncio
import errno
import grp
import json
import os
import socket
import stat
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass

from ewbd.errors import ConfigError

__all__ = ["ControlServer", "ControlSocketError", "ServerStats"]

_UNIX_PATH_MAX = 107


class ControlSocketError(ConfigError):
    """The control socket cannot be created (path, permissions, group, another server)."""


@dataclass
class ServerStats:
    accepted: int = 0
    rejected_full: int = 0  # connections refused because max_clients were connected
    requests: int = 0  # lines handed to the handler
    bad_requests: int = 0  # malformed JSON / not an object: answered without the handler
    handler_errors: int = 0  # the handler raised or returned a non-object
    dropped_long_line: int = 0
    dropped_backlog: int = 0
    dropped_idle: int = 0
    throttled: int = 0  # requests that waited for the budget (max_requests_per_s)
    reply_timeouts: int = 0  # deferred replies not resolved within reply_timeout_s


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


def _dumps(obj: dict) -> bytes:
    return (json.dumps(obj, separators=(",", ":"), allow_nan=False, default=str) + "\n").encode()


class _Budget:
    """A token bucket: at most ``rate_per_s`` requests per second over all clients, bursts of ``burst``."""

    def __init__(self, rate_per_s: float, burst: float):
        self.rate, self.burst = rate_per_s, burst
        self.tokens, self.t = burst, time.monotonic()

    async def take(self, stats: "ServerStats") -> None:
        while True:
            now = time.monotonic()
            self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
            self.t = now
            if self.tokens >= 1.0:
                self.tokens -= 1.0
                return
            stats.throttled += 1
            await asyncio.sleep((1.0 - self.tokens) / self.rate)


class ControlServer:
    def __init__(self, path: str, handler: Callable[[dict], "dict | Future"], *, mode: int = 0o660,
                 group: str | int | None = None, max_clients: int = 64, max_line_bytes: int = 65536,
                 client_timeout_s: float = 10.0, max_reply_backlog_bytes: int = 1 << 20,
                 max_requests_per_round: int = 32, max_requests_per_s: float = 20000.0,
                 reply_timeout_s: float = 2.0, urgent: frozenset[str] = frozenset()):
        self.path = os.fspath(path)
        self.handler = handler
        self.mode = mode
        self.group = group
        self.max_clients = max_clients
        self.max_line_bytes = max_line_bytes
        self.client_timeout_s = client_timeout_s
        self.max_reply_backlog_bytes = max_reply_backlog_bytes
        self.max_requests_per_s = max_requests_per_s
        # bursts: a round's worth, or 10 ms of the rate
        burst = max(float(max_requests_per_round), max_requests_per_s / 100)
        self._budget = _Budget(max_requests_per_s, burst)
        self.urgent = urgent  # the "cmd"s that take from the urgent bucket
        self._urgent_budget = _Budget(max_requests_per_s, burst)
        self.reply_timeout_s = reply_timeout_s
        self.stats = ServerStats()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_evt: asyncio.Event | None = None
        self._started = threading.Event()
        self._clients: set[asyncio.Task] = set()
        self._inode: tuple[int, int] | None = None
        self.error: BaseException | None = None  # the server thread died of this (never expected)

    @property
    def address(self) -> str:
        return self.path

    @property
    def clients(self) -> int:
        return len(self._clients)

    # ---------------------------------------------------------------- socket creation
    def _gid(self) -> int:
        g = self.group
        if g is None:
            return -1
        if isinstance(g, int) or (isinstance(g, str) and g.isdigit()):
            return int(g)
        try:
            return grp.getgrnam(g).gr_gid
        except KeyError:
            raise ControlSocketError(f"control socket {self.path}: group {g!r} does not exist") from None

    def _remove_stale(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        except OSError as exc:
            raise ControlSocketError(f"control socket {self.path}: {exc.strerror}") from None
        if not stat.S_ISSOCK(st.st_mode):
            raise ControlSocketError(f"control socket {self.path}: exists and is not a socket (not removed)")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(0.5)
        try:
            probe.connect(self.path)
        except (ConnectionRefusedError, FileNotFoundError):
            pass  # nobody accepts: stale
        except OSError as exc:
            if exc.errno not in (errno.ECONNREFUSED, errno.ENOENT):
                raise ControlSocketError(f"control socket {self.path}: cannot probe ({exc.strerror})") from None
        else:
            raise ControlSocketError(f"control socket {self.path}: another server is listening on it")
        finally:
            probe.close()
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass

    def _create(self) -> socket.socket:
        if len(os.fsencode(self.path)) > _UNIX_PATH_MAX - 12:
            raise ControlSocketError(f"control socket {self.path}: path too long for a Unix socket "
                                     f"(at most {_UNIX_PATH_MAX - 12} bytes here)")
        d = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(d):
            raise ControlSocketError(f"control socket {self.path}: directory {d} does not exist")
        gid = self._gid()
        self._remove_stale()
        tmp = os.path.join(d, f".{os.path.basename(self.path)}.{os.getpid()}.tmp")[: _UNIX_PATH_MAX]
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            try:
                s.bind(tmp)
            except OSError as exc:
                raise ControlSocketError(f"control socket {self.path}: cannot create ({exc.strerror})") from None
            try:
                os.chmod(tmp, self.mode)
                if gid != -1:
                    try:
                        os.chown(tmp, -1, gid)
                    except PermissionError:
                        raise ControlSocketError(
                            f"control socket {self.path}: cannot give it group {self.group!r} "
                            "(the daemon must be a member of the group, e.g. SupplementaryGroups=)") from None
                s.listen(min(self.max_clients, socket.SOMAXCONN))
                s.setblocking(False)
                os.rename(tmp, self.path)
            except BaseException:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
                raise
        except BaseException:
            s.close()
            raise
        st = os.stat(self.path)
        self._inode = (st.st_dev, st.st_ino)
        return s

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> "ControlServer":
        if self._thread is not None:
            raise RuntimeError("ControlServer already started")
        lsock = self._create()
        self._thread = threading.Thread(target=self._serve, args=(lsock,), name="ewbd-control", daemon=True)
        self._thread.start()
        self._started.wait(10.0)
        if self.error is not None:
            raise self.error
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop serving, close every connection, remove the socket file (if it is still ours)."""
        loop, evt = self._loop, self._stop_evt
        if loop is not None and evt is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(evt.set)
            except RuntimeError:
                pass  # the loop has just closed
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        self._unlink()

    def __enter__(self) -> "ControlServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _unlink(self) -> None:
        if self._inode is None:
            return
        try:
            st = os.stat(self.path)
            if (st.st_dev, st.st_ino) == self._inode:
                os.unlink(self.path)
        except OSError:
            pass
        self._inode = None

    # ---------------------------------------------------------------- the thread
    def _serve(self, lsock: socket.socket) -> None:
        try:
            asyncio.run(self._main(lsock))
        except BaseException as exc:  # noqa: BLE001  (kept for the daemon to report)
            self.error = exc
        finally:
            self._started.set()

    async def _main(self, lsock: socket.socket) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop_evt = asyncio.Event()
        # the limit: a line of max_line_bytes plus its newline
        server = await asyncio.start_unix_server(self._client, sock=lsock, limit=self.max_line_bytes + 1)
        self._started.set()
        try:
            await self._stop_evt.wait()
        finally:
            server.close()
            for t in list(self._clients):
                t.cancel()
            if self._clients:
                await asyncio.gather(*self._clients, return_exceptions=True)
            await server.wait_closed()

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        transport = writer.transport
        if len(self._clients) >= self.max_clients:
            self.stats.rejected_full += 1
            writer.write(_dumps({"ok": False, "error": f"too many clients ({self.max_clients}); try again later"}))
            await self._close(writer)
            return
        task = asyncio.current_task()
        self._clients.add(task)
        self.stats.accepted += 1
        # replies are never awaited (drain): the backlog is checked after each one instead
        transport.set_write_buffer_limits(high=self.max_reply_backlog_bytes + 1)
        try:
            while True:
                try:
                    line = await asyncio.wait_for(reader.readuntil(b"\n"), self.client_timeout_s)
                except asyncio.TimeoutError:
                    self.stats.dropped_idle += 1
                    break
                except asyncio.IncompleteReadError:
                    break  # the client closed: its complete lines are answered
                except asyncio.LimitOverrunError:
                    self.stats.dropped_long_line += 1
                    writer.write(_dumps({"ok": False, "error": f"request line longer than "
                                                               f"{self.max_line_bytes} bytes; closing"}))
                    break
                except (ConnectionError, OSError):
                    break
                writer.write(await self._reply(line.strip()))
                if transport.get_write_buffer_size() > self.max_reply_backlog_bytes:
                    self.stats.dropped_backlog += 1  # it sends but never reads
                    transport.abort()
                    return
        except asyncio.CancelledError:
            pass
        finally:
            self._clients.discard(task)
            await self._close(writer)

    @staticmethod
    async def _close(writer: asyncio.StreamWriter) -> None:
        try:
            writer.close()
            await asyncio.wait_for(writer.wait_closed(), 1.0)
        except (asyncio.TimeoutError, ConnectionError, OSError, asyncio.CancelledError):
            writer.transport.abort()

    async def _reply(self, line: bytes) -> bytes:
        """The reply line to one request line."""
        if not line:  # answered like any bad request: every line gets exactly one reply
            self.stats.bad_requests += 1
            return _dumps({"ok": False, "error": "empty request line (expected one JSON object per line)"})
        try:
            req = json.loads(line, parse_constant=_reject_constant)
        except (ValueError, RecursionError) as exc:
            self.stats.bad_requests += 1
            msg = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
            return _dumps({"ok": False, "error": f"malformed JSON: {msg}"})
        if not isinstance(req, dict):
            self.stats.bad_requests += 1
            return _dumps({"ok": False, "error": f"request must be a JSON object, got {type(req).__name__}"})
        cmd = req.get("cmd")
        urgent = isinstance(cmd, str) and cmd in self.urgent  # (a list is no set member: it raises)
        await (self._urgent_budget if urgent else self._budget).take(self.stats)
        self.stats.requests += 1
        rid = req.get("id")
        try:
            rep = self.handler(req)
            if isinstance(rep, Future):
                try:  # shielded: a late answer lands in the (then forgotten) future, not in the loop
                    rep = await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(rep)), self.reply_timeout_s)
                except asyncio.TimeoutError:
                    self.stats.reply_timeouts += 1
                    rep = {"ok": False, "error": f"the control loop did not answer within {self.reply_timeout_s:g} s"}
            if not isinstance(rep, dict):
                raise TypeError(f"handler returned {type(rep).__name__}, not a dict")
        except Exception as exc:  # noqa: BLE001  (never into the server loop)
            self.stats.handler_errors += 1
            rep = {"ok": False, "error": f"internal error: {type(exc).__name__}: {str(exc)[:200]}"}
        if isinstance(rid, (str, int)) and not isinstance(rid, bool) and "id" not in rep:
            rep = {**rep, "id": rid}
        return _dumps(rep)
