"""URScript command lines for joint-velocity streaming (pure formatting).

The backend sends one line per control tick to the controller's script port:

* ``speedj([qd1, ..., qd6], a, t)``: accelerate the joints to ``qd`` [rad/s] with leading
  joint acceleration ``a`` [rad/s^2]; ``t`` [s] is how long the call lasts (CB2 1.x:
  the minimum time before it returns; CB3 3.2+: the time after which it returns even if
  the speed was not reached).  Each new line replaces the running one, so streaming at
  the tick rate with ``t`` a few ticks long rides over one lost packet.
* ``stopj(a)``: decelerate every joint to rest with ``a`` [rad/s^2].

Values are checked before formatting: anything non-finite, a wrong count or a
non-positive ``a`` / ``t`` raises ``ValueError``, so a malformed line is never sent.
Numbers are written in fixed notation with 6 decimals (1 urad/s; URScript has no need
for exponents and not every controller version parses them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

DECIMALS = 6


def _fmt(x: float) -> str:
    s = f"{x:.{DECIMALS}f}"
    return s[1:] if s.startswith("-") and float(s) == 0.0 else s  # no "-0.000000"


def _finite(name: str, x: object) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        try:
            x = float(x)  # numpy scalars
        except (TypeError, ValueError):
            raise ValueError(f"{name}: expected a number, got {x!r}") from None
    x = float(x)
    if not math.isfinite(x):
        raise ValueError(f"{name}: expected a finite number, got {x!r}")
    return x


def _positive(name: str, x: object) -> float:
    v = _finite(name, x)
    if v <= 0.0:
        raise ValueError(f"{name}: expected a number > 0, got {v!r}")
    if float(_fmt(v)) <= 0.0:  # it would reach the controller as 0
        raise ValueError(f"{name}: expected a number >= {10.0 ** -DECIMALS:g} "
                         f"(written with {DECIMALS} decimals), got {v!r}")
    return v


def speedj(qd: Sequence[float], a: float, t: float) -> str:
    """``speedj([...], a, t)\\n`` for 6 finite joint velocities [rad/s]."""
    if len(qd) != 6:
        raise ValueError(f"qd: expected 6 joint velocities, got {len(qd)}")
    vals = [_finite(f"qd[{i}]", x) for i, x in enumerate(qd)]
    return (f"speedj([{', '.join(_fmt(v) for v in vals)}], "
            f"{_fmt(_positive('a', a))}, {_fmt(_positive('t', t))})\n")


def stopj(a: float) -> str:
    """``stopj(a)\\n``: decelerate every joint to rest with ``a`` [rad/s^2]."""
    return f"stopj({_fmt(_positive('a', a))})\n"
