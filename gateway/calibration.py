"""Capacitance -> distance calibration of one board (pure).

Model (docs/gateway.md): the capacitance the board measures with a target of material m at
distance d is

    C(d) = baseline + A_m * exp(-d / lambda)            [fF, mm]

so the shift above the baseline inverts to

    d = lambda * ln(A_m / (C - baseline))               clamped to [0, max_range]

A shift below the curve's value at ``max_range`` (or below the noise threshold) means that
nothing is within range: the distance is ``None``.  Which amplitude ``A_m`` to use is the
classifier's call; the human curve is the conservative one (it has the smaller amplitude,
so the same shift reads as a *nearer* object).

The baseline is given: stored by the gateway (``gateway.baselines``) or in the config;
it is replaced when the board acknowledges the gateway's own re-baseline command.  It is
never learned from readings the gateway took on its own: ``verify`` only compares the
median of the first samples after start-up with it.  Until it exists no distance can be
computed.  While nothing is in
range it follows slow drift (temperature: ~1.6 fF and ~25 ppm per degC) with a long time
constant (``track``); while an object is seen it is frozen.
"""

from __future__ import annotations

import math
from statistics import median

from common.config import Calibration

_log = math.log

#: Capacitive noise threshold (fF): about 5 sigma of the 0.3 fF RMS front-end noise.
DEFAULT_NOISE_FF = 1.5
#: Samples whose median is compared with the stored baseline at start-up.
DEFAULT_VERIFY_SAMPLES = 16
#: Time constant (s) of the baseline tracking while nothing is near; 0 disables it.
DEFAULT_TRACK_TAU_S = 30.0
#: The curve used when the inductive channel cannot tell the material.
DEFAULT_MATERIAL = "human"
#: Materials whose distance is never read farther than it is (docs/gateway.md, "Which
#: curve"); plastic (a tiny amplitude) is seen close up only and is not among them.
CONTRACT_MATERIALS = ("human", "metal")


def capacitance_shift_ff(d_mm: float, amplitude_ff: float, decay_mm: float) -> float:
    """C(d) - baseline for a target at ``d_mm``: the forward model."""
    return amplitude_ff * math.exp(-d_mm / decay_mm)


def distance_mm(shift_ff: float, amplitude_ff: float, decay_mm: float, max_range_mm: float,
                threshold_ff: float = 0.0) -> float | None:
    """The inverse of :func:`capacitance_shift_ff`, clamped to [0, max_range_mm].

    ``None`` (nothing within range) when the shift is at or below ``threshold_ff`` or below
    the curve's value at ``max_range_mm``.
    """
    if shift_ff <= threshold_ff or shift_ff <= 0.0:
        return None
    d = decay_mm * math.log(amplitude_ff / shift_ff)
    if d > max_range_mm:
        # exactly at max range the round trip exp/log may land a few ulp beyond it
        return max_range_mm if d - max_range_mm <= 1e-9 * max_range_mm else None
    return d if d > 0.0 else 0.0


