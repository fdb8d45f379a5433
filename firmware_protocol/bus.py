"""Bus plumbing shared by both nodes (the bench PC's driver backend and the firmware-sim):
the interface check, opening a python-can bus with this node's kernel receive filters,
and sending DBC frames with their alive counters.

Kernel filters: on SocketCAN python-can installs ``can_filters`` in the kernel. If it
cannot, it falls back to filtering in ``recv()`` — and that emulation returns None from
``recv(timeout=0)`` at the first filtered frame, which would end a non-blocking drain
early. So after opening, a bus that is not kernel-filtered gets no filters at all and
the node drops unknown IDs itself (counted). python-can tells which through the private
``_is_filtered`` of its bus (no public API says it); it is read here only.
"""
from __future__ import annotations

import errno
import os
from typing import Any

from .codec import Protocol, get_protocol

_IFF_UP = 0x1


class BusUnavailable(Exception):
    """The CAN interface is missing, down or cannot be opened; ``str()`` is one line with
    the commands that fix it."""


def interface_hint(channel: str, bitrate: int) -> str:
    """The commands that create / bring up ``channel``."""
    if channel.startswith("vcan"):
        return f"ip link add dev {channel} type vcan && ip link set up {channel}"
    return f"ip link set {channel} up type can bitrate {bitrate}"


def check_interface(channel: str, bitrate: int, sys_class_net: str = "/sys/class/net") -> None:
    """Raise BusUnavailable when ``channel`` is missing or down."""
    sysdir = f"{sys_class_net}/{channel}"
    hint = interface_hint(channel, bitrate)
    if not os.path.isdir(sysdir):
        raise BusUnavailable(f"CAN interface {channel} does not exist; create it with: {hint}")
    try:
        with open(f"{sysdir}/flags") as f:
            flags = int(f.read().strip(), 16)
    except (OSError, ValueError):
        return  # cannot tell: let the bus try
    if not flags & _IFF_UP:
        raise BusUnavailable(f"CAN interface {channel} is down; bring it up with: {hint}")


def open_bus(node: str, channel: str, bitrate: int, interface: str = "socketcan",
             proto: Protocol | None = None, **bus_kwargs: Any) -> tuple[Any, bool]:
    """A python-can bus for ``node`` on ``channel``: (bus, kernel_filtered).

    On SocketCAN the interface is checked first and ``node``'s receive filters installed
    in the kernel; python-can's ``virtual`` interface (in-process tests) gets none (see the
    module docstring)."""
    import can  # lazy: the model backend never pays for python-can
    proto = proto or get_protocol()
    filters = None
    if interface == "socketcan":
        check_interface(channel, bitrate)
        filters = proto.can_filters(node)
    try:
        bus = can.Bus(interface=interface, channel=channel, can_filters=filters, **bus_kwargs)
    except (OSError, can.CanError) as exc:
        raise BusUnavailable(f"CAN interface {channel}: cannot open ({exc}); "
                             f"create it with: {interface_hint(channel, bitrate)}") from None
    kernel_filtered = bool(filters is not None and getattr(bus, "_is_filtered", False))
    if filters is not None and not kernel_filtered:
        bus.set_filters(None)
    return bus, kernel_filtered


class FrameSender:
    """Sends ``node``'s DBC frames on ``bus``, each with its own alive counter (advanced
    only when the frame was sent) and E2E CRC; never raises on a send failure (counted)."""

    def __init__(self, bus, node: str, proto: Protocol | None = None):
        import can
        self._can = can
        self.bus = bus
        self.proto = proto = proto or get_protocol()
        self.counters = {n: 0 for n in proto.tx_frames(node)}  # the next counter of each frame
        self._msgs = {n: can.Message(arbitration_id=proto.frame_id(n), is_extended_id=False,
                                     data=bytes(proto.spec(n).dlc)) for n in proto.tx_frames(node)}
        self.tx_frames = 0
        self.tx_errors = 0
        self.last_tx_error: str | None = None
        self.net_down = False  # the last send failed with ENETDOWN (the interface went down)
        self.on_sent = None  # called with each frame sent (the daemon logs the raw bus: ewbd/canlog.py)

    def send(self, name: str, signals: dict) -> bool:
        counter = self.counters[name]
        _, data = self.proto.encode(name, signals, counter)
        msg = self._msgs[name]
        msg.data = bytearray(data)
        try:
            self.bus.send(msg, timeout=0)
        except (self._can.CanError, OSError) as exc:
            self.tx_errors += 1
            self.last_tx_error = f"{name}: {exc}"
            self.net_down = errno.ENETDOWN in (getattr(exc, "error_code", None), getattr(exc, "errno", None))
            return False
        self.net_down = False
        self.counters[name] = (counter + 1) & 0x0F
        self.tx_frames += 1
        if self.on_sent is not None:
            self.on_sent(msg)
        return True

    def last_counter(self, name: str) -> int:
        """Alive counter of the ``name`` frame sent last."""
        return (self.counters[name] - 1) & 0x0F
