"""Campaign statistics (pure): Wilson intervals, percentiles, the grouped summary.

A run record (one line of ``results.jsonl``, written by proxgate.eval.campaign) holds the
run's outcome, completion times with and without obstacles, and per obstacle its
material, motion, true minimum clearance, contact, peak force and detection times.
``summarise(records)`` groups them per algorithm, and per algorithm by material, motion,
speed band and whether the contact was seen in time; docs/evaluation.md explains each.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from typing import Any

OUTCOMES = ("clear", "touch", "collision")
SEEN_IN_TIME_S = 0.2
CLOSE_MM = 20.0  # a clear run this near an obstacle (true clearance) is counted (issue 11)
Z95 = 1.959963984540054  # two-sided 95% normal quantile


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n (Wilson 1927; Newcombe 1998,
    method 3).  (0, 1) when n = 0."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= k <= n:
        raise ValueError(f"wilson: need 0 <= k <= n, got k={k}, n={n}")
    p = k / n
    z2 = z * z
    den = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / den
    half = z / den * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def percentile(xs: Sequence[float], q: float) -> float | None:
    """Linear-interpolated percentile (numpy's default method), None for no data."""
    v = sorted(float(x) for x in xs)
    if not v:
        return None
    pos = (len(v) - 1) * q / 100.0
    lo = math.floor(pos)
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def rates(outcomes: Iterable[str]) -> dict[str, Any]:
    """Counts, rates and 95% Wilson intervals of clear / touch / collision."""
    out = list(outcomes)
    n = len(out)
    res: dict[str, Any] = {"n": n}
    for o in OUTCOMES:
        k = sum(1 for x in out if x == o)
        lo, hi = wilson(k, n)
        res[o] = {"k": k, "rate": k / n if n else None, "ci95": [round(lo, 4), round(hi, 4)]}
    return res


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else round(x, nd)


def reference_time(r: dict[str, Any]) -> float | None:
    """What a run's completion time is compared with: the same task and algorithm run
    without obstacles, or (campaigns with --no-free-runs) the task as the controller
    first planned it (start plus the reference trajectory's duration)."""
    return r.get("free_completion_time_s") or r.get("planned_completion_s")


def run_block(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Outcome rates, completion ratio, true clearance and peak force of some runs."""
    ratios = [r["completion_time_s"] / reference_time(r) for r in runs
              if r.get("completion_time_s") is not None and reference_time(r)]
    clear = [r["min_clearance_mm"] for r in runs if r.get("min_clearance_mm") is not None]
    forces = [r["peak_force_n"] for r in runs if r["outcome"] != "clear"]
    return {
        **rates(r["outcome"] for r in runs),
        # issue 11's measures: clear runs that came within 20 mm (true clearance), runs
        # with a controlled stop, runs found stuck and runs that escaped (+mem only)
        "clear_under_20mm": sum(1 for r in runs if r["outcome"] == "clear"
                                and r.get("min_clearance_mm") is not None
                                and r["min_clearance_mm"] < CLOSE_MM),
        "with_controlled_stop": sum(1 for r in runs if (r.get("controlled_stops") or 0) > 0),
        "stuck": sum(1 for r in runs if (r.get("stuck_events") or 0) > 0),
        "escaped": sum(1 for r in runs if (r.get("escapes") or 0) > 0),
        "completion_ratio": {"median": _r(percentile(ratios, 50)),
                             "p90": _r(percentile(ratios, 90)),
                             "not_completed": sum(1 for r in runs
                                                  if r.get("completion_time_s") is None)},
        "min_clearance_mm": {f"p{q}": _r(percentile(clear, q), 1) for q in (5, 25, 50)},
        "peak_force_n": {"median": _r(percentile(forces, 50), 1),
                         "p90": _r(percentile(forces, 90), 1),
                         "max": _r(max(forces), 1) if forces else None},
    }


def encounter_block(encs: list[dict[str, Any]]) -> dict[str, Any]:
    """Outcome rates, clearance and force of obstacle encounters (one obstacle, one run)."""
    clear = [e["min_clearance_mm"] for e in encs if e.get("min_clearance_mm") is not None]
    forces = [e["peak_force_n"] for e in encs if e["outcome"] != "clear"]
    return {
        **rates(e["outcome"] for e in encs),
        "min_clearance_mm": {f"p{q}": _r(percentile(clear, q), 1) for q in (5, 25, 50)},
        "peak_force_n": {"median": _r(percentile(forces, 50), 1),
                         "max": _r(max(forces), 1) if forces else None},
    }


def _encounters(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{**o, "speed_band": r["speed_band"], "algorithm": r["algorithm"]}
            for r in runs for o in r.get("obstacles", [])]


def _group(items: list[dict[str, Any]], key: Callable[[dict[str, Any]], str],
           block: Callable[[list[dict[str, Any]]], dict[str, Any]]) -> dict[str, Any]:
    groups: dict[str, list[dict[str, Any]]] = {}
    for it in items:
        groups.setdefault(key(it), []).append(it)
    return {k: block(v) for k, v in sorted(groups.items())}


def seen_class(e: dict[str, Any]) -> str:
    """How a contact was seen: ``seen >= 0.2 s before``, ``seen late`` or ``never seen``
    (``no contact`` for an encounter without one)."""
    if e["outcome"] == "clear":
        return "no contact"
    lead = e.get("lead_time_s")
    if lead is None:
        return "never seen"
    return "seen >= 0.2 s before" if lead >= SEEN_IN_TIME_S else "seen late"


def summarise(records: list[dict[str, Any]], algorithms: Sequence[str] | None = None
              ) -> dict[str, Any]:
    """The campaign summary: per algorithm, overall and split (module doc)."""
    algs = list(algorithms) if algorithms else sorted({r["algorithm"] for r in records})
    out: dict[str, Any] = {"algorithms": algs, "scenes": len({r["scene"] for r in records}),
                           "runs": len(records), "per_algorithm": {}}
    for a in algs:
        runs = [r for r in records if r["algorithm"] == a]
        encs = _encounters(runs)
        contacts = [e for e in encs if e["outcome"] != "clear"]
        out["per_algorithm"][a] = {
            "overall": run_block(runs),
            "by_speed_band": _group(runs, lambda r: r["speed_band"], run_block),
            "by_material": _group(encs, lambda e: e["material"], encounter_block),
            "by_motion": _group(encs, lambda e: e["motion"], encounter_block),
            "by_seen": _group(encs, seen_class, encounter_block),
            "contacts_seen_in_time": sum(1 for e in contacts
                                         if seen_class(e) == "seen >= 0.2 s before"),
            # issue 11's invariant: the arm drove into an obstacle it had seen in time
            "arm_drove_into_seen": sum(1 for e in contacts if e.get("closed_by_arm")
                                       and seen_class(e) == "seen >= 0.2 s before"),
            "contacts_closed_by_arm": sum(1 for e in contacts if e.get("closed_by_arm")),
            "contacts": len(contacts),
        }
    return out


def _pct(x: dict[str, Any]) -> str:
    if x["rate"] is None:
        return "-"
    lo, hi = x["ci95"]
    return f"{100 * x['rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def format_markdown(summary: dict[str, Any]) -> str:
    """The summary as markdown tables (docs/evaluation.md quotes them)."""
    algs = summary["algorithms"]
    pa = summary["per_algorithm"]
    lines = [f"{summary['scenes']} scenes, {summary['runs']} runs; rates with 95% Wilson "
             "intervals [%]", "",
             "| algorithm | n | collision | touch | clear | completion ratio median / p90 | "
             "not completed | true min clearance p5 / p50 [mm] | peak force median / max [N] "
             "| contacts seen >= 0.2 s before / contacts |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for a in algs:
        o = pa[a]["overall"]
        cr, cl, pf = o["completion_ratio"], o["min_clearance_mm"], o["peak_force_n"]
        lines.append(
            f"| `{a}` | {o['n']} | {_pct(o['collision'])} | {_pct(o['touch'])} | "
            f"{_pct(o['clear'])} | {cr['median']} / {cr['p90']} | {cr['not_completed']} | "
            f"{cl['p5']} / {cl['p50']} | {pf['median']} / {pf['max']} | "
            f"{pa[a]['contacts_seen_in_time']} / {pa[a]['contacts']} |")
    lines += ["", "Issue 11's measures: clear runs under 20 mm true clearance, runs with a "
              "controlled stop, runs found stuck / that escaped (runs)", "",
              "| algorithm | clear < 20 mm | controlled stop | stuck | escaped | contacts "
              "the arm's motion closed / of them seen >= 0.2 s before |",
              "|---|---|---|---|---|---|"]
    for a in algs:
        o = pa[a]["overall"]
        lines.append(f"| `{a}` | {o['clear_under_20mm']} | {o['with_controlled_stop']} | "
                     f"{o['stuck']} | {o['escaped']} | {pa[a]['contacts_closed_by_arm']} / "
                     f"{pa[a]['arm_drove_into_seen']} |")
    for split, title in (("by_material", "material"), ("by_motion", "motion"),
                         ("by_speed_band", "speed band [m/s]"),
                         ("by_seen", "contact seen in time")):
        keys = sorted({k for a in algs for k in pa[a][split]})
        lines += ["", f"Collision rate by {title} (n in brackets: "
                  f"{'runs' if split == 'by_speed_band' else 'obstacle encounters'})", "",
                  "| algorithm | " + " | ".join(keys) + " |",
                  "|---|" + "---|" * len(keys)]
        for a in algs:
            cells = []
            for k in keys:
                b = pa[a][split].get(k)
                cells.append("-" if b is None else f"{_pct(b['collision'])} ({b['n']})")
            lines.append(f"| `{a}` | " + " | ".join(cells) + " |")
    return "\n".join(lines)
