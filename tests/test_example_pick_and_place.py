"""examples/pick_and_place.py against ``proxgate sim --realtime --router``: a whole
pick-and-place cycle of goals, each of which must succeed on the simulated arm."""

from __future__ import annotations

import re
import subprocess
import sys

from conftest import ProcessManager, proxgate_argv

from common.config import REPO_ROOT


def test_pick_and_place_cycle_against_the_realtime_sim(procs: ProcessManager,
                                                       router: str) -> None:
    procs.start("sim", proxgate_argv(
        "sim", "--realtime", "--router", router,
        "--scenario", str(REPO_ROOT / "examples" / "pick_and_place.yaml"),
        "--duration", "400"))
    r = subprocess.run([sys.executable, str(REPO_ROOT / "examples" / "pick_and_place.py"),
                        "--router", router, "--cycles", "1", "--timeout", "90"],
                       capture_output=True, text=True, timeout=600, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    moves = ("lift", "carry over", "place", "back", "pick")
    assert [re.match(r"cycle 1 (.+?): succeeded in [0-9.]+ s", ln).group(1)
            for ln in lines] == list(moves), r.stdout
    # the box between the poses is in the wrist's way on the carry: the controller
    # held back (eq. 19 / eqs. 16-17 active) and still got there
    carry = next(ln for ln in lines if ln.startswith("cycle 1 carry over"))
    assert "slowed" in carry, carry
