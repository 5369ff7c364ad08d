"""Physics of one dual-type (capacitive + inductive) proximity sensor (docs/firmware_sim.md).

Pure: the ground truth (distance to the nearest object in the field, its material) and
the board temperature in, the two converters' DATA words (the kept bits, as sent in a
data frame) out. Noise comes from a numpy Generator seeded by the caller, so a run is
reproducible.

Capacitive channel (FDC2214-like LC tank, constants in ``protocol.units``)::

    C_sensor(d, T) = C_par + k_C (T - 25 degC) + A_material exp(-d / lambda)     (d <= 200 mm)
    f = 1 / (2 pi sqrt(L (C_tank + C_sensor + n_C))),  DATA = f 2^28 / f_ref,  n_C ~ N(0, 0.3 fF)

``A_material`` and ``lambda`` are the board's calibration in the config (``Calibration``:
``cap_amplitude_ff``, ``cap_decay_mm``), the "true" curve a calibration must recover.

Inductive channel (LDC1614-like coil tank)::

    metal:  L = L0(T) (1 - K_metal exp(-d / lambda_metal))     eddy currents, short range
    human:  L = L0(T) (1 + C_stray exp(-d / lambda) / C_tank)   stray capacitance across the
                                                                 tank, read as a slightly higher L
    human+metal (a hand holding a tool): A = A_human + s_C A_metal, and
            L = L0(T) (1 - s_L K_metal exp(-d / lambda_metal))
                      (1 + C_stray exp(-d / lambda) / C_tank)
    L0(T) = L0 (1 + k_L (T - 25 degC)),  noise N(0, 1 ppm of L)

Beyond ``max_range_mm`` (200 mm) or with no object, the sensor reads its baseline: the
hard cut-off the system's contract states (nothing is reported beyond 200 mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.config import Calibration
from protocol import codec, units

#: ``human+metal``: a hand holding a metal tool (or wearing a watch), both at the distance
#: given: the hand's capacitance plus the tool's share of a metal plate's, and the tool's
#: eddy currents in the coil (with the hand's stray capacitance).
MATERIALS = ("human", "metal", "plastic", "human+metal")
MIXED = "human+metal"

T_REF_C = 25.0
CAP_TEMPCO_FF_PER_C = 1.6  # electrode parasitic: FR4 permittivity ~ +200 ppm/degC of 8 pF
IND_TEMPCO_PPM_PER_C = 25.0  # coil geometry (copper expansion) and tank capacitor
COIL_DIAMETER_MM = 40.0
IND_METAL_K = 0.25  # relative L drop, flat metal at contact
IND_METAL_DECAY_MM = 0.2 * COIL_DIAMETER_MM  # eddy coupling gone beyond ~20 % of the diameter
IND_HUMAN_STRAY_PF = 0.05  # a hand at contact: stray capacitance across the coil tank
# A hand-held tool (a spanner, a screwdriver, a watch case) against the flat plate the
# metal curve is calibrated with: a quarter of its capacitive coupling and half its
# inductive one (smaller area over the electrode, but metal close to the coil).
TOOL_CAP_SHARE = 0.25
TOOL_IND_SHARE = 0.5
PARASITIC_SPREAD = 0.02  # board-to-board spread (1 sigma) of C_par and L0 when not given
IND_L0_SPREAD = 0.005


@dataclass(frozen=True)
class SensorParams:
    """The 'true' constants of one board's sensor (what a calibration estimates)."""

    cap_parasitic_ff: float
    cap_amplitude_ff: dict[str, float]
    cap_decay_mm: float
    ind_l0_uh: float
    max_range_mm: float = 200.0
    cap_noise_ff: float = units.CAP_NOISE_FF
    ind_noise_ppm: float = units.IND_NOISE_PPM

    @classmethod
    def from_calibration(cls, cal: Calibration, rng: np.random.Generator,
                         max_range_mm: float = 200.0) -> SensorParams:
        """Use the config's calibration; a baseline of 0 ('learn') gets a seeded spread."""
        if cal.cap_baseline_ff > 0:
            c_par = cal.cap_baseline_ff
        else:
            c_par = units.CAP_PARASITIC_FF * (1.0 + PARASITIC_SPREAD * float(rng.standard_normal()))
        if cal.ind_baseline > 0:
            l0 = units.ind_raw_to_uh(cal.ind_baseline)
        else:
            l0 = units.IND_L_H * 1e6 * (1.0 + IND_L0_SPREAD * float(rng.standard_normal()))
        return cls(c_par, dict(cal.cap_amplitude_ff), cal.cap_decay_mm, l0, max_range_mm)


