"""The control socket: a Unix stream socket served by one thread (selectors, non-blocking).

Line-delimited JSON: one request object per line in, one reply object per line out, in
order (an empty line too gets an error reply). The handler (the daemon's: validate, hand to the loop through a bounded queue)
runs in the server thread and must not block: it returns the reply, or a
``concurrent.futures.Future`` of it that another thread (the loop) resolves. While a
client's reply is pending, its further lines wait (replies stay in order) and every other
client is served; a reply not resolved within ``reply_timeout_s`` is answered with an
error. So a stalled loop never stalls the server: an E-stop from another client is read
and flagged at once.

Nothing a client does can stall the server or another client:

* input is bounded: a line longer than ``max_line_bytes`` gets an error reply, then the
  connection is closed;
* output is bounded: a client whose unsent replies exceed ``max_reply_backlog_bytes``
  (it sends but never reads) is dropped;
* a client is served at most ``max_requests_per_round`` lines before the others get a
  turn, and the thread does at most ``max_requests_per_s`` requests in total: a flood
  costs the loop thread a bounded share of the GIL;
* a connection idle for ``client_timeout_s`` is closed; beyond ``max_clients`` a new
  connection gets one error line and is closed.

Creating the socket: a stale socket file (nobody accepting) is removed, a live one or a
non-socket at the path is an error. The socket is bound under a temporary name, given its
mode and group, put in the listening state, then renamed onto the path: it never exists
at the path with other permissions.
"""
from __future__ import annotations

import errno
import grp
import json
import os
import selectors
import socket
import stat
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass

from ewbd.errors import ConfigError

__all__ = ["ControlServer", "ControlSocketError", "ServerStats"]

_RECV = 65536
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
    throttled_rounds: int = 0  # rounds cut short by max_requests_per_s
    reply_timeouts: int = 0  # deferred replies not resolved within reply_timeout_s


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON")


def _dumps(obj: dict) -> bytes:
    return (json.dumps(obj, separators=(",", ":"), allow_nan=False, default=str) + "\n").encode()


class _Client:
    __slots__ = ("sock", "fd", "inbuf", "outbuf", "last_active", "closing", "events", "tail_error", "waiting")

    def __init__(self, sock: socket.socket, now: float):
        self.sock = sock
        self.fd = sock.fileno()
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.last_active = now
        self.closing = False  # no more reading: answer the complete lines, flush, then close
        self.events = selectors.EVENT_READ
        self.tail_error: bytes | None = None  # sent after the complete lines are answered
        self.waiting: tuple[Future, float, object] | None = None  # (reply, deadline, request id)


