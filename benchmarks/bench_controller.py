"""Controller compute time: the core tick, kinematics, the QP, the fuzzy damping.

    .venv/bin/python benchmarks/bench_controller.py [--ticks N]

- tick: ``ControllerCore.step`` (kinematics, trajectory, admittance, tank, fuzzy, QP,
  acceleration limit, payloads) with all 11 sensors seeing an obstacle, closed loop on a
  kinematic arm, per algorithm (``vac+qp+fuzzy+vlim`` with ``memory=False``: the paper's
  method); then the full method with issue 11's additions and the obstacle memory kept
  full (48 entries, 16 whole-link rows); the input handlers (``on_*``) timed separately.
- escape: the detour planner with the memory full (controller/escape.py).
- kinematics: ``Kinematics.update`` (one batched pass) against the per-frame pinocchio
  queries it replaces (computeJointJacobians + updateFramePlacements + 12
  getFrameJacobian and placements).
- QP: ``SafetyQP.solve`` on the full constraint set (11 obstacle rows, 28 Cartesian rows)
  and piqp's update+solve alone, against a fresh DenseSolver set up and solved each tick.
- fuzzy: ``FuzzyDamping.ratio`` against scikit-fuzzy on the same rule base:
  ``ControlSystemSimulation`` when scikit-fuzzy's control API can load (it needs
  networkx), else its functional Mamdani API (trapmf / interp_membership / defuzz).

Targets: tick p99 <= 0.5 ms (the full method, memory full: the median p99 of
``--repeats`` more runs after the table's, each right after a run of the paper's method,
in wall-clock and in thread-CPU time; the table's run is printed too), fuzzy >= 200x
faster than scikit-fuzzy.  The tick is also
timed in thread CPU time, which leaves out the time the process waited for a core (on a
shared machine the wall-clock p99 measures the other jobs).  Prints machine info, medians
and p99, and one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pinocchio as pin  # noqa: E402
import piqp  # noqa: E402
from _machine import cpu_model  # noqa: E402  (benchmarks/ is on sys.path)

from common import config  # noqa: E402
from common.config import ALGORITHMS, FULL_METHOD  # noqa: E402
from controller import fuzzy as F  # noqa: E402
from controller import qp as qpmod  # noqa: E402
from controller.core import ControllerCore  # noqa: E402
from controller.kinematics import Kinematics  # noqa: E402

Q0 = np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0])


def machine_info() -> dict:
    cpu = cpu_model()
    return {"python": platform.python_version(), "platform": platform.platform(),
            "cpu": cpu, "cpus": os.cpu_count(), "loadavg": list(os.getloadavg()),
            "numpy": np.__version__, "pinocchio": pin.__version__,
            "piqp": getattr(piqp, "__version__", "?")}


def stats_us(samples_ns: list[int] | np.ndarray) -> dict:
    a = np.asarray(samples_ns, dtype=float) / 1000.0
    return {"p50_us": round(float(np.percentile(a, 50)), 2),
            "p99_us": round(float(np.percentile(a, 99)), 2),
            "max_us": round(float(a.max()), 2), "n": int(a.size)}


def time_calls(fn: Callable[[], object], n: int, warmup: int = 50) -> dict:
    for _ in range(warmup):
        fn()
    out = []
    pc = time.perf_counter_ns
    for _ in range(n):
        t0 = pc()
        fn()
        out.append(pc() - t0)
    return stats_us(out)


# ---------------------------------------------------------------------------


def prox_msg(b: int, t: float, d: float, mat: str, app: float) -> dict:
    return {"v": 1, "seq": 0, "t_pub": t, "board": b, "t_rx": t, "counter": 0,
            "distance_mm": d, "material": mat, "approach_speed_mm_s": app, "cap_ff": 0.0,
            "ind_shift_ppm": 0.0, "sensor_flags": [], "health": "ok"}


def fill_memory(core: ControllerCore, t: float) -> dict[str, np.ndarray]:
    """Fill the obstacle memory to capacity with metal caps around the arm at Q0 (within
    eq. 19's influence distance of the links, so the whole-link rows are all in use);
    returns the arrays to restore before every tick (outside the timed step)."""
    mem = core.memory
    assert mem is not None
    kin = core.kin
    kin.update(Q0)
    P, N = kin.sensor_positions(), kin.sensor_normals()
    rng = np.random.default_rng(7)
    for e in range(mem.capacity):
        b = e % len(P)
        mem.p[e] = P[b] + rng.uniform(-0.08, 0.08, 3)
        mem.n[e] = N[b]
        mem.d[e] = rng.uniform(0.06, 0.18)
        mem.t[e] = t
        mem.material[e] = 2   # metal: 30 s timeout, longer than the run
        mem.board[e] = -1
        mem.active[e] = True
        mem.cleared[e] = 0
    return {k: getattr(mem, k).copy() for k in ("p", "n", "d", "t", "material", "board",
                                                "active", "cleared")}


def bench_tick(cfg: config.Config, kin: Kinematics, algorithm: str, ticks: int,
               memory: bool | None = None, full_memory: bool = False) -> dict:
    core = ControllerCore(cfg, kin, algorithm, memory=memory)
    # Where the tick goes: the time inside kinematics, QP and fuzzy calls, per tick.
    parts = {"kinematics": 0, "qp": 0, "fuzzy": 0}
    part_ns: dict[str, list[int]] = {k: [] for k in parts}

    def timed(name: str, fn: Callable) -> Callable:
        def wrapper(*a, **kw):
            t0 = time.perf_counter_ns()
            try:
                return fn(*a, **kw)
            finally:
                parts[name] += time.perf_counter_ns() - t0
        return wrapper
    kin_update = kin.update
    kin.update = timed("kinematics", kin_update)  # type: ignore[method-assign]
    if core.qp is not None:
        core.qp.solve_rows = timed("qp", core.qp.solve_rows)  # type: ignore[method-assign]
    if core.fuzzy is not None:
        core.fuzzy.ratio = timed("fuzzy", core.fuzzy.ratio)  # type: ignore[method-assign]
    period = 1.0 / cfg.controller.rate_hz
    q = Q0.copy()
    qd = np.zeros(6)
    t = 1000.0
    step_ns: list[int] = []
    feed_ns: list[int] = []
    modes: dict[str, int] = {}
    qp_fail = 0
    pc = time.perf_counter_ns
    tc = time.thread_time_ns  # CPU time of this thread: without the waits for a core
    cpu_ns: list[int] = []
    saved = fill_memory(core, t) if full_memory else None
    if core.stuck is not None:
        # every board sees something all the time here: a stuck arm by construction.  The
        # tick is measured running; the escape planner's cost is measured apart.
        core.stuck.stuck_s = math.inf
    mem_min = None
    link_rows: list[int] = []
    for k in range(ticks + 100):
        t += period
        if saved is not None:  # keep the memory full (readings would clear some entries)
            for name, arr in saved.items():
                np.copyto(getattr(core.memory, name), arr)
        t0 = pc()
        core.on_joint_state({"v": 1, "seq": k, "t_pub": t, "t_meas": t, "q": q.tolist(),
                             "qd": qd.tolist(), "source": "bench"}, t)
        for b in cfg.board_ids:
            # every sensor sees something between 60 and 180 mm, people and metal mixed
            d = 120.0 + 60.0 * math.sin(0.01 * k + b)
            app = 600.0 * math.cos(0.01 * k + b) * 0.01 / period / 125.0
            core.on_proximity(prox_msg(b, t, d, "human" if b % 3 else "metal", app), t)
        for name in parts:
            parts[name] = 0
        c1 = tc()
        t1 = pc()
        cmd, status = core.step(t)
        t2 = pc()
        c2 = tc()
        if k >= 100:
            feed_ns.append(t1 - t0)
            step_ns.append(t2 - t1)
            cpu_ns.append(c2 - c1)
            for name, v in parts.items():
                part_ns[name].append(v)
            modes[cmd["mode"]] = modes.get(cmd["mode"], 0) + 1
            qp_fail += 0 if status.get("qp_ok", True) else 1
            if status.get("memory_entries") is not None:
                mem_min = status["memory_entries"] if mem_min is None \
                    else min(mem_min, status["memory_entries"])
                link_rows.append(int(status["link_rows"]))
        qd = np.array(cmd["qd"])
        q = q + qd * period
    kin.update = kin_update  # type: ignore[method-assign]
    inside = {f"{k}_p50_us": stats_us(v)["p50_us"] for k, v in part_ns.items()}
    rest = np.array(step_ns) - sum(np.array(v) for v in part_ns.values())
    inside["rest_p50_us"] = stats_us(rest)["p50_us"]
    return {"step": stats_us(step_ns), "step_cpu": stats_us(cpu_ns), "feed": stats_us(feed_ns),
            "inside_step": inside,
            "modes": modes, "qp_failures": qp_fail,
            "memory_entries_min": mem_min,
            "memory_capacity": None if core.memory is None else core.memory.capacity,
            "link_rows_p50": float(np.median(link_rows)) if link_rows else None}


def bench_escape(cfg: config.Config, kin: Kinematics, n: int = 10) -> dict:
    """DetourPlanner.plan with the memory full, from Q0 to a pose 1.2 rad of shoulder
    pan away (found or not within its bound of state checks)."""
    core = ControllerCore(cfg, kin, FULL_METHOD, memory=True)
    fill_memory(core, 0.0)
    assert core.planner is not None
    goal = Q0 + np.array([1.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    out, found, checks = [], 0, []
    for _ in range(n):
        c0 = core.planner.checks
        t0 = time.perf_counter_ns()
        via = core.planner.plan(Q0, goal)
        out.append(time.perf_counter_ns() - t0)
        checks.append(core.planner.checks - c0)
        found += via is not None
    return {"plan": stats_us(out), "found": f"{found}/{n}",
            "checks_p50": float(np.median(checks))}


def per_frame_baseline(kin: Kinematics) -> Callable[[np.ndarray], None]:
    """What Kinematics.update replaces: one pinocchio frame query per point."""
    model, data = kin.model, kin.data
    fids = [model.getFrameId(kin.tcp_frame)] + [
        model.getFrameId(kin.sensor_frame_name(b)) for b in kin.board_ids]
    lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    P = np.zeros((len(fids), 3))
    N = np.zeros((len(fids), 3))
    J = np.zeros((len(fids), 3, 6))

    def update(q: np.ndarray) -> None:
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        for i, f in enumerate(fids):
            m = data.oMf[f]
            P[i] = m.translation
            N[i] = m.rotation[:, 2]
            J[i] = pin.getFrameJacobian(model, data, f, lwa)[:3]
    return update


def qp_problem(kin: Kinematics, rng: np.random.Generator) -> tuple:
    """The core's full QP: TCP + 11 sensor rows + posture; 11 obstacle + 28 Cartesian rows."""
    q = Q0 + rng.normal(0.0, 0.2, 6)
    kin.update(q)
    Jt, Js, N = kin.tcp_jacobian(), kin.sensor_jacobians(), kin.sensor_normals()
    J = np.vstack([Jt, np.einsum("ki,kij->kj", -N, Js), np.eye(6)])
    x = np.concatenate([rng.normal(0, 0.2, 3), rng.uniform(0, 0.2, 11), rng.normal(0, 0.1, 6)])
    w = np.concatenate([np.ones(3), 10.0 * np.ones(11), 0.05 * np.ones(6)])
    lb, ub = qpmod.joint_limit_bounds(q, kin.q_lower, kin.q_upper, kin.qd_max, 8.0, 0.008)
    d = rng.uniform(60.0, 180.0, 11)
    G1, h1 = qpmod.obstacle_rows_batch(N, Js, d, rng.random(11) < 0.3,
                                       rng.normal(0, 0.1, 6), 0.008)
    v = qpmod.cartesian_speed_limit(float(d.min()), "human")
    G2, h2 = qpmod.cartesian_velocity_rows(Jt, v)
    G3, h3 = qpmod.cartesian_velocity_rows(Js[int(np.argmin(d))], v)
    return J, x, w, lb, ub, np.vstack([G1, G2, G3]), np.concatenate([h1, h2, h3])


def bench_qp(kin: Kinematics, n: int) -> dict:
    rng = np.random.default_rng(1)
    problems = [qp_problem(kin, rng) for _ in range(64)]
    solver = qpmod.SafetyQP(6, max_rows=11 + 2 * qpmod.CARTESIAN_ROWS, mu=0.01)
    it = iter(range(10**9))

    def wrapped() -> None:
        solver.solve(*problems[next(it) % len(problems)])
    res_wrapped = time_calls(wrapped, n)
    ok = sum(solver.solve(*p).ok for p in problems)

    # piqp alone: the matrices as SafetyQP hands them over
    mats = []
    for J, x, w, lb, ub, G, h in problems:
        jw = J.T * w
        P = np.asfortranarray(jw @ J + 0.01 * np.eye(6))
        Gp = np.asfortranarray(np.vstack([G, np.zeros((solver.max_rows - len(G), 6))]))
        hp = np.concatenate([h, np.ones(solver.max_rows - len(h))])
        mats.append((P, -(jw @ x), Gp, hp, lb, ub))
    s = solver._solver
    it2 = iter(range(10**9))

    def raw() -> None:
        P, c, G, h, lb, ub = mats[next(it2) % len(mats)]
        s.update(P=P, c=c, G=G, h_u=h, x_l=lb, x_u=ub)
        s.solve()
    res_raw = time_calls(raw, n)

    it3 = iter(range(10**9))

    def fresh() -> None:
        P, c, G, h, lb, ub = mats[next(it3) % len(mats)]
        f = piqp.DenseSolver()
        f.settings.verbose = False
        f.setup(P, c, None, None, G, None, h, lb, ub)
        f.solve()
    res_fresh = time_calls(fresh, max(200, n // 5))
    return {"safety_qp_solve": res_wrapped, "piqp_update_solve": res_raw,
            "piqp_fresh_setup_solve": res_fresh, "solved": f"{ok}/{len(problems)}",
            "iterations_p50": float(np.median([solver.solve(*p).iterations
                                               for p in problems])),
            "fresh_over_update": round(res_fresh["p50_us"] / res_raw["p50_us"], 2)}


def skfuzzy_reference() -> tuple[str, Callable[[float, float, float], float]]:
    """scikit-fuzzy on the rule base of controller.fuzzy (same terms, same 18 rules)."""
    import skfuzzy as fuzz

    U_D = np.linspace(*F.DISTANCE_MM, 401)
    U_R = np.linspace(*F.ROBOT_SPEED_M_S, 241)
    U_O = np.linspace(*F.OBSTACLE_SPEED_MM_S, 401)
    U_A = np.linspace(*F.ALPHA, 2001)
    c = F.output_centers()
    hw = c[1] - c[0]
    try:
        from skfuzzy import control as ctrl

        dist = ctrl.Antecedent(U_D, "distance")
        rob = ctrl.Antecedent(U_R, "robot")
        obs = ctrl.Antecedent(U_O, "obstacle")
        alpha = ctrl.Consequent(U_A, "alpha", defuzzify_method="centroid")
        for k, v in F.DISTANCE_TERMS.items():
            dist[k] = fuzz.trapmf(U_D, list(v))
        for k, v in F.ROBOT_SPEED_TERMS.items():
            rob[k] = fuzz.trapmf(U_R, list(v))
        for k, v in F.OBSTACLE_SPEED_TERMS.items():
            obs[k] = fuzz.trapmf(U_O, list(v))
        for k, cc in zip(F.OUTPUT_TERMS, c, strict=True):
            alpha[k] = fuzz.trimf(U_A, [cc - hw, cc, cc + hw])
        system = ctrl.ControlSystem([ctrl.Rule(dist[dn] & rob[rn] & obs[on], alpha[out])
                                     for dn, rn, on, out in F.rules()])
        sim = ctrl.ControlSystemSimulation(system)

        def via_control(d: float, r: float, o: float) -> float:
            sim.input["distance"] = min(max(d, U_D[0]), U_D[-1])
            sim.input["robot"] = min(max(r, U_R[0]), U_R[-1])
            sim.input["obstacle"] = min(max(o, U_O[0]), U_O[-1])
            sim.compute()
            return float(sim.output["alpha"])
        return "skfuzzy.control.ControlSystemSimulation", via_control
    except ImportError as e:  # skfuzzy.control needs networkx
        why = str(e)

    mf_d = {k: fuzz.trapmf(U_D, list(v)) for k, v in F.DISTANCE_TERMS.items()}
    mf_r = {k: fuzz.trapmf(U_R, list(v)) for k, v in F.ROBOT_SPEED_TERMS.items()}
    mf_o = {k: fuzz.trapmf(U_O, list(v)) for k, v in F.OBSTACLE_SPEED_TERMS.items()}
    mf_a = {k: fuzz.trimf(U_A, [cc - hw, cc, cc + hw])
            for k, cc in zip(F.OUTPUT_TERMS, c, strict=True)}

    def functional(d: float, r: float, o: float) -> float:
        d = min(max(d, U_D[0]), U_D[-1])
        r = min(max(r, U_R[0]), U_R[-1])
        o = min(max(o, U_O[0]), U_O[-1])
        agg = np.zeros_like(U_A)
        for dn, rn, on, out in F.rules():
            s = min(fuzz.interp_membership(U_D, mf_d[dn], d),
                    fuzz.interp_membership(U_R, mf_r[rn], r),
                    fuzz.interp_membership(U_O, mf_o[on], o))
            agg = np.fmax(agg, np.fmin(s, mf_a[out]))
        return float(fuzz.defuzz(U_A, agg, "centroid"))
    return f"skfuzzy functional Mamdani API (control API unavailable: {why})", functional


def bench_fuzzy(n: int) -> dict:
    fz = F.FuzzyDamping()
    name, ref = skfuzzy_reference()
    rng = np.random.default_rng(2)
    pts = [(float(rng.uniform(0, 200)), float(rng.uniform(0, 1.2)),
            float(rng.uniform(-500, 500))) for _ in range(256)]
    it = iter(range(10**9))
    ours = time_calls(lambda: fz.ratio(*pts[next(it) % len(pts)]), n)
    it2 = iter(range(10**9))
    theirs = time_calls(lambda: ref(*pts[next(it2) % len(pts)]), max(100, n // 50), warmup=5)
    dev = max(abs(fz.ratio(*p) - ref(*p)) for p in pts[:64])
    return {"ours": ours, "reference": theirs, "reference_impl": name,
            "speedup_p50": round(theirs["p50_us"] / ours["p50_us"], 1),
            "max_deviation": round(dev, 5)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=3000, help="control ticks per algorithm")
    ap.add_argument("--calls", type=int, default=5000, help="calls per micro-benchmark")
    ap.add_argument("--repeats", type=int, default=5,
                    help="runs of the full method with the memory full, each after a run of "
                         "the paper's method (the p99 verdict: their median)")
    args = ap.parse_args()

    info = machine_info()
    print("machine:", json.dumps(info))
    cfg = config.load()
    kin = Kinematics(cfg)
    gc.collect()

    rng = np.random.default_rng(0)
    qs = [Q0 + rng.normal(0, 0.3, 6) for _ in range(64)]
    it = iter(range(10**9))
    kin_ours = time_calls(lambda: kin.update(qs[next(it) % 64]), args.calls)
    base = per_frame_baseline(kin)
    it2 = iter(range(10**9))
    kin_base = time_calls(lambda: base(qs[next(it2) % 64]), args.calls)
    kin_res = {"batched_update": kin_ours, "per_frame_baseline": kin_base,
               "speedup_p50": round(kin_base["p50_us"] / kin_ours["p50_us"], 2)}
    print(f"kinematics update (TCP + 11 sensors): p50 {kin_ours['p50_us']} us, "
          f"p99 {kin_ours['p99_us']} us; per-frame pinocchio baseline p50 "
          f"{kin_base['p50_us']} us ({kin_res['speedup_p50']}x)")

    qp_res = bench_qp(kin, args.calls)
    print(f"QP, 6 vars, 39 rows + box: SafetyQP.solve p50 "
          f"{qp_res['safety_qp_solve']['p50_us']} us, p99 {qp_res['safety_qp_solve']['p99_us']}"
          f" us; piqp update+solve p50 {qp_res['piqp_update_solve']['p50_us']} us, p99 "
          f"{qp_res['piqp_update_solve']['p99_us']} us; fresh setup+solve p50 "
          f"{qp_res['piqp_fresh_setup_solve']['p50_us']} us ({qp_res['fresh_over_update']}x); "
          f"solved {qp_res['solved']}, iterations p50 {qp_res['iterations_p50']}")

    fz_res = bench_fuzzy(args.calls)
    print(f"fuzzy ratio: p50 {fz_res['ours']['p50_us']} us, p99 {fz_res['ours']['p99_us']} us;"
          f" {fz_res['reference_impl']}: p50 {fz_res['reference']['p50_us']} us -> "
          f"{fz_res['speedup_p50']}x faster (target >= 200x), max deviation "
          f"{fz_res['max_deviation']}")

    ticks = {}
    gc.collect()
    gc.freeze()  # as the controller process does after start-up
    # The paper's variants (the full method with memory=False is the paper's own last
    # variant), then the full method with issue 11's additions, memory full.
    runs = [(alg, alg, False if alg == FULL_METHOD else None, False) for alg in ALGORITHMS]
    runs.append((f"{FULL_METHOD} +memory full", FULL_METHOD, True, True))
    for label, alg, mem, full in runs:
        r = bench_tick(cfg, kin, alg, args.ticks, memory=mem, full_memory=full)
        ticks[label] = r
        print(f"tick {label:>31}: step p50 {r['step']['p50_us']} us, p99 {r['step']['p99_us']}"
              f" us, max {r['step']['max_us']} us; input handlers p50 {r['feed']['p50_us']} us;"
              f" modes {r['modes']}, QP failures {r['qp_failures']}")
        if r["memory_entries_min"] is not None:
            print(f"{'':>24}memory: {r['memory_entries_min']}/{r['memory_capacity']} entries "
                  f"(fewest in any tick), link rows p50 {r['link_rows_p50']}")
        print(f"{'':>24}step CPU time (this thread only, without preemption): p50 "
              f"{r['step_cpu']['p50_us']} us, p99 {r['step_cpu']['p99_us']} us")
        i = r["inside_step"]
        print(f"{'':>24}inside the step (p50): kinematics {i['kinematics_p50_us']} us, QP "
              f"{i['qp_p50_us']} us, fuzzy {i['fuzzy_p50_us']} us, the rest (laws, "
              f"constraint rows, payloads) {i['rest_p50_us']} us")
    # The p99 of one run moves with the machine's other load for a second or so (on a
    # shared 2-CPU machine the paper's method's own p99 varied 250-430 us between runs):
    # repeated runs, each right after one of the paper's method, and their median.
    label = f"{FULL_METHOD} +memory full"
    runs_p99: list[float] = []
    runs_cpu_p99: list[float] = []
    paper_p99: list[float] = []
    for _ in range(max(args.repeats, 1)):
        paper_p99.append(bench_tick(cfg, kin, FULL_METHOD, args.ticks,
                                    memory=False)["step"]["p99_us"])
        rr = bench_tick(cfg, kin, FULL_METHOD, args.ticks, memory=True, full_memory=True)
        runs_p99.append(rr["step"]["p99_us"])
        runs_cpu_p99.append(rr["step_cpu"]["p99_us"])
    repeats = {"full_memory_p99_us": runs_p99, "full_memory_cpu_p99_us": runs_cpu_p99,
               "paper_p99_us": paper_p99,
               "full_memory_p99_median_us": round(float(np.median(runs_p99)), 2),
               "full_memory_cpu_p99_median_us": round(float(np.median(runs_cpu_p99)), 2),
               "full_over_paper_p99_median": round(float(np.median(
                   np.array(runs_p99) / np.array(paper_p99))), 2)}
    print(f"tick {label}, {len(runs_p99)} runs: p99 {runs_p99} us, median "
          f"{repeats['full_memory_p99_median_us']} us (CPU time p99 {runs_cpu_p99} us, "
          f"median {repeats['full_memory_cpu_p99_median_us']} us); the paper's method's run "
          f"before each:"
          f" p99 {paper_p99} us; ratio median {repeats['full_over_paper_p99_median']}")
    esc = bench_escape(cfg, kin)
    print(f"escape planning (memory full, OMPL RRT-Connect): p50 {esc['plan']['p50_us']} us, "
          f"max {esc['plan']['max_us']} us, found {esc['found']}, state checks p50 "
          f"{esc['checks_p50']}")
    full = ticks[f"{FULL_METHOD} +memory full"]["step"]
    full_cpu = ticks[f"{FULL_METHOD} +memory full"]["step_cpu"]
    paper = ticks[FULL_METHOD]["step"]
    p99 = repeats["full_memory_p99_median_us"]
    verdict = {"tick_p99_us": p99, "tick_p99_target_us": 500.0,
               "tick_p99_ok": p99 <= 500.0,
               "tick_p99_table_run_us": full["p99_us"],
               "tick_cpu_p99_us": repeats["full_memory_cpu_p99_median_us"],
               "tick_cpu_p99_ok": repeats["full_memory_cpu_p99_median_us"] <= 500.0,
               "tick_cpu_p99_table_run_us": full_cpu["p99_us"],
               "fuzzy_speedup": fz_res["speedup_p50"], "fuzzy_target": 200.0,
               "fuzzy_ok": fz_res["speedup_p50"] >= 200.0,
               # machine-independent: the tick in units of the bare piqp solve it contains
               "tick_p50_over_piqp_p50": round(
                   full["p50_us"] / qp_res["piqp_update_solve"]["p50_us"], 2),
               # what issue 11's additions cost, against the paper's method in this run
               "memory_full_over_paper_p50": round(full["p50_us"] / paper["p50_us"], 2)}
    print(f"targets: tick p99 (median of {len(runs_p99)} runs) {p99} us <= 500 us: "
          f"{verdict['tick_p99_ok']} (CPU time, the same median: "
          f"{verdict['tick_cpu_p99_us']} us: {verdict['tick_cpu_p99_ok']}; the table's run: "
          f"p99 {full['p99_us']} us, CPU {full_cpu['p99_us']} us; load average "
          f"{info['loadavg'][0]:.1f} on {info['cpus']} CPUs); "
          f"fuzzy {fz_res['speedup_p50']}x >= 200x: {verdict['fuzzy_ok']}; tick p50 = "
          f"{verdict['tick_p50_over_piqp_p50']}x piqp's update+solve alone (same run)")
    print(json.dumps({"benchmark": "controller", "machine": info, "kinematics": kin_res,
                      "qp": qp_res, "fuzzy": fz_res, "tick": ticks, "repeats": repeats,
                      "escape": esc,
                      "verdict": verdict}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
