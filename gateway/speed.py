"""Approach speed of the obstacle in front of one board (pure): an alpha-beta filter.

The filter tracks distance and its rate from the measured distances (irregular sample
times are fine: dt comes from the frames' receive stamps).  It is robust in the two ways
that matter here: a jump no moving object can make between two samples (a new object, a
board that comes back) restarts it instead of producing a speed spike, and a change of
calibration curve (human <-> metal) shifts its state by the same offset the distances
jumped, so the change does not read as motion.  No obstacle -> speed 0.
"""

from __future__ import annotations

#: Position gain; the rate gain follows Kalata's critically damped relation.
ALPHA = 0.4
#: Longest gap between samples (s) the filter bridges; longer -> restart.
MAX_GAP_S = 0.1
#: A residual larger than MAX_JUMP_MM + MAX_SPEED_MM_S * dt between two samples is a new
#: object (or a board that came back), not motion.
MAX_JUMP_MM = 20.0
MAX_SPEED_MM_S = 3000.0


class ApproachSpeed:
    """``update(t, d)`` -> approach speed in mm/s (> 0 approaching), 0 until it knows."""

    __slots__ = ("alpha", "beta", "max_gap_s", "max_jump_mm", "max_speed_mm_s", "_x", "_v",
                 "_t", "_n")

    def __init__(self, alpha: float = ALPHA, beta: float | None = None,
                 max_gap_s: float = MAX_GAP_S, max_jump_mm: float = MAX_JUMP_MM,
                 max_speed_mm_s: float = MAX_SPEED_MM_S):
        if not 0.0 < alpha < 1.0:
            raise ValueError("alpha must be in (0, 1)")
        self.alpha = alpha
        self.beta = alpha * alpha / (2.0 - alpha) if beta is None else beta
        if not 0.0 < self.beta < 2.0:
            raise ValueError("beta must be in (0, 2)")
        self.max_gap_s = max_gap_s
        self.max_jump_mm = max_jump_mm
        self.max_speed_mm_s = max_speed_mm_s
        self._x = 0.0
        self._v = 0.0
        self._t: float | None = None
        self._n = 0

    def reset(self) -> None:
        self._t = None
        self._v = 0.0
        self._n = 0

    def shift(self, delta_mm: float) -> None:
        """The distance scale moved by ``delta_mm`` (a new curve): move the state too."""
        self._x += delta_mm

    def update(self, t: float, d: float | None) -> float:
        if d is None:
            self._t = None
            self._v = 0.0
            self._n = 0
            return 0.0
        t0 = self._t
        if t0 is None or not 0.0 < t - t0 <= self.max_gap_s:
            if t0 is not None and t == t0:
                return -self._v if self._n >= 2 else 0.0
            self._x = d
            self._v = 0.0
            self._t = t
            self._n = 1
            return 0.0
        dt = t - t0
        xp = self._x + self._v * dt
        r = d - xp
        jump = self.max_jump_mm + self.max_speed_mm_s * dt
        if r > jump or r < -jump:
            self._x = d
            self._v = 0.0
            self._t = t
            self._n = 1
            return 0.0
        if self._n == 1:
            # two-point start: the rate from the first difference, then filter
            self._v = (d - self._x) / dt
            self._x = d
        else:
            self._x = xp + self.alpha * r
            self._v += self.beta * r / dt
        self._t = t
        self._n += 1
        return -self._v
