"""A campaign: N generated scenes x algorithms, run in parallel worker processes.

Tasks are plain dicts, so the same function runs in a local process pool (spawn) or on
a dask.distributed cluster (``--scheduler``).  Each scene is generated once
(proxgate.eval.scenes), then run under every algorithm with its obstacles and without
them (the completion-time reference: the same task and algorithm, nothing in the way).

Per run the worker records, beside ``RunResult.as_json()``, what the observer measures
each control tick in the same world: per obstacle the true minimum clearance to the arm
(pybullet closest points, geometry) and which link, its contacts and peak normal force,
and when a board first reported something within the detection limit while that
obstacle was near (``near_m``) the arm.  Where the run's result already carries per-contact
outcomes or lead times (the simulation's own contact model), those are used instead.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from proxgate.eval import scenes as scenegen
from proxgate.eval import stats

NEAR_M = 0.25  # an obstacle this near the arm may be what a board reports
GAP_REACH_M = 0.5  # closest points are searched this far (beyond: "far")


# ---------------------------------------------------------------------------
# The worker side


@dataclass
class _Obs:
    name: str
    material: str
    motion: str
    shape: str
    link_target: str | None
    appear_s: float
    min_gap: float = math.inf
    min_link: str | None = None
    first_contact: float | None = None
    peak_force: float = 0.0
    first_seen: float | None = None


@dataclass
class Observer:
    """Per-tick ground truth of a lock-step run (Hooks.on_tick)."""

    scene_tags: dict[str, Any]
    detection_mm: float
    obs: list[_Obs] = field(default_factory=list)
    first_detection: float | None = None
    planned_completion: float | None = None
    stuck_events: int | None = None    # issue 11's stuck monitor (+mem only), last value
    escapes: int | None = None
    _bodies: list[int] = field(default_factory=list)

    def on_tick(self, t: float, stack: Any) -> None:
        import pybullet as pb

        st = stack.last_status or {}
        if st.get("stuck_events") is not None:
            self.stuck_events = int(st["stuck_events"])
            self.escapes = int(st.get("escapes") or 0)
        if self.planned_completion is None:
            if st.get("traj_duration_s") is not None:  # the task as first planned
                self.planned_completion = t - stack.dt + float(st["traj_duration_s"])
        arm = stack.arm
        if not self.obs:
            tags = {o["name"]: o for o in self.scene_tags.get("obstacles", [])}
            for o, body in zip(arm.obstacles, arm.obstacle_ids, strict=True):
                tg = tags.get(o.name, {})
                self.obs.append(_Obs(o.name, o.material, tg.get("motion", o.motion), o.shape,
                                     tg.get("link"), o.appear_s))
                self._bodies.append(body)
        truth = stack.last_truth or {}
        seen = any((s.get("distance_mm") is not None and s["distance_mm"] < self.detection_mm)
                   for s in truth.get("sensors", {}).values())
        if seen and self.first_detection is None:
            self.first_detection = t
        for o, body in zip(self.obs, self._bodies, strict=True):
            if t < o.appear_s:
                continue
            pts = pb.getClosestPoints(body, arm.robot, distance=GAP_REACH_M,
                                      physicsClientId=arm.client)
            if pts:
                p = min(pts, key=lambda p: p[8])
                g = float(p[8])
                if g < o.min_gap:
                    o.min_gap = g
                    o.min_link = arm.link_names.get(p[4], str(p[4]))
                if seen and o.first_seen is None and g < NEAR_M:
                    o.first_seen = t
        for c in arm.contacts():
            for o in self.obs:
                if o.name == c.obstacle:
                    if o.first_contact is None:
                        o.first_contact = t
                    o.peak_force = max(o.peak_force, float(c.normal_force_n))


def _result_contacts(res: dict[str, Any], name: str) -> list[dict[str, Any]]:
    """Per-contact entries of the run's result for one obstacle, if the result has any."""
    cs = res.get("contacts")
    if not isinstance(cs, list):
        return []
    return [c for c in cs if isinstance(c, dict) and c.get("obstacle") == name]


def _worst(outcomes: Iterable[str]) -> str | None:
    outs = [o for o in outcomes if o in stats.OUTCOMES]
    return max(outs, key=stats.OUTCOMES.index) if outs else None