class SensorModel:
    """One sensor: ``sample(distance_mm, material, temperature_c) -> (cap, ind, flags)``."""

    NOISE_BLOCK = 4096

    def __init__(self, params: SensorParams, rng: np.random.Generator):
        self.p = params
        self._rng = rng
        self._noise = rng.standard_normal(self.NOISE_BLOCK).tolist()
        self._i = 0
        self._l_cap = units.CAP_L_H
        self._c_tank_ff = units.CAP_TANK_F * 1e15
        self._k_cap = 1.0 / (2.0 * math.pi * math.sqrt(units.CAP_L_H * 1e-15))
        self._k_ind = 1.0 / (2.0 * math.pi * math.sqrt(units.IND_TANK_F * 1e-6))
        self._data_per_hz = units.DATA_FULL / units.F_REF_HZ
        self._human_ratio = IND_HUMAN_STRAY_PF / (units.IND_TANK_F * 1e12)
        amp = dict(params.cap_amplitude_ff)
        amp[MIXED] = amp["human"] + TOOL_CAP_SHARE * amp["metal"]
        self._amp = amp

    def _n(self) -> float:
        i = self._i
        if i >= self.NOISE_BLOCK:
            self._noise = self._rng.standard_normal(self.NOISE_BLOCK).tolist()
            i = 0
        self._i = i + 1
        return self._noise[i]

    # --- noise-free physics -------------------------------------------------

    def in_field(self, distance_mm: float | None, material: str) -> bool:
        return (distance_mm is not None and material in MATERIALS
                and distance_mm <= self.p.max_range_mm)

    def cap_ff(self, distance_mm: float | None, material: str,
               temperature_c: float = T_REF_C) -> float:
        """Sensor capacitance (fF) without noise."""
        c = self.p.cap_parasitic_ff + CAP_TEMPCO_FF_PER_C * (temperature_c - T_REF_C)
        if self.in_field(distance_mm, material):
            d = max(distance_mm, 0.0)  # type: ignore[type-var]
            c += self._amp[material] * math.exp(-d / self.p.cap_decay_mm)
        return c

    def ind_uh(self, distance_mm: float | None, material: str,
               temperature_c: float = T_REF_C) -> float:
        """Apparent coil inductance (uH) without noise."""
        l0 = self.p.ind_l0_uh * (1.0 + IND_TEMPCO_PPM_PER_C * 1e-6 * (temperature_c - T_REF_C))
        if not self.in_field(distance_mm, material):
            return l0
        d = max(distance_mm, 0.0)  # type: ignore[type-var]
        if material == "metal":
            return l0 * (1.0 - IND_METAL_K * math.exp(-d / IND_METAL_DECAY_MM))
        if material == "human":
            stray = IND_HUMAN_STRAY_PF * math.exp(-d / self.p.cap_decay_mm)
            return l0 * (1.0 + stray / (units.IND_TANK_F * 1e12))
        if material == MIXED:
            stray = IND_HUMAN_STRAY_PF * math.exp(-d / self.p.cap_decay_mm)
            return (l0 * (1.0 - TOOL_IND_SHARE * IND_METAL_K * math.exp(-d / IND_METAL_DECAY_MM))
                    * (1.0 + stray / (units.IND_TANK_F * 1e12)))
        return l0

    # --- converters -----------------------------------------------------------

    def sample(self, distance_mm: float | None, material: str,
               temperature_c: float = T_REF_C) -> tuple[int, int, int]:
        """One conversion of both channels: ``(cap_raw, ind_raw, flags)`` with noise, the
        kept bits of the DATA words as a data frame carries them."""
        cd, ld, flags = self.sample_data(distance_mm, material, temperature_c)
        return cd >> units.CAP_SHIFT, ld >> units.IND_SHIFT, flags

    def sample_data(self, distance_mm: float | None, material: str,
                    temperature_c: float = T_REF_C) -> tuple[int, int, int]:
        """One conversion: the two converters' whole 28-bit DATA words and the flags.

        The same physics as ``cap_ff`` and ``ind_uh``, inlined: this runs per frame.
        """
        p = self.p
        dt = temperature_c - T_REF_C
        c = p.cap_parasitic_ff + CAP_TEMPCO_FF_PER_C * dt
        l_uh = p.ind_l0_uh * (1.0 + IND_TEMPCO_PPM_PER_C * 1e-6 * dt)
        if distance_mm is not None and distance_mm <= p.max_range_mm:
            amp = self._amp.get(material)
            if amp is not None:
                d = distance_mm if distance_mm > 0.0 else 0.0
                e = math.exp(-d / p.cap_decay_mm)
                c += amp * e
                if material == "metal":
                    l_uh *= 1.0 - IND_METAL_K * math.exp(-d / IND_METAL_DECAY_MM)
                elif material == "human":
                    l_uh *= 1.0 + self._human_ratio * e
                elif material == MIXED:
                    l_uh *= ((1.0 - TOOL_IND_SHARE * IND_METAL_K
                              * math.exp(-d / IND_METAL_DECAY_MM))
                             * (1.0 + self._human_ratio * e))
        c += p.cap_noise_ff * self._n()
        l_uh *= 1.0 + p.ind_noise_ppm * 1e-6 * self._n()
        flags = 0
        c_tot = self._c_tank_ff + c
        cd = int(self._k_cap / math.sqrt(c_tot) * self._data_per_hz) if c_tot > 0 else 0
        if cd > units.DATA_MAX:
            cd = units.DATA_MAX
            flags |= codec.FLAG_BITS["cap_amplitude"]
        elif cd < units.DATA_MIN:  # the tank no longer oscillates
            cd = 0
            flags |= codec.FLAG_BITS["cap_watchdog"]
        ld = int(self._k_ind / math.sqrt(l_uh) * self._data_per_hz) if l_uh > 0 else 0
        if ld > units.DATA_MAX:
            ld = units.DATA_MAX
            flags |= codec.FLAG_BITS["ind_over_range"]
        elif ld < units.DATA_MIN:
            ld = 0
            flags |= codec.FLAG_BITS["ind_under_range"]
        return cd, ld, flags

    def baseline_raw(self, temperature_c: float = T_REF_C) -> tuple[int, int]:
        """Noise-free words with nothing in the field."""
        return (units.cap_ff_to_raw(self.cap_ff(None, "none", temperature_c)),
                units.ind_uh_to_raw(self.ind_uh(None, "none", temperature_c)))
