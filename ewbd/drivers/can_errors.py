"""CAN error frames (``linux/can/error.h``) decoded into counters and the bus state.

Its own module because python-can's constants lack the error-frame classes and the
controller-status bits: they are copied here from the kernel header. python-can's
socketcan bus enables error frames itself (``CAN_RAW_ERR_FILTER = CAN_ERR_MASK``; its only
knob is ``ignore_rx_error_frames``); they bypass the ID filters in the kernel.
"""
from __future__ import annotations

from dataclasses import dataclass

# error class (can_id bits)
CAN_ERR_TX_TIMEOUT = 0x001   # TX timeout (by netdevice driver)
CAN_ERR_LOSTARB = 0x002      # lost arbitration    / data[0]
CAN_ERR_CRTL = 0x004         # controller problems / data[1]
CAN_ERR_PROT = 0x008         # protocol violations / data[2..3]
CAN_ERR_TRX = 0x010          # transceiver status  / data[4]
CAN_ERR_ACK = 0x020          # received no ACK on transmission
CAN_ERR_BUSOFF = 0x040       # bus off
CAN_ERR_BUSERROR = 0x080     # bus error (may flood!)
CAN_ERR_RESTARTED = 0x100    # controller restarted
CAN_ERR_CNT = 0x200          # TX error counter / data[6], RX error counter / data[7]
# data[1] (CAN_ERR_CRTL)
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

BUS_ERROR_ACTIVE = "error-active"
BUS_ERROR_WARNING = "error-warning"
BUS_ERROR_PASSIVE = "error-passive"
BUS_OFF = "bus-off"


@dataclass
class BusErrors:
    """What the error frames said: counters per class and the controller's state."""

    error_frames: int = 0
    bus_off: bool = False
    bus_off_events: int = 0
    bus_state: str = BUS_ERROR_ACTIVE
    tx_timeouts: int = 0
    lost_arbitration: int = 0
    controller_errors: int = 0
    rx_overflows: int = 0
    tx_overflows: int = 0
    protocol_violations: int = 0
    transceiver_errors: int = 0
    ack_errors: int = 0
    bus_errors: int = 0
    restarts: int = 0
    tx_error_counter: int | None = None
    rx_error_counter: int | None = None
    last_error_frame: tuple[int, bytes] | None = None

    def on_error_frame(self, error_class: int, data: bytes) -> None:
        """One error frame: its class (the can_id bits) and its 8 data bytes."""
        d = bytes(data) + bytes(8 - len(data)) if len(data) < 8 else bytes(data)
        self.error_frames += 1
        self.last_error_frame = (error_class, d)
        cls = error_class
        if cls & CAN_ERR_TX_TIMEOUT:
            self.tx_timeouts += 1
        if cls & CAN_ERR_LOSTARB:
            self.lost_arbitration += 1
        if cls & CAN_ERR_CRTL:
            self.controller_errors += 1
            c = d[1]
            if c & CAN_ERR_CRTL_RX_OVERFLOW:
                self.rx_overflows += 1
            if c & CAN_ERR_CRTL_TX_OVERFLOW:
                self.tx_overflows += 1
            if c & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                self.bus_state = BUS_ERROR_PASSIVE
            elif c & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
                self.bus_state = BUS_ERROR_WARNING
            elif c & CAN_ERR_CRTL_ACTIVE:
                self.bus_state = BUS_ERROR_ACTIVE
        if cls & CAN_ERR_PROT:
            self.protocol_violations += 1
        if cls & CAN_ERR_TRX:
            self.transceiver_errors += 1
        if cls & CAN_ERR_ACK:
            self.ack_errors += 1
        if cls & CAN_ERR_BUSERROR:
            self.bus_errors += 1
        if cls & CAN_ERR_CNT:
            self.tx_error_counter, self.rx_error_counter = d[6], d[7]
        if cls & CAN_ERR_BUSOFF:
            if not self.bus_off:
                self.bus_off_events += 1
            self.bus_off = True
            self.bus_state = BUS_OFF
        if cls & CAN_ERR_RESTARTED:
            self.restarts += 1
            self.bus_off = False
            self.bus_state = BUS_ERROR_ACTIVE