def _encounter(o: _Obs, res: dict[str, Any], touch_force_n: float) -> dict[str, Any]:
    from proxgate.sim.metrics import outcome_of

    mine = outcome_of(o.peak_force, o.first_contact is not None, touch_force_n)
    theirs = _result_contacts(res, o.name)
    outcome = _worst(c.get("outcome", "") for c in theirs) or mine
    lead = None
    leads = [c.get("lead_time_s") for c in theirs if "lead_time_s" in c]
    if theirs and leads:
        known = [x for x in leads if isinstance(x, (int, float))]
        lead = min(known) if len(known) == len(leads) else None  # any "never seen": None
    elif o.first_contact is not None and o.first_seen is not None:
        lead = o.first_contact - o.first_seen
    return {
        "name": o.name, "material": o.material, "motion": o.motion, "shape": o.shape,
        "link_target": o.link_target, "outcome": outcome,
        "min_clearance_mm": None if not math.isfinite(o.min_gap)
        else round(1000.0 * max(o.min_gap, 0.0), 1),
        "closest_link": o.min_link,
        "peak_force_n": round(o.peak_force, 2),
        "first_contact_t_s": o.first_contact, "first_seen_t_s": o.first_seen,
        "lead_time_s": None if lead is None else round(lead, 3),
        # did the arm's own motion close the gap in any of its contacts (docs/evaluation.md)
        "closed_by_arm": any(c.get("closed_by") == "arm" for c in theirs) if theirs
        else None,
    }


def run_task(task: dict[str, Any]) -> dict[str, Any]:
    """One unit of work: ``{"kind": "scene", ...}`` or ``{"kind": "run", ...}``.  A run
    that raises is returned as a record with ``error`` (counted, not summarised), so one
    broken run does not end the campaign."""
    if task["kind"] == "run":
        try:
            return _run(task)
        except Exception as e:  # noqa: BLE001 - reported in the record and the summary
            return {"kind": "run", "free": bool(task.get("free")),
                    "scene": task["scene"]["name"],
                    "index": task["scene"].get("tags", {}).get("index"),
                    "algorithm": task["algorithm"], "error": f"{type(e).__name__}: {e}"}
    return _scene(task)


def _scene(task: dict[str, Any]) -> dict[str, Any]:
    from robot_iface.quiet_import import import_quietly

    import_quietly("pybullet")
    try:
        data = scenegen.generate(task["seed"], task["index"])
    except scenegen.SceneGenerationError as e:  # no valid draw: counted, the campaign goes on
        return {"kind": "scene", "index": task["index"], "error": str(e)}
    return {"kind": "scene", "index": task["index"], "data": data}


def _run(task: dict[str, Any]) -> dict[str, Any]:
    from robot_iface.quiet_import import import_quietly

    import_quietly("pybullet")
    from proxgate.sim.lockstep import Hooks, run_lockstep
    from proxgate.sim.metrics import TOUCH_FORCE_N
    from robot_iface.world import parse_scenario, scenario_config

    data = task["scene"]
    if task.get("free"):
        data = scenegen.without_obstacles(data)
    sc = parse_scenario(data, f"{data['name']}.yaml")
    alg = task["algorithm"]
    cfg = scenario_config(sc, task.get("config"), {"controller": {"algorithm": alg}})
    obs = Observer(data.get("tags", {}), cfg.controller.detection_limit_mm)
    touch = float(task.get("touch_force_n", TOUCH_FORCE_N))
    r, _ = run_lockstep(cfg, sc, algorithm=alg, seed=int(task.get("noise_seed", 0)),
                        hooks=Hooks(on_tick=obs.on_tick), touch_force_n=touch)
    res = r.as_json()
    encs = [_encounter(o, res, touch) for o in obs.obs]
    gaps = [e["min_clearance_mm"] for e in encs if e["min_clearance_mm"] is not None]
    tags = data.get("tags", {})
    return {
        "kind": "run", "free": bool(task.get("free")), "scene": task["scene"]["name"],
        "index": tags.get("index"), "algorithm": alg,
        "speed_m_s": cfg.trajectory.max_tcp_speed_m_s,
        "speed_band": tags.get("speed_band",
                               scenegen.speed_band(cfg.trajectory.max_tcp_speed_m_s)),
        "outcome": _worst([r.outcome, *(e["outcome"] for e in encs)]) or r.outcome,
        "completion_time_s": r.completion_time_s,
        "planned_completion_s": None if obs.planned_completion is None
        else round(obs.planned_completion, 3),
        "min_clearance_mm": min(gaps) if gaps else None,
        "peak_force_n": round(r.peak_contact_force_n, 2),
        "first_detection_t_s": obs.first_detection,
        "controlled_stops": len(r.stop_reasons),
        "stuck_events": obs.stuck_events, "escapes": obs.escapes,
        "obstacles": encs, "result": res,
    }