class ControlServer:
    def __init__(self, path: str, handler: Callable[[dict], "dict | Future"], *, mode: int = 0o660,
                 group: str | int | None = None,
                 max_clients: int = 64, max_line_bytes: int = 65536, client_timeout_s: float = 10.0,
                 max_reply_backlog_bytes: int = 1 << 20, max_requests_per_round: int = 32,
                 max_requests_per_s: float = 20000.0, reply_timeout_s: float = 2.0):
        self.path = os.fspath(path)
        self.handler = handler
        self.mode = mode
        self.group = group
        self.max_clients = max_clients
        self.max_line_bytes = max_line_bytes
        self.client_timeout_s = client_timeout_s
        self.max_reply_backlog_bytes = max_reply_backlog_bytes
        self.max_requests_per_round = max(1, max_requests_per_round)
        self.max_requests_per_s = max_requests_per_s
        self.reply_timeout_s = reply_timeout_s
        self.stats = ServerStats()
        self._waiting: dict[int, _Client] = {}  # clients with a deferred reply outstanding
        self._sel: selectors.BaseSelector | None = None
        self._lsock: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._clients: dict[int, _Client] = {}
        self._pending: deque[_Client] = deque()  # clients with complete lines not yet handled
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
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
        self._lsock = self._create()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._lsock, selectors.EVENT_READ, None)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._serve, name="ewbd-control", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        """Stop serving, close every connection, remove the socket file (if it is still ours)."""
        self._stopping.set()
        if self._wake_w is not None:
            try:
                self._wake_w.send(b"x")
            except OSError:
                pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
        self._unlink()
        if self._thread is None or not self._thread.is_alive():
            self._cleanup()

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

    def _cleanup(self) -> None:
        for c in list(self._clients.values()):
            self._close(c)
        for s in (self._lsock, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._lsock = self._wake_r = self._wake_w = None
        if self._sel is not None:
            self._sel.close()
            self._sel = None

    # ---------------------------------------------------------------- the thread
    def _serve(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001  (kept for the daemon to report)
            self.error = exc
        finally:
            self._stopping.set()

    def _loop(self) -> None:
        sel = self._sel
        budget = float(self.max_requests_per_round)
        last_refill = time.monotonic()
        last_sweep = last_refill
        sweep_every = min(1.0, max(0.05, self.client_timeout_s / 4))
        while not self._stopping.is_set():
            now = time.monotonic()
            if self.max_requests_per_s:
                budget = min(budget + (now - last_refill) * self.max_requests_per_s,
                             max(float(self.max_requests_per_round), self.max_requests_per_s / 100))
            last_refill = now
            if self._pending and budget >= 1:
                timeout = 0.0
            elif self._pending:  # throttled: wait for the budget to refill a little
                timeout = max(0.0005, (1 - budget) / self.max_requests_per_s)
            else:
                timeout = sweep_every
            if self._waiting:
                timeout = min(timeout, 0.05)  # deferred replies: resolved ones are woken, timeouts polled
            for key, events in sel.select(timeout):
                if key.data == "wake":
                    try:
                        self._wake_r.recv(64)
                    except OSError:
                        pass
                    continue
                if key.data is None:
                    self._accept()
                    continue
                c: _Client = key.data
                if c.fd not in self._clients:
                    continue
                if events & selectors.EVENT_WRITE:
                    self._flush(c)
                if events & selectors.EVENT_READ and c.fd in self._clients and not c.closing:
                    self._read(c)
            if self._waiting:
                self._collect_replies(time.monotonic())
            # handle complete lines, a few per client per round (fair), within the rate budget
            n = len(self._pending)
            for _ in range(n):
                if self.max_requests_per_s and budget < 1:
                    self.stats.throttled_rounds += 1
                    break
                c = self._pending.popleft()
                if c.fd not in self._clients or c.waiting is not None:
                    continue  # (a waiting client is pended again when its reply is in)
                done = self._handle_lines(c, int(min(self.max_requests_per_round, budget))
                                          if self.max_requests_per_s else self.max_requests_per_round)
                budget -= done
                if c.fd in self._clients:
                    if b"\n" in c.inbuf and c.waiting is None:
                        self._pending.append(c)
                    self._flush(c)
            now = time.monotonic()
            if now - last_sweep >= sweep_every:
                last_sweep = now
                for c in list(self._clients.values()):
                    if now - c.last_active > self.client_timeout_s:
                        self.stats.dropped_idle += 1
                        self._close(c)
        self._cleanup()

    def _accept(self) -> None:
        for _ in range(16):
            try:
                s, _ = self._lsock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM, errno.ECONNABORTED):
                    return  # retried at the next readiness
                raise
            s.setblocking(False)
            if len(self._clients) >= self.max_clients:
                self.stats.rejected_full += 1
                try:
                    s.send(_dumps({"ok": False, "error": f"too many clients ({self.max_clients}); try again later"}))
                except OSError:
                    pass
                s.close()
                continue
            c = _Client(s, time.monotonic())
            self._clients[c.fd] = c
            self._sel.register(s, selectors.EVENT_READ, c)
            self.stats.accepted += 1

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(_RECV)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(c)
            return
        if not data:  # the client closed (or shut down its sending side): answer its lines, then close
            c.closing = True
            self._flush(c)
            return
        c.last_active = time.monotonic()
        had_line = b"\n" in c.inbuf
        c.inbuf += data
        if not had_line and b"\n" in data:
            self._pending.append(c)
        # the unfinished last line must fit
        last_nl = c.inbuf.rfind(b"\n")
        if len(c.inbuf) - (last_nl + 1) > self.max_line_bytes:
            # answer the complete lines before it, then the error, then close
            self.stats.dropped_long_line += 1
            del c.inbuf[last_nl + 1:]
            c.tail_error = _dumps({"ok": False,
                                   "error": f"request line longer than {self.max_line_bytes} bytes; closing"})
            c.closing = True
            if not c.inbuf:
                c.outbuf += c.tail_error
                c.tail_error = None
        self._flush(c)  # (re)computes what to wait for: no reading while the input buffer is full

    def _collect_replies(self, now: float) -> None:
        for fd, c in list(self._waiting.items()):
            fut, deadline, rid = c.waiting
            if fut.done():
                try:
                    rep = fut.result()
                except Exception as exc:  # noqa: BLE001
                    rep = {"ok": False, "error": f"internal error: {type(exc).__name__}: {str(exc)[:200]}"}
            elif now >= deadline:
                self.stats.reply_timeouts += 1
                rep = {"ok": False, "error": f"the control loop did not answer within {self.reply_timeout_s:g} s"}
            else:
                continue
            del self._waiting[fd]
            c.waiting = None
            if fd not in self._clients:
                continue
            c.outbuf += self._encode(rep, rid)
            if b"\n" in c.inbuf:
                self._pending.append(c)
            if c.tail_error is not None and b"\n" not in c.inbuf:
                c.outbuf += c.tail_error
                c.tail_error = None
            self._flush(c)

    def _wake(self, _fut=None) -> None:
        w = self._wake_w
        if w is not None:
            try:
                w.send(b"r")
            except OSError:
                pass  # full (a wake-up is pending anyway) or closing

    def _handle_lines(self, c: _Client, limit: int) -> int:
        done = 0
        buf = c.inbuf
        start = 0
        while done < limit and c.waiting is None:
            nl = buf.find(b"\n", start)
            if nl < 0:
                break
            line = bytes(buf[start:nl])
            start = nl + 1
            if len(line) > self.max_line_bytes:
                c.outbuf += _dumps({"ok": False, "error": f"request line longer than {self.max_line_bytes} bytes"})
                self.stats.dropped_long_line += 1
                continue
            line = line.strip()
            done += 1
            if not line:  # answered like any bad request: every line gets exactly one reply
                self.stats.bad_requests += 1
                c.outbuf += _dumps({"ok": False, "error": "empty request line (expected one JSON object per line)"})
            else:
                rep = self._reply(line)
                if isinstance(rep, tuple):  # deferred: the rest of this client's lines wait for it
                    c.waiting = (rep[0], time.monotonic() + self.reply_timeout_s, rep[1])
                    self._waiting[c.fd] = c
                    rep[0].add_done_callback(self._wake)
                else:
                    c.outbuf += rep
            if len(c.outbuf) > self.max_reply_backlog_bytes:
                break
        del buf[:start]
        if c.tail_error is not None and b"\n" not in buf and c.waiting is None:
            c.outbuf += c.tail_error
            c.tail_error = None
        return done

    @staticmethod
    def _encode(rep: dict, rid: object) -> bytes:
        if not isinstance(rep, dict):
            rep = {"ok": False, "error": f"internal error: handler returned {type(rep).__name__}, not a dict"}
        if rid is not None and "id" not in rep and isinstance(rid, (str, int)) and not isinstance(rid, bool):
            rep = {**rep, "id": rid}
        return _dumps(rep)

    def _reply(self, line: bytes) -> "bytes | tuple[Future, object]":
        try:
            req = json.loads(line, parse_constant=_reject_constant)
        except (ValueError, RecursionError) as exc:
            self.stats.bad_requests += 1
            msg = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
            return _dumps({"ok": False, "error": f"malformed JSON: {msg}"})
        if not isinstance(req, dict):
            self.stats.bad_requests += 1
            return _dumps({"ok": False, "error": f"request must be a JSON object, got {type(req).__name__}"})
        self.stats.requests += 1
        rid = req.get("id")
        try:
            rep = self.handler(req)
            if isinstance(rep, Future):
                return rep, rid
            if not isinstance(rep, dict):
                raise TypeError(f"handler returned {type(rep).__name__}, not a dict")
            if rid is not None and "id" not in rep and isinstance(rid, (str, int)):
                rep = {**rep, "id": rid}
            return _dumps(rep)
        except Exception as exc:  # noqa: BLE001  (never into the server loop)
            self.stats.handler_errors += 1
            out = {"ok": False, "error": f"internal error: {type(exc).__name__}: {str(exc)[:200]}"}
            if isinstance(rid, (str, int)) and not isinstance(rid, bool):
                out["id"] = rid
            return _dumps(out)

    def _flush(self, c: _Client) -> None:
        if c.outbuf:
            try:
                n = c.sock.send(c.outbuf)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:  # EPIPE, ECONNRESET: gone
                self._close(c)
                return
            if n:
                del c.outbuf[:n]
                c.last_active = time.monotonic()
        if len(c.outbuf) > self.max_reply_backlog_bytes:
            self.stats.dropped_backlog += 1
            self._close(c)
            return
        if c.closing and not c.outbuf and b"\n" not in c.inbuf:
            self._close(c)
            return
        # backpressure: stop reading while a buffer's worth of input waits to be handled (the kernel
        # buffer fills and the client blocks); the selector never spins on data we do not read.
        # A client that never reads keeps being read until its reply backlog is full: dropped above.
        reading = not c.closing and len(c.inbuf) <= self.max_line_bytes
        want = (selectors.EVENT_READ if reading else 0) | (selectors.EVENT_WRITE if c.outbuf else 0)
        if want == 0:
            if c.events:
                self._sel.unregister(c.sock)
                c.events = 0
            return
        if c.events == 0:
            self._sel.register(c.sock, want, c)
            c.events = want
        elif want != c.events:
            c.events = want
            self._sel.modify(c.sock, want, c)

    def _close(self, c: _Client) -> None:
        if self._clients.pop(c.fd, None) is None:
            return
        self._waiting.pop(c.fd, None)
        if c.events:
            try:
                self._sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
        c.sock.close()
