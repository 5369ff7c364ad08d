"""PNG figures of a run, after the paper's Fig. 11 (paths), 13 (distances) and 15
(velocity at contact)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from proxgate.sim.metrics import RunLog, RunResult  # noqa: E402
from robot_iface.world import Scenario  # noqa: E402


def write_plots(out_dir: str | Path, result: RunResult, log: RunLog,
                scenario: Scenario) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"{result.scenario}_{result.algorithm.replace('+', '-')}_{result.speed_m_s:g}"
    title = f"{result.scenario}, {result.algorithm}, {result.speed_m_s} m/s: {result.outcome}"
    paths = []

    # Fig. 11: the TCP's path seen from above, with the obstacles' start positions.
    fig, ax = plt.subplots(figsize=(6, 5))
    xs = [p[0] for p in log.tcp_xyz]
    ys = [p[1] for p in log.tcp_xyz]
    ax.plot(xs, ys, "-", label="TCP path")
    if xs:
        ax.plot(xs[0], ys[0], "go", label="start")
        ax.plot(xs[-1], ys[-1], "ks", label="end")
    for o in scenario.obstacles:
        ax.plot(o.pos[0], o.pos[1], "x", ms=10,
                color="tab:red" if o.material == "human" else "tab:gray",
                label=f"{o.name} ({o.material})")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.axis("equal")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    paths.append(_save(fig, out / f"{stem}_fig11_path.png"))

    # Fig. 13: (a) minimum sensor distance, (b) distance to the target, over time.
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    a.plot(log.t, [d if d is not None else float("nan") for d in log.min_sensor_distance_mm])
    a.axhline(100.0, ls="--", color="gray", lw=0.8, label="desired distance")
    a.set_ylabel("min. sensor distance [mm]")
    a.set_ylim(0, 210)
    a.legend(fontsize=7)
    b.plot(log.t, log.target_distance_m)
    b.set_ylabel("distance to target [m]")
    b.set_xlabel("time [s]")
    a.set_title(title, fontsize=9)
    paths.append(_save(fig, out / f"{stem}_fig13_distances.png"))

    # Fig. 15: TCP speed, with the contacts marked.
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(log.t, log.tcp_speed_m_s, label="TCP speed")
    ct = [t for t, f in zip(log.t, log.peak_force_n, strict=True) if f > 0]
    if ct:
        ax.axvline(ct[0], color="tab:red", ls="--", lw=0.8, label="first contact")
    ax2 = ax.twinx()
    ax2.plot(log.t, log.peak_force_n, color="tab:red", alpha=0.5, lw=0.8)
    ax2.set_ylabel("contact force [N]", color="tab:red")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("TCP speed [m/s]")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title, fontsize=9)
    paths.append(_save(fig, out / f"{stem}_fig15_contact_velocity.png"))
    return paths


def _save(fig: plt.Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
