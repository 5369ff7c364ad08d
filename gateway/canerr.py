"""SocketCAN error frames: their class (linux/can/error.h), pure.

The kernel reports the CAN controller's troubles as error frames (``CAN_ERR_FLAG`` in the
id, the class bits in the rest of the id, details in the data bytes); the gateway's raw
socket subscribes to all of them (``CAN_RAW_ERR_FILTER``). ``classify`` names what one
frame says; ``BusState`` follows the controller's fault confinement state (ISO 11898-1
clause 12: error active, warning at 96 errors, error passive at 128, bus off at 256) as
the error frames report it.
"""

from __future__ import annotations

# linux/can/error.h: class bits of the error frame's id
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
# data[1] for CAN_ERR_CRTL
CAN_ERR_CRTL_RX_OVERFLOW = 0x01
CAN_ERR_CRTL_TX_OVERFLOW = 0x02
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40

_ID_CLASSES = ((CAN_ERR_TX_TIMEOUT, "tx_timeout"), (CAN_ERR_LOSTARB, "lost_arbitration"),
               (CAN_ERR_PROT, "protocol_violation"), (CAN_ERR_TRX, "transceiver"),
               (CAN_ERR_ACK, "no_ack"), (CAN_ERR_BUSOFF, "bus_off"),
               (CAN_ERR_BUSERROR, "bus_error"), (CAN_ERR_RESTARTED, "restarted"))
_CRTL_CLASSES = ((CAN_ERR_CRTL_RX_OVERFLOW, "controller_rx_overflow"),
                 (CAN_ERR_CRTL_TX_OVERFLOW, "controller_tx_overflow"),
                 (CAN_ERR_CRTL_RX_WARNING, "error_warning"),
                 (CAN_ERR_CRTL_TX_WARNING, "error_warning"),
                 (CAN_ERR_CRTL_RX_PASSIVE, "error_passive"),
                 (CAN_ERR_CRTL_TX_PASSIVE, "error_passive"),
                 (CAN_ERR_CRTL_ACTIVE, "error_active"))
#: every class ``classify`` can return
CLASSES = tuple(dict.fromkeys([n for _, n in _ID_CLASSES] + ["controller_problem"]
                              + [n for _, n in _CRTL_CLASSES]))
#: the controller's fault confinement states, in order of severity
BUS_STATES = ("error_active", "error_warning", "error_passive", "bus_off")


def classify(can_id: int, data: bytes | bytearray) -> list[str]:
    """The classes an error frame reports (``can_id`` without ``CAN_ERR_FLAG``)."""
    out = [name for bit, name in _ID_CLASSES if can_id & bit]
    if can_id & CAN_ERR_CRTL:
        out.append("controller_problem")
        d1 = data[1] if len(data) > 1 else 0
        out += [n for bit, n in _CRTL_CLASSES if d1 & bit and n not in out]
    return out


def error_counters(can_id: int, data: bytes | bytearray) -> tuple[int, int] | None:
    """(tx, rx) error counters when the frame carries them (``CAN_ERR_CNT``)."""
    if can_id & CAN_ERR_CNT and len(data) >= 8:
        return data[6], data[7]
    return None


def next_bus_state(state: str, classes: list[str]) -> str:
    """The fault confinement state after an error frame with ``classes``."""
    if "bus_off" in classes:
        return "bus_off"
    if "restarted" in classes or "error_active" in classes:
        return "error_active"
    if "error_passive" in classes:
        return "error_passive"
    if "error_warning" in classes and state != "error_passive":
        return "error_warning"
    return state
