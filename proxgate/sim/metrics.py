"""Per-run metrics of a simulated scenario (pure): outcome, distances, forces, energy.

Outcome of a run, from the contacts between the arm and the obstacles:

- ``clear``: no contact at all;
- ``touch``: contact (a touching point, with or without force) whose peak normal force
  stayed at or below ``touch_force_n``
  (default 30 N: below the transient-contact force that ISO/TS 15066 allows on the hand,
  and the scale of the paper's "slight shaking of the obstacle");
- ``collision``: any contact above it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

TOUCH_FORCE_N = 30.0


@dataclass
class RunLog:
    """Time series of one run, sampled once per control tick."""

    t: list[float] = field(default_factory=list)
    min_distance_mm: list[float | None] = field(default_factory=list)  # truth, all sensors
    target_distance_m: list[float] = field(default_factory=list)  # TCP to final waypoint
    tcp_speed_m_s: list[float] = field(default_factory=list)
    tcp_xyz: list[tuple[float, float, float]] = field(default_factory=list)
    tank_energy_j: list[float] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    reason: list[str] = field(default_factory=list)  # the command's reason (why not run)
    peak_force_n: list[float] = field(default_factory=list)  # per tick, 0 without contact
    contacts: list[dict[str, Any]] = field(default_factory=list)  # first contact per tick


@dataclass(frozen=True)
class RunResult:
    scenario: str
    algorithm: str
    speed_m_s: float
    seed: int
    outcome: str
    min_distance_mm: float | None
    completion_time_s: float | None
    peak_contact_force_n: float
    contact_tcp_speed_m_s: float | None
    tank_energy_j: tuple[float, float] | None
    first_contact_t: float | None
    stops: int
    sim_time_s: float
    wall_time_s: float
    # (time, reason) of each controlled stop, the reason the controller gave
    stop_reasons: tuple[tuple[float, str], ...] = ()

    def as_json(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "algorithm": self.algorithm,
            "speed_m_s": self.speed_m_s,
            "seed": self.seed,
            "outcome": self.outcome,
            "min_distance_mm": _r(self.min_distance_mm, 1),
            "completion_time_s": _r(self.completion_time_s, 3),
            "peak_contact_force_n": _r(self.peak_contact_force_n, 2),
            "contact_tcp_speed_m_s": _r(self.contact_tcp_speed_m_s, 4),
            "tank_energy_j": None if self.tank_energy_j is None
            else [_r(self.tank_energy_j[0], 4), _r(self.tank_energy_j[1], 4)],
            "first_contact_t_s": _r(self.first_contact_t, 3),
            "controlled_stops": self.stops,
            "controlled_stop_reasons": [{"t_s": _r(t, 3), "reason": why}
                                        for t, why in self.stop_reasons],
            "sim_time_s": _r(self.sim_time_s, 3),
            "wall_time_s": _r(self.wall_time_s, 3),
        }


def _r(x: float | None, nd: int) -> float | None:
    return None if x is None else round(float(x), nd)


def outcome_of(peak_force_n: float, had_contact: bool,
               touch_force_n: float = TOUCH_FORCE_N) -> str:
    if not had_contact:
        return "clear"
    return "touch" if peak_force_n <= touch_force_n else "collision"


def summarise(log: RunLog, *, scenario: str, algorithm: str, speed: float, seed: int,
              completion_time_s: float | None, wall_time_s: float,
              touch_force_n: float = TOUCH_FORCE_N) -> RunResult:
    dists = [d for d in log.min_distance_mm if d is not None]
    # a contact point with no force yet (resting against the arm) is a touch too
    first = next((i for i, c in enumerate(log.contacts) if c), None)
    peak = max(log.peak_force_n, default=0.0)
    tank = (min(log.tank_energy_j), max(log.tank_energy_j)) if log.tank_energy_j else None
    stop_at = [i + 1 for i, (a, b) in enumerate(zip(log.mode, log.mode[1:], strict=False))
               if a == "run" and b != "run"]
    stops = len(stop_at)
    reasons = tuple((log.t[i], log.reason[i] if i < len(log.reason) else "")
                    for i in stop_at)
    return RunResult(
        scenario=scenario, algorithm=algorithm, speed_m_s=speed, seed=seed,
        outcome=outcome_of(peak, first is not None, touch_force_n),
        min_distance_mm=min(dists) if dists else None,
        completion_time_s=completion_time_s,
        peak_contact_force_n=peak,
        contact_tcp_speed_m_s=None if first is None else log.tcp_speed_m_s[first],
        tank_energy_j=tank,
        first_contact_t=None if first is None else log.t[first],
        stops=stops,
        stop_reasons=reasons,
        sim_time_s=log.t[-1] if log.t else 0.0,
        wall_time_s=wall_time_s,
    )


MAX_STOPS_SHOWN = 8  # controlled stops listed in the text result (--json has all)


def _short(reason: str, width: int = 100) -> str:
    return reason if len(reason) <= width else reason[:width - 3] + "..."


def format_result(r: RunResult) -> str:
    def f(x: float | None, unit: str, nd: int = 2) -> str:
        return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) \
            else f"{x:.{nd}f} {unit}"

    tank = "n/a" if r.tank_energy_j is None else \
        f"[{r.tank_energy_j[0]:.3f}, {r.tank_energy_j[1]:.3f}] J"
    lines = [
        f"scenario {r.scenario}, algorithm {r.algorithm}, max TCP speed {r.speed_m_s} m/s, "
        f"seed {r.seed}",
        f"  outcome:                 {r.outcome}",
        f"  minimum sensor distance: {f(r.min_distance_mm, 'mm', 1)}",
        f"  time to complete:        "
        f"{f(r.completion_time_s, 's') if r.completion_time_s is not None else 'not completed'}",
        f"  peak contact force:      {f(r.peak_contact_force_n, 'N')}",
        f"  TCP speed at contact:    {f(r.contact_tcp_speed_m_s, 'm/s', 3)}",
        f"  tank energy range:       {tank}",
        f"  controlled stops:        {r.stops}",
        *(f"    at {t:.2f} s: {_short(why) or '(no reason given)'}"
          for t, why in r.stop_reasons[:MAX_STOPS_SHOWN]),
        *([f"    ... and {len(r.stop_reasons) - MAX_STOPS_SHOWN} more (--json lists all)"]
          if len(r.stop_reasons) > MAX_STOPS_SHOWN else []),
        f"  simulated {r.sim_time_s:.2f} s in {r.wall_time_s:.2f} s wall",
    ]
    return "\n".join(lines)
