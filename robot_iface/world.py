"""Scenarios: obstacle shapes, materials and scripted motion, loaded from YAML (pure).

A scenario file (``configs/scenarios/<name>.yaml``, format in docs/scenarios.md) names the
obstacles of one experiment, how each moves, and the config keys the experiment overrides
(the pick-and-place trajectory, its maximum TCP speed, ...).  This module parses and
validates the file (errors name the file and the key) and evaluates the scripted motion
as plain functions of time and of what the world reports (where the target point on the
arm is, how far the obstacle is from it, whether it touches the arm); pybullet_arm.py
places the bodies.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from common import config as cfgmod
from common.config import ConfigError
from robot_iface.body_model import BODY_REGIONS, DEFAULT_BODY_REGION

SCENARIO_DIR = cfgmod.REPO_ROOT / "configs" / "scenarios"
SHAPES = ("box", "cylinder", "capsule", "sphere", "human_arm")
MOTIONS = ("static", "waypoints", "approach", "touch")
# Where an obstacle waits before its ``appear_s``: far below the cell, out of every ray's
# and every link's reach.
PARKED = (0.0, 0.0, -100.0)
Vec3 = tuple[float, float, float]
PLANE_DEFAULTS = {"name": "plane", "material": "plastic", "size": [4.0, 4.0],
                  "center": [0.0, 0.0], "thickness": 0.05}
# The UR10's base stands on z = 0 within this radius [m]: a plane there must be below it.
BASE_FOOTPRINT_M = 0.1
BASE_CLEARANCE_M = 0.005  # the base mesh reaches 1 mm below z = 0
# A human hand and forearm (capsules, metres): radius, length of the cylindrical part.
HAND = (0.04, 0.10)
FOREARM = (0.045, 0.25)


# ---------------------------------------------------------------------------
# Data


@dataclass(frozen=True)
class Waypoint:
    t: float
    pos: tuple[float, float, float]
    rpy: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Target:
    """A point fixed to an arm link: ``offset`` [m] in the link's URDF frame."""

    link: str
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Obstacle:
    """One body of the scenario.  ``key`` is where it is in its file (for errors)."""

    name: str
    material: str
    shape: str
    key: str
    size: tuple[float, float, float] = (0.1, 0.1, 0.1)  # box: full extents [m]
    radius: float = 0.05  # cylinder, capsule, sphere
    length: float = 0.1  # cylinder (full), capsule (cylindrical part, without the caps)
    hand: tuple[float, float] = HAND  # human_arm: (radius, length)
    forearm: tuple[float, float] = FOREARM
    motion: str = "static"
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    waypoints: tuple[Waypoint, ...] = ()
    loop: bool = False
    target: Target | None = None
    start_s: float = 0.0
    speed_m_s: float = 0.1
    stop_distance_m: float = 0.05
    track: bool = True
    hold_s: float | None = None
    aim: bool = False  # approach/touch: local +z along the direction of motion
    body_region: str | None = None  # human: ISO/TS 15066 body region (body_model.py)

    @property
    def region(self) -> str | None:
        """The body region its contacts are judged by (humans only; default a hand)."""
        if self.material != "human":
            return None
        return self.body_region or DEFAULT_BODY_REGION
    appear_s: float = 0.0  # absent (parked at PARKED) before this scenario time


@dataclass(frozen=True)
class Scenario:
    name: str
    path: str
    description: str = ""
    duration_s: float = 10.0
    config: dict[str, Any] = field(default_factory=dict)  # overrides of config keys
    q0: tuple[float, ...] | None = None  # initial joints (default: first waypoint)
    obstacles: tuple[Obstacle, ...] = ()
    # "task": scripted motions' times count from the task's start (the arm's first
    # reference motion); "absolute": from the start of the run
    timing: str = "task"
    tags: dict[str, Any] = field(default_factory=dict)  # free metadata, not interpreted
    after_completion_s: float = 0.5  # the run goes on this long after the task completes

    def obstacle(self, name: str) -> Obstacle:
        for o in self.obstacles:
            if o.name == name:
                return o
        raise KeyError(name)