# ---------------------------------------------------------------------------
# Executors: local process pool, or dask.distributed.  Both: submit(fn, task) -> future,
# wait_any(futures) -> the finished ones (future.result() gives the record).


class LocalPool:
    """A spawn-context process pool (fresh interpreters: pybullet and numba state are
    never forked)."""

    def __init__(self, workers: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.workers = workers
        self._ex = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))

    def submit(self, fn: Callable[[dict[str, Any]], dict[str, Any]], task: dict[str, Any]
               ) -> Any:
        return self._ex.submit(fn, task)

    def wait_any(self, futures: set[Any]) -> set[Any]:
        from concurrent.futures import FIRST_COMPLETED, wait

        return wait(futures, return_when=FIRST_COMPLETED).done

    def close(self) -> None:
        self._ex.shutdown(wait=True, cancel_futures=True)


class DaskPool:
    """Tasks on an existing dask.distributed scheduler (its workers need proxgate)."""

    def __init__(self, address: str, client: Any = None, wait: Any = None):
        if client is None:
            try:
                from dask.distributed import Client
                from dask.distributed import wait as dwait
            except ImportError:
                raise SystemExit("proxgate eval: --scheduler needs dask.distributed "
                                 "(pip install 'proxgate[eval]')") from None
            client, wait = Client(address), dwait
        self.client, self._wait = client, wait
        info = getattr(client, "scheduler_info", None)
        self.workers = max(1, sum(w.get("nthreads", 1) for w in
                                  (info() if callable(info) else {}).get("workers", {})
                                  .values()) or 1)

    def submit(self, fn: Callable[[dict[str, Any]], dict[str, Any]], task: dict[str, Any]
               ) -> Any:
        return self.client.submit(fn, task, pure=False)

    def wait_any(self, futures: set[Any]) -> set[Any]:
        return set(self._wait(list(futures), return_when="FIRST_COMPLETED").done)

    def close(self) -> None:
        self.client.close()


# ---------------------------------------------------------------------------
# The campaign


@dataclass
class Campaign:
    scenes: int
    algorithms: list[str]
    seed: int = 0
    out: Path = Path("campaign")
    config: str | None = None
    free_runs: bool = True

    def scene_tasks(self) -> list[dict[str, Any]]:
        return [{"kind": "scene", "seed": self.seed, "index": i} for i in range(self.scenes)]

    def run_tasks(self, scene_data: list[dict[str, Any]]) -> list[dict[str, Any]]:
        tasks = []
        for data in scene_data:
            for a in self.algorithms:
                base = {"kind": "run", "scene": data, "algorithm": a, "config": self.config,
                        "noise_seed": data["tags"]["index"]}
                tasks.append(base)
                if self.free_runs:
                    tasks.append({**base, "free": True})
        return tasks


def join_free(records: list[dict[str, Any]], algorithms: list[str] | None = None
              ) -> list[dict[str, Any]]:
    """The obstacle runs, each with the completion time of its obstacle-free twin.

    With ``algorithms``, only scenes whose obstacle runs finished under every one of them
    (a campaign summarised while it runs compares like with like).  Runs that failed
    (``error``) are left out; ``errors`` counts them."""
    ok = [r for r in records if "error" not in r]
    free = {(r["scene"], r["algorithm"]): r["completion_time_s"] for r in ok if r.get("free")}
    runs = [{**r, "free_completion_time_s": free.get((r["scene"], r["algorithm"]))}
            for r in ok if not r.get("free")]
    if algorithms:
        have: dict[str, set[str]] = {}
        for r in runs:
            have.setdefault(r["scene"], set()).add(r["algorithm"])
        runs = [r for r in runs if have[r["scene"]] >= set(algorithms)]
    return runs


