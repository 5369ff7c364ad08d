"""Issue 11's scenes, the whole stack lock-step (proxgate.sim.lockstep: pybullet world,
firmware, CAN codec, gateway, controller, command guard): the full method with and
without the obstacle memory.  Contacts and clearances come from pybullet's geometry (the
URDF collision meshes against the obstacles), not from the controller's capsules.

Scenario files: tests/scenarios/*.yaml, in the format of docs/scenarios.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from robot_iface.quiet_import import import_quietly

import_quietly("pybullet")

from controller.core import ControllerCore  # noqa: E402
from proxgate.sim import lockstep as L  # noqa: E402
from robot_iface.world import load_scenario, scenario_config  # noqa: E402

HERE = Path(__file__).resolve().parent / "scenarios"


@dataclass
class Trace:
    links_hit: list[str] = field(default_factory=list)
    clearance_m: list[float] = field(default_factory=list)
    remembered_unseen: int = 0     # ticks with memory entries while no board saw anything
    task_status: list[str] = field(default_factory=list)
    modes: list[str] = field(default_factory=list)
    first_seen_t: float | None = None
    first_contact_t: float | None = None


def run(name: str, memory: bool, duration_s: float | None = None) -> tuple[object, Trace]:
    sc = load_scenario(HERE / f"{name}.yaml")
    cfg = scenario_config(sc, None, {})
    tr = Trace()

    def on_tick(t: float, st: L.LockstepStack) -> None:
        s = st.last_status or {}
        for c in st.arm.contacts():
            tr.links_hit.append(c.link)
            if tr.first_contact_t is None:
                tr.first_contact_t = t
        tr.clearance_m.append(min(min(st.arm._gap(b, 0.2), 0.2) for b in st.arm.obstacle_ids))
        if s.get("nearest_mm") is not None and tr.first_seen_t is None:
            tr.first_seen_t = t
        if (s.get("memory_entries") or 0) > 0 and s.get("nearest_mm") is None:
            tr.remembered_unseen += 1
        tr.task_status.append(str(s.get("task_status")))
        tr.modes.append(str(s.get("mode")))

    orig = L.ControllerCore
    L.ControllerCore = lambda c, algorithm=None: orig(c, algorithm=algorithm, memory=memory)
    try:
        res, _ = L.run_lockstep(cfg, sc, duration_s=duration_s,
                                hooks=L.Hooks(on_tick=on_tick))
    finally:
        L.ControllerCore = orig
    return res, tr


@pytest.fixture(scope="module")
def lost() -> dict[bool, tuple[object, Trace]]:
    return {m: run("lost-from-field", m) for m in (False, True)}


def test_obstacle_lost_from_the_field_is_not_hit(lost):
    paper, paper_tr = lost[False]
    full, full_tr = lost[True]
    # the scene is a real test: the paper's method alone runs into the pole (with wrist 3,
    # on a side no board's field covers), which its boards had seen well before (>= 0.2 s)
    assert paper_tr.first_contact_t is not None
    assert paper_tr.first_seen_t is not None
    assert paper_tr.first_contact_t - paper_tr.first_seen_t >= 0.2
    # with the memory: the pole left every board's field while remembered, and the arm
    # never touched it
    assert full_tr.remembered_unseen > 0
    assert full_tr.links_hit == [], f"hit with {sorted(set(full_tr.links_hit))}"
    assert full.outcome == "clear"          # type: ignore[attr-defined]
    assert min(full_tr.clearance_m) > 0.0


def test_obstacle_on_wrist_2_is_not_hit():
    """The paper's method alone runs wrist 2, which carries no board, into a pole the
    wrist board sees; the whole-link rows keep every link clear of it."""
    paper, paper_tr = run("wrist2-pole", False)
    full, full_tr = run("wrist2-pole", True)
    assert "wrist_2_link" in paper_tr.links_hit
    assert paper_tr.first_contact_t - paper_tr.first_seen_t >= 0.2   # type: ignore[operator]
    assert full_tr.links_hit == [], f"hit with {sorted(set(full_tr.links_hit))}"
    assert full.outcome == "clear"          # type: ignore[attr-defined]


def test_trap_scene_never_touches_and_reports_stuck():
    """A wall across the sweep: a local minimum.  The arm never touches it, is found
    stuck, and then escapes round it or holds (a controlled stop), reported."""
    res, tr = run("trap-wall", True)
    assert tr.links_hit == [], f"hit with {sorted(set(tr.links_hit))}"
    assert res.outcome == "clear"          # type: ignore[attr-defined]
    assert any(s in ("stuck", "escaping", "holding") for s in tr.task_status)
    # the first "stuck" comes after the monitor's 2 s without progress, not at once
    k = next(i for i, s in enumerate(tr.task_status) if s != "running")
    assert k * 0.008 >= 2.0
    assert tr.task_status[-1] in ("done", "holding", "escaping", "running", "stuck")
    if tr.task_status[-1] == "holding":
        assert tr.modes[-1] in ("stopping", "stopped")


def test_core_without_memory_keeps_the_paper_meaning():
    """memory=False leaves the paper's method as it was: no status fields of issue 11."""
    from common import config

    core = ControllerCore(config.load(), memory=False)
    assert core.memory is None and core.links is None and core.planner is None
    assert ControllerCore(config.load()).memory is None   # opt-in (docs/controller.md)
    on = config.load(overrides={"controller": {"obstacle_memory": True}})
    assert ControllerCore(on).memory is not None   # the full method with the additions
    assert ControllerCore(config.load(), algorithm="vac+qp+fuzzy+vlim+mem").memory is not None
    for alg in ("vac", "vac+fuzzy", "vac+qp", "vac+qp+fuzzy"):
        assert ControllerCore(on, algorithm=alg).memory is None   # only the full method
