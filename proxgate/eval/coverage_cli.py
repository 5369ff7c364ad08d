"""``proxgate coverage``: how much of the arm's surface the boards see over a task's
poses, which parts are blind, and (``--optimise``) a better placement of the 11 boards
on their links (proxgate.eval.coverage; docs/evaluation.md, "Sensor coverage")."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, metavar="PATH",
                   help="config whose boards are assessed (default configs/default.yaml)")
    p.add_argument("--scenario", default=None, metavar="NAME_OR_PATH",
                   help="take the task (trajectory) from this scenario (default: the "
                   "config's trajectory)")
    p.add_argument("--poses", type=int, default=24, help="task poses sampled (default 24)")
    p.add_argument("--points", type=int, default=3000,
                   help="surface samples over the moving links (default 3000)")
    p.add_argument("--optimise", action="store_true",
                   help="optimise the boards' positions on their links")
    p.add_argument("--write", metavar="PATH", default=None,
                   help="with --optimise: write a config file with the optimised boards")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _poses(cfg, arm, n: int) -> list[list[float]]:
    from robot_iface.world import OpenLoopPath

    def fk(q):
        arm.reset(q)
        return arm.tcp_position()

    tr = cfg.trajectory
    path = OpenLoopPath(tr.waypoints, tr.max_tcp_speed_m_s, fk, arm.qd_max, tr.dwell_s)
    return [path.position(t).tolist() for t in np.linspace(0.0, path.duration, n)]


def _fmt(rep: dict, title: str) -> str:
    ds = [str(int(d)) for d in rep["distances_mm"]]
    lines = [title, "  share of the moving links' surface seen at distance D (mean over "
             "the task's poses; never = not in any pose):",
             "  D [mm]      " + "".join(f"{d:>8}" for d in ds),
             "  overall     " + "".join(f"{100 * rep['overall'][d]:>7.1f}%" for d in ds),
             "  never seen  " + "".join(f"{100 * rep['never_covered'][d]:>7.1f}%" for d in ds)]
    for link, v in rep["per_link"].items():
        lines.append(f"  {link:<12}" + "".join(f"{100 * v[d]:>7.1f}%" for d in ds))
    lines.append(f"  blind at 100 mm (< 50% seen): {', '.join(rep['blind_links_at_100mm'])}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from robot_iface.quiet_import import import_quietly

    import_quietly("pybullet")
    import yaml

    from common import config as cfgmod
    from proxgate.eval import coverage as cov
    from robot_iface.pybullet_arm import SimArm
    from robot_iface.world import load_scenario, scenario_config

    cfg = (scenario_config(load_scenario(args.scenario), args.config) if args.scenario
           else cfgmod.load(args.config))
    surf = cov.arm_surface(args.points)
    b_link = np.array([cov.LINKS.index(b.link) for b in cfg.boards])
    b_p = np.array([b.position for b in cfg.boards], dtype=float)
    b_n = np.array([b.normal for b in cfg.boards], dtype=float)
    b_n /= np.linalg.norm(b_n, axis=1)[:, None]
    range_m = cfg.sensors.max_range_mm / 1000.0
    out: dict = {}
    with SimArm(cfg) as arm:
        poses = _poses(cfg, arm, args.poses)
        frames = cov.link_frames(arm, poses)
        out["layout"] = cov.report(frames, surf, b_link, b_p, b_n, range_m)
        links = [b.link for b in cfg.boards]
        off = cov.surface_offsets(arm, links, b_p)
        out["layout"]["surface_offset_mm"] = {str(b.id): round(1000 * o, 1)
                                              for b, o in zip(cfg.boards, off, strict=True)}
        text = [_fmt(out["layout"], f"coverage of {cfg.path} boards over {len(poses)} poses"),
                "  board distance from its link's surface [mm] (< 0 inside): " + ", ".join(
                    f"{k}: {v:g}" for k, v in out["layout"]["surface_offset_mm"].items())]
        if args.optimise:
            p, n, before, after = cov.optimise(arm, poses, surf, b_link, b_p, b_n, range_m)
            out["optimised"] = cov.report(frames, surf, b_link, p, n, range_m)
            out["objective"] = {"before": round(before, 4), "after": round(after, 4)}
            boards = [{"id": b.id, "name": b.name, "link": b.link,
                       "position": [round(float(x), 4) for x in p[i]],
                       "normal": [round(float(x), 4) for x in n[i]]}
                      for i, b in enumerate(cfg.boards)]
            out["boards"] = boards
            text.append(_fmt(out["optimised"], "optimised layout (same links and counts)"))
            text.append(f"  objective (mean share at 50/100/150 mm): {before:.3f} -> "
                        f"{after:.3f}")
            text += [f"  board {b['id']:>2} {b['link']:<15} position {b['position']} "
                     f"normal {b['normal']}" for b in boards]
            if args.write:
                raw = yaml.safe_load(open(cfg.path)) if cfg.path else {}
                raw["boards"] = boards
                with open(args.write, "w") as f:
                    f.write("# proxgate config with the board layout of `proxgate coverage "
                            "--optimise` (docs/evaluation.md)\n")
                    yaml.safe_dump(raw, f, sort_keys=False, default_flow_style=None)
                cfgmod.load(args.write)  # the written file is a valid config
                print(f"wrote {args.write}", file=sys.stderr)
    print(json.dumps(out) if args.json else "\n".join(text))
    return 0
