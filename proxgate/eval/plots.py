"""PNG figures of a campaign summary: outcome rates with 95% Wilson intervals per
algorithm, by material, motion and speed band; completion-time ratios; true clearances."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from proxgate.eval import stats  # noqa: E402

COLOURS = {"collision": "#c0392b", "touch": "#e67e22", "clear": "#27ae60"}


def _rate_bars(ax: Any, algs: list[str], blocks: list[dict[str, Any] | None],
               outcome: str = "collision") -> None:
    xs = range(len(algs))
    vals, lo, hi = [], [], []
    for b in blocks:
        if b is None or b["n"] == 0:
            vals.append(0.0)
            lo.append(0.0)
            hi.append(0.0)
            continue
        r = b[outcome]
        vals.append(100 * r["rate"])
        lo.append(100 * (r["rate"] - r["ci95"][0]))
        hi.append(100 * (r["ci95"][1] - r["rate"]))
    ax.bar(xs, vals, yerr=[lo, hi], capsize=3, color=COLOURS[outcome])
    ax.set_xticks(list(xs))
    ax.set_xticklabels(algs, rotation=40, ha="right", fontsize=7)
    ax.set_ylim(0, 100)


def write_plots(out_dir: str | Path, summary: dict[str, Any],
                records: list[dict[str, Any]]) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    algs = summary["algorithms"]
    pa = summary["per_algorithm"]
    paths = []

    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharey=True)
    for ax, o in zip(axes, stats.OUTCOMES[::-1], strict=True):
        _rate_bars(ax, algs, [pa[a]["overall"] for a in algs], o)
        ax.set_title(f"{o} rate [%] (95% Wilson)")
    fig.suptitle(f"{summary['scenes']} generated scenes")
    fig.tight_layout()
    paths.append(out / "outcomes.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    for split, title in (("by_material", "material"), ("by_motion", "motion"),
                         ("by_speed_band", "speed band [m/s]"),
                         ("by_seen", "how the contact was seen")):
        keys = sorted({k for a in algs for k in pa[a][split]})
        if not keys:
            continue
        fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.8), sharey=True,
                                 squeeze=False)
        for ax, k in zip(axes[0], keys, strict=True):
            _rate_bars(ax, algs, [pa[a][split].get(k) for a in algs])
            ax.set_title(k, fontsize=9)
        axes[0][0].set_ylabel("collision rate [%]")
        fig.suptitle(f"collision rate by {title}")
        fig.tight_layout()
        paths.append(out / f"collision_{split}.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4))
    ratios = [[r["completion_time_s"] / stats.reference_time(r) for r in records
               if r["algorithm"] == a and r.get("completion_time_s") is not None
               and stats.reference_time(r)] for a in algs]
    a1.boxplot([x or [float("nan")] for x in ratios], showfliers=True)
    a1.set_xticks(range(1, len(algs) + 1))
    a1.set_xticklabels(algs, rotation=40, ha="right", fontsize=7)
    a1.set_ylabel("completion time / without obstacles")
    a1.set_title("cost: completion time ratio (completed runs)")
    clear = [[r["min_clearance_mm"] for r in records
              if r["algorithm"] == a and r.get("min_clearance_mm") is not None] for a in algs]
    a2.boxplot([x or [float("nan")] for x in clear], showfliers=True)
    a2.set_xticks(range(1, len(algs) + 1))
    a2.set_xticklabels(algs, rotation=40, ha="right", fontsize=7)
    a2.set_ylabel("true minimum clearance [mm] (0 = contact)")
    a2.set_title("true minimum clearance per run")
    fig.tight_layout()
    paths.append(out / "cost_and_clearance.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
