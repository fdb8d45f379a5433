"""Live view: the log's channels over the Foxglove WebSocket protocol, with foxglove-sdk's server.

Where it runs, and why: the loop thread does the loop and nothing else. Every tick already
goes to the MCAP writer process; that process also hands each batch it receives (the same
packed tick records) and each event to the **live-view process** (``LiveView``), one
long-lived process per daemon, over a Unix datagram socket that it writes without ever
waiting (``ewbd.mcaplog.live_forward.LiveForward``: a full socket buffer or an absent live
view drops the batch and counts it). So the loop's only cost is the writer's, a stalled
client stalls nobody, and the server survives log rotation (``ewbd serve`` starts a writer
per file; each new writer sends to the same socket, the port never moves).

The live-view process encodes the ticks with the writer's own encoder (``TickEncoder``: the
same CDR bodies and ros2msg schemas as the file) and publishes them on the same channels
(``register_log_channels``: the file's list), so the shipped layout
(foxglove/ewbd-layout.json) works live unchanged. foxglove-sdk keeps a bounded backlog per
client (``message_backlog_size``) and drops the oldest messages of a client that does not
read; the loop never sees it.

Drops counted: batches and events the writer could not hand over (``live_dropped`` in the
logger's statistics); the live process reports what it published and how many clients it
served when it stops.

Control (``ewbd serve`` with service.live_control safe or full): the same server also offers
Foxglove services and parameters, each a client of the daemon's control socket
(ewbd/service/console.py, console_params.py): the live-view process holds no authority of its own.
With live_control off (the default) it advertises neither, as before.

Rule: this module takes only public names of ewbd.mcaplog; the datagram format is the sender's
(ewbd/mcaplog/live_forward.py).
"""
from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

from ewbd.errors import EwbdError
from ewbd.mcaplog.live_forward import KIND_EVENT, KIND_TICKS, MAX_DATAGRAM

#: the live process's receive buffer: ~1 s of ticks at 1 kHz with the plant (251 B per tick, records.TICK_SIZE)
RECV_BUFFER_BYTES = 256 * 1024
#: foxglove-sdk's per-client backlog (messages): ~0.25 s of the four tick topics at 1 kHz
CLIENT_BACKLOG_MESSAGES = 1024
START_TIMEOUT_S = 20.0
#: the live-view process's GIL switch interval with control on (as ewbd serve's own, for its server thread)
CONTROL_SWITCH_INTERVAL_S = 2e-4


class LiveViewError(EwbdError):
    """The live view cannot start (port in use, bad host)."""

    exit_code = 2


@dataclass
class LiveStats:
    url: str
    ticks_published: int = 0
    events_published: int = 0
    clients_seen: int = 0
    subscriptions: int = 0


@dataclass(frozen=True)
class LiveControl:
    """The console the live view serves (service.live_control safe or full) and the control socket
    it is a client of: its replies come within ``timeout_s``; a connection quiet for
    ``keepalive_s`` gets a status request (the server closes idle ones)."""

    mode: str
    socket: str
    timeout_s: float
    keepalive_s: float

    def args(self) -> list[str]:
        return ["--control", self.mode, "--control-socket", self.socket, "--control-timeout-s", repr(self.timeout_s),
                "--control-keepalive-s", repr(self.keepalive_s)]


class LiveView:
    """The daemon's handle on the live-view process: start it (the port bound, or LiveViewError),
    hand its socket path to every MCAP writer, stop it at the end (its statistics)."""

    def __init__(self, host: str, port: int, with_plant: bool, control: LiveControl | None = None):
        self.host, self.port, self.with_plant, self.control = host, port, with_plant, control
        self._dir = tempfile.mkdtemp(prefix="ewbd-live-")
        self.socket_path = str(Path(self._dir) / "ticks.sock")
        self._proc: subprocess.Popen | None = None
        self.url = ""

    def start(self) -> "LiveView":
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen(
            [sys.executable, "-P", "-m", "ewbd.live", "--socket", self.socket_path, "--host", self.host,
             "--port", str(self.port)] + (["--with-plant"] if self.with_plant else [])
            + (self.control.args() if self.control is not None else []),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, close_fds=True, text=True)
        ready, _, _ = select.select([self._proc.stdout], [], [], START_TIMEOUT_S)
        line = self._proc.stdout.readline() if ready else ""
        msg = json.loads(line) if line.startswith("{") else {"error": "the live-view process did not start"}
        if "error" in msg:
            self._kill()
            raise LiveViewError(f"live view on {self.host}:{self.port}: {msg['error']}")
        self.port, self.url = msg["port"], msg["url"]
        return self

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5)
        self._cleanup()

    def _cleanup(self) -> None:
        for p in (self.socket_path, self._dir):
            try:
                (os.unlink if p == self.socket_path else os.rmdir)(p)
            except OSError:
                pass

    def stop(self, timeout_s: float = 5.0) -> dict:
        """Stop the server (stdin closed); returns its statistics."""
        if self._proc is None:
            return {}
        stats: dict = {"url": self.url}
        try:
            out, _ = self._proc.communicate(timeout=timeout_s)  # closes its stdin: the stop signal
            for line in out.splitlines():
                if line.startswith("{"):
                    stats.update(json.loads(line))
        except subprocess.TimeoutExpired:
            self._kill()
            stats["error"] = "the live-view process did not stop in time (killed)"
        self._proc = None
        self._cleanup()
        return stats


