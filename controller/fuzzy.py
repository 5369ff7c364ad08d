"""Fuzzy damping ratio (paper Sec. III-D, Fig. 8): Mamdani, 3 inputs, 18 rules, 9 outputs.

The admittance damping is ``d = alpha * sqrt(m k)`` (Sec. III-D); this module picks
``alpha`` from the nearest obstacle's distance, the robot's speed and the obstacle's
speed.  Low damping (agile avoidance) when the obstacle is close or approaching or the
robot is fast; high damping (the tank recharges faster, eqs. 8-10) when the obstacle is
far or receding and the robot is slow.

Inference is textbook Mamdani: AND = min, implication = min (clipping), aggregation =
max, centroid defuzzification.  scikit-fuzzy is the reference in the tests, but it costs
5-12 ms per evaluation.  ``ratio`` evaluates one input in about ten microseconds: the
rule strengths by a scalar loop over the firing terms only, and the centroid in closed
form (exact, no grid) from the structure of the output terms; ``ratios`` evaluates
arrays of inputs at once on a sampled output grid (numpy, for tests and tools).

Rule base: 3 (distance) x 2 (robot speed) x 3 (obstacle speed) = 18 rules, a complete
table.  The paper names the obstacle-speed terms "approaching, receding"; a third term
"still" makes 18 rules as the paper counts and gives a static obstacle (the paper's
first experiment) its own rules instead of a 50/50 blend.  Each rule's output category
is ``DIST + ROBOT + OBSTACLE`` with the scores below, which makes the table monotone in
every input and uses each of the 9 categories (very close, dangerous, approaching ->
very low; normal, safe, receding -> very high).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from controller import kernels as K

# Universes (inputs are clipped to them, as scikit-fuzzy's clip_to_bounds does).
DISTANCE_MM = (0.0, 200.0)
ROBOT_SPEED_M_S = (0.0, 1.2)
OBSTACLE_SPEED_MM_S = (-500.0, 500.0)  # > 0 approaching
ALPHA = (1.0, 3.0)  # output universe; "mid" = 2.0 = Table I's 200 / sqrt(10 * 1000)

# Trapezoids (a, b, c, d): 0 below a, rising to 1 at b, 1 until c, 0 from d on.
# Each input's terms form a partition of unity (they sum to 1 everywhere).
DISTANCE_TERMS = {
    "very_close": (0.0, 0.0, 40.0, 80.0),
    "close": (40.0, 80.0, 110.0, 150.0),
    "normal": (110.0, 150.0, 200.0, 200.0),
}
ROBOT_SPEED_TERMS = {
    "safe": (0.0, 0.0, 0.25, 0.5),
    "dangerous": (0.25, 0.5, 1.2, 1.2),
}
OBSTACLE_SPEED_TERMS = {
    "receding": (-500.0, -500.0, -100.0, 0.0),
    "still": (-100.0, 0.0, 0.0, 100.0),
    "approaching": (0.0, 100.0, 500.0, 500.0),
}
OUTPUT_TERMS = ("very_low", "low", "slightly_low", "mid_minus", "mid", "mid_plus",
                "slightly_high", "high", "very_high")

DISTANCE_SCORE = {"very_close": 0, "close": 2, "normal": 4}
ROBOT_SPEED_SCORE = {"dangerous": 0, "safe": 1}
OBSTACLE_SPEED_SCORE = {"approaching": 0, "still": 1, "receding": 3}


def rules() -> list[tuple[str, str, str, str]]:
    """The 18 rules as (distance term, robot speed term, obstacle speed term, output term)."""
    out = []
    for dn, ds in DISTANCE_SCORE.items():
        for rn, rs in ROBOT_SPEED_SCORE.items():
            for on, os_ in OBSTACLE_SPEED_SCORE.items():
                out.append((dn, rn, on, OUTPUT_TERMS[ds + rs + os_]))
    return out


def output_centers() -> np.ndarray:
    """Peaks of the 9 triangular output terms, evenly spaced over ``ALPHA``."""
    return np.linspace(ALPHA[0], ALPHA[1], len(OUTPUT_TERMS))


def trapezoid(x: np.ndarray | float, abcd: Sequence[float]) -> np.ndarray:
    """Trapezoidal membership (vectorised); a == b or c == d give vertical shoulders."""
    a, b, c, d = abcd
    x = np.asarray(x, dtype=float)
    up = np.ones_like(x) if b <= a else np.clip((x - a) / (b - a), 0.0, 1.0)
    down = np.ones_like(x) if d <= c else np.clip((d - x) / (d - c), 0.0, 1.0)
    mu = np.minimum(up, down)
    if b <= a:
        mu = np.where(x < a, 0.0, mu)
    if d <= c:
        mu = np.where(x > d, 0.0, mu)
    return mu


class FuzzyDamping:
    """Mamdani fuzzy damping ratio (Fig. 8); ``ratio()`` is the per-tick call."""

    def __init__(self, grid_points: int = 401) -> None:
        """``grid_points``: output grid of the batch path ``ratios`` (``ratio`` is exact)."""
        if grid_points < 3:
            raise ValueError("grid_points must be >= 3")
        centers = output_centers()
        half = centers[1] - centers[0]
        self.grid = np.linspace(ALPHA[0], ALPHA[1], grid_points)
        # (9, N) output terms sampled once: triangles peaking at each center.
        self._mu_out = np.clip(1.0 - np.abs(self.grid[None, :] - centers[:, None]) / half,
                               0.0, 1.0)
        # Uniform-grid trapezoid rule: end points weigh half.
        w = np.full(grid_points, 1.0)
        w[0] = w[-1] = 0.5
        self._w = w
        self._wx = w * self.grid
        self._dist = tuple(DISTANCE_TERMS.values())
        self._robot = tuple(ROBOT_SPEED_TERMS.values())
        self._obst = tuple(OBSTACLE_SPEED_TERMS.values())
        # Term scores: rule (i, j, k) fires output category dscore[i] + rscore[j] + oscore[k].
        self._dscore = np.array([DISTANCE_SCORE[k] for k in DISTANCE_TERMS], dtype=np.int64)
        self._rscore = np.array([ROBOT_SPEED_SCORE[k] for k in ROBOT_SPEED_TERMS],
                                dtype=np.int64)
        self._oscore = np.array([OBSTACLE_SPEED_SCORE[k] for k in OBSTACLE_SPEED_TERMS],
                                dtype=np.int64)
        # Rule -> output category as a (3, 2, 3) table for the vectorised batch path.
        self._cat = (self._dscore[:, None, None] + self._rscore[None, :, None]
                     + self._oscore[None, None, :])
        self._centers = np.array(centers, dtype=float)
        self._half = float(half)
        # the terms' trapezoids (a, b, c, d) as arrays for kernels.fuzzy_firing
        self._dist_t = np.array(self._dist, dtype=float)
        self._robot_t = np.array(self._robot, dtype=float)
        self._obst_t = np.array(self._obst, dtype=float)
        self._act = np.zeros(len(OUTPUT_TERMS))

    def activations(self, distance_mm: float, robot_speed_m_s: float,
                    obstacle_speed_mm_s: float) -> np.ndarray:
        """Firing strength of each of the 9 output terms (max over the rules naming it)."""
        return self._firing(distance_mm, robot_speed_m_s, obstacle_speed_mm_s).copy()

    def _firing(self, distance_mm: float, robot_speed_m_s: float,
                obstacle_speed_mm_s: float) -> np.ndarray:
        """The 9 firing strengths in ``self._act`` (overwritten by the next call)."""
        d = min(max(float(distance_mm), DISTANCE_MM[0]), DISTANCE_MM[1])
        r = min(max(float(robot_speed_m_s), ROBOT_SPEED_M_S[0]), ROBOT_SPEED_M_S[1])
        o = min(max(float(obstacle_speed_mm_s), OBSTACLE_SPEED_MM_S[0]),
                OBSTACLE_SPEED_MM_S[1])
        K.fuzzy_firing(d, r, o, self._dist_t, self._robot_t, self._obst_t, self._dscore,
                       self._rscore, self._oscore, self._act)
        return self._act

    def ratio(self, distance_mm: float, robot_speed_m_s: float,
              obstacle_speed_mm_s: float) -> float:
        """Damping ratio alpha (``d = alpha sqrt(m k)``) for one input.

        ``distance_mm``: nearest obstacle (200 or more = nothing in range);
        ``robot_speed_m_s``: robot speed; ``obstacle_speed_mm_s``: > 0 approaching.
        Non-finite inputs raise ``ValueError`` (the caller validates its data).
        """
        if not (math.isfinite(distance_mm) and math.isfinite(robot_speed_m_s)
                and math.isfinite(obstacle_speed_mm_s)):
            raise ValueError("fuzzy inputs must be finite")
        act = self._firing(distance_mm, robot_speed_m_s, obstacle_speed_mm_s)
        # Exact centroid of the aggregate max_j min(act_j, tri_j(x)) (kernels.fuzzy_centroid).
        # Neighbouring triangles overlap pairwise, so between the peaks c_j and c_j+1
        # (x = c_j + u h) the aggregate is max(min(a, 1 - u), min(b, u)), a = act_j,
        # b = act_j+1: the falling part of term j up to the crossing u*, the rising part of
        # term j+1 after; each part integrates in closed form.
        return K.fuzzy_centroid(act, self._centers, self._half,
                                0.5 * (ALPHA[0] + ALPHA[1]))

    def ratios(self, distance_mm: np.ndarray, robot_speed_m_s: np.ndarray,
               obstacle_speed_mm_s: np.ndarray) -> np.ndarray:
        """``ratio`` over arrays of inputs (broadcast together), vectorised."""
        d, r, o = np.broadcast_arrays(
            np.clip(np.asarray(distance_mm, float), *DISTANCE_MM),
            np.clip(np.asarray(robot_speed_m_s, float), *ROBOT_SPEED_M_S),
            np.clip(np.asarray(obstacle_speed_mm_s, float), *OBSTACLE_SPEED_MM_S))
        shape = d.shape
        d, r, o = d.ravel(), r.ravel(), o.ravel()
        md = np.stack([trapezoid(d, t) for t in self._dist], axis=1)  # (B, 3)
        mr = np.stack([trapezoid(r, t) for t in self._robot], axis=1)  # (B, 2)
        mo = np.stack([trapezoid(o, t) for t in self._obst], axis=1)  # (B, 3)
        strength = np.minimum(np.minimum(md[:, :, None, None], mr[:, None, :, None]),
                              mo[:, None, None, :]).reshape(len(d), -1)  # (B, 18)
        cat = self._cat.ravel()
        act = np.zeros((len(d), len(OUTPUT_TERMS)))
        for c in range(len(OUTPUT_TERMS)):
            sel = cat == c
            if sel.any():
                act[:, c] = strength[:, sel].max(axis=1)
        agg = np.minimum(act[:, :, None], self._mu_out[None, :, :]).max(axis=1)  # (B, N)
        return ((agg @ self._wx) / (agg @ self._w)).reshape(shape)

