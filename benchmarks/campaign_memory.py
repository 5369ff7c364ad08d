"""Randomized scenes, the full method with and without issue 11's additions (obstacle
memory, whole-link rows, stopping distance, escape), lock-step (proxgate.sim.lockstep).

    .venv/bin/python benchmarks/campaign_memory.py --scenes 30 --seed 1100 [--out DIR]

Each scene (the documented scenario format, written to DIR) is a pick-and-place task
(pick pan angle, lift, sweep, place, at 0.3 to 1.0 m/s) with 1 to 3 obstacles of metal
(boxes standing on the floor), plastic (cylinders) or human (a hand and forearm, static
or reaching for a link at 0.2 to 0.5 m/s), each placed on the open-loop path of a random
link (upper arm, forearm, wrist 1, wrist 2, wrist 3) at a random time of the sweep, moved
off it sideways by 0 to 60 mm: in the arm's way by construction.  This is a stand-in for
the campaign generator of issue 10 (proxgate/eval/), which this branch does not have.

Prints one line per run and, last, one JSON object: per variant, collisions (a contact
above 30 N), touches, clear runs with a true clearance under 20 mm, controlled stops,
stuck/escaped runs, and the median completion-time ratio to the reference trajectory's
own duration (the obstacle-free task).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

LINKS = ("upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")
# where on each link the obstacle is aimed (link frame) and the link's half-thickness
AIM = {"upper_arm_link": ((0.0, -0.045, 0.35), 0.08), "forearm_link": ((0.0, 0.0, 0.3), 0.05),
       "wrist_1_link": ((0.0, 0.11, 0.0), 0.07), "wrist_2_link": ((0.0, 0.0, 0.11), 0.07),
       "wrist_3_link": ((0.0, 0.07, 0.0), 0.05)}


def make_scene(rng: np.random.Generator, k: int, kin) -> dict:
    import pinocchio as pin

    pick = float(rng.uniform(-0.9, -0.2))
    place = float(rng.uniform(0.6, 1.3))
    lift = [-1.6 + float(rng.uniform(-0.15, 0.15)), 1.9 + float(rng.uniform(-0.15, 0.15))]
    down = [-1.4, 2.2]
    wps = [[pick, *down, -2.371, -1.571, 0.0], [pick, *lift, -1.871, -1.571, 0.0],
           [place, *lift, -1.871, -1.571, 0.0], [place, *down, -2.371, -1.571, 0.0]]
    speed = float(rng.choice([0.3, 0.5, 1.0]))
    obstacles = []
    model, data = kin.model, kin.model.createData()
    for j in range(int(rng.integers(1, 4))):
        link = str(rng.choice(LINKS))
        s = float(rng.uniform(0.3, 0.8))
        q = np.array(wps[1]) + s * (np.array(wps[2]) - np.array(wps[1]))
        pin.framesForwardKinematics(model, data, q)
        M = data.oMf[model.getFrameId(link, pin.FrameType.BODY)]
        aim, half = AIM[link]
        p = M.act(np.array(aim))
        radial = np.array([p[0], p[1], 0.0])
        radial /= max(np.linalg.norm(radial), 1e-9)
        side = float(rng.choice([-1.0, 1.0]))
        off = half + float(rng.uniform(0.0, 0.06))
        mat = str(rng.choice(["metal", "human", "plastic"]))
        name = f"o{j}"
        if mat == "metal":
            # a box from the floor to just above the link point, off to one side (radial)
            top = p[2] + float(rng.uniform(-0.05, 0.05))
            sx, sy = float(rng.uniform(0.08, 0.18)), float(rng.uniform(0.08, 0.18))
            c = p + side * (off + sx / 2) * radial
            if top < 0.1:
                continue
            obstacles.append({"name": name, "material": "metal", "shape": "box",
                              "size": [sx, sy, round(top, 3)],
                              "pos": [round(c[0], 3), round(c[1], 3), round(top / 2, 3)],
                              "rpy": [0.0, 0.0, round(math.atan2(radial[1], radial[0]), 3)],
                              "motion": "static"})
        elif mat == "plastic":
            r = float(rng.uniform(0.04, 0.08))
            c = p + side * (off + r) * radial
            obstacles.append({"name": name, "material": "plastic", "shape": "cylinder",
                              "radius": round(r, 3), "length": round(max(c[2] * 2, 0.1), 3),
                              "pos": [round(c[0], 3), round(c[1], 3),
                                      round(max(c[2], 0.05), 3)], "motion": "static"})
        else:
            if rng.random() < 0.5:
                c = p + side * (off + 0.05) * radial
                obstacles.append({"name": name, "material": "human", "shape": "human_arm",
                                  "pos": [round(v, 3) for v in c.tolist()],
                                  "rpy": [0.0, 1.5708, 0.0], "motion": "static"})
            else:
                c = p + side * 0.5 * radial + np.array([0.0, 0.0, 0.1])
                obstacles.append({"name": name, "material": "human", "shape": "human_arm",
                                  "motion": "approach",
                                  "pos": [round(v, 3) for v in c.tolist()],
                                  "target": {"link": link, "offset": list(aim)},
                                  "start_s": round(float(rng.uniform(0.5, 3.0)), 2),
                                  "speed_m_s": round(float(rng.uniform(0.2, 0.5)), 2),
                                  "stop_distance_m": 0.04, "hold_s": 2.0, "aim": True})
    # nothing within 0.3 m of the link points at the pick and the place poses
    ends = []
    for q in (wps[0], wps[-1]):
        pin.framesForwardKinematics(model, data, np.array(q))
        for lk in LINKS:
            ends.append(data.oMf[model.getFrameId(lk, pin.FrameType.BODY)].act(
                np.array(AIM[lk][0])))
    obstacles = [o for o in obstacles if min(
        float(np.linalg.norm(np.array(o["pos"]) - e)) for e in ends) > 0.3]
    return {"name": f"mem-{k:03d}", "description": "randomized (benchmarks/campaign_memory.py)",
            "duration_s": 25.0,
            "config": {"trajectory": {"waypoints": wps, "max_tcp_speed_m_s": speed,
                                      "dwell_s": 0.3}},
            "obstacles": obstacles}


def in_the_way(path: Path) -> bool:
    """The scene is a test: a static obstacle comes within 20 mm of the arm (or hits
    it) on the waypoints joined in joint space, or a person reaches for a link; and
    nothing is within 0.2 m at the pick and place poses.  Checked on the pybullet arm
    placed kinematically along the path (no physics)."""
    from robot_iface.pybullet_arm import SimArm
    from robot_iface.world import load_scenario, scenario_config

    sc = load_scenario(path)
    if not sc.obstacles:
        return False
    cfg = scenario_config(sc, None, {})
    wps = np.array(cfg.trajectory.waypoints)
    statics = [o.name for o in sc.obstacles if o.motion == "static"]
    with SimArm(cfg, sc) as arm:
        for q in (wps[0], wps[-1]):
            arm.reset(q)
            if any(arm.min_gap(o.name) < 0.2 for o in sc.obstacles if o.motion == "static"):
                return False
        if len(statics) < len(sc.obstacles):
            return True
        for a, b in zip(wps[:-1], wps[1:], strict=True):
            for s in np.linspace(0.0, 1.0, 41):
                arm.reset(a + s * (b - a))
                if min(arm.min_gap(n) for n in statics) < 0.02:
                    return True
    return False


def _plain(x):
    """numpy scalars to Python numbers, recursively (for yaml)."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def run_scene(path: Path, memory: bool) -> dict:
    from proxgate.sim import lockstep as L
    from robot_iface.world import load_scenario, scenario_config

    scenario = load_scenario(path)
    cfg = scenario_config(scenario, None, {})
    orig = L.ControllerCore
    L.ControllerCore = lambda c, algorithm=None: orig(c, algorithm=algorithm, memory=memory)
    last: dict = {}
    near: list[float] = []

    def on_tick(t: float, st) -> None:
        last["s"] = st.last_status or {}
        # true clearance (geometry, not the sensors), searched only within 50 mm: cheap
        near.append(min((min(st.arm._gap(b, 0.05), 0.05) for b in st.arm.obstacle_ids),
                        default=0.05))

    try:
        r, log = L.run_lockstep(cfg, scenario, hooks=L.Hooks(on_tick=on_tick))
    finally:
        L.ControllerCore = orig
    s = last.get("s", {})
    ref = cfg.trajectory
    from controller.kinematics import Kinematics
    from controller.trajectory import JointTrajectory

    kin = Kinematics(cfg)

    def pts(q):
        kin.update(q)
        return np.vstack([kin.tcp_position()[None, :], kin.sensor_positions()])

    c = cfg.controller
    free = JointTrajectory([np.array(w) for w in ref.waypoints], pts, ref.max_tcp_speed_m_s,
                           kin.qd_max, c.max_joint_acceleration_rad_s2,
                           0.5 * c.max_acceleration_m_s2, dwell_s=ref.dwell_s).duration
    out = r.as_json()
    out.update({"memory": memory, "free_duration_s": round(free, 3),
                "ratio": None if r.completion_time_s is None
                else round(r.completion_time_s / free, 3),
                "stuck_events": s.get("stuck_events"), "escapes": s.get("escapes"),
                "task_status": s.get("task_status"), "reason": s.get("reason"),
                "true_clearance_mm": round(1000 * min(near), 1) if near else None})
    return out