class BoardCalibration:
    """One board's baselines and curves."""

    __slots__ = ("cap_baseline_ff", "ind_baseline_raw", "amplitude_ff", "decay_mm",
                 "max_range_mm", "noise_ff", "threshold_ff", "exit_threshold_ff",
                 "verify_samples", "_cap_samples", "_ind_samples",
                 "track_tau_s", "track_max_gap_s", "_t_track", "_ind_track", "conservative")

    def __init__(self, cal: Calibration, max_range_mm: float,
                 noise_ff: float = DEFAULT_NOISE_FF,
                 verify_samples: int = DEFAULT_VERIFY_SAMPLES,
                 exit_ratio: float = 0.8, track_tau_s: float = DEFAULT_TRACK_TAU_S):
        if verify_samples < 1:
            raise ValueError("verify_samples must be >= 1")
        if not 0.0 < exit_ratio <= 1.0:
            raise ValueError("exit_ratio must be in (0, 1]")
        self.amplitude_ff = dict(cal.cap_amplitude_ff)
        self.amplitude_ff.setdefault(DEFAULT_MATERIAL, 420.0)
        self.amplitude_ff.setdefault("metal", self.amplitude_ff[DEFAULT_MATERIAL])
        self.decay_mm = float(cal.cap_decay_mm)
        self.max_range_mm = float(max_range_mm)
        self.noise_ff = float(noise_ff)
        # Presence threshold: the conservative (smallest-amplitude) of human and metal at
        # max range, never below the noise threshold.  Plastic (tiny amplitude) is only
        # seen close up, and then reads as a human farther away (docs/gateway.md).
        a_min = min(self.amplitude_ff.get("human", math.inf), self.amplitude_ff.get("metal",
                                                                                    math.inf))
        #: The curve every distance is read with: of the materials the distance contract
        #: covers (a human, metal, and both at once: a hand holding a tool), the one with
        #: the smallest amplitude, which reads any shift as the nearest object. The
        #: inductive channel can show that metal is there, never that no human is.
        self.conservative = min(CONTRACT_MATERIALS, key=lambda m: self.amplitude_ff[m])
        at_range = capacitance_shift_ff(self.max_range_mm, a_min, self.decay_mm)
        self.threshold_ff = max(self.noise_ff, at_range)
        # Hysteresis on presence: an object already seen stays until the shift falls below
        # this lower threshold (it then reads as at max range, the conservative side).
        self.exit_threshold_ff = max(self.noise_ff * exit_ratio, self.threshold_ff * exit_ratio)
        self.verify_samples = verify_samples
        self.cap_baseline_ff: float | None = float(cal.cap_baseline_ff) or None
        self.ind_baseline_raw: float | None = float(cal.ind_baseline) or None
        self._cap_samples: list[float] = []
        self._ind_samples: list[float] = []
        self.track_tau_s = float(track_tau_s)
        self.track_max_gap_s = 0.1
        self._t_track: float | None = None
        self._ind_track = self.ind_baseline_raw

    @property
    def ready(self) -> bool:
        """True once both baselines exist (stored, configured or re-baselined)."""
        return self.cap_baseline_ff is not None and self.ind_baseline_raw is not None

    def verify(self, cap_ff: float, ind_raw: int, tol_ff: float,
               tol_ppm: float) -> bool | None:
        """Feed a start-up sample (both words valid). After ``verify_samples`` of them:
        True if their medians agree with the baselines within ``tol_ff`` (capacitance) and
        ``tol_ppm`` (inductance), else False; None while collecting. Nothing is adopted."""
        if not self.ready:
            return None
        self._cap_samples.append(cap_ff)
        self._ind_samples.append(float(ind_raw))
        if len(self._cap_samples) < self.verify_samples:
            return None
        c = float(median(self._cap_samples))
        i = float(median(self._ind_samples))
        self._cap_samples = []
        self._ind_samples = []
        ib = self.ind_baseline_raw
        ppm = ((ib + 0.5) ** 2 / (i + 0.5) ** 2 - 1.0) * 1e6  # as units.ind_shift_ppm
        return abs(c - self.cap_baseline_ff) <= tol_ff and abs(ppm) <= tol_ppm  # type: ignore[operator]

    def set_baseline(self, cap_ff: float | None, ind_raw: float | None) -> None:
        """Adopt a new baseline (stored, or a re-baseline acknowledgement); ``None`` keeps
        that one."""
        if cap_ff is not None and math.isfinite(cap_ff):
            self.cap_baseline_ff = float(cap_ff)
        if ind_raw is not None and math.isfinite(ind_raw) and ind_raw > 0:
            self.ind_baseline_raw = self._ind_track = float(ind_raw)
        self._cap_samples = []
        self._ind_samples = []
        self._t_track = None

    def track(self, t: float, cap_ff: float, ind_raw: int) -> bool:
        """Follow slow drift with a sample taken while nothing is in range.

        First-order filter with time constant ``track_tau_s`` on the receive times; a gap
        longer than ``track_max_gap_s`` (an object was seen, frames were lost) restarts
        the clock.  The
        inductive baseline moves in steps of one raw count so that the caller's per-word
        cache stays valid between steps; returns True when it stepped.
        """
        t0 = self._t_track
        self._t_track = t
        if t0 is None or self.track_tau_s <= 0.0 or self.cap_baseline_ff is None:
            return False
        dt = t - t0
        if not 0.0 < dt <= self.track_max_gap_s:
            return False
        a = dt / self.track_tau_s
        self.cap_baseline_ff += a * (cap_ff - self.cap_baseline_ff)
        ib = self.ind_baseline_raw
        if ind_raw > 0 and ib is not None and self._ind_track is not None:
            self._ind_track += a * (ind_raw - self._ind_track)
            if abs(self._ind_track - ib) >= 1.0:
                self.ind_baseline_raw = float(round(self._ind_track))
                return True
        return False

    def track_pause(self) -> None:
        """An object is seen: the next ``track`` sample restarts the clock."""
        self._t_track = None

    def amplitude(self, material: str) -> float:
        return self.amplitude_ff.get(material, self.amplitude_ff[DEFAULT_MATERIAL])

    def present(self, shift_ff: float, was_present: bool) -> bool:
        """Whether a shift shows an object, with hysteresis (lower exit threshold)."""
        return shift_ff > (self.exit_threshold_ff if was_present else self.threshold_ff)

    def distance(self, shift_ff: float, material: str) -> float:
        """Distance (mm) of an object known to be present, with ``material``'s curve.

        Clamped to [0, max_range_mm]: a shift too small for the curve (an object leaving,
        within the presence hysteresis) reads as at max range.
        """
        if shift_ff <= 0.0:
            return self.max_range_mm
        d = self.decay_mm * _log(self.amplitude_ff[material] / shift_ff)
        if d >= self.max_range_mm:
            return self.max_range_mm
        return d if d > 0.0 else 0.0

    def shift_for(self, d_mm: float, material: str) -> float:
        """Forward model: the capacitance shift (fF) at ``d_mm`` for ``material``."""
        return capacitance_shift_ff(d_mm, self.amplitude(material), self.decay_mm)
