"""Seeded scene generator: random pick-and-place tasks with 1-3 obstacles in the way.

``generate(seed, index)`` returns one scene as scenario data (the YAML format of
docs/scenarios.md, validated by ``robot_iface.world.parse_scenario``).  The same
(seed, index) gives the same scene on any machine.  The distribution, and why, is in
docs/evaluation.md ("Scene distribution"):

- a pick-and-place task of the UR10, tool pointing down: start above the pick, down,
  up, sweep the shoulder to above the place, down; joint positions within the URDF
  limits and the TCP 0.15-0.9 m above the floor; maximum TCP speed 0.3-1.0 m/s;
- 1-3 obstacles, each aimed at a part of the arm (upper arm, forearm, wrist 1, wrist 2,
  wrist 3 / tool) at a moment it sweeps past: static (one in two of those appears on the
  path shortly before the arm gets there), scripted (waypoints in and out of the path),
  approaching (stops short of the arm) or touching (keeps coming until it touches);
  human (hand and forearm, or a head-sized sphere), metal or plastic (box, cylinder,
  sphere);
- each scene is a real test: on the open-loop arm (the waypoints joined at the speed
  limit, no avoidance, ``world.OpenLoopPath`` in the same pybullet world) every obstacle
  hits the arm or comes within ``REAL_TEST_M`` (100 mm, the desired distance) of it, by
  geometry (pybullet closest points), and nothing is within ``START_CLEAR_M`` (200 mm, the
  sensors' range) of the arm at the start or when it appears.  A draw that fails is
  drawn again (the obstacle alone, up to ``MAX_DRAWS`` times).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from common import config as cfgmod
from robot_iface.world import OpenLoopPath, parse_scenario, quat_from_rpy

REAL_TEST_M = 0.100
START_CLEAR_M = 0.200


class SceneGenerationError(RuntimeError):
    """No valid scene for this (seed, index) within the generator's draws."""


MAX_DRAWS = 40
SPEED_RANGE = (0.3, 1.0)
SPEED_BANDS = ((0.3, 0.5, "0.3-0.5"), (0.5, 0.75, "0.5-0.75"), (0.75, 1.0001, "0.75-1.0"))
# (link, offset range along the link's z [m], the link's radius [m]) of the swept parts.
PARTS = (
    ("upper_arm_link", (0.15, 0.55), 0.075),
    ("forearm_link", (0.10, 0.50), 0.06),
    ("wrist_1_link", (0.0, 0.0), 0.05),
    ("wrist_2_link", (0.0, 0.0), 0.05),
    ("wrist_3_link", (0.0, 0.0), 0.05),
)
MOTION_P = {"static": 0.3, "waypoints": 0.2, "approach": 0.3, "touch": 0.2}
MATERIAL_P = {"human": 0.5, "metal": 0.35, "plastic": 0.15}
N_OBSTACLES_P = {1: 0.4, 2: 0.35, 3: 0.25}
TCP_Z_RANGE = (0.15, 0.9)
TCP_RADIUS_RANGE = (0.45, 1.15)
DWELL_S = 0.3
SAMPLE_DT = 0.02


def speed_band(v: float) -> str:
    for lo, hi, name in SPEED_BANDS:
        if lo <= v < hi:
            return name
    return f"{v:.2f}"


def _choice(rng: np.random.Generator, p: dict) -> Any:
    keys = list(p)
    return keys[int(rng.choice(len(keys), p=np.array(list(p.values())) / sum(p.values())))]


def _tool_down(pan: float, shoulder: float, elbow: float) -> list[float]:
    # wrist 1 keeps the tool flange's axis vertical (as the shipped scenarios' poses)
    return [pan, shoulder, elbow, -shoulder - elbow - math.pi / 2, -math.pi / 2, 0.0]


@dataclass
class _Kin:
    """Forward kinematics of the arm's links through a bare pybullet arm (no obstacles)."""

    arm: Any

    def tcp(self, q: np.ndarray) -> np.ndarray:
        self.arm.reset(q)
        return self.arm.tcp_position()

    def point(self, q: np.ndarray, link: str, offset: tuple[float, float, float]
              ) -> np.ndarray:
        self.arm.reset(q)
        pos, rot = self.arm._link_frame(self.arm.link_index[link])
        return pos + rot @ np.asarray(offset)


