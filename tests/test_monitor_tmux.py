"""proxgate monitor in a real terminal (tmux) at 80x24 and 120x40: every section and all
11 boards are on the screen, and no line runs past the terminal's width.

The screen is read with ``tmux capture-pane``, as a user would see it; the data come from a
zenoh session of the test on a router of its own, like a running cell's.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
import time

import pytest
from test_monitor import cmd, ctrl_status, health, joints, prox, robot_status

from common import bus, config, topics
from common.config import ZenohConfig

R = "ur10"
BOARD_NAMES = [b.name for b in config.load().boards]


def _tmux(sock: str, *args: str) -> str:
    return subprocess.run(["tmux", "-L", sock, *args], capture_output=True, text=True,
                          check=True, timeout=20).stdout


@pytest.mark.parametrize("cols,rows", [(80, 24), (120, 40)])
def test_monitor_fits_the_terminal(router: str, cols: int, rows: int) -> None:
    assert shutil.which("tmux"), "tmux is needed (scripts/setup installs it)"
    sock = f"proxgate-test-{cols}x{rows}-{time.monotonic_ns()}"
    argv = [sys.executable, "-m", "proxgate.cli", "monitor", "--router", router,
            "--interval", "0.2"]
    # the shell stays (sleep) if the monitor dies, so that its last words can be read
    _tmux(sock, "new-session", "-d", "-s", "mon", "-x", str(cols), "-y", str(rows),
          "env TERM=xterm-256color " + shlex.join(argv) + "; sleep 60")
    try:
        with bus.open_session(ZenohConfig(router=router)) as s:
            tokens = [s.liveliness().declare_token(topics.alive(R, p))
                      for p in ("gateway", "controller", "robot")]
            screen = ""
            end = time.monotonic() + 30
            i = 0
            while time.monotonic() < end:
                t = time.time()
                for b in range(1, 12):
                    s.put(topics.proximity(R, b), prox(b, i, t, d=50.0 + b))
                if i % 5 == 0:
                    for b in range(1, 12):
                        s.put(topics.health(R, b), health(b, "ok", t))
                    s.put(topics.controller_status(R), ctrl_status(t))
                    s.put(topics.joint_state(R), joints(t))
                    s.put(topics.robot_status(R), robot_status(t))
                    s.put(topics.joint_velocity_cmd(R), cmd(t))
                    s.put(topics.task_status(R), topics.dumps({
                        "v": 1, "seq": i, "t_pub": t, "goal_id": "pick-1",
                        "status": "slowed", "reason": "", "remaining_rad": 0.42}))
                    screen = _tmux(sock, "capture-pane", "-p", "-t", "mon")
                    if "end_cap" in screen and "alive" in screen and "61.0" in screen:
                        break
                i += 1
                time.sleep(0.02)
            time.sleep(0.5)
            screen = _tmux(sock, "capture-pane", "-p", "-t", "mon")
            for tok in tokens:
                tok.undeclare()
    finally:
        subprocess.run(["tmux", "-L", sock, "kill-server"], capture_output=True, timeout=20)
    lines = screen.splitlines()
    assert len(lines) <= rows, screen
    assert all(len(line) <= cols for line in lines), screen
    for section in ("boards", "controller", "robot", "processes"):
        assert any(line.strip().startswith(section) or f"  {section}" in line
                   for line in lines), f"no {section} section at {cols}x{rows}:\n{screen}"
    for b, name in enumerate(BOARD_NAMES, start=1):
        row = next((line for line in lines if name in line), None)
        assert row is not None, f"board {name} not on the screen at {cols}x{rows}:\n{screen}"
        assert f"{50.0 + b:.1f}" in row and "ok" in row, row
    assert "router: connected" in screen, screen
    assert "goal pick-1 slowed 0.42 rad" in screen, screen
    for proc in ("gateway", "controller", "robot"):
        assert any(proc in line and "alive" in line for line in lines), screen
    assert "vac+qp+fuzzy+vlim" in screen and "1.250" in screen  # the controller's figures
    assert "0.210" in screen  # the robot's TCP speed
