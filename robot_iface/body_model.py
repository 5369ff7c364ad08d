"""What a contact does to an obstacle (pure): the compliant contact law and the limits.

Human obstacles follow ISO/TS 15066:2016 Annex A's body model: each body region has an
effective spring constant, an effective mass and a maximum permissible force for
quasi-static contact; transient contact (the first ``TRANSIENT_S`` of a contact, where
the body part can still recoil) may reach ``transient_factor`` times that force (2, none
for the skull, forehead and face).  Metal and plastic obstacles are stiff; any contact
with them above ``INANIMATE_TOUCH_N`` counts as a collision.

The contact force is a Kelvin-Voigt spring-damper on the penetration depth ``delta`` and
its rate, never pulling: ``F = max(k delta + c delta', 0)`` with ``c = 2 zeta sqrt(k m)``
(``m`` the region's effective mass, or ``INANIMATE_MASS_KG``).  docs/scenarios.md has the
table and its source.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class BodyRegion:
    """One body region of ISO/TS 15066 Annex A (quasi-static force, spring, mass)."""

    name: str
    label: str
    max_force_n: float          # maximum permissible quasi-static force [N]
    spring_n_mm: float          # effective spring constant [N/mm]
    mass_kg: float              # effective mass [kg]
    transient_factor: float = 2.0   # transient contact may reach this times max_force_n

    @property
    def transient_force_n(self) -> float:
        return self.transient_factor * self.max_force_n


# ISO/TS 15066:2016, Annex A: maximum permissible quasi-static force (Table A.2), effective
# spring constant and effective mass of the body model (Table A.3).  Transient contact:
# twice the quasi-static force, except the skull, forehead and face, where the
# specification permits no transient contact (judged by the quasi-static force here).
BODY_REGIONS: dict[str, BodyRegion] = {r.name: r for r in (
    BodyRegion("skull_forehead", "skull and forehead", 130.0, 150.0, 4.4, 1.0),
    BodyRegion("face", "face", 65.0, 75.0, 4.4, 1.0),
    BodyRegion("neck", "neck", 150.0, 50.0, 1.2),
    BodyRegion("back_shoulders", "back and shoulders", 210.0, 35.0, 40.0),
    BodyRegion("chest", "chest", 140.0, 25.0, 40.0),
    BodyRegion("abdomen", "abdomen", 110.0, 10.0, 40.0),
    BodyRegion("pelvis", "pelvis", 180.0, 25.0, 40.0),
    BodyRegion("upper_arm_elbow", "upper arms and elbow joints", 150.0, 30.0, 3.0),
    BodyRegion("lower_arm_wrist", "lower arms and wrist joints", 160.0, 40.0, 2.0),
    BodyRegion("hand_fingers", "hands and fingers", 140.0, 75.0, 0.6),
    BodyRegion("thigh_knee", "thighs and knees", 220.0, 50.0, 75.0),
    BodyRegion("lower_leg", "lower legs", 130.0, 60.0, 75.0),
)}
# A human obstacle without a body_region: a hand (the scenarios' people reach with one).
DEFAULT_BODY_REGION = "hand_fingers"
# ISO/TS 15066's transient contact lasts at most 0.5 s; longer, a contact is quasi-static.
TRANSIENT_S = 0.5

# Inanimate obstacles: stiffer than any body region (the skull, 150 N/mm, is the stiffest)
# yet soft enough that the explicit contact law converges at 1 kHz physics (the rate test
# in tests/test_pybullet_arm.py); the arm's own compliance is not modelled.
MATERIAL_SPRING_N_MM = {"metal": 1000.0, "plastic": 300.0}
INANIMATE_MASS_KG = 10.0
# Damping ratio of every contact (an assumption: the specification gives no damping).
CONTACT_DAMPING_RATIO = 0.3
# Metal, plastic: a contact whose peak force stays at or below this is a touch (it does
# not move a box standing on a table: "slight shaking" in the paper); above, a collision.
INANIMATE_TOUCH_N = 10.0


@dataclass(frozen=True)
class ContactLaw:
    """Spring [N/m] and damper [N s/m] of one obstacle's contacts."""

    stiffness_n_m: float
    damping_ns_m: float

    def force(self, depth_m: float, rate_m_s: float) -> float:
        """Normal force [N] at penetration ``depth_m`` (> 0: inside) growing at
        ``rate_m_s``; 0 when apart, and never pulling."""
        if depth_m <= 0.0:
            return 0.0
        return max(self.stiffness_n_m * depth_m + self.damping_ns_m * rate_m_s, 0.0)


def contact_law(material: str, body_region: str | None) -> ContactLaw:
    """The contact law of an obstacle of ``material`` (human: of ``body_region``)."""
    if material == "human":
        r = BODY_REGIONS[body_region or DEFAULT_BODY_REGION]
        k, m = 1000.0 * r.spring_n_mm, r.mass_kg
    else:
        k, m = 1000.0 * MATERIAL_SPRING_N_MM[material], INANIMATE_MASS_KG
    return ContactLaw(k, 2.0 * CONTACT_DAMPING_RATIO * math.sqrt(k * m))


@dataclass(frozen=True)
class Verdict:
    """How one contact is judged: ``touch`` (within the limits) or ``collision``."""

    outcome: str
    limit_n: float              # the limit that applied to the worst phase
    phase: str                  # "transient", "quasi-static" or "inanimate"


def judge(material: str, body_region: str | None, peak_transient_n: float,
          peak_quasi_static_n: float) -> Verdict:
    """Judge a contact by its peak force in the transient phase (its first
    ``TRANSIENT_S``) and after it (quasi-static)."""
    if material != "human":
        peak = max(peak_transient_n, peak_quasi_static_n)
        return Verdict("collision" if peak > INANIMATE_TOUCH_N else "touch",
                       INANIMATE_TOUCH_N, "inanimate")
    r = BODY_REGIONS[body_region or DEFAULT_BODY_REGION]
    if peak_quasi_static_n > r.max_force_n:
        return Verdict("collision", r.max_force_n, "quasi-static")
    if peak_transient_n > r.transient_force_n:
        return Verdict("collision", r.transient_force_n, "transient")
    # within both: report the limit the contact came closest to
    if peak_quasi_static_n / r.max_force_n >= peak_transient_n / r.transient_force_n:
        return Verdict("touch", r.max_force_n, "quasi-static")
    return Verdict("touch", r.transient_force_n, "transient")