def _task(rng: np.random.Generator, kin: _Kin, q_lo: np.ndarray, q_hi: np.ndarray
          ) -> list[list[float]]:
    """Five waypoints: above pick, pick, above pick, above place, place."""
    for _ in range(200):
        pan1 = float(rng.uniform(-1.8, 1.8))
        sweep = float(rng.uniform(0.8, 2.2)) * (1 if rng.random() < 0.5 else -1)
        pan2 = pan1 + sweep
        if abs(pan2) > 2.8:
            pan2 = pan1 - sweep
        poses = []
        for pan in (pan1, pan2):
            s = float(rng.uniform(-2.1, -1.2))
            e = float(rng.uniform(1.3, 2.4))
            lift = float(rng.uniform(0.15, 0.35))
            down = _tool_down(pan, s, e)
            up = _tool_down(pan, s - lift, e - 0.5 * lift)
            poses.append((up, down))
        wps = [poses[0][0], poses[0][1], poses[0][0], poses[1][0], poses[1][1]]
        ok = True
        for q in wps:
            qa = np.asarray(q)
            if np.any(qa < q_lo + 0.05) or np.any(qa > q_hi - 0.05):
                ok = False
                break
            p = kin.tcp(qa)
            r = math.hypot(p[0], p[1])
            if not (TCP_Z_RANGE[0] <= p[2] <= TCP_Z_RANGE[1]
                    and TCP_RADIUS_RANGE[0] <= r <= TCP_RADIUS_RANGE[1]):
                ok = False
                break
        if ok:
            return [[round(x, 4) for x in q] for q in wps]
    raise SceneGenerationError("no reachable pick-and-place task drawn in 200 tries")


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def _perpendicular(rng: np.random.Generator, v: np.ndarray) -> np.ndarray:
    """A random unit vector perpendicular to ``v``, not pointing far under the floor."""
    for _ in range(50):
        u = rng.normal(size=3)
        u -= (u @ v) * v
        u = _unit(u)
        if u[2] > -0.5:
            return u
    return _unit(np.cross(v, [0.0, 0.0, 1.0]))


def _rpy_z_along(u: np.ndarray) -> list[float]:
    """rpy turning the local +z axis onto ``u`` (as world.quat_z_along)."""
    u = _unit(u)
    pitch = math.acos(max(-1.0, min(1.0, float(u[2]))))
    yaw = math.atan2(float(u[1]), float(u[0])) if math.hypot(u[0], u[1]) > 1e-12 else 0.0
    return [0.0, round(pitch, 4), round(yaw, 4)]


def _r(v: np.ndarray) -> list[float]:
    return [round(float(x), 4) for x in v]


def _shape(rng: np.random.Generator, material: str) -> tuple[dict[str, Any], float]:
    """Shape keys and the obstacle's half-size towards the arm [m]."""
    if material == "human":
        if rng.random() < 0.8:
            return {"shape": "human_arm"}, 0.04
        r = float(rng.uniform(0.08, 0.11))  # a head
        return {"shape": "sphere", "radius": round(r, 3)}, r
    kind = _choice(rng, {"box": 0.45, "cylinder": 0.35, "sphere": 0.2})
    if kind == "box":
        size = rng.uniform(0.06, 0.30, size=3)
        return {"shape": "box", "size": _r(size)}, float(size.min()) / 2
    if kind == "cylinder":
        r = float(rng.uniform(0.03, 0.08))
        return {"shape": "cylinder", "radius": round(r, 3),
                "length": round(float(rng.uniform(0.15, 0.6)), 3)}, r
    r = float(rng.uniform(0.04, 0.12))
    return {"shape": "sphere", "radius": round(r, 3)}, r


