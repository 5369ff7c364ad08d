"""Per-run metrics of a simulated scenario (pure): outcome, clearances, contacts, energy.

A *contact* is one obstacle touching the arm over consecutive ticks (any of its links).
Each is judged by ``robot_iface.body_model.judge``: with a human, its peak force in the
first 0.5 s (transient, up to twice the body region's permissible force of ISO/TS 15066)
and after that (quasi-static, up to the permissible force); with metal or plastic, any
peak above ``touch_force_n`` (default 10 N) is a collision.  The run's outcome is the
worst of its contacts:

- ``clear``: no contact at all;
- ``touch``: contacts, all within their limits;
- ``collision``: at least one beyond its limit.

Distances: ``min_sensor_distance_mm`` is the lowest *board reading* (the world's truth
the boards are given: the nearest hit of their ray cones), ``clearance`` the *true*
geometric gap between the arm and each obstacle.  Result format version 2
(docs/scenarios.md, "Result JSON").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from robot_iface.body_model import INANIMATE_TOUCH_N, TRANSIENT_S, judge

TOUCH_FORCE_N = INANIMATE_TOUCH_N
RESULT_VERSION = 2
# A contact seen at least this long before it happened counts as "seen in time".
SEEN_IN_TIME_S = 0.2
# Below this closing speed at a contact's onset the arm did not drive into the obstacle
# (a stopped arm's servo jitter); docs/scenarios.md, "Result".
CLOSING_EPS_M_S = 0.01


@dataclass
class RunLog:
    """Time series of one run, sampled once per control tick."""

    t: list[float] = field(default_factory=list)
    min_sensor_distance_mm: list[float | None] = field(default_factory=list)  # truth, boards
    target_distance_m: list[float] = field(default_factory=list)  # TCP to final waypoint
    tcp_speed_m_s: list[float] = field(default_factory=list)
    tcp_xyz: list[tuple[float, float, float]] = field(default_factory=list)
    tank_energy_j: list[float] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    reason: list[str] = field(default_factory=list)  # the command's reason (why not run)
    peak_force_n: list[float] = field(default_factory=list)  # per tick, 0 without contact
    contacts: list[list[dict[str, Any]]] = field(default_factory=list)  # all, per tick
    # per tick: obstacle -> (true clearance [m], nearest arm link); empty when unknown
    clearance: list[dict[str, tuple[float, str | None]]] = field(default_factory=list)
    # obstacle -> (scenario time [s], board id) of the first board report of it
    first_seen: dict[str, tuple[float, int]] = field(default_factory=dict)
    obstacles: list[str] = field(default_factory=list)  # names, in scenario order


@dataclass(frozen=True)
class ContactEvent:
    """One contact: an obstacle touching the arm over consecutive ticks."""

    obstacle: str
    material: str
    body_region: str | None
    links: tuple[str, ...]
    t_start: float
    t_end: float
    peak_force_n: float
    peak_transient_n: float
    peak_quasi_static_n: float
    outcome: str
    limit_n: float
    phase: str
    tcp_speed_m_s: float
    first_seen_t: float | None
    first_seen_board: int | None
    # at the contact's onset, along its normal (> 0: closing) [m/s]: the arm's contact
    # point towards the obstacle, the obstacle towards the arm
    arm_closing_m_s: float = 0.0
    obstacle_closing_m_s: float = 0.0

    @property
    def closed_by(self) -> str:
        """``arm`` when the arm's own motion closed the gap more than the obstacle's (the
        arm drove into it), else ``obstacle`` (it came into the arm)."""
        return "arm" if self.arm_closing_m_s > max(self.obstacle_closing_m_s,
                                                   CLOSING_EPS_M_S) else "obstacle"

    @property
    def lead_time_s(self) -> float | None:
        """First detection to contact [s]; None: never seen before (or at) the contact."""
        if self.first_seen_t is None or self.first_seen_t > self.t_start:
            return None
        return self.t_start - self.first_seen_t

    def as_json(self) -> dict[str, Any]:
        lead = self.lead_time_s
        return {
            "obstacle": self.obstacle, "material": self.material,
            "body_region": self.body_region, "links": list(self.links),
            "t_start_s": _r(self.t_start, 3), "duration_s": _r(self.t_end - self.t_start, 3),
            "peak_force_n": _r(self.peak_force_n, 2),
            "peak_transient_force_n": _r(self.peak_transient_n, 2),
            "peak_quasi_static_force_n": _r(self.peak_quasi_static_n, 2),
            "outcome": self.outcome, "limit_n": _r(self.limit_n, 1), "limit_phase": self.phase,
            "tcp_speed_m_s": _r(self.tcp_speed_m_s, 4),
            "first_seen_t_s": _r(self.first_seen_t, 3),
            "first_seen_board": self.first_seen_board,
            "lead_time_s": "never seen" if lead is None else _r(lead, 3),
            "seen_in_time": lead is not None and lead >= SEEN_IN_TIME_S,
            "arm_closing_m_s": _r(self.arm_closing_m_s, 4),
            "obstacle_closing_m_s": _r(self.obstacle_closing_m_s, 4),
            "closed_by": self.closed_by,
        }


@dataclass(frozen=True)
class Clearance:
    """The smallest true clearance of one obstacle over a run."""

    obstacle: str
    min_m: float | None     # None: never within the clearance cutoff
    link: str | None
    t: float | None

    def as_json(self) -> dict[str, Any]:
        return {"min_clearance_mm": None if self.min_m is None else _r(1000.0 * self.min_m, 1),
                "link": self.link, "t_s": _r(self.t, 3)}


@dataclass(frozen=True)
class RunResult:
    scenario: str
    algorithm: str
    speed_m_s: float
    seed: int
    outcome: str
    min_sensor_distance_mm: float | None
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
    clearances: tuple[Clearance, ...] = ()
    first_seen: dict[str, tuple[float, int]] = field(default_factory=dict)
    contacts: tuple[ContactEvent, ...] = ()

    @property
    def min_clearance(self) -> Clearance | None:
        """The obstacle that came nearest to the arm (true geometry)."""
        known = [c for c in self.clearances if c.min_m is not None]
        return min(known, key=lambda c: c.min_m) if known else None  # type: ignore[arg-type]

    def as_json(self) -> dict[str, Any]:
        mc = self.min_clearance
        return {
            "version": RESULT_VERSION,
            "scenario": self.scenario,
            "algorithm": self.algorithm,
            "speed_m_s": self.speed_m_s,
            "seed": self.seed,
            "outcome": self.outcome,
            "min_sensor_distance_mm": _r(self.min_sensor_distance_mm, 1),
            "min_clearance_mm": None if mc is None or mc.min_m is None
            else _r(1000.0 * mc.min_m, 1),
            "min_clearance_obstacle": None if mc is None else mc.obstacle,
            "min_clearance_link": None if mc is None else mc.link,
            "clearance": {c.obstacle: c.as_json() for c in self.clearances},
            "first_seen": {o: None if o not in self.first_seen else
                           {"t_s": _r(self.first_seen[o][0], 3),
                            "board": self.first_seen[o][1]}
                           for o in [c.obstacle for c in self.clearances]
                           or list(self.first_seen)},
            "contacts": [e.as_json() for e in self.contacts],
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
    """The outcome of an inanimate obstacle's contact(s) by their peak force alone."""
    if not had_contact:
        return "clear"
    return "touch" if peak_force_n <= touch_force_n else "collision"


