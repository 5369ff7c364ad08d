"""Nominal front-end constants of a proxgate board and raw <-> physical conversions.

Pure functions, shared by the firmware simulator and the gateway (docs/protocol.md).

Capacitive channel (TI FDC2214 style): the sensor electrode's capacitance C_sensor is
in parallel with a fixed tank capacitor C_tank across an inductor L; the converter
reports DATA = f * 2^28 / f_ref with f = 1 / (2 pi sqrt(L (C_tank + C_sensor))).
Inductive channel (TI LDC1614 style): the sensing coil L_coil with a fixed tank
capacitor; DATA = f * 2^28 / f_ref with f = 1 / (2 pi sqrt(L_coil C_ind_tank)).

The front ends are sized so that f < f_ref / 4 (10 MHz, the FDC2214's maximum sensor
frequency), hence DATA < 2^26 and DATA[27:26] are always 0. A data frame keeps
DATA[25:6] of the capacitive word (20 bits) and DATA[25:4] of the inductive word
(22 bits): see the resolution figures below.
"""

from __future__ import annotations

import math

F_REF_HZ = 40e6
DATA_BITS = 28
DATA_FULL = 1 << DATA_BITS
DATA_MAX = (1 << 26) - 1  # f < f_ref/4
F_SENSOR_MIN_HZ = 10e3  # below this the converters see no oscillation (watchdog)
DATA_MIN = int(F_SENSOR_MIN_HZ * DATA_FULL / F_REF_HZ)

# capacitive front end
CAP_L_H = 18e-6  # tank inductor
CAP_TANK_F = 33e-12  # fixed tank capacitor
CAP_PARASITIC_FF = 8000.0  # electrode to ground with nothing near, 25 degC (nominal)
CAP_SHIFT = 6  # DATA[25:6] is sent
CAP_NOISE_FF = 0.3  # RMS at 100 samples/s

# inductive front end
IND_L_H = 12e-6  # coil, nothing near, 25 degC (nominal)
IND_TANK_F = 100e-12
IND_SHIFT = 4  # DATA[25:4] is sent
IND_NOISE_PPM = 1.0  # RMS of L at 100 samples/s

_TWO_PI = 2.0 * math.pi
_DATA_PER_HZ = DATA_FULL / F_REF_HZ


def freq_to_data(f_hz: float) -> int:
    """The converter's 28-bit DATA word for sensor frequency ``f_hz`` (saturating)."""
    d = int(f_hz * _DATA_PER_HZ)
    return 0 if d < 0 else DATA_MAX if d > DATA_MAX else d


def data_to_freq(data: float) -> float:
    return data / _DATA_PER_HZ


# --- capacitive -------------------------------------------------------------


def cap_ff_to_freq(c_ff: float) -> float:
    """Tank frequency (Hz) for a sensor capacitance ``c_ff`` (fF, beyond the tank cap)."""
    return 1.0 / (_TWO_PI * math.sqrt(CAP_L_H * (CAP_TANK_F + c_ff * 1e-15)))


def cap_ff_to_raw(c_ff: float) -> int:
    """Kept DATA bits (``cap_raw`` of a data frame) for sensor capacitance ``c_ff``."""
    return freq_to_data(cap_ff_to_freq(c_ff)) >> CAP_SHIFT


def cap_raw_to_ff(cap_raw: float) -> float:
    """Sensor capacitance (fF) from ``cap_raw``, taken at the centre of its DATA bin.

    Accepts a float so that averaged words convert too. More capacitance = lower
    frequency = a smaller word.
    """
    if cap_raw <= 0:
        raise ValueError(f"cap_raw: expected > 0, got {cap_raw!r}")
    f = data_to_freq((cap_raw + 0.5) * (1 << CAP_SHIFT))
    return (1.0 / (CAP_L_H * (_TWO_PI * f) ** 2) - CAP_TANK_F) * 1e15


def cap_lsb_ff(c_ff: float = CAP_PARASITIC_FF) -> float:
    """Capacitance step of one ``cap_raw`` count around ``c_ff`` (fF)."""
    f = cap_ff_to_freq(c_ff)
    df = (1 << CAP_SHIFT) / _DATA_PER_HZ
    # f ~ C^-1/2  =>  dC = 2 C df / f
    return 2.0 * (CAP_TANK_F * 1e15 + c_ff) * df / f


# --- inductive --------------------------------------------------------------


def ind_uh_to_freq(l_uh: float) -> float:
    return 1.0 / (_TWO_PI * math.sqrt(l_uh * 1e-6 * IND_TANK_F))


def ind_uh_to_raw(l_uh: float) -> int:
    """Kept DATA bits (``ind_raw``) for an (apparent) coil inductance ``l_uh`` (uH)."""
    return freq_to_data(ind_uh_to_freq(l_uh)) >> IND_SHIFT


def ind_raw_to_uh(ind_raw: float) -> float:
    """Apparent coil inductance (uH) from ``ind_raw``, at the centre of its DATA bin."""
    if ind_raw <= 0:
        raise ValueError(f"ind_raw: expected > 0, got {ind_raw!r}")
    f = data_to_freq((ind_raw + 0.5) * (1 << IND_SHIFT))
    return 1.0 / (IND_TANK_F * (_TWO_PI * f) ** 2) * 1e6


def ind_shift_ppm(ind_raw: float, ind_baseline: float) -> float:
    """Inductance change (ppm of L) of ``ind_raw`` against the baseline word.

    Negative for metal (eddy currents lower L), slightly positive for a human.
    """
    return (ind_raw_to_uh(ind_raw) / ind_raw_to_uh(ind_baseline) - 1.0) * 1e6


def ind_lsb_ppm(l_uh: float = IND_L_H * 1e6) -> float:
    """Inductance step (ppm of L) of one ``ind_raw`` count around ``l_uh``."""
    f = ind_uh_to_freq(l_uh)
    df = (1 << IND_SHIFT) / _DATA_PER_HZ
    return 2.0 * df / f * 1e6


NOMINAL_CAP_RAW = cap_ff_to_raw(CAP_PARASITIC_FF)
NOMINAL_IND_RAW = ind_uh_to_raw(IND_L_H * 1e6)