def _obstacle(rng: np.random.Generator, name: str, path: OpenLoopPath, kin: _Kin,
              moving_t: np.ndarray) -> dict[str, Any]:
    link, (z_lo, z_hi), r_link = PARTS[int(rng.integers(len(PARTS)))]
    offset = (0.0, 0.0, round(float(rng.uniform(z_lo, z_hi)), 3))
    material = _choice(rng, MATERIAL_P)
    motion = _choice(rng, MOTION_P)
    shape, half = _shape(rng, material)
    t_star = float(rng.choice(moving_t))
    q_star = path.position(t_star)
    p_star = kin.point(q_star, link, offset)
    p_next = kin.point(path.position(t_star + SAMPLE_DT), link, offset)
    v_dir = _unit(p_next - p_star)
    side = _perpendicular(rng, v_dir)
    o: dict[str, Any] = {"name": name, "material": material, **shape, "motion": motion}
    tags = {"link": link, "t_star": round(t_star, 3)}
    if motion == "static":
        gap = float(rng.uniform(-0.10, 0.07))
        centre = p_star + side * (r_link + half + gap)
        o["pos"] = _r(centre)
        if shape["shape"] == "human_arm":
            o["rpy"] = _rpy_z_along(-side)  # the hand held out towards the path
        elif shape["shape"] in ("box", "cylinder"):
            o["rpy"] = [0.0, 0.0, round(float(rng.uniform(-math.pi, math.pi)), 4)]
        if rng.random() < 0.5:  # appears on the path shortly before the arm gets there
            o["appear_s"] = round(max(0.05, t_star - float(rng.uniform(0.4, 1.5))), 3)
    elif motion == "waypoints":
        speed = float(rng.uniform(0.2, 0.8))
        inside = p_star + side * (r_link + half + float(rng.uniform(-0.08, 0.06)))
        outside = inside + side * 0.45
        t_in = max(0.0, t_star - 0.45 / speed)
        hold = float(rng.uniform(0.5, 2.0))
        rpy = _rpy_z_along(-side) if shape["shape"] == "human_arm" else None
        wps = [{"t": round(t_in, 3), "pos": _r(outside)},
               {"t": round(t_in + 0.45 / speed, 3), "pos": _r(inside)},
               {"t": round(t_in + 0.45 / speed + hold, 3), "pos": _r(inside)},
               {"t": round(t_in + 0.9 / speed + hold, 3), "pos": _r(outside)}]
        if rpy is not None:
            wps[0]["rpy"] = rpy
        o["waypoints"] = wps
        tags["speed_m_s"] = round(speed, 3)
    else:  # approach, touch: a person reaching for the link point
        speed = float(rng.uniform(0.15, 0.6))
        start_s = max(0.0, t_star - float(rng.uniform(0.3, 1.0)))
        p_start = kin.point(path.position(start_s), link, offset)
        o["pos"] = _r(p_start + side * (r_link + half + float(rng.uniform(0.3, 0.5))))
        o["target"] = {"link": link, "offset": list(offset)}
        o["start_s"] = round(start_s, 3)
        o["speed_m_s"] = round(speed, 3)
        o["hold_s"] = round(float(rng.uniform(0.5, 2.0)), 3)
        o["track"] = bool(rng.random() < 0.7)
        if motion == "approach":
            o["stop_distance_m"] = round(float(rng.uniform(0.01, 0.08)), 3)
        if shape["shape"] == "human_arm":
            o["aim"] = True
        tags["speed_m_s"] = round(speed, 3)
    o["_tags"] = tags
    return o


def open_loop_check(cfg: cfgmod.Config, data: dict[str, Any], path: OpenLoopPath,
                    duration: float) -> dict[str, dict[str, Any]]:
    """Per obstacle, on the open-loop arm: min gap [m] (geometry), whether it touched,
    and its gap when it entered the cell (at t = 0 or its ``appear_s``)."""
    import pybullet as pb

    from robot_iface.pybullet_arm import SimArm

    sc = parse_scenario(data, f"<scene {data['name']}>")
    out = {o.name: {"min_gap_m": math.inf, "touched": False, "start_gap_m": None}
           for o in sc.obstacles}
    with SimArm(cfg, sc) as arm:
        bodies = dict(zip([o.name for o in sc.obstacles], arm.obstacle_ids, strict=True))

        def gap(body: int, reach: float) -> float:
            pts = pb.getClosestPoints(body, arm.robot, distance=reach,
                                      physicsClientId=arm.client)
            return min((p[8] for p in pts), default=math.inf)

        # Clear at the start (or where a static obstacle appears, with the arm where the
        # path has it then): geometry before any physics; a scene that fails is redrawn.
        q0 = path.position(0.0)
        for o in sc.obstacles:
            body = bodies[o.name]
            if o.appear_s > 0.0:
                arm.reset(path.position(o.appear_s))
                pb.resetBasePositionAndOrientation(body, list(o.pos), quat_from_rpy(o.rpy),
                                                   physicsClientId=arm.client)
            out[o.name]["start_gap_m"] = gap(body, 1.0)
            arm.reset(q0)
        if any(r["start_gap_m"] < START_CLEAR_M for r in out.values()):
            return out
        n = int(round(duration / arm.dt))
        for _ in range(n):
            t0 = arm.time
            arm.apply_velocity(path.velocity(t0))
            t = arm.step_tick()
            for o in sc.obstacles:
                rec = out[o.name]
                if t >= o.appear_s and not rec["touched"]:
                    rec["min_gap_m"] = min(rec["min_gap_m"], gap(bodies[o.name], 0.3))
            for ct in arm.contacts():
                out[ct.obstacle]["touched"] = True
            if all(r["touched"] or r["min_gap_m"] <= 0.0 for r in out.values()):
                break  # every obstacle hit: nothing more to learn
    return out