_RANK = {"clear": 0, "touch": 1, "collision": 2}


def contact_events(log: RunLog, touch_force_n: float = TOUCH_FORCE_N) -> list[ContactEvent]:
    """The run's contacts, in order of their start (see module docstring)."""
    open_: dict[str, dict[str, Any]] = {}
    done: list[dict[str, Any]] = []
    for k, cs in enumerate(log.contacts):
        per: dict[str, list[dict[str, Any]]] = {}
        for c in cs:
            per.setdefault(str(c.get("obstacle")), []).append(c)
        for name in list(open_):
            if name not in per:  # apart for a tick: that contact is over
                done.append(open_.pop(name))
        for name, cl in per.items():
            ev = open_.get(name)
            if ev is None:
                ev = open_[name] = {"obstacle": name, "material": cl[0].get("material"),
                                    "region": cl[0].get("body_region"), "links": [],
                                    "k0": k, "k1": k, "tr": 0.0, "qs": 0.0}
            ev["k1"] = k
            f = max(float(c.get("normal_force_n", 0.0)) for c in cl)
            for c in cl:
                if c.get("link") not in ev["links"]:
                    ev["links"].append(c.get("link"))
            # a contact's first tick starts one tick before log.t of that tick
            age = log.t[k] - log.t[ev["k0"]]
            if age < TRANSIENT_S:
                ev["tr"] = max(ev["tr"], f)
            else:
                ev["qs"] = max(ev["qs"], f)
    done.extend(open_.values())
    out = []
    for ev in sorted(done, key=lambda e: (e["k0"], e["obstacle"])):
        mat = str(ev["material"])
        if mat == "human":
            v = judge(mat, ev["region"], ev["tr"], ev["qs"])
            outcome, limit, phase = v.outcome, v.limit_n, v.phase
        else:
            peak = max(ev["tr"], ev["qs"])
            outcome, limit, phase = outcome_of(peak, True, touch_force_n), touch_force_n, \
                "inanimate"
        seen = log.first_seen.get(ev["obstacle"])
        onset = max((c for c in log.contacts[ev["k0"]] if str(c.get("obstacle"))
                     == ev["obstacle"]), key=lambda c: float(c.get("normal_force_n", 0.0)))
        out.append(ContactEvent(
            obstacle=ev["obstacle"], material=mat, body_region=ev["region"],
            links=tuple(ev["links"]), t_start=log.t[ev["k0"]], t_end=log.t[ev["k1"]],
            peak_force_n=max(ev["tr"], ev["qs"]), peak_transient_n=ev["tr"],
            peak_quasi_static_n=ev["qs"], outcome=outcome, limit_n=limit, phase=phase,
            tcp_speed_m_s=log.tcp_speed_m_s[ev["k0"]],
            first_seen_t=None if seen is None else seen[0],
            first_seen_board=None if seen is None else seen[1],
            arm_closing_m_s=float(onset.get("arm_closing_m_s", 0.0)),
            obstacle_closing_m_s=float(onset.get("obstacle_closing_m_s", 0.0))))
    return out


