"""Variable admittance control (paper eq. 2) with the energy tank (eqs. 7-12).

One *stacked* admittance carries every control point: the TCP's 3-D translation error
``x~ = x_d - x0`` and, for each proximity sensor ``i``, a 1-D displacement ``y_i`` of the
sensor point along its avoidance direction ``-n_i``.  All share the scalar virtual mass
``M``, stiffness ``K(t)`` and damping ``D(t)`` of eq. 2 (isotropic ``M_d, K_d, D_d``), so
one storage function (eq. 4) and one tank (eqs. 7-12) cover them all:

    M z'' + D z' + K z = F          (eq. 2, z = [x~ ; y_1 .. y_n])
    V = 1/2 K |z|^2 + 1/2 M |z'|^2  (eq. 4)

Integration is the implicit midpoint rule over one control period (for this linear,
component-wise decoupled system it has a closed form, no iteration).  It is used instead
of semi-implicit Euler because it satisfies the discrete energy balance *exactly*:

    V(k+1) - V(k) = dt zm'^T F - dt zm'^T D zm',   zm' = (z'(k) + z'(k+1)) / 2

so the port power ``zm'^T F`` and the dissipated power ``zm'^T D zm'`` of each tick are
exact, the tank can store exactly the dissipated energy, and eq. 12 (``W`` never grows
faster than the port power) holds tick by tick up to rounding.  Semi-implicit Euler
conserves only a modified energy, so eq. 4's ``V`` would drift by O(dt) per tick and
the eq. 12 check would need a tolerance large enough to hide real violations.  The
midpoint rule is also unconditionally stable for any ``K``, ``D`` and rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller import kernels as K
from controller.tank import EnergyTank, TankStep

# Material codes used in the vectorised laws.
NONE, HUMAN, METAL, PLASTIC = 0, 1, 2, 3
MATERIAL_CODES = {"none": NONE, "human": HUMAN, "metal": METAL, "plastic": PLASTIC}
MATERIAL_NAMES = {v: k for k, v in MATERIAL_CODES.items()}

# Eq. 13's buffer distance: a human approaching at v adds v * BUFFER_TIME_S, at most
# BUFFER_MAX_M (the distance the hand covers in that time: the arm keeps its distance
# from where the hand will be, not where it was).  Metal, plastic: no buffer.
BUFFER_TIME_S = 0.25
BUFFER_MAX_M = 0.06

# Stiffness schedule: K0 at or beyond the detection limit, K_MIN_RATIO * K0 at or below
# the desired distance, a smoothstep between; and never so low that the equilibrium
# excursion |F| / K exceeds MAX_EXCURSION_M ("the robot is pushed too far").
K_MIN_RATIO = 0.1
MAX_EXCURSION_M = 0.3

def buffer_distance(material: np.ndarray, approach_speed_m_s: np.ndarray) -> np.ndarray:
    """Eq. 13's ``delta_d`` [m] per sensor: grows as a human approaches."""
    grow = np.minimum(np.maximum(np.asarray(approach_speed_m_s, float) * BUFFER_TIME_S, 0.0),
                      BUFFER_MAX_M)
    grow *= np.asarray(material) == HUMAN
    return grow


def repulsive_force(distance_m: np.ndarray, delta_d_m: np.ndarray, k_d: float,
                    d_desired_m: float, detection_limit_m: float) -> np.ndarray:
    """Eq. 13 per sensor: ``F_i = k_d (d_desired + delta_d - d_i)`` while positive.

    The paper writes ``F_ext = k_d (x + delta_d)`` with ``x`` "the current distance to
    the target"; read as the intrusion into the desired distance, which is what makes
    the force push the arm away and vanish at ``d_desired + delta_d`` (Fig. 7a).  Sensors
    with nothing in range (``inf`` or beyond the detection limit) give 0.
    """
    d = np.asarray(distance_m, float)
    f = np.asarray(delta_d_m, float) - d
    f += d_desired_m
    f *= k_d
    np.maximum(f, 0.0, out=f)
    f *= d < detection_limit_m
    return f


def eq13(distance_m: float, material: int, approach_speed_m_s: float, k_d: float,
         d_desired_m: float, detection_limit_m: float) -> tuple[float, float]:
    """``(delta_d, F)`` of one sensor: ``buffer_distance`` and ``repulsive_force`` for a
    single reading, in plain floats (the core evaluates it once per proximity message)."""
    if material == HUMAN:
        delta = min(max(approach_speed_m_s * BUFFER_TIME_S, 0.0), BUFFER_MAX_M)
    else:
        delta = 0.0
    if not distance_m < detection_limit_m:
        return delta, 0.0
    return delta, max(k_d * (d_desired_m + delta - distance_m), 0.0)


def stiffness_schedule(d_min_m: float, force_n: float, k0: float, d_desired_m: float,
                       detection_limit_m: float) -> float:
    """Desired stiffness for the nearest obstacle distance (Sec. III-D).

    Falls from ``k0`` at the detection limit to ``K_MIN_RATIO k0`` at the desired
    distance (smoothstep), so the arm yields and keeps its distance (Fig. 7a); but at
    least ``|F| / MAX_EXCURSION_M``, so that a strong push never drives it further
    than ``MAX_EXCURSION_M`` from its path (the paper's "position error" term).
    """
    k_min = K_MIN_RATIO * k0
    if not math.isfinite(d_min_m) or d_min_m >= detection_limit_m:
        return k0
    s = (d_min_m - d_desired_m) / (detection_limit_m - d_desired_m)
    s = min(max(s, 0.0), 1.0)
    k = k_min + (k0 - k_min) * s * s * (3.0 - 2.0 * s)
    return min(max(k, abs(force_n) / MAX_EXCURSION_M), k0)


