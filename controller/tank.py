"""Energy tank for variable stiffness (paper eqs. 7-12), in discrete time.

Tank state ``e_t`` with energy ``T = e_t^2 / 2`` (eq. 7), kept in ``[t_min, t_max]``.
Per control tick (eq. 8 integrated over the tick):

* the energy the admittance's damper dissipated during the last tick,
  ``dt * xdot~^T D xdot~`` (see below), is stored while ``T < t_max`` (``sigma`` of eq. 9),
  clamped so that ``T`` never exceeds ``t_max``;
* a stiffness change ``dK`` changes the spring's stored energy by
  ``1/2 x~^T dK x~`` (eq. 5's ``1/2 x~^T Kdot x~`` integrated).  An increase is paid from the
  tank (``gamma = 1``); the largest part of the increase the tank can pay while staying
  at or above ``t_min`` is applied, and this is decided *before* the new stiffness is
  applied, never corrected a tick late.  A decrease returns its energy to the tank when
  ``sigma = 1`` (``gamma = sigma``, eq. 9), again clamped at ``t_max``.

Eqs. 8 and 10 write the stored term as ``sigma x~^T D xdot~``; the power a damper
dissipates is ``xdot~^T D xdot~`` (it is what eq. 6 subtracts from ``Vdot``, and only with it
does eq. 12 reduce to ``Wdot <= xdot~^T F_ext``), so that is what is stored here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(slots=True)
class TankStep:
    """What one tick did to the tank."""

    energy: float        # T after the tick [J]
    stored: float        # dissipated energy put in this tick [J] (>= 0)
    paid: float          # energy drawn for a stiffness increase [J] (>= 0)
    returned: float      # energy put back by a stiffness decrease [J] (>= 0)
    k: float             # stiffness applied from now on
    k_requested: float   # the stiffness that was asked for
    sigma: float         # eq. 9 (1 while the tank can store)
    gamma: float         # eq. 9
    limited: bool        # the increase was clamped to what the tank could pay


class EnergyTank:
    """Energy tank of eqs. 7-12; ``energy`` is ``T(e_t)`` in joules."""

    def __init__(self, t_min: float, t_max: float, t_init: float) -> None:
        for name, v in (("t_min", t_min), ("t_max", t_max), ("t_init", t_init)):
            if not math.isfinite(v) or v <= 0.0:
                raise ValueError(f"{name} must be a positive finite energy, got {v!r}")
        if not t_min < t_max:
            raise ValueError(f"t_min ({t_min}) must be below t_max ({t_max})")
        if not t_min <= t_init <= t_max:
            raise ValueError(f"t_init ({t_init}) must lie in [{t_min}, {t_max}]")
        self.t_min = float(t_min)
        self.t_max = float(t_max)
        self.energy = float(t_init)

    @property
    def state(self) -> float:
        """Tank state ``e_t`` (eq. 7: ``T = e_t^2 / 2``)."""
        return math.sqrt(2.0 * self.energy)

    @property
    def sigma(self) -> float:
        """Eq. 9: 1 while the tank is below its maximum, else 0."""
        return 1.0 if self.energy < self.t_max else 0.0

    def store(self, dissipated_j: float) -> float:
        """Store dissipated energy (eq. 8's first term), clamped at ``t_max``; returns it."""
        if not math.isfinite(dissipated_j):
            raise ValueError(f"dissipated energy must be finite, got {dissipated_j!r}")
        put = min(max(dissipated_j, 0.0), self.t_max - self.energy) * self.sigma
        self.energy = min(self.energy + put, self.t_max)
        return put

    def pay_stiffness(self, k_current: float, k_desired: float,
                      x_tilde_sq: float) -> tuple[float, float, float, float, bool]:
        """Decide the stiffness to apply next (eq. 8's second term), before applying it.

        ``x_tilde_sq`` is ``|x~|^2`` at the current state.  Returns ``(k, paid, returned,
        gamma, limited)``.
        """
        if not (math.isfinite(k_current) and math.isfinite(k_desired)
                and math.isfinite(x_tilde_sq)):
            raise ValueError("stiffness and x~ must be finite")
        dk = k_desired - k_current
        need = 0.5 * dk * max(x_tilde_sq, 0.0)  # 1/2 x~^T dK x~
        if dk > 0.0:
            gamma = 1.0
            avail = max(self.energy - self.t_min, 0.0)
            if need <= avail:
                self.energy -= need
                return k_desired, need, 0.0, gamma, False
            # Largest increase the tank can pay: 1/2 dk' |x~|^2 = avail.
            dk_ok = 2.0 * avail / x_tilde_sq
            self.energy = self.t_min
            return k_current + dk_ok, avail, 0.0, gamma, True
        gamma = self.sigma
        back = min(-need * gamma, self.t_max - self.energy)
        self.energy = min(self.energy + back, self.t_max)
        return k_desired, 0.0, back, gamma, False

    def step(self, k_current: float, k_desired: float, x_tilde_sq: float,
             dissipated_j: float) -> TankStep:
        """One tick at a tick boundary: store the energy the damper dissipated over the
        tick that just ended, then pay for the stiffness of the tick that starts.
        """
        sigma = self.sigma
        stored = self.store(dissipated_j)
        k, paid, returned, gamma, limited = self.pay_stiffness(k_current, k_desired,
                                                                x_tilde_sq)
        return TankStep(self.energy, stored, paid, returned, k, k_desired, sigma, gamma,
                        limited)