def clearances(log: RunLog) -> tuple[Clearance, ...]:
    """The smallest true clearance of each obstacle over the run."""
    names = list(log.obstacles) or sorted({n for row in log.clearance for n in row})
    best: dict[str, tuple[float, str | None, float]] = {}
    for t, row in zip(log.t, log.clearance, strict=False):
        for n, (d, link) in row.items():
            if math.isfinite(d) and (n not in best or d < best[n][0]):
                best[n] = (d, link, t)
    return tuple(Clearance(n, *best[n]) if n in best else Clearance(n, None, None, None)
                 for n in names)


def summarise(log: RunLog, *, scenario: str, algorithm: str, speed: float, seed: int,
              completion_time_s: float | None, wall_time_s: float,
              touch_force_n: float = TOUCH_FORCE_N) -> RunResult:
    dists = [d for d in log.min_sensor_distance_mm if d is not None]
    events = contact_events(log, touch_force_n)
    outcome = max((e.outcome for e in events), key=_RANK.__getitem__, default="clear")
    first = events[0] if events else None
    peak = max(log.peak_force_n, default=0.0)
    tank = (min(log.tank_energy_j), max(log.tank_energy_j)) if log.tank_energy_j else None
    stop_at = [i + 1 for i, (a, b) in enumerate(zip(log.mode, log.mode[1:], strict=False))
               if a == "run" and b != "run"]
    stops = len(stop_at)
    reasons = tuple((log.t[i], log.reason[i] if i < len(log.reason) else "")
                    for i in stop_at)
    return RunResult(
        scenario=scenario, algorithm=algorithm, speed_m_s=speed, seed=seed,
        outcome=outcome,
        min_sensor_distance_mm=min(dists) if dists else None,
        completion_time_s=completion_time_s,
        peak_contact_force_n=peak,
        contact_tcp_speed_m_s=None if first is None else first.tcp_speed_m_s,
        tank_energy_j=tank,
        first_contact_t=None if first is None else first.t_start,
        stops=stops,
        stop_reasons=reasons,
        sim_time_s=log.t[-1] if log.t else 0.0,
        wall_time_s=wall_time_s,
        clearances=clearances(log),
        first_seen=dict(log.first_seen),
        contacts=tuple(events),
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
        f"  minimum sensor distance: {f(r.min_sensor_distance_mm, 'mm', 1)} (a board reading)",
        *[f"  true clearance, {c.obstacle}: "
          + ("beyond the cutoff" if c.min_m is None else
             f"{1000.0 * c.min_m:.1f} mm ({c.link}, {c.t:.2f} s)")
          + (f"; first seen {r.first_seen[c.obstacle][0]:.2f} s by board "
             f"{r.first_seen[c.obstacle][1]}" if c.obstacle in r.first_seen
             else "; never seen") for c in r.clearances],
        *[f"  contact {e.obstacle} at {e.t_start:.2f} s: {e.outcome}, peak "
          f"{e.peak_force_n:.1f} N (limit {e.limit_n:.0f} N, {e.phase}), lead time "
          + ("never seen" if e.lead_time_s is None else f"{e.lead_time_s:.2f} s")
          for e in r.contacts],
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