# ---------------------------------------------------------------------------- the live-view process
def _foxglove_channel(ch):
    """A log channel (ewbd.mcaplog.schemas.ChannelDecl) on foxglove-sdk's server."""
    import foxglove
    return foxglove.Channel(ch.topic, message_encoding=ch.message_encoding,
                            schema=foxglove.Schema(name=ch.schema_name, encoding=ch.schema_encoding,
                                                   data=ch.schema_data))


def _listen(socket_path: str, host: str, port: int, stats: LiveStats, console=None, board=None):
    """The datagram socket bound and the WebSocket server started: (socket, server); raises if not.
    With a console: its services (and, with a board, the parameters) on the same server."""
    import foxglove

    class Listener(foxglove.ServerListener):
        def on_subscribe(self, client, channel) -> None:  # noqa: ARG002
            stats.subscriptions += 1

    class ParameterListener(Listener):  # foxglove-sdk calls these in its server's thread: they never wait
        def on_get_parameters(self, client, param_names, request_id=None):  # noqa: ARG002
            return _parameters(board.get(param_names))

        def on_set_parameters(self, client, parameters, request_id=None):  # noqa: ARG002
            return _parameters(board.set(client.id, [(p.name, p.get_value()) for p in parameters]))

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER_BYTES)
    sock.bind(socket_path)
    if console is None:
        server = foxglove.start_server(name="ewbd", host=host, port=port, server_listener=Listener(),
                                       message_backlog_size=CLIENT_BACKLOG_MESSAGES)
        return sock, server
    from foxglove.websocket import Capability, StatusLevel

    from ewbd.service.console import foxglove_services
    caps = [Capability.Services] + ([Capability.Parameters] if board is not None else [])
    server = foxglove.start_server(name="ewbd", host=host, port=port,
                                   server_listener=ParameterListener() if board is not None else Listener(),
                                   message_backlog_size=CLIENT_BACKLOG_MESSAGES, capabilities=caps,
                                   supported_encodings=["json"], services=foxglove_services(console))
    if board is not None:
        board.attach(lambda values: server.publish_parameter_values(_parameters(values)),
                     lambda text, status_id: server.publish_status(text, StatusLevel.Warning, id=status_id))
    return sock, server


def _parameters(values: dict) -> list:
    """Values as foxglove-sdk parameters (a float as float64, whole-valued ones too)."""
    from foxglove.websocket import Parameter
    return [Parameter(name, value=value) for name, value in values.items() if value is not None]


class _Publisher:
    """The log's channels on the server (registered on construction) and what publishes the
    datagrams on them: the ticks encoded by the writer's own encoder, the events as foxglove Log."""

    def __init__(self, with_plant: bool):
        from ewbd.mcaplog.encode import TickEncoder
        from ewbd.mcaplog.schemas import register_log_channels

        self.channels, self.events = register_log_channels(_foxglove_channel, with_plant)
        self.encoder = TickEncoder([(i, spec) for i, (_ch, spec) in enumerate(self.channels)])

    def run(self, sock: socket.socket, stats: LiveStats, stop: threading.Event) -> None:
        """Until ``stop``: each datagram received, published."""
        from ewbd.mcaplog.cdr import encode_log
        from ewbd.mcaplog.records import TICK_SIZE
        from ewbd.mcaplog.ring import unpack_event

        encoder, k = self.encoder, len(self.channels)
        sock.settimeout(0.2)
        while not stop.is_set():
            try:
                data = sock.recv(MAX_DATAGRAM + 16)
            except socket.timeout:
                continue
            kind, payload = data[:1], data[1:]
            if kind == KIND_TICKS and len(payload) % TICK_SIZE == 0 and payload:
                enc = encoder.encode(payload)
                log_t = enc.log_t
                for i, body in enumerate(encoder.bodies(enc)):
                    self.channels[i % k][0].log(body, log_time=int(log_t[i]))
                stats.ticks_published += enc.n_ticks
            elif kind == KIND_EVENT:
                t, level, name, msg = unpack_event(payload)
                self.events.log(encode_log(t, level, name, msg), log_time=t)
                stats.events_published += 1


