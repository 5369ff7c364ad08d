"""Readable reference implementations of the laws that the tick runs as kernels.

``controller/kernels.py`` writes each law's arithmetic as a compiled loop over
caller-owned buffers, fast but hard to read against the paper.  This module writes the
same laws the way the paper and docs/controller.md state them, in plain numpy with
keyword-only arguments and fresh return values; the tests check every kernel against
them (tests/test_laws.py).  Nothing here runs in the control loop.
"""

from __future__ import annotations

import numpy as np


def braking_bounds(*, q: np.ndarray, q_lower: np.ndarray, q_upper: np.ndarray,
                   qd_max: np.ndarray, a_max: np.ndarray | None = None, dt: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 15: the joint velocity box; 0 toward a limit at or past it.  With ``a_max``,
    toward a limit at distance s also at most sqrt(2 a s) - a dt / 2 (never below 0): the
    speed from which decelerating by a dt per tick stops the joint at the limit."""
    q = np.asarray(q, float)
    v = np.abs(np.asarray(qd_max, float))
    ub = np.where(q >= q_upper, 0.0, v)
    lb = np.where(q <= q_lower, 0.0, -v)
    if a_max is not None:
        a = np.broadcast_to(np.asarray(a_max, float), q.shape)
        s_up = np.maximum(np.asarray(q_upper, float) - q, 0.0)
        s_down = np.maximum(q - np.asarray(q_lower, float), 0.0)
        ub = np.minimum(ub, np.maximum(np.sqrt(2.0 * a * s_up) - a * dt / 2.0, 0.0))
        lb = np.maximum(lb, np.minimum(a * dt / 2.0 - np.sqrt(2.0 * a * s_down), 0.0))
    return lb, ub


def command_limits(*, q: np.ndarray, qd_prev: np.ndarray, qd: np.ndarray,
                   q_lower: np.ndarray, q_upper: np.ndarray, qd_max: np.ndarray,
                   a_max: np.ndarray, dt: float, J_tcp: np.ndarray | None = None,
                   dv_max: float = np.inf) -> np.ndarray:
    """The last stage of every tick: each joint's command clipped into eq. 15's box
    (``braking_bounds``), then into eq. 18's |qd - qd_prev| <= a dt (which wins if the
    two do not meet), then into the velocity limit; non-finite commands count as 0.
    Then, only if ``qd_prev`` itself lies in eq. 15's box (so the whole segment back to
    it does), the change is scaled toward ``qd_prev`` so that the TCP's velocity changes
    by at most ``dv_max``: |J_tcp (qd - qd_prev)| <= dv_max."""
    lb, ub = braking_bounds(q=q, q_lower=q_lower, q_upper=q_upper, qd_max=qd_max,
                            a_max=a_max, dt=dt)
    x = np.where(np.isfinite(qd), qd, 0.0)
    x = np.clip(x, lb, ub)
    step = np.abs(np.asarray(a_max, float)) * dt
    x = np.clip(x, qd_prev - step, qd_prev + step)
    v = np.abs(np.asarray(qd_max, float))
    x = np.clip(x, -v, v)
    if J_tcp is not None and np.isfinite(dv_max) and np.all((lb <= qd_prev)
                                                            & (qd_prev <= ub)):
        dv = float(np.linalg.norm(J_tcp @ (x - qd_prev)))
        if dv > dv_max:
            x = qd_prev + dv_max / dv * (x - qd_prev)
    return x
