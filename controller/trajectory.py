"""Reference trajectory: the equilibrium ``x0(t)`` of the admittance (eq. 2).

Straight segments in joint space between the config's waypoints, each from rest to rest
(as UR ``movej`` does, the paper's "predefined poses ... using joint trajectory
planning"), with an optional dwell at each waypoint.  Each segment ``q(s) = q_a + s (q_b -
q_a)``, ``s in [0, 1]``, is timed by a time-optimal-style forward/backward pass over a
sampled path so that, at every sample and so between samples too:

* the TCP speed ``|dx/ds| sdot`` stays at or below ``max_tcp_speed`` (the chord slopes
  of the sampled TCP path bound both ends of each sample interval),
* every joint stays within ``joint_speed_fraction * qd_max`` and
  ``joint_accel_fraction * qdd_max`` (head-room for the avoidance motion),
* the TCP's tangential acceleration ``|dx/ds| sddot`` stays within ``max_tcp_accel``.

The path is tabulated once: joint values are exact (linear in ``s``); the positions of
the tracked points (the TCP and the sensor points, from ``points_fn``) are interpolated
linearly between samples, with their velocities ``dp/ds * sdot``.  ``sample(t)`` is a
table lookup, cheap enough for every control tick.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

JOINT_SPEED_FRACTION = 0.5
JOINT_ACCEL_FRACTION = 0.5
MIN_SEGMENT_SAMPLES = 16
SAMPLE_STEP_RAD = 0.02   # at most this much joint motion between two path samples
# A waypoint closer than this to the previous one (every joint) is already reached: no
# segment, no dwell.  A held arm drifts by about 1e-5 rad while the controller waits for
# its inputs; a segment of that drift used to add a whole dwell before the task started.
AT_WAYPOINT_RAD = 1e-4


@dataclass(slots=True)
class RefSample:
    """The reference at one instant."""

    t: float
    q: np.ndarray          # (6,)
    qd: np.ndarray         # (6,)
    qdd: np.ndarray        # (6,)
    points: np.ndarray     # (P, 3) tracked points; row 0 is the TCP
    points_vel: np.ndarray  # (P, 3)
    segment: int
    done: bool


@dataclass
class _Segment:
    q_a: np.ndarray
    dq: np.ndarray          # q_b - q_a (zero for a dwell)
    t0: float
    t_knots: np.ndarray     # (N+1,) times of the samples, from 0
    s_knots: np.ndarray     # (N+1,)
    sd_knots: np.ndarray    # (N+1,)
    sdd: np.ndarray         # (N,) constant path acceleration per interval
    pts: np.ndarray         # (N+1, P, 3)
    dpts: np.ndarray        # (N, P, 3) dp/ds per interval

    def __post_init__(self) -> None:
        # Python lists for the per-tick lookups (bisect on a list beats numpy's
        # searchsorted on small arrays, scalar reads too).
        self.t_list = self.t_knots.tolist()
        self.s_list = self.s_knots.tolist()
        self.sd_list = self.sd_knots.tolist()
        self.sdd_list = self.sdd.tolist()
        self.dpts_list = [x for x in self.dpts]
        self.pts_diff = np.diff(self.pts, axis=0)

    @property
    def duration(self) -> float:
        return float(self.t_knots[-1])


class JointTrajectory:
    """Rest-to-rest joint-space trajectory through waypoints, TCP speed bounded."""

    def __init__(self, waypoints: Sequence[Sequence[float]],
                 points_fn: Callable[[np.ndarray], np.ndarray],
                 max_tcp_speed: float, qd_max: Sequence[float],
                 qdd_max: float | Sequence[float], max_tcp_accel: float,
                 dwell_s: float = 0.0) -> None:
        """``points_fn(q) -> (P, 3)`` world positions of the tracked points, row 0 = TCP."""
        wps = np.asarray(waypoints, dtype=float)
        if wps.ndim != 2 or wps.shape[0] < 1 or wps.shape[1] != 6:
            raise ValueError("waypoints must be a list of 6-joint vectors")
        if not np.all(np.isfinite(wps)):
            raise ValueError("waypoints must be finite")
        if not (max_tcp_speed > 0 and max_tcp_accel > 0 and dwell_s >= 0):
            raise ValueError("max_tcp_speed and max_tcp_accel must be > 0, dwell_s >= 0")
        self.qd_max = np.broadcast_to(np.asarray(qd_max, float), (6,)).copy()
        self.qdd_max = np.broadcast_to(np.asarray(qdd_max, float), (6,)).copy()
        if np.any(self.qd_max <= 0) or np.any(self.qdd_max <= 0):
            raise ValueError("qd_max and qdd_max must be > 0")
        self.waypoints = wps
        self.max_tcp_speed = float(max_tcp_speed)
        self.max_tcp_accel = float(max_tcp_accel)
        self.dwell_s = float(dwell_s)
        self._points_fn = points_fn
        self._segments: list[_Segment] = []
        t = 0.0
        arrivals = [0.0]  # when the reference reaches each waypoint
        for i in range(len(wps) - 1):
            if np.max(np.abs(wps[i + 1] - wps[i])) < AT_WAYPOINT_RAD:
                arrivals.append(t)
                continue
            seg = self._plan(wps[i], wps[i + 1], t)
            self._segments.append(seg)
            t += seg.duration
            arrivals.append(t)
            if self.dwell_s > 0.0:
                dw = self._dwell(wps[i + 1], t)
                self._segments.append(dw)
                t += dw.duration
        if not self._segments:  # a single pose: hold it
            self._segments.append(self._dwell(wps[-1], 0.0, duration=0.0))
        self.duration = t
        self.arrivals = tuple(arrivals)
        self._t0s = [s.t0 for s in self._segments]

    # -- planning ---------------------------------------------------------------

    def _dwell(self, q: np.ndarray, t0: float, duration: float | None = None) -> _Segment:
        dur = self.dwell_s if duration is None else duration
        p = np.asarray(self._points_fn(q.copy()), float)
        return _Segment(q_a=q.copy(), dq=np.zeros(6), t0=t0,
                        t_knots=np.array([0.0, dur]), s_knots=np.zeros(2),
                        sd_knots=np.zeros(2), sdd=np.zeros(1),
                        pts=np.stack([p, p]), dpts=np.zeros((1,) + p.shape))

    def _plan(self, q_a: np.ndarray, q_b: np.ndarray, t0: float) -> _Segment:
        dq = q_b - q_a
        n = max(MIN_SEGMENT_SAMPLES, math.ceil(float(np.max(np.abs(dq))) / SAMPLE_STEP_RAD))
        s = np.linspace(0.0, 1.0, n + 1)
        pts = np.stack([np.asarray(self._points_fn(q_a + si * dq), float) for si in s])
        if pts.ndim != 3 or pts.shape[2] != 3 or not np.all(np.isfinite(pts)):
            raise ValueError("points_fn must return finite (P, 3) positions")
        ds = 1.0 / n
        dpts = np.diff(pts, axis=0) / ds                  # (n, P, 3)
        slope = np.linalg.norm(dpts[:, 0, :], axis=1)     # |dx_tcp/ds| per interval
        adq = np.abs(dq)
        moving = adq > 1e-12
        sd_joint = float(np.min(JOINT_SPEED_FRACTION * self.qd_max[moving] / adq[moving]))
        sdd_joint = float(np.min(JOINT_ACCEL_FRACTION * self.qdd_max[moving] / adq[moving]))
        smax = float(np.max(slope))
        sdd_max = sdd_joint if smax <= 0 else min(sdd_joint, self.max_tcp_accel / smax)
        # Speed bound at each knot: both adjacent intervals' TCP slopes.
        knot_slope = np.maximum(np.concatenate([[0.0], slope]), np.concatenate([slope, [0.0]]))
        with np.errstate(divide="ignore"):
            sd_tcp = np.where(knot_slope > 0, self.max_tcp_speed / knot_slope, np.inf)
        cap = np.minimum(sd_tcp, sd_joint)
        cap[0] = cap[-1] = 0.0
        # Forward / backward passes: sdot^2 changes by at most 2 sddot_max ds per interval.
        sd2 = cap ** 2
        lim = 2.0 * sdd_max * ds
        for i in range(1, n + 1):
            sd2[i] = min(sd2[i], sd2[i - 1] + lim)
        for i in range(n - 1, -1, -1):
            sd2[i] = min(sd2[i], sd2[i + 1] + lim)
        sd = np.sqrt(sd2)
        dt = 2.0 * ds / (sd[:-1] + sd[1:])
        t_knots = np.concatenate([[0.0], np.cumsum(dt)])
        sdd = (sd[1:] - sd[:-1]) / dt
        return _Segment(q_a=q_a.copy(), dq=dq, t0=t0, t_knots=t_knots, s_knots=s,
                        sd_knots=sd, sdd=sdd, pts=pts, dpts=dpts)

    # -- evaluation -------------------------------------------------------------

    def sample(self, t: float) -> RefSample:
        """The reference at trajectory time ``t`` (clamped to ``[0, duration]``)."""
        t = min(max(float(t), 0.0), self.duration)
        j = max(bisect.bisect_right(self._t0s, t) - 1, 0)
        seg = self._segments[j]
        tl = t - seg.t0
        tk = seg.t_list
        i = min(max(bisect.bisect_right(tk, tl) - 1, 0), len(tk) - 2)
        tau = min(max(tl - tk[i], 0.0), tk[i + 1] - tk[i])
        sdd = seg.sdd_list[i]
        sd0 = seg.sd_list[i]
        s0, s1 = seg.s_list[i], seg.s_list[i + 1]
        sd = sd0 + sdd * tau
        s = min(max(s0 + sd0 * tau + 0.5 * sdd * tau * tau, s0), s1)
        u = (s - s0) / (s1 - s0) if s1 > s0 else 0.0
        dq = seg.dq
        return RefSample(t, seg.q_a + s * dq, sd * dq, sdd * dq,
                         seg.pts[i] + u * seg.pts_diff[i], sd * seg.dpts_list[i], j,
                         t >= self.duration)

    def waypoints_reached(self, t: float) -> int:
        """How many waypoints after the first one the reference has reached by ``t``."""
        return bisect.bisect_right(self.arrivals, float(t) + 1e-9) - 1
