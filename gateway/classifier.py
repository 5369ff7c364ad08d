"""Material class from the inductance shift, with hysteresis and debounce (pure).

Metal lowers the coil's inductance (eddy currents), a human raises it slightly; both raise
the capacitance.  The inductive channel only sees metal at short range (tens of mm), so an
object that the capacitive channel sees but whose inductance shift is ambiguous is reported
as ``human``: the class the controller treats most carefully (docs/gateway.md).

Changes toward the safe class are taken at once (none -> human, metal -> human); changes
away from it (human -> metal, any -> none) need ``debounce`` consecutive samples, so a
single noisy sample can make the gateway more careful but never less.
"""

from __future__ import annotations

NONE, HUMAN, METAL = "none", "human", "metal"
MATERIALS = (NONE, HUMAN, METAL)

#: Default thresholds on the inductance shift (ppm of the baseline inductance), for the
#: board's front end (docs/gateway.md): noise ~1 ppm RMS, temperature ~25 ppm/degC, metal
#: -25 % at contact decaying over ~8 mm (seen to ~55 mm at -200 ppm), a human +500 ppm at
#: contact decaying like the capacitance (confirmed to ~125 mm at +30 ppm).
METAL_ENTER_PPM = -200.0
METAL_EXIT_PPM = -120.0
HUMAN_ENTER_PPM = 30.0
HUMAN_EXIT_PPM = 15.0
DEBOUNCE = 3


class MaterialClassifier:
    """One board's material state.  ``update`` once per valid data frame.

    ``material`` is the reported class; ``confirmed`` tells whether the inductive channel
    supports it (metal below the metal threshold, human above the small positive one)
    rather than it being the safe default for an ambiguous shift.
    """

    __slots__ = ("material", "confirmed", "metal_enter", "metal_exit", "human_enter",
                 "human_exit", "debounce", "_cand", "_count")

    def __init__(self, metal_enter_ppm: float = METAL_ENTER_PPM,
                 metal_exit_ppm: float = METAL_EXIT_PPM,
                 human_enter_ppm: float = HUMAN_ENTER_PPM,
                 human_exit_ppm: float = HUMAN_EXIT_PPM,
                 debounce: int = DEBOUNCE):
        if not metal_enter_ppm < metal_exit_ppm < 0.0:
            raise ValueError("need metal_enter_ppm < metal_exit_ppm < 0 (hysteresis)")
        if not 0.0 <= human_exit_ppm <= human_enter_ppm:
            raise ValueError("need 0 <= human_exit_ppm <= human_enter_ppm (hysteresis)")
        if debounce < 1:
            raise ValueError("debounce must be >= 1")
        self.metal_enter = metal_enter_ppm
        self.metal_exit = metal_exit_ppm
        self.human_enter = human_enter_ppm
        self.human_exit = human_exit_ppm
        self.debounce = debounce
        self.material = NONE
        self.confirmed = False
        self._cand = NONE
        self._count = 0

    def reset(self) -> None:
        self.material = NONE
        self.confirmed = False
        self._cand = NONE
        self._count = 0

    def update(self, present: bool, shift_ppm: float) -> str:
        """Feed one sample: ``present`` from the capacitive channel, the inductance shift."""
        prev = cur = self.material
        if not present:
            cand = NONE
        elif shift_ppm < (self.metal_exit if cur == METAL else self.metal_enter):
            cand = METAL
        else:
            cand = HUMAN
        if cand == cur:
            self._count = 0
        elif cand == HUMAN:
            self.material = cur = HUMAN
            self._count = 0
        else:
            if cand == self._cand:
                self._count += 1
            else:
                self._count = 1
            if self._count >= self.debounce:
                self.material = cur = cand
                self._count = 0
            elif cur == NONE:
                # an object appeared: it is there at once, as the safe class, while the
                # metal verdict is being confirmed
                self.material = cur = HUMAN
        self._cand = cand
        if cur == METAL:
            self.confirmed = True
        elif cur == HUMAN:
            was = self.confirmed and prev == HUMAN
            self.confirmed = shift_ppm > (self.human_exit if was else self.human_enter)
        else:
            self.confirmed = False
        return cur
