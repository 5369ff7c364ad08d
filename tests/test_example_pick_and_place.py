"""examples/pick_and_place.py against ``proxgate sim --realtime --router``: a whole
pick-and-place cycle of goals, each of which must succeed on the simulated arm."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import yaml
from conftest import ProcessManager, proxgate_argv
from test_supervision import wait_gone

from common.config import REPO_ROOT


def test_pick_and_place_cycle_against_the_realtime_sim(procs: ProcessManager, router: str,
                                                       tmp_path: Path) -> None:
    # The example's scenario, with the input age limits widened as in
    # test_controller_process.py: on this shared 2-core machine (load ~20) the processes
    # are starved for 50-150 ms now and then, and every such stall is a controlled stop
    # and a re-plan; the stuck timeout likewise counts running time between them.
    sc = yaml.safe_load((REPO_ROOT / "examples" / "pick_and_place.yaml").read_text())
    sc["config"]["controller"] = {"joint_state_max_age_ticks": 12}
    sc["config"]["sensors"] = {"stale_periods": 10}
    sc["config"]["trajectory"]["stuck_timeout_s"] = 20.0
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(sc))
    sim = procs.start("sim", proxgate_argv(
        "sim", "--realtime", "--router", router, "--scenario", str(tmp_path / "scene.yaml"),
        "--duration", "600"))
    r = subprocess.run([sys.executable, str(REPO_ROOT / "examples" / "pick_and_place.py"),
                        "--router", router, "--cycles", "1", "--timeout", "150"],
                       capture_output=True, text=True, timeout=900, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    moves = ("lift", "carry over", "place", "back", "pick")
    got = [re.match(r"cycle 1 (.+?): succeeded in [0-9.]+ s", ln) for ln in lines]
    assert [m.group(1) if m else ln for m, ln in zip(got, lines, strict=True)] \
        == list(moves), r.stdout
    # the box between the poses is in the wrist's way on the carry: the controller
    # held back (eq. 19 / eqs. 16-17 active) and still got there
    carry = next(ln for ln in lines if ln.startswith("cycle 1 carry over"))
    assert "slowed" in carry, carry
    # SIGTERM to the sim (as systemd or a test stops it) stops every process of its stack
    children = children_of(sim.pid)
    assert len(children) >= 5, children   # can-hub, robot, firmware-sim, gateway, controller
    sim.stop(timeout=60)
    left = [c for c in children if not wait_gone(c, 15.0)]
    assert not left, f"processes left running after the sim stopped: {left}"


def children_of(pid: int) -> list[int]:
    """Pids whose parent is ``pid``, from the kernel's process table."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (FileNotFoundError, ProcessLookupError):
                pass
    return out