@dataclass(slots=True)
class VacStep:
    """One tick of the variable admittance, with the passivity monitor (eqs. 4, 11, 12)."""

    k: float                 # stiffness applied this tick [N/m]
    k_desired: float
    d: float                 # damping applied this tick [N s/m]
    alpha: float             # d = alpha sqrt(m k)
    tank: TankStep
    v: float                 # eq. 4 at the start of the tick (after the stiffness change)
    t: float                 # tank energy T at the same instant
    w: float                 # eq. 11: W = V + T
    dw: float                # W(k) - W(k-1)
    port_power: float        # zm'^T F over the previous tick [W]
    dissipated_power: float  # zm'^T D zm' over the previous tick [W]
    passive: bool            # eq. 12: dW <= port_power * dt (+ rounding)


class VariableAdmittance:
    """Stacked variable admittance (eq. 2) whose stiffness changes go through the tank.

    ``step(force, k_desired, alpha, dt)`` per tick, in this order (every energy term
    booked at the tick boundary, so eq. 12 holds between consecutive boundaries):

    1. the tank stores what the damper dissipated over the previous tick and pays for
       the new stiffness (clamped to what it can pay: ``EnergyTank.step``);
    2. the passivity monitor evaluates ``V``, ``T``, ``W`` at this boundary and checks
       ``W(k) - W(k-1) <= port energy of the previous tick``;
    3. eq. 2 is integrated over ``dt`` with the applied ``K`` and ``D = alpha sqrt(M K)``.
    """

    def __init__(self, n: int, mass: float, k0: float, tank: EnergyTank,
                 alpha0: float = 2.0) -> None:
        if n < 1:
            raise ValueError("n must be >= 1")
        if not (mass > 0.0 and k0 > 0.0 and alpha0 >= 0.0):
            raise ValueError("mass and k0 must be > 0, alpha0 >= 0")
        self.n = n
        self.m = float(mass)
        self.k = float(k0)
        self.alpha = float(alpha0)
        self.d = self.alpha * math.sqrt(self.m * self.k)
        self.tank = tank
        self.z = np.zeros(n)
        self.zd = np.zeros(n)
        self._pending_diss = 0.0   # energy dissipated over the last tick [J]
        self._pending_port = 0.0   # port energy over the last tick [J]
        self._pending_dt = 0.0
        self._w_prev: float | None = None

    def energy(self) -> float:
        """Eq. 4 at the current state and stiffness."""
        return 0.5 * self.k * float(self.z @ self.z) + 0.5 * self.m * float(self.zd @ self.zd)

    def reset(self, idx: np.ndarray | slice | None = None) -> None:
        """Zero the state of some components (all if ``idx`` is None).

        Dropping a component's energy is dissipation: ``W`` only falls.
        """
        if idx is None:
            self.z[:] = 0.0
            self.zd[:] = 0.0
        else:
            self.z[idx] = 0.0
            self.zd[idx] = 0.0

    def snapshot(self) -> tuple:
        """Everything ``step`` and ``reset`` change, the tank's energy included, for
        ``restore`` (the core undoes a tick that does not execute)."""
        return (self.z.copy(), self.zd.copy(), self.k, self.alpha, self.d,
                self._pending_diss, self._pending_port, self._pending_dt, self._w_prev,
                self.tank.energy)

    def restore(self, snap: tuple) -> None:
        """Back to the state of ``snapshot()``: as if nothing had happened since."""
        z, zd, self.k, self.alpha, self.d, self._pending_diss, self._pending_port, \
            self._pending_dt, self._w_prev, self.tank.energy = snap
        self.z[:] = z
        self.zd[:] = zd

    def step(self, force: np.ndarray, k_desired: float, alpha: float, dt: float) -> VacStep:
        """One tick (see the class docstring); ``force`` is eq. 2's F for every component."""
        if not (dt > 0.0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive finite period, got {dt!r}")
        if not (math.isfinite(k_desired) and k_desired > 0.0):
            raise ValueError(f"k_desired must be positive and finite, got {k_desired!r}")
        if not (math.isfinite(alpha) and alpha >= 0.0):
            raise ValueError(f"alpha must be finite and >= 0, got {alpha!r}")
        f = np.ascontiguousarray(force, dtype=np.float64)
        if f.shape != (self.n,):
            raise ValueError(f"force must be {self.n} finite numbers")
        z, zd = self.z, self.zd
        zz, vv, fsum = K.admittance_norms(z, zd, f)
        if not math.isfinite(fsum):
            raise ValueError(f"force must be {self.n} finite numbers")
        # 1. tank: store last tick's dissipation, pay for the new stiffness (eqs. 8-10).
        ts = self.tank.step(self.k, k_desired, zz, self._pending_diss)
        m = self.m
        k = self.k = ts.k
        self.alpha = alpha = float(alpha)
        d = self.d = alpha * math.sqrt(m * k)
        # 2. monitor at this boundary (eqs. 4, 11, 12).
        v = 0.5 * k * zz + 0.5 * m * vv
        t = self.tank.energy
        w = v + t
        pdt = self._pending_dt
        if self._w_prev is None or pdt <= 0.0:
            dw, port_p, diss_p, passive = 0.0, 0.0, 0.0, True
        else:
            port = self._pending_port
            dw = w - self._w_prev
            port_p = port / pdt
            diss_p = self._pending_diss / pdt
            passive = dw <= port + 1e-9 * (1.0 + abs(w) + abs(port))
        self._w_prev = w
        # 3. eq. 2, implicit midpoint over dt (kernels.admittance_integrate).
        self._pending_port, self._pending_diss = K.admittance_integrate(z, zd, f, m, k, d, dt)
        self._pending_dt = dt
        return VacStep(k, k_desired, d, alpha, ts, v, t, w, dw, port_p, diss_p, passive)
