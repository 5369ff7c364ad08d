"""``proxgate eval``: a randomized campaign, N generated scenes x algorithms."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from common.config import ALGORITHMS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.description = (
        "Generate N seeded scenes (proxgate.eval.scenes: pick-and-place tasks with 1-3 "
        "obstacles that the open-loop arm hits or passes within 100 mm), run each under "
        "every algorithm, with and without its obstacles, in parallel worker processes; "
        "write scenes/, runs.jsonl, results.jsonl, summary.json, summary.md and plots/ "
        "under --out (docs/evaluation.md).")
    p.add_argument("--scenes", type=int, default=30, metavar="N", help="default 30")
    p.add_argument("--seed", type=int, default=0, help="campaign seed (default 0)")
    p.add_argument("--algorithms", default="all", metavar="A,B,...",
                   help=f"comma-separated, or all (default): {','.join(ALGORITHMS)}")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: the CPU count)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on an existing dask.distributed scheduler (tcp://host:8786) "
                   "instead of local processes; needs the optional extra proxgate[eval] "
                   "and proxgate on its workers")
    p.add_argument("--out", default="campaign", metavar="DIR", help="default ./campaign")
    p.add_argument("--config", default=None, metavar="PATH",
                   help="config file (default configs/default.yaml)")
    p.add_argument("--no-free-runs", action="store_true",
                   help="skip the obstacle-free reference runs (half the work): completion "
                   "times are then compared with the task as the controller planned it")
    p.add_argument("--summarise", metavar="DIR", default=None,
                   help="only summarise (and plot) the runs.jsonl already in DIR")
    p.add_argument("--no-plots", action="store_true")


def _algorithms(spec: str) -> list[str]:
    if spec == "all":
        return list(ALGORITHMS)
    algs = [a.strip() for a in spec.split(",") if a.strip()]
    bad = [a for a in algs if a not in ALGORITHMS]
    if bad or not algs:
        raise SystemExit(f"proxgate eval: --algorithms: expected names from "
                         f"{list(ALGORITHMS)} or all, got {bad or spec!r}")
    return algs


def _summarise_dir(d: Path, algs: list[str] | None, plots: bool) -> dict:
    from proxgate.eval import campaign, stats

    records = [json.loads(line) for line in (d / "runs.jsonl").read_text().splitlines()
               if line.strip()]
    present = {r["algorithm"] for r in records}
    order = [a for a in (algs or ALGORITHMS) if a in present]
    joined = campaign.join_free(records, order)
    joined.sort(key=lambda r: (r["index"], order.index(r["algorithm"])))
    summary = stats.summarise(joined, order)
    summary["errors"] = [{k: r[k] for k in ("scene", "algorithm", "free", "error")}
                         for r in campaign.errors(records)]
    (d / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in joined))
    (d / "summary.json").write_text(json.dumps(summary, indent=1))
    (d / "summary.md").write_text(stats.format_markdown(summary) + "\n")
    if plots:
        from proxgate.eval.plots import write_plots

        write_plots(d / "plots", summary, joined)
    return summary


def run(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from proxgate.eval import campaign, stats

    algs = _algorithms(args.algorithms)
    if args.summarise:
        summary = _summarise_dir(Path(args.summarise),
                                 None if args.algorithms == "all" else algs,
                                 not args.no_plots)
        print(stats.format_markdown(summary))
        return 0
    if args.scenes < 1:
        raise SystemExit("proxgate eval: --scenes: expected a number >= 1")
    c = campaign.Campaign(scenes=args.scenes, algorithms=algs, seed=args.seed,
                          out=Path(args.out), config=args.config,
                          free_runs=not args.no_free_runs)
    pool = (campaign.DaskPool(args.scheduler) if args.scheduler
            else campaign.LocalPool(args.workers or os.cpu_count() or 1))
    try:
        with Progress("[progress.description]{task.description}", BarColumn(),
                      MofNCompleteColumn(), TimeRemainingColumn(),
                      console=None, transient=False) as prog:
            bars: dict[str, int] = {}

            def progress(stage: str, k: int, n: int) -> None:
                if stage not in bars:
                    bars[stage] = prog.add_task(stage, total=n)
                prog.update(bars[stage], completed=k)

            summary = campaign.run_campaign(c, pool, progress)
    finally:
        pool.close()
    if not args.no_plots:
        from proxgate.eval.plots import write_plots

        joined = [json.loads(x) for x in (c.out / "results.jsonl").read_text().splitlines()]
        for p in write_plots(c.out / "plots", summary, joined):
            print(f"wrote {p}", file=sys.stderr)
    print(stats.format_markdown(summary))
    return 0
