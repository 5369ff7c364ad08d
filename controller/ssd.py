"""Stopping distance: the approach speed from which the arm can still stop short of an
obstacle, as ISO/TS 15066 speed and separation monitoring (clause 5.5.4) sizes it.

ISO/TS 15066 eq. (1)-(4): the protective separation S_p = S_h + S_r + S_s + C + Z_d + Z_r,
with the person's travel S_h = v_h (T_r + T_s), the robot's during the reaction time
S_r = v_r T_r, its stopping distance S_s and the intrusion and uncertainty terms.  Here,
for a point of the arm approaching an obstacle at v (toward it) with the obstacle
approaching at v_h, a reaction time T_r (the loop's latency, below) and a braking
deceleration a (stopping time v / a, distance v^2 / 2a):

    v T_r + v^2 / 2a + v_h (T_r + v / a) <= s,   s = d - C

(C: the eq. 19 stop distance of the material, the gap kept at standstill, which also holds
the intrusion and position uncertainties of the sensing), so

    v <= a (-(T_r + v_h / a) + sqrt((T_r + v_h / a)^2 + 2 (s - v_h T_r) / a)),

0 when ``s - v_h T_r < 0`` (no approach at all: the obstacle alone closes the gap within
the reaction time; eq. 19's damper then demands a retreat).

Latency T_r (docs/controller.md, "Stopping distance", has the sources): sensor sample age
up to one period at 100 Hz (10 ms), CAN + gateway + zenoh under 1 ms (bench_gateway p99
0.6 ms, bench_e2e p99 3.7 ms frame to command including the tick wait), the control tick's
wait for its deadline up to one period at 125 Hz (8 ms) plus its compute (0.5 ms), and the
UR's command path (a speedj sent at one 125 Hz controller cycle acts from the next, and
the joint servo follows within another: 16 ms).  Sum 35.5 ms; ``LATENCY_S`` = 40 ms.

Deceleration: ``STOP_DECEL_M_S2`` = 2.5 m/s^2, half of Table I's 5 m/s^2 Cartesian limit,
which the controller's own braking (eq. 18 and the Cartesian acceleration limit) can
always give a point of the arm that moves at the speeds these bounds allow.
"""

from __future__ import annotations

import math

import numpy as np

from controller.kernels import njit

LATENCY_S = 0.040
STOP_DECEL_M_S2 = 2.5


@njit
def approach_limit(s: float, v_h: float, t_r: float, a: float) -> float:
    """The largest approach speed [m/s] from which a point ``s`` metres short of the
    separation it must keep can stop in time (module docstring); 0 when none can."""
    v_h = max(v_h, 0.0)
    rest = s - v_h * t_r
    if rest <= 0.0:
        return 0.0
    b = t_r + v_h / a
    return a * (math.sqrt(b * b + 2.0 * rest / a) - b)


def stopping_travel(v: float, v_h: float, t_r: float = LATENCY_S,
                    a: float = STOP_DECEL_M_S2) -> float:
    """How much a gap closes [m] when a point approaching at ``v`` is commanded to stop
    now, with the obstacle approaching at ``v_h`` (the left side of the inequality)."""
    v = max(v, 0.0)
    return v * t_r + v * v / (2.0 * a) + max(v_h, 0.0) * (t_r + v / a)


@njit
def limit_sensor_rows(h: np.ndarray, idx: np.ndarray, m: int, d_mm: np.ndarray,
                      metal: np.ndarray, app_m_s: np.ndarray, human_stop_mm: float,
                      metal_stop_mm: float, t_r: float, a: float) -> None:
    """Tighten eq. 19's rows ``h[:m]`` (row r for board ``idx[r]``) to the stopping
    bound: the sensor point may approach no faster than it can stop before the stop
    distance, given the obstacle's own approach speed."""
    for r in range(m):
        i = idx[r]
        ds = metal_stop_mm if metal[i] else human_stop_mm
        v = approach_limit((d_mm[i] - ds) / 1000.0, app_m_s[i], t_r, a)
        if v < h[r]:
            h[r] = v


def warm_up() -> None:
    approach_limit(0.1, 0.0, LATENCY_S, STOP_DECEL_M_S2)
    h = np.ones(1)
    limit_sensor_rows(h, np.zeros(1, dtype=np.int64), 1, np.ones(1) * 100.0,
                      np.zeros(1, dtype=np.bool_), np.zeros(1), 50.0, 20.0, LATENCY_S,
                      STOP_DECEL_M_S2)