# ---------------------------------------------------------------------------
# Parsing


class _Check:
    """Value checks whose errors name the scenario file and the dotted key."""

    def __init__(self, file: str):
        self.file = file

    def err(self, key: str, expected: str, got: Any) -> ConfigError:
        return ConfigError(self.file, key, expected, got)

    def mapping(self, key: str, v: Any, allowed: Sequence[str],
                required: Sequence[str] = ()) -> dict[str, Any]:
        if not isinstance(v, dict):
            raise self.err(key, "a mapping", v)
        for k in v:
            if k not in allowed:
                raise self.err(f"{key}.{k}" if key else str(k),
                               f"one of the keys {sorted(allowed)}", "unknown key")
        for k in required:
            if k not in v:
                raise self.err(f"{key}.{k}" if key else k, "a value (required)", None)
        return v

    def num(self, key: str, v: Any, lo: float | None = None, lo_open: bool = False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.err(key, "a finite number", v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.err(key, f"a number {'>' if lo_open else '>='} {lo}", v)
        return float(v)

    def vec(self, key: str, v: Any, n: int, lo: float | None = None,
            lo_open: bool = False) -> tuple[float, ...]:
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.err(key, f"a list of {n} numbers", v)
        return tuple(self.num(f"{key}[{i}]", x, lo, lo_open) for i, x in enumerate(v))

    def str_(self, key: str, v: Any, choices: Sequence[str] | None = None) -> str:
        if not isinstance(v, str) or not v:
            raise self.err(key, "a non-empty string", v)
        if choices is not None and v not in choices:
            raise self.err(key, f"one of {list(choices)}", v)
        return v

    def bool_(self, key: str, v: Any) -> bool:
        if not isinstance(v, bool):
            raise self.err(key, "true or false", v)
        return v


_COMMON_KEYS = ("name", "material", "shape", "size", "radius", "length", "hand", "forearm",
                "motion", "pos", "rpy", "body_region", "appear_s")
_MOTION_KEYS = {
    "static": (),
    "waypoints": ("waypoints", "loop"),
    "approach": ("target", "start_s", "speed_m_s", "stop_distance_m", "track", "hold_s",
                 "aim"),
    "touch": ("target", "start_s", "speed_m_s", "track", "hold_s", "aim"),
}


def _parse_obstacle(c: _Check, key: str, raw: Any) -> Obstacle:
    if not isinstance(raw, dict):
        raise c.err(key, "a mapping", raw)
    motion = c.str_(f"{key}.motion", raw.get("motion", "static"), MOTIONS)
    m = c.mapping(key, raw, _COMMON_KEYS + _MOTION_KEYS[motion], ("name", "material", "shape"))
    kw: dict[str, Any] = {
        "name": c.str_(f"{key}.name", m["name"]),
        "material": c.str_(f"{key}.material", m["material"], cfgmod.MATERIALS),
        "shape": c.str_(f"{key}.shape", m["shape"], SHAPES),
        "motion": motion,
        "key": key,
    }
    if "body_region" in m:
        if kw["material"] != "human":
            raise c.err(f"{key}.body_region", "no body_region for a "
                        f"{kw['material']} obstacle (humans only)", m["body_region"])
        kw["body_region"] = c.str_(f"{key}.body_region", m["body_region"],
                                   list(BODY_REGIONS))
    shape = kw["shape"]
    need = {"box": ("size",), "cylinder": ("radius", "length"), "capsule": ("radius", "length"),
            "sphere": ("radius",), "human_arm": ()}[shape]
    for k in need:
        if k not in m:
            raise c.err(f"{key}.{k}", f"a value (required for shape {shape})", None)
    for k in ("size", "radius", "length", "hand", "forearm"):
        if k in m and k not in need and not (shape == "human_arm" and k in ("hand", "forearm")):
            raise c.err(f"{key}.{k}", f"no {k} for shape {shape}", m[k])
    if "size" in m:
        kw["size"] = c.vec(f"{key}.size", m["size"], 3, 0.0, lo_open=True)
    if "radius" in m:
        kw["radius"] = c.num(f"{key}.radius", m["radius"], 0.0, lo_open=True)
    if "length" in m:
        kw["length"] = c.num(f"{key}.length", m["length"], 0.0, lo_open=shape == "cylinder")
    for part in ("hand", "forearm"):
        if part in m:
            pm = c.mapping(f"{key}.{part}", m[part], ("radius", "length"))
            default = HAND if part == "hand" else FOREARM
            kw[part] = (c.num(f"{key}.{part}.radius", pm.get("radius", default[0]), 0.0, True),
                        c.num(f"{key}.{part}.length", pm.get("length", default[1]), 0.0))
    if "rpy" in m:
        kw["rpy"] = c.vec(f"{key}.rpy", m["rpy"], 3)
    if "appear_s" in m:
        kw["appear_s"] = c.num(f"{key}.appear_s", m["appear_s"], 0.0)

    if motion == "waypoints":
        if "pos" in m:
            raise c.err(f"{key}.pos", "no pos with motion waypoints (the first waypoint's)",
                        m["pos"])
        wraw = m.get("waypoints")
        if not isinstance(wraw, list) or not wraw:
            raise c.err(f"{key}.waypoints", "a non-empty list of {t, pos, rpy?}", wraw)
        wps = []
        for i, w in enumerate(wraw):
            wk = f"{key}.waypoints[{i}]"
            wm = c.mapping(wk, w, ("t", "pos", "rpy"), ("t", "pos"))
            t = c.num(f"{wk}.t", wm["t"], 0.0)
            if wps and t <= wps[-1].t:
                raise c.err(f"{wk}.t", f"a time after the previous waypoint's {wps[-1].t}", t)
            wps.append(Waypoint(t, c.vec(f"{wk}.pos", wm["pos"], 3),
                                c.vec(f"{wk}.rpy", wm["rpy"], 3) if "rpy" in wm else None))
        kw["waypoints"] = tuple(wps)
        kw["pos"] = wps[0].pos
        if wps[0].rpy is not None:
            if "rpy" in m:
                raise c.err(f"{key}.rpy", "rpy either on the obstacle or on its waypoints",
                            m["rpy"])
            kw["rpy"] = wps[0].rpy
        kw["loop"] = c.bool_(f"{key}.loop", m.get("loop", False))
        if kw["loop"] and len(wps) < 2:
            raise c.err(f"{key}.loop", "at least 2 waypoints to loop over", True)
    else:
        if "pos" not in m:
            raise c.err(f"{key}.pos", "a value (required)", None)
        kw["pos"] = c.vec(f"{key}.pos", m["pos"], 3)

    if motion in ("approach", "touch"):
        if "target" not in m:
            raise c.err(f"{key}.target", "a value (required for motion "
                        f"{motion}): {{link, offset}}", None)
        tm = c.mapping(f"{key}.target", m["target"], ("link", "offset"), ("link",))
        kw["target"] = Target(c.str_(f"{key}.target.link", tm["link"]),
                              c.vec(f"{key}.target.offset", tm.get("offset", [0, 0, 0]), 3))
        kw["start_s"] = c.num(f"{key}.start_s", m.get("start_s", 0.0), 0.0)
        kw["speed_m_s"] = c.num(f"{key}.speed_m_s", m.get("speed_m_s", 0.1), 0.0, True)
        if motion == "approach":
            kw["stop_distance_m"] = c.num(f"{key}.stop_distance_m",
                                          m.get("stop_distance_m", 0.05), 0.0)
        kw["track"] = c.bool_(f"{key}.track", m.get("track", True))
        kw["aim"] = c.bool_(f"{key}.aim", m.get("aim", False))
        if kw["aim"] and "rpy" in m:
            raise c.err(f"{key}.rpy", "no rpy with aim: true (the motion orients it)",
                        m["rpy"])
        if m.get("hold_s") is not None:
            kw["hold_s"] = c.num(f"{key}.hold_s", m["hold_s"], 0.0)
    return Obstacle(**kw)


def parse_scenario(data: Any, path: str | Path, links: Sequence[str] | None = None) -> Scenario:
    """Validate a scenario given as parsed YAML; ``path`` names it in errors.

    ``links``, when given, are the arm's link names that ``target.link`` must be one of.
    """
    c = _Check(str(path))
    m = c.mapping("", data, ("name", "description", "duration_s", "config", "arm", "obstacles",
                             "timing", "tags", "plane", "after_completion_s"), ("name",))
    name = c.str_("name", m["name"])
    desc = m.get("description", "")
    if not isinstance(desc, str):
        raise c.err("description", "a string", desc)
    duration = c.num("duration_s", m.get("duration_s", 10.0), 0.0, lo_open=True)
    over = m.get("config") or {}
    if not isinstance(over, dict):
        raise c.err("config", "a mapping of config keys to override", over)
    if "boards" in over:
        # the boards are the hardware, not an experiment's choice
        raise c.err("config.boards", "no boards override in a scenario", "boards")
    q0 = None
    if m.get("arm") is not None:
        am = c.mapping("arm", m["arm"], ("q0",))
        if "q0" in am:
            q0 = c.vec("arm.q0", am["q0"], 6)
    oraw = m.get("obstacles") or []
    if not isinstance(oraw, list):
        raise c.err("obstacles", "a list of obstacles", oraw)
    obstacles = tuple(_parse_obstacle(c, f"obstacles[{i}]", o) for i, o in enumerate(oraw))
    if m.get("plane") is not None:
        obstacles = (*obstacles, _parse_plane(c, m["plane"]))
    tags = m.get("tags") or {}
    if not isinstance(tags, dict) or not all(isinstance(k, str) for k in tags):
        raise c.err("tags", "a mapping of free keys (strings) to values", tags)
    after = c.num("after_completion_s", m.get("after_completion_s", 0.5), 0.0)
    seen: set[str] = set()
    for o in obstacles:
        if o.name in seen:
            raise c.err(f"{o.key}.name", "a name not used by another obstacle", o.name)
        seen.add(o.name)
        if links is not None and o.target is not None and o.target.link not in links:
            raise c.err(f"{o.key}.target.link", f"a link of the arm: one of {list(links)}",
                        o.target.link)
    timing = c.str_("timing", m.get("timing", "task"), ("task", "absolute"))
    return Scenario(name=name, path=str(path), description=desc.strip(), duration_s=duration,
                    config=over, q0=q0, obstacles=obstacles, tags=dict(tags), timing=timing,
                    after_completion_s=after)


def _parse_plane(c: _Check, raw: Any) -> Obstacle:
    """``plane:``, a floor or table: a static box whose top face is at ``z``."""
    m = c.mapping("plane", raw, ("name", "z", "material", "size", "center", "thickness",
                                 "appear_s"), ("z",))
    v = {**PLANE_DEFAULTS, **m}
    z = c.num("plane.z", v["z"])
    sx, sy = c.vec("plane.size", v["size"], 2, 0.0, lo_open=True)
    cx, cy = c.vec("plane.center", v["center"], 2)
    th = c.num("plane.thickness", v["thickness"], 0.0, lo_open=True)
    over_base = abs(cx) < sx / 2 + BASE_FOOTPRINT_M and abs(cy) < sy / 2 + BASE_FOOTPRINT_M
    if over_base and z > -BASE_CLEARANCE_M:
        raise c.err("plane.z", "a height <= -0.005 (the plane reaches under the robot's base, "
                    "which stands on z = 0), or a size/center that keeps it beside the base",
                    z)
    return Obstacle(name=c.str_("plane.name", v["name"]),
                    material=c.str_("plane.material", v["material"], cfgmod.MATERIALS),
                    shape="box", key="plane", size=(sx, sy, th), pos=(cx, cy, z - th / 2),
                    appear_s=c.num("plane.appear_s", v.get("appear_s", 0.0), 0.0))


def present(o: Obstacle, t: float) -> bool:
    """Whether obstacle ``o`` is in the cell at scenario time ``t`` (see ``appear_s``)."""
    return t >= o.appear_s


def scenario_names() -> list[str]:
    """Names of the scenarios shipped in ``configs/scenarios/``."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def resolve(name_or_path: str | Path) -> Path:
    """A shipped scenario's name (``static-metal``) or the path of a scenario file."""
    s = str(name_or_path)
    p = Path(s)
    if p.suffix in (".yaml", ".yml") or "/" in s or p.is_file():
        return p
    cand = SCENARIO_DIR / f"{s}.yaml"
    if not cand.is_file():
        raise ConfigError("--scenario", "scenario",
                          f"a scenario file or one of {scenario_names()}", s)
    return cand


def load_scenario(name_or_path: str | Path, links: Sequence[str] | None = None) -> Scenario:
    """Load and validate a scenario by name or path (errors name the file and key)."""
    p = resolve(name_or_path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(p, "(file)", "a readable scenario YAML file", str(e)) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(p, "(file)", "valid YAML", str(e)) from None
    return parse_scenario(data, p, links)


def scenario_config(scenario: Scenario, config_path: str | Path | None = None,
                    overrides: dict[str, Any] | None = None,
                    options: Mapping[str, str] | None = None) -> cfgmod.Config:
    """The config file with the scenario's ``config:`` overrides merged in, validated.

    ``overrides`` (command-line ones) are applied last; ``options`` names the option of
    each (``config.load``).  An error the scenario's keys cause names the scenario file
    and ``config.<key>``.
    """
    # the config itself must be valid alone
    base = cfgmod.load(config_path, overrides, options)
    if not scenario.config:
        return base
    merged = cfgmod.merge(scenario.config, overrides or {})
    try:
        return cfgmod.load(config_path, merged)
    except ConfigError as e:
        raise ConfigError(scenario.path, f"config.{e.key}", e.expected, e.got) from None


# ---------------------------------------------------------------------------
# Motion (pure)


def quat_from_rpy(rpy: Sequence[float]) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of roll-pitch-yaw (fixed axes X, then Y, then Z), as URDF."""
    r, p, y = (0.5 * a for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), \
        math.cos(y), math.sin(y)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def quat_z_along(u: Sequence[float]) -> tuple[float, float, float, float]:
    """A quaternion (x, y, z, w) turning the local +z axis onto the direction ``u``."""
    # plain floats: numpy's per-call overhead is most of the cost on a 3-vector, and
    # sqrt(x*x + y*y + z*z) is what np.linalg.norm computes, to the bit
    x, y, z = (float(a) for a in u)
    n = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / n, y / n, z / n
    pitch = math.acos(max(-1.0, min(1.0, z)))
    yaw = math.atan2(y, x) if math.hypot(x, y) > 1e-12 else 0.0
    return quat_from_rpy((0.0, pitch, yaw))


def waypoint_pose(o: Obstacle, t: float) -> tuple[Vec3, tuple[float, ...]]:
    """Position and rpy of a ``waypoints`` (or ``static``) obstacle at scenario time ``t``.

    Linear between waypoints; before the first and after the last it holds still, or with
    ``loop`` it starts over from the first after the last.
    """
    wps = o.waypoints
    if o.motion != "waypoints" or not wps:
        return _vec3(o.pos), o.rpy
    t0, t1 = wps[0].t, wps[-1].t
    if o.loop and t > t1:
        t = t0 + (t - t0) % (t1 - t0) if t1 > t0 else t0
    rpys = [w.rpy if w.rpy is not None else o.rpy for w in wps]
    if t <= t0:
        return _vec3(wps[0].pos), rpys[0]
    if t >= t1:
        return _vec3(wps[-1].pos), rpys[-1]
    i = max(k for k in range(len(wps)) if wps[k].t <= t)
    a, b = wps[i], wps[i + 1]
    s = (t - a.t) / (b.t - a.t)
    r = 1 - s
    pos = (r * a.pos[0] + s * b.pos[0], r * a.pos[1] + s * b.pos[1],
           r * a.pos[2] + s * b.pos[2])
    rpy = tuple(r * x + s * y for x, y in zip(rpys[i], rpys[i + 1], strict=True))
    return pos, rpy


class ApproachTrack:
    """The state of an ``approach`` or ``touch`` obstacle (one per obstacle).

    Phases: ``waiting`` at ``pos`` until ``start_s``; ``approaching`` the target point at
    ``speed_m_s`` until it touches the arm, or (``approach``) its gap to the arm is at most
    ``stop_distance_m``; ``holding`` for ``hold_s`` (for ever without one); ``retreating``
    to ``pos``; ``done``.  A person reaching for one link stops at whatever part of the arm
    comes first.
    """

    def __init__(self, o: Obstacle):
        if o.motion not in ("approach", "touch"):
            raise ValueError(f"{o.name}: motion {o.motion} is not approach or touch")
        self.o = o
        # 3-vectors as float tuples: stepped every physics step, where numpy's per-call
        # overhead on three numbers costs more than the arithmetic
        self._home = _vec3(o.pos)
        self.xyz = self._home  # the position [m], as floats
        self.phase = "waiting"
        self._aim: Vec3 | None = None
        self._t_reached: float | None = None
        self.direction: Vec3 | None = None  # of the last approach step (unit)
        # orientation() of the direction it was last asked for (the same tuple: it holds
        # still while waiting, holding and retreating)
        self._q_of: tuple[Vec3 | None, tuple[float, float, float, float]] | None = None

    @property
    def pos(self) -> np.ndarray:
        """The obstacle's position now [m]."""
        return np.array(self.xyz)

    def _move_to(self, goal: Vec3, dt: float, steer: bool = False) -> bool:
        px, py, pz = self.xyz
        dx, dy, dz = goal[0] - px, goal[1] - py, goal[2] - pz
        n = math.sqrt(dx * dx + dy * dy + dz * dz)
        if steer and n > 1e-9:
            self.direction = (dx / n, dy / n, dz / n)
        step = self.o.speed_m_s * dt
        if n <= step:
            self.xyz = goal
            return True
        k = step / n
        self.xyz = (px + dx * k, py + dy * k, pz + dz * k)
        return False

    def update(self, t: float, dt: float, target_point: Sequence[float], gap: float,
               touching: bool) -> Vec3:
        """Advance by ``dt`` to time ``t``; ``target_point`` is the world position of the
        target now, ``gap`` the obstacle's distance to the arm [m], ``touching`` whether it
        is in contact with the arm.  Returns the new position."""
        o = self.o
        if self.phase == "waiting" and t >= o.start_s:
            self.phase = "approaching"
            self._aim = _vec3(target_point)
        if self.phase == "approaching":
            reached = touching or (o.motion == "approach" and gap <= o.stop_distance_m)
            if not reached:
                aim = _vec3(target_point) if o.track else self._aim
                assert aim is not None
                # the aim point itself is inside the arm: arriving there means reached
                reached = self._move_to(aim, dt, steer=True)
            if reached:
                self.phase = "holding"
                self._t_reached = t
        if self.phase == "holding" and o.hold_s is not None:
            assert self._t_reached is not None
            if t - self._t_reached >= o.hold_s:
                self.phase = "retreating"
        if self.phase == "retreating" and self._move_to(self._home, dt):
            self.phase = "done"
        return self.xyz

    def orientation(self) -> tuple[float, float, float, float]:
        """Quaternion (x, y, z, w): the fixed ``rpy``, or with ``aim`` +z along the
        approach (towards the target point from the start before the first step)."""
        d = self.direction if self.o.aim else None
        if self._q_of is None or self._q_of[0] is not d:
            self._q_of = (d, quat_from_rpy(self.o.rpy) if d is None else quat_z_along(d))
        return self._q_of[1]

    def start_aim(self, target_point: Sequence[float]) -> None:
        """Point an ``aim`` obstacle at the target before it starts to move."""
        if self.o.aim and self.direction is None:
            gx, gy, gz = _vec3(target_point)
            px, py, pz = self.xyz
            dx, dy, dz = gx - px, gy - py, gz - pz
            n = math.sqrt(dx * dx + dy * dy + dz * dz)
            if n > 1e-9:
                self.direction = (dx / n, dy / n, dz / n)


def _vec3(v: Sequence[float]) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


# ---------------------------------------------------------------------------
# The uncontrolled baseline


class OpenLoopPath:
    """The trajectory's waypoints joined by straight joint-space segments, no avoidance.

    Each segment runs at one constant joint velocity, as fast as the joint limits and
    ``max_tcp_speed`` allow (the TCP speed, sampled along the segment through ``fk``,
    never exceeds it), with ``dwell_s`` at rest on every waypoint it reaches.  This is what
    the arm does without a controller reacting to obstacles: scenarios are checked against it
    (an obstacle must be hit, or come within the desired distance, on this path).
    """

    def __init__(self, waypoints: Sequence[Sequence[float]], max_tcp_speed: float,
                 fk: Callable[[np.ndarray], np.ndarray], qd_max: Sequence[float],
                 dwell_s: float = 0.0, samples: int = 50):
        self.waypoints = np.asarray(waypoints, dtype=float)
        self.dwell_s = float(dwell_s)
        qd_max = np.asarray(qd_max, dtype=float)
        durations = []
        for a, b in zip(self.waypoints[:-1], self.waypoints[1:], strict=True):
            pts = np.array([fk(a + s * (b - a)) for s in np.linspace(0.0, 1.0, samples + 1)])
            step = float(np.max(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
            t_tcp = step * samples / max_tcp_speed
            t_joint = float(np.max(np.abs(b - a) / qd_max))
            durations.append(max(t_tcp, t_joint, 1e-6))
        self.durations = np.array(durations)
        # segment k moves during [start_k, start_k + durations_k), after the dwell on the
        # waypoint the previous segment reached (none at the start: the arm is there
        # already, as the controller's reference trajectory)
        self.starts = np.array([self.dwell_s * k + float(np.sum(self.durations[:k]))
                                for k in range(len(durations))])

    @property
    def duration(self) -> float:
        return float(self.starts[-1] + self.durations[-1] + self.dwell_s)

    def velocity(self, t: float) -> np.ndarray:
        """Joint velocity [rad/s] of the path at time ``t`` (zero while dwelling)."""
        for k, (s, d) in enumerate(zip(self.starts, self.durations, strict=True)):
            if s <= t < s + d:
                return (self.waypoints[k + 1] - self.waypoints[k]) / d
        return np.zeros(self.waypoints.shape[1])

    def position(self, t: float) -> np.ndarray:
        """Joint positions of the path at time ``t``."""
        q = self.waypoints[0].copy()
        for k, (s, d) in enumerate(zip(self.starts, self.durations, strict=True)):
            if t >= s + d:
                q = self.waypoints[k + 1].copy()
            elif t > s:
                return self.waypoints[k] + (t - s) / d * (self.waypoints[k + 1] - self.waypoints[k])
        return q