def errors(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in records if "error" in r]


def run_campaign(c: Campaign, pool: Any, progress: Callable[[str, int, int], None]
                 ) -> dict[str, Any]:
    """Generate, run, write ``scenes/``, ``runs.jsonl``, ``results.jsonl``,
    ``summary.json`` and ``summary.md`` under ``c.out``; returns the summary.

    Scene by scene: a scene's runs go before the next scene is generated (at most as
    many tasks in flight as the pool has workers), so a campaign stopped early has whole
    scenes.  Scenes already in ``scenes/`` and runs already in ``runs.jsonl`` (a campaign
    interrupted and started again with the same arguments) are not redone."""
    import yaml

    c.out.mkdir(parents=True, exist_ok=True)
    sdir = c.out / "scenes"
    sdir.mkdir(exist_ok=True)
    runs_path = c.out / "runs.jsonl"
    records: list[dict[str, Any]] = []
    if runs_path.is_file():
        records = [json.loads(x) for x in runs_path.read_text().splitlines() if x.strip()]
        records = [r for r in records if "error" not in r]  # failed runs: try again
    done = {(r["scene"], r["algorithm"], bool(r.get("free"))) for r in records}
    n_runs = c.scenes * len(c.algorithms) * (2 if c.free_runs else 1)
    k_runs = 0
    scene_tasks = c.scene_tasks()
    run_queue: list[dict[str, Any]] = []
    inflight: dict[Any, dict[str, Any]] = {}
    width = max(1, int(getattr(pool, "workers", 1)))
    k_scenes = 0
    not_generated: list[dict[str, Any]] = []

    def scene_loaded(data: dict[str, Any]) -> None:
        nonlocal k_runs, k_scenes
        k_scenes += 1
        progress("scenes", k_scenes, c.scenes)
        for t in c.run_tasks([data]):
            if (data["name"], t["algorithm"], bool(t.get("free"))) in done:
                k_runs += 1
            else:
                run_queue.append(t)
        progress("runs", k_runs, n_runs)

    with open(runs_path, "w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
        while scene_tasks or run_queue or inflight:
            while len(inflight) < width and (run_queue or scene_tasks):
                if run_queue:
                    t = run_queue.pop(0)
                else:
                    t = scene_tasks.pop(0)
                    cached = sdir / f"gen-{c.seed}-{t['index']:04d}.yaml"
                    if cached.is_file():
                        scene_loaded(yaml.safe_load(cached.read_text()))
                        continue
                inflight[pool.submit(run_task, t)] = t
            for fut in pool.wait_any(set(inflight)):
                inflight.pop(fut)
                res = fut.result()
                if res["kind"] == "scene" and "error" in res:
                    not_generated.append({"index": res["index"], "error": res["error"]})
                    k_scenes += 1
                    n_runs -= len(c.algorithms) * (2 if c.free_runs else 1)
                    progress("scenes", k_scenes, c.scenes)
                    progress("runs", k_runs, n_runs)
                elif res["kind"] == "scene":
                    data = res["data"]
                    (sdir / f"{data['name']}.yaml").write_text(
                        yaml.safe_dump(data, sort_keys=False))
                    scene_loaded(data)
                else:
                    records.append(res)
                    f.write(json.dumps(res) + "\n")
                    f.flush()
                    k_runs += 1
                    progress("runs", k_runs, n_runs)
    joined = join_free(records, c.algorithms)
    joined.sort(key=lambda r: (r["index"], c.algorithms.index(r["algorithm"])))
    with open(c.out / "results.jsonl", "w") as f:
        for r in joined:
            f.write(json.dumps(r) + "\n")
    summary = stats.summarise(joined, c.algorithms)
    summary["seed"] = c.seed
    summary["cpus"] = os.cpu_count()
    # scene indices the generator found no valid draw for (scenes.MAX_DRAWS tries): left
    # out, so the campaign has that many scenes fewer than asked
    summary["scenes_not_generated"] = sorted(not_generated, key=lambda x: x["index"])
    summary["errors"] = [{k: r[k] for k in ("scene", "algorithm", "free", "error")}
                         for r in errors(records)]
    (c.out / "summary.json").write_text(json.dumps(summary, indent=1))
    (c.out / "summary.md").write_text(stats.format_markdown(summary) + "\n")
    return summary