def generate(seed: int, index: int, cfg: cfgmod.Config | None = None) -> dict[str, Any]:
    """Scene ``index`` of campaign ``seed``, as scenario data (docs/scenarios.md)."""
    from robot_iface.pybullet_arm import SimArm

    cfg = cfg or cfgmod.load()
    rng = np.random.default_rng([seed, index])
    with SimArm(cfg) as bare:
        kin = _Kin(bare)
        wps = _task(rng, kin, bare.q_lower, bare.q_upper)
        speed = round(float(rng.uniform(*SPEED_RANGE)), 3)
        path = OpenLoopPath(wps, speed, kin.tcp, bare.qd_max, DWELL_S)
        t_all = np.arange(0.0, path.duration, SAMPLE_DT)
        moving = np.array([t for t in t_all if np.any(path.velocity(t))])
        n_obs = _choice(rng, N_OBSTACLES_P)
        duration = round(1.6 * path.duration + 3.0, 2)
        name = f"gen-{seed}-{index:04d}"
        base: dict[str, Any] = {
            "name": name,
            "description": f"generated scene {index} of campaign seed {seed} "
                           "(proxgate.eval.scenes)",
            "duration_s": duration, "after_completion_s": 0.5,
            "config": {"trajectory": {"waypoints": wps, "max_tcp_speed_m_s": speed,
                                      "dwell_s": DWELL_S}},
            "arm": {"q0": wps[0]},
        }
        run_cfg = cfgmod.load(None, base["config"])
        obstacles = [_obstacle(rng, f"o{k}", path, kin, moving) for k in range(n_obs)]
        for _ in range(MAX_DRAWS):
            data = {**base, "obstacles": [{k: v for k, v in o.items() if k != "_tags"}
                                          for o in obstacles]}
            check = open_loop_check(run_cfg, data, path, path.duration + 0.5)
            bad = [k for k, o in enumerate(obstacles)
                   if not _real_test(check[o["name"]])]
            if not bad:
                break
            for k in bad:
                obstacles[k] = _obstacle(rng, f"o{k}", path, kin, moving)
        else:
            raise SceneGenerationError(f"{name}: no valid obstacles in {MAX_DRAWS} draws")
    per = [{"name": o["name"], "material": o["material"], "shape": o["shape"],
            "motion": _motion_tag(o), **o["_tags"],
            "open_loop_min_gap_mm": round(1000.0 * max(check[o["name"]]["min_gap_m"], 0.0), 1),
            "open_loop_touch": check[o["name"]]["touched"]} for o in obstacles]
    data["tags"] = {
        "generator": "proxgate.eval.scenes", "seed": seed, "index": index,
        "speed_m_s": speed, "speed_band": speed_band(speed),
        "open_loop_duration_s": round(path.duration, 3),
        "obstacles": per,
    }
    parse_scenario(data, f"<scene {name}>")  # valid by construction; checked anyway
    return data


def _motion_tag(o: dict[str, Any]) -> str:
    """static | appearing | scripted | approaching | touching."""
    if o["motion"] == "static":
        return "appearing" if "appear_s" in o else "static"
    return {"waypoints": "scripted", "approach": "approaching", "touch": "touching"}[
        o["motion"]]


def _real_test(rec: dict[str, Any]) -> bool:
    start = rec["start_gap_m"]
    return (start is not None and start >= START_CLEAR_M
            and (rec["touched"] or rec["min_gap_m"] <= REAL_TEST_M))


def without_obstacles(data: dict[str, Any]) -> dict[str, Any]:
    """The same task with no obstacles (the completion-time reference)."""
    out = {k: v for k, v in data.items() if k not in ("obstacles", "plane")}
    out["name"] = f"{data['name']}-free"
    return out