def summary(rows: list[dict]) -> dict:
    n = len(rows)
    ratios = [r["ratio"] for r in rows if r["ratio"] is not None]

    def clear_under(r: dict) -> bool:
        d = r["true_clearance_mm"] if r["true_clearance_mm"] is not None \
            else r["min_distance_mm"]
        return r["outcome"] == "clear" and d is not None and d < 20.0

    return {"runs": n,
            "collisions": sum(r["outcome"] == "collision" for r in rows),
            "touches": sum(r["outcome"] == "touch" for r in rows),
            "clear_under_20mm": sum(clear_under(r) for r in rows),
            "controlled_stops": sum(r["controlled_stops"] > 0 for r in rows),
            "not_completed": sum(r["completion_time_s"] is None for r in rows),
            "stuck": sum((r["stuck_events"] or 0) > 0 for r in rows),
            "escaped": sum((r["escapes"] or 0) > 0 for r in rows),
            "median_ratio": statistics.median(ratios) if ratios else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1100)
    ap.add_argument("--out", default="/tmp/proxgate-mem-scenes")
    ap.add_argument("--variants", default="off,on")
    ap.add_argument("--only", default="", help="run only these scene indices (a,b-c)")
    args = ap.parse_args()
    from robot_iface.quiet_import import import_quietly

    import_quietly("pybullet")
    from common import config
    from controller.kinematics import Kinematics

    kin = Kinematics(config.load())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    paths: list[Path] = []
    tried = 0
    while len(paths) < args.scenes:
        sc = make_scene(rng, len(paths), kin)
        tried += 1
        p = out / f"{sc['name']}.yaml"
        p.write_text(yaml.safe_dump(_plain(sc), sort_keys=False))
        if in_the_way(p):
            paths.append(p)
    print(f"{len(paths)} scenes in the arm's way out of {tried} generated", file=sys.stderr)
    if args.only:
        keep: set[int] = set()
        for part in args.only.split(","):
            a, _, b = part.partition("-")
            keep.update(range(int(a), int(b or a) + 1))
        paths = [p for k, p in enumerate(paths) if k in keep]
    results: dict[str, list[dict]] = {}
    t0 = time.time()
    for v in args.variants.split(","):
        rows = []
        for p in paths:
            row = run_scene(p, v == "on")
            rows.append(row)
            print(json.dumps({"variant": v, **row}), flush=True)
        results[v] = rows
    print(json.dumps({"seed": args.seed, "scenes": args.scenes,
                      "wall_s": round(time.time() - t0, 1),
                      **{f"memory_{v}": summary(r) for v, r in results.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
