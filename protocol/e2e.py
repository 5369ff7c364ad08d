"""AUTOSAR E2E Profile 1 (P01) as proxgate uses it (docs/protocol.md, "Integrity").

Protection (in ``codec``): CRC-8 with the SAE J1850 polynomial 0x1D as P01 computes it,
i.e. start value 0x00 and no final XOR (P01 calls Crc_CalculateCRC8 with start 0xFF and
IsFirstCall FALSE, which undoes the library's own 0xFF, and XORs the result with 0xFF
again), over the Data ID (mode BOTH: low byte, then high byte) and the frame's bytes
1..7; the CRC is byte 0, the 4-bit counter bits 8..11 (CounterOffset 8), running 0..14 and
wrapping to 0; 15 is never sent.

Check (this module): the receiver's state machine of P01's ``E2E_P01Check`` (AUTOSAR
SWS E2E Library, R4.0.3), run once per received frame (a receiver that calls it only
when a frame arrived: NewDataAvailable is always true here, so there is no NONEWDATA):

- ``MaxDeltaCounter`` grows by 1 at every call (up to 14), and is reset to
  ``max_delta_counter_init`` by every accepted frame;
- the first frame after ``reset`` (power-up, a board's reboot) is ``INITIAL``;
- ``delta = (counter - last valid counter) mod 15``: 1 is ``OK``; 0 is ``REPEATED``;
  2..MaxDeltaCounter is ``OK_SOME_LOST`` (``lost = delta - 1``); anything larger is
  ``WRONG_SEQUENCE`` and does not move the last valid counter (so a receiver resynchronises
  once MaxDeltaCounter has grown to the jump);
- a wrong CRC, and the counter value 15 (outside P01's range), are ``ERROR``.

OK, INITIAL and OK_SOME_LOST frames may be used; the others must not.
"""

from __future__ import annotations

COUNTER_MAX = 14
COUNTER_MODULO = COUNTER_MAX + 1
DELTA_MAX = 14  # MaxDeltaCounter saturates here (P01)

OK = "ok"
INITIAL = "initial"
REPEATED = "repeated"
OK_SOME_LOST = "ok_some_lost"
WRONG_SEQUENCE = "wrong_sequence"
ERROR = "error"
STATUSES = (OK, INITIAL, REPEATED, OK_SOME_LOST, WRONG_SEQUENCE, ERROR)
#: statuses whose frame may be used
USABLE = frozenset({OK, INITIAL, OK_SOME_LOST})


class P01Check:
    """The receiver state of one Data ID (one kind of frame of one board)."""

    __slots__ = ("max_delta_counter_init", "max_delta", "last", "lost", "status")

    def __init__(self, max_delta_counter_init: int = 2):
        if not 1 <= max_delta_counter_init <= DELTA_MAX:
            raise ValueError(f"max_delta_counter_init: expected 1..{DELTA_MAX}, got "
                             f"{max_delta_counter_init!r}")
        self.max_delta_counter_init = max_delta_counter_init
        self.reset()

    def reset(self) -> None:
        """Wait for the first frame again (P01's WaitForFirstData)."""
        self.max_delta = 0
        self.last: int | None = None
        self.lost = 0
        self.status = INITIAL

    def check(self, counter: int, crc_ok: bool = True) -> str:
        """One received frame's counter (and whether its CRC was right): its status."""
        if self.max_delta < DELTA_MAX:
            self.max_delta += 1
        if not crc_ok or not 0 <= counter <= COUNTER_MAX:
            self.status = ERROR
            return ERROR
        last = self.last
        if last is None:
            self.max_delta = self.max_delta_counter_init
            self.last = counter
            self.lost = 0
            self.status = INITIAL
            return INITIAL
        delta = (counter - last) % COUNTER_MODULO
        if delta == 1:
            st = OK
            self.lost = 0
        elif delta == 0:
            self.status = REPEATED
            return REPEATED
        elif delta <= self.max_delta:
            st = OK_SOME_LOST
            self.lost = delta - 1
        else:
            self.status = WRONG_SEQUENCE
            return WRONG_SEQUENCE
        self.max_delta = self.max_delta_counter_init
        self.last = counter
        self.status = st
        return st


def counter_next(counter: int) -> int:
    """The sender's next counter: 0..14, wrapping."""
    return (counter + 1) % COUNTER_MODULO
