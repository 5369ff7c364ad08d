"""Table II of the paper: the static metal obstacle at 0.3 and 1.0 m/s, four algorithms."""

from __future__ import annotations

from collections.abc import Callable

from proxgate.sim.metrics import RunResult

SPEEDS = (0.3, 1.0)
ALGORITHMS = ("vac", "vac+fuzzy", "vac+qp", "vac+qp+fuzzy")
# Moon et al., Table II: time to complete the trajectory, or what went wrong.
PAPER: dict[tuple[float, str], str] = {
    (0.3, "vac"): "collision",
    (0.3, "vac+fuzzy"): "5.96",
    (0.3, "vac+qp"): "5.89",
    (0.3, "vac+qp+fuzzy"): "5.88",
    (1.0, "vac"): "collision",
    (1.0, "vac+fuzzy"): "collision",
    (1.0, "vac+qp"): "touch, 4.30",
    (1.0, "vac+qp+fuzzy"): "4.31",
}


def cell(r: RunResult) -> str:
    """A cell as the paper writes it: the outcome unless clear, and the completion time."""
    t = "not completed" if r.completion_time_s is None else f"{r.completion_time_s:.2f}"
    if r.outcome == "clear":
        return t
    return f"{r.outcome}" if r.completion_time_s is None else f"{r.outcome}, {t}"


def run_table(run: Callable[[float, str], RunResult]) -> dict[tuple[float, str], RunResult]:
    return {(v, a): run(v, a) for v in SPEEDS for a in ALGORITHMS}


def format_table(results: dict[tuple[float, str], RunResult]) -> str:
    w = 22
    head = f"{'V_max':<8}" + "".join(f"{a:<{w}}" for a in ALGORITHMS)
    lines = ["Table II: time to complete the trajectory [s] (static-metal scenario)",
             "  ours  = this simulation; paper = Moon et al., RA-L 2026", "", head]
    for v in SPEEDS:
        lines.append(f"{f'{v} m/s':<8}" + "".join(
            f"{'ours  ' + cell(results[(v, a)]):<{w}}" for a in ALGORITHMS))
        lines.append(f"{'':<8}" + "".join(f"{'paper ' + PAPER[(v, a)]:<{w}}"
                                           for a in ALGORITHMS))
    lines.append("")
    lines.append("true minimum clearance [mm] (< 0: penetration) / peak contact force [N]:")
    for v in SPEEDS:
        lines.append(f"{f'{v} m/s':<8}" + "".join(
            f"{_dist(results[(v, a)]):<{w}}" for a in ALGORITHMS))
    return "\n".join(lines)


def _dist(r: RunResult) -> str:
    mc = r.min_clearance
    d = "n/a" if mc is None or mc.min_m is None else f"{1000.0 * mc.min_m:.0f}"
    return f"{d} / {r.peak_contact_force_n:.1f}"


def table_json(results: dict[tuple[float, str], RunResult]) -> dict[str, object]:
    return {
        "table": [
            {"speed_m_s": v, "algorithm": a, "ours": cell(r), "paper": PAPER[(v, a)],
             **r.as_json()}
            for (v, a), r in results.items()
        ]
    }