def _start_console(control: LiveControl | None):
    """(console, board) of a live view with control (the daemon reached once: its status, and with
    the parameters their first values and bounds), or (None, None); raises ClientError."""
    if control is None:
        return None, None
    from ewbd.service.console import Console
    from ewbd.service.console_params import ParameterBoard

    # a call's handler takes the GIL back after each socket wait: at the default 5 ms switch interval,
    # behind the publisher thread, an E-stop took a median 18 ms from a Foxglove client instead of 5
    sys.setswitchinterval(CONTROL_SWITCH_INTERVAL_S)
    console = Console(control.mode, control.socket, control.timeout_s, control.keepalive_s)
    board = ParameterBoard(console) if control.mode == "full" else None
    # the E-stop's connection made now and kept: an E-stop never finds the server at max_clients
    console.links["urgent"].call({"cmd": "status"}, retry=True)
    if board is not None:
        board.poll()
    return console, board


def _console_threads(console, board, stop: threading.Event) -> None:
    """The console's own threads: the parameter polls and the keepalives; the sets."""
    if console is None:
        return
    from ewbd.service.client import ClientError
    from ewbd.service.console_params import POLL_PERIOD_S

    def background() -> None:
        while not stop.wait(POLL_PERIOD_S):
            try:
                if board is not None:
                    board.poll()
                console.keepalive()
            except ClientError:
                pass  # the daemon is going (it stops us next) or busy: the next poll tries again
    threading.Thread(target=background, name="ewbd-console", daemon=True).start()
    if board is not None:
        threading.Thread(target=board.run_sets, args=(stop,), name="ewbd-console-sets", daemon=True).start()


def _serve(socket_path: str, host: str, port: int, with_plant: bool, control: LiveControl | None = None) -> int:
    """The live-view process: listen (one JSON line to the parent: the port, or the error), publish
    until the parent closes our stdin, then one JSON line of statistics."""
    import foxglove  # noqa: F401  first: without foxglove-sdk the process fails here, before it listens

    from ewbd.loop.realtime import lower_priority

    # as the writer: a waking loop thread preempts us at once; a busy client costs the loop nothing
    priority_note = lower_priority()
    stats = LiveStats(url="")
    try:
        console, board = _start_console(control)
        sock, server = _listen(socket_path, host, port, stats, console, board)
    except Exception as exc:  # noqa: BLE001  one line to the parent
        print(json.dumps({"error": str(exc) or type(exc).__name__}), flush=True)
        return 2
    publisher = _Publisher(with_plant)
    stats.url = f"ws://{host}:{server.port}"
    print(json.dumps({"port": server.port, "url": stats.url, "priority": priority_note}), flush=True)
    stop = threading.Event()

    def watch_stdin() -> None:  # the parent closes our stdin to stop us (or dies)
        sys.stdin.read()
        stop.set()
    threading.Thread(target=watch_stdin, daemon=True).start()
    _console_threads(console, board, stop)
    publisher.run(sock, stats, stop)
    server.stop()
    sock.close()
    end = {"ticks_published": stats.ticks_published, "events_published": stats.events_published,
           "subscriptions": stats.subscriptions}
    if console is not None:
        console.close()
        end.update(control_calls=console.log.calls, control_refused=console.log.refused)
    print(json.dumps(end), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="ewbd.live", description="the live-view process (started by ewbd run/serve)")
    p.add_argument("--socket", required=True)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--with-plant", action="store_true")
    p.add_argument("--control", choices=("safe", "full"), help="serve the console (service.live_control)")
    p.add_argument("--control-socket", help="the daemon's control socket")
    p.add_argument("--control-timeout-s", type=float, default=4.0)
    p.add_argument("--control-keepalive-s", type=float, default=3.0)
    a = p.parse_args(argv)
    if a.control is not None and not a.control_socket:
        p.error("--control needs --control-socket")
    control = None if a.control is None else LiveControl(a.control, a.control_socket, a.control_timeout_s,
                                                         a.control_keepalive_s)
    return _serve(a.socket, a.host, a.port, a.with_plant, control)


if __name__ == "__main__":
    sys.exit(main())
