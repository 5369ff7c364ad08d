"""`proxgate controller` as a process, driven through zenoh only.

A router on a free port, the controller as a subprocess, and this test as the rest of
the cell: it publishes joint state (integrating the commanded velocities, a kinematic
arm), the boards' proximity and health, and watches the commands and the status.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import Proc, ProcessManager, Router, proxgate_argv

from common import bus, config, topics
from common.config import ZenohConfig
from controller.kinematics import Kinematics

ROBOT = "ur10"
BOARDS = tuple(range(1, 12))
A_JOINT = 8.0  # controller.max_joint_acceleration_rad_s2 of the default config
Q0 = [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
Q1 = [1.2, -1.9, 1.9, -1.571, -1.571, 0.0]


def wait_until(pred: Callable[[], bool], timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def cfg_path(zenoh_router: Router, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The default config on the test's router, with a long back-and-forth trajectory."""
    data = yaml.safe_load(config.DEFAULT_CONFIG.read_text())
    data["zenoh"]["router"] = zenoh_router.endpoint
    data["trajectory"]["waypoints"] = [Q0, Q1] * 10
    # This test's publisher is Python on a shared 2-core machine, where other jobs starve
    # it for 50-150 ms now and then: allow that (joint state 12 ticks = 96 ms instead of 2,
    # proximity 10 periods = 100 ms instead of 3) so that the stops seen are the ones the
    # tests cause.  The limits themselves are the core's (tests/test_controller_core.py);
    # here: that the process feeds the core correctly and the transitions reach zenoh.
    data["controller"]["joint_state_max_age_ticks"] = 12
    data["sensors"]["stale_periods"] = 10
    p = tmp_path_factory.mktemp("ctl") / "controller.yaml"
    p.write_text(yaml.safe_dump(data))
    config.load(p)  # valid
    return p


class Cell:
    """The rest of the cell over zenoh: a kinematic arm, the gateway's topics, a recorder."""

    def __init__(self, ep: str) -> None:
        self.session = bus.open_session(ZenohConfig(router=ep))
        self.lock = threading.Lock()
        self.cmds: list[tuple[float, dict]] = []
        self.status: list[dict] = []
        # switches, changed by the tests while the feeder runs
        self.joint_on = True
        self.prox_on = set(BOARDS)
        self.health = dict.fromkeys(BOARDS, "ok")
        self.distance: dict[int, float | None] = dict.fromkeys(BOARDS)
        self.q = np.array(Q0)
        self._q_sent: dict[float, np.ndarray] = {}
        self._health_sent: dict[int, str] = {}
        self._seq = 0
        self._stop = threading.Event()
        self._subs = [
            self.session.declare_subscriber(topics.joint_velocity_cmd(ROBOT), self._on_cmd),
            self.session.declare_subscriber(topics.controller_status(ROBOT), self._on_status),
        ]
        self._thread = threading.Thread(target=self._feed, daemon=True)
        self._thread.start()

    def _on_cmd(self, sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.cmds.append((time.monotonic(), msg))

    def _on_status(self, sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.status.append(msg)
            del self.status[:-50]

    def last_cmd(self) -> dict | None:
        with self.lock:
            return self.cmds[-1][1] if self.cmds else None

    def last_status(self) -> dict | None:
        with self.lock:
            return self.status[-1] if self.status else None

    def q_at(self, t_meas: float | None) -> np.ndarray | None:
        """The joint positions published with ``t_meas``."""
        with self.lock:
            return None if t_meas is None else self._q_sent.get(t_meas)

    def cmds_since(self, t_mono: float) -> list[dict]:
        with self.lock:
            return [m for t, m in self.cmds if t >= t_mono]

    def put(self, key: str, payload: bytes | dict) -> None:
        self.session.put(key, payload if isinstance(payload, bytes) else topics.dumps(payload))

    def _feed(self) -> None:
        t_joint = t_prox = t_health = time.monotonic()
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            t = time.time()
            cmd = self.last_cmd()
            qd = np.array(cmd["qd"]) if cmd else np.zeros(6)
            self.q = self.q + qd * (now - last)  # the arm follows its command
            last = now
            if now >= t_joint:
                t_joint += 0.008
                if self.joint_on:
                    with self.lock:
                        self._q_sent[t] = self.q.copy()
                        if len(self._q_sent) > 2000:
                            del self._q_sent[next(iter(self._q_sent))]
                    self.put(topics.joint_state(ROBOT), {
                        "v": 1, "seq": self._seq, "t_pub": t, "t_meas": t,
                        "q": self.q.tolist(), "qd": qd.tolist(), "source": "test"})
            if now >= t_prox:
                t_prox += 0.010
                for b in sorted(self.prox_on):
                    d = self.distance[b]
                    self.put(topics.proximity(ROBOT, b), {
                        "v": 1, "seq": self._seq, "t_pub": t, "board": b, "t_rx": t,
                        "counter": self._seq % 16, "distance_mm": d,
                        "material": "none" if d is None else "human",
                        "approach_speed_mm_s": 0.0, "cap_ff": 0.0, "ind_shift_ppm": 0.0,
                        "sensor_flags": [], "health": self.health[b]})
            periodic = now >= t_health
            if periodic:
                t_health += 1.0
            for b in BOARDS:
                if periodic or self._health_sent.get(b) != self.health[b]:
                    self._health_sent[b] = self.health[b]
                    self.put(topics.health(ROBOT, b), {
                        "v": 1, "seq": self._seq, "t_pub": t, "board": b,
                        "state": self.health[b], "reason": "test", "since": t,
                        "t_last_frame": t, "board_state": "operational", "fw_version": "1.0",
                        "temperature_c": 30.0, "board_errors": 0})
            self._seq += 1
            time.sleep(max(0.0, min(t_joint, t_prox) - time.monotonic()))

    def all_fresh(self) -> None:
        self.distance = dict.fromkeys(BOARDS)
        self.joint_on = True
        self.prox_on = set(BOARDS)
        self.health = dict.fromkeys(BOARDS, "ok")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for s in self._subs:
            s.undeclare()
        self.session.close()


def start_controller(pm: ProcessManager, cfg_path: Path, *extra: str) -> Proc:
    return pm.start("controller", proxgate_argv("controller", "--config", str(cfg_path),
                                                "--duration", "300", *extra))


@pytest.fixture(scope="module")
def cell(zenoh_router: Router) -> Iterator[Cell]:
    c = Cell(zenoh_router.endpoint)
    try:
        yield c
    finally:
        c.close()


@pytest.fixture(scope="class")
def controller(module_procs: ProcessManager, cfg_path: Path, cell: Cell) -> Iterator[Proc]:
    """One controller for the fail-safe tests (each begins from all inputs fresh)."""
    # at 1 m/s (the paper's fast case) a stop takes several ticks at the acceleration limit
    proc = start_controller(module_procs, cfg_path, "--speed", "1.0")
    try:
        wait_until(lambda: cell.last_cmd() is not None, 30.0, "the first command")
        yield proc
    finally:
        assert proc.stop() == 0


def deadline_count(st0: dict, st1: dict) -> int:
    """Loop deadlines passed between two status messages (ticks run + deadlines skipped)."""
    a, b = st0["loop"], st1["loop"]
    return b["ticks"] + b["missed_deadlines"] - a["ticks"] - a["missed_deadlines"]


def running(cell: Cell, timeout: float = 10.0, speed: float = 0.3) -> None:
    """All inputs fresh, and the arm moving (some joint faster than ``speed``) in mode run."""
    cell.all_fresh()

    def moving() -> bool:
        with cell.lock:
            last = [m for _, m in cell.cmds[-2:]]
        if len(last) < 2 or any(m["mode"] != "run" for m in last):
            return False
        s0, s1 = (max(map(abs, m["qd"])) for m in last)
        # speeding up: at the start of a segment, well before it slows for a waypoint
        return s1 > speed and s1 > s0
    wait_until(moving, timeout, "mode run with the arm moving")


def assert_within_acceleration(msgs: list[dict], decelerating: bool = False) -> None:
    """Consecutive commands change by at most a dt per tick (dt <= 2 periods in the core;
    a command this test did not receive counts as a tick, by seq)."""
    for a, b in zip(msgs, msgs[1:], strict=False):
        ticks = b["seq"] - a["seq"]
        assert ticks >= 1
        qa, qb = np.array(a["qd"]), np.array(b["qd"])
        assert np.all(np.abs(qb - qa) <= A_JOINT * 2 * 0.008 * ticks + 1e-9), (a, b)
        if decelerating and ticks == 1:
            assert np.all(np.abs(qb) <= np.abs(qa) + 1e-12)


def check_controlled_stop(cell: Cell, t_fault: float, reason_part: str,
                          hold_s: float = 0.4, also: tuple[str, ...] = ()) -> None:
    """From t_fault: stopping (decelerating within the limit), then stopped, zero, held.

    ``also``: faults injected at the same time.  Which one the controller sees first
    depends on delivery (a backlog of joint states delivered late counts from arrival,
    a board's proximity from its frame's reception), so the first halt may name any of
    them; while held, the reason names all of them."""
    try:
        wait_until(lambda: (c := cell.last_cmd()) is not None and c["mode"] == "stopped",
                   3.0, "mode stopped")
    except AssertionError as e:
        seen = [(m["mode"], m["reason"]) for m in cell.cmds_since(t_fault)]
        raise AssertionError(f"{e}; since the fault: {seen[:3]} ... {seen[-3:]}") from None
    t_stopped = time.monotonic()
    time.sleep(hold_s)  # the fault persists: it must stay stopped
    with cell.lock:
        before = [m for t, m in cell.cmds if t < t_fault][-1:]
    msgs = before + cell.cmds_since(t_fault)
    modes = [m["mode"] for m in msgs]
    assert modes[0] == "run"
    first_halt = next(i for i, m in enumerate(modes) if m != "run")
    # the stop began at once: 2 ticks + transport after the fault reached the controller
    # (generous: this test's own publisher may be late on a loaded machine)
    t_halt = float(msgs[first_halt]["t_pub"])
    assert t_halt - msgs[0]["t_pub"] < 1.0
    halted = msgs[first_halt:]
    assert all(m["mode"] in ("stopping", "stopped") for m in halted)
    assert any(r in halted[0]["reason"] for r in (reason_part, *also)), halted[0]["reason"]
    assert all(r in halted[-1]["reason"] for r in (reason_part, *also)), halted[-1]["reason"]
    i_stopped = next(i for i, m in enumerate(halted) if m["mode"] == "stopped")
    speed = max(map(abs, msgs[first_halt - 1]["qd"]))
    assert speed > 0.25  # it was moving, too fast to stop within one tick
    assert i_stopped > 0, "stopped at once from motion: not a controlled stop"
    assert_within_acceleration(msgs[first_halt - 1:first_halt + i_stopped + 1], decelerating=True)
    for m in halted[i_stopped:]:
        assert m["mode"] == "stopped" and m["qd"] == [0.0] * 6
    assert cell.cmds_since(t_stopped), "commands kept coming while stopped"


class TestFailSafe:
    """Through zenoh only: the fail-safe transitions of the controller process."""

    def test_runs_when_all_inputs_are_fresh(self, controller: Proc, cell: Cell) -> None:
        running(cell)
        st0 = cell.last_status()
        t0 = time.monotonic()
        time.sleep(1.0)
        msgs = cell.cmds_since(t0)
        st = cell.last_status()
        # (a loaded machine may delay this test's own publisher beyond the staleness
        # limits now and then: the controller then rightly stops for a moment)
        halts = [m["reason"] for m in msgs if m["mode"] != "run"]
        assert len(halts) <= 0.5 * len(msgs), halts
        assert all("stale" in r for r in halts), halts
        assert st["mode"] == "run" and st["algorithm"] == "vac+qp+fuzzy+vlim"
        # absolute deadlines at 125 Hz: each one runs a tick or, late by a whole period
        # on a loaded machine, is skipped (counted) rather than caught up in a burst
        loop = st["loop"]
        assert loop["rate_hz"] == 125.0
        assert {"jitter_p99_us", "compute_p99_us", "jitter_us", "compute_us"} <= set(loop)
        deadlines = deadline_count(st0, st)
        assert deadlines / (st["t_pub"] - st0["t_pub"]) == pytest.approx(125, rel=0.1)
        # most deadlines run a tick (a starved machine skips some: counted, not caught up)
        assert st["loop"]["ticks"] - st0["loop"]["ticks"] >= 0.25 * deadlines
        # one command per tick, in order (this test's own subscriber may lose some on a
        # loaded machine: zenoh drops rather than blocks the controller)
        seqs = [m["seq"] for m in msgs]
        assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False))
        assert len(msgs) >= 10

    def test_stops_when_joint_state_stops_then_resumes(self, controller: Proc, cell: Cell) -> None:
        running(cell)
        t_fault = time.monotonic()
        cell.joint_on = False
        check_controlled_stop(cell, t_fault, "joint state")
        running(cell)

    @pytest.mark.parametrize("state", ["lost", "fault"])
    def test_stops_while_a_board_is_lost_or_in_fault(self, controller: Proc, cell: Cell,
                                                     state: str) -> None:
        running(cell)
        t_fault = time.monotonic()
        cell.health[4] = state
        if state == "lost":
            cell.prox_on.discard(4)  # a lost board sends nothing
        check_controlled_stop(cell, t_fault, f"board 4 {state}")
        # the other inputs are fresh, the board's proximity even, but it stays stopped
        cell.prox_on.add(4)
        time.sleep(0.3)
        assert cell.last_cmd()["mode"] == "stopped"
        running(cell)

    def test_stops_when_proximity_goes_stale(self, controller: Proc, cell: Cell) -> None:
        running(cell)
        t_fault = time.monotonic()
        cell.prox_on.discard(7)  # health still ok: only the data is missing
        check_controlled_stop(cell, t_fault, "board 7 proximity stale")
        running(cell)

    def test_stays_stopped_until_every_input_is_fresh(self, controller: Proc, cell: Cell) -> None:
        running(cell)
        t_fault = time.monotonic()
        cell.joint_on = False
        cell.prox_on.discard(2)
        check_controlled_stop(cell, t_fault, "joint state", also=("board 2 proximity stale",))
        cell.joint_on = True  # joint state back, board 2 still silent
        time.sleep(0.4)
        last = cell.last_cmd()
        assert last["mode"] == "stopped" and "board 2" in last["reason"]
        running(cell)

    def test_infeasible_qp_is_counted_and_no_point_approaches(self, controller: Proc,
                                                              cell: Cell) -> None:
        # Touching both sides of the upper arm at once: eq. 19 asks boards 1 (+x) and 3
        # (-x) to retreat along opposite directions, which no joint velocity can do.  The
        # infeasible solve is counted; the core then solves again with eq. 19 relaxed to
        # "no approach" (its design, docs/controller.md), so neither point moves closer.
        running(cell)
        before = cell.last_status()["qp_failures_by_status"].get("primal_infeasible", 0)
        cell.distance[1] = cell.distance[3] = 0.0
        wait_until(lambda: cell.last_status()["qp_failures_by_status"].get(
            "primal_infeasible", 0) > before + 10, 5.0, "infeasible solves counted")
        st = cell.last_status()
        assert st["qp_relaxed"] is True and st["qp_ok"] is True
        t0 = time.monotonic()
        time.sleep(0.3)
        kin = Kinematics(config.load())
        i1, i3 = kin.board_index[1], kin.board_index[3]
        checked = 0
        for m in cell.cmds_since(t0):
            q = cell.q_at(m["t_state"])
            if q is None or m["mode"] != "run":
                continue
            kin.update(q)
            N, J = kin.sensor_normals(), kin.sensor_jacobians()
            qd = np.array(m["qd"])
            # toward its obstacle: no faster than what the acceleration limit cannot brake
            for i in (i1, i3):
                assert float(N[i] @ J[i] @ qd) <= 0.05
            checked += 1
        assert checked >= 5
        cell.distance[1] = cell.distance[3] = None
        running(cell)

    def test_malformed_messages_are_counted_and_ignored(self, controller: Proc, cell: Cell) -> None:
        running(cell)
        before = dict(cell.last_status()["malformed"])
        bad = {
            "proximity/2": b"\xff not json",
            "health/3": topics.dumps({"v": 99, "seq": 0, "t_pub": 0.0, "board": 3}),
            "state/joints": topics.dumps({"v": 1, "seq": 0, "t_pub": 0.0, "t_meas": time.time(),
                                          "q": [0.0, "x", 0, 0, 0, 0], "qd": [0.0] * 6}),
            "proximity/5": topics.dumps({"v": 1, "seq": 0, "t_pub": 0.0, "board": 6}),
        }
        for _ in range(3):
            for k, raw in bad.items():
                cell.put(topics.key(ROBOT, k), raw)
            time.sleep(0.02)

        def counted() -> bool:
            m = cell.last_status()["malformed"]
            return all(m.get(k, 0) >= before.get(k, 0) + 3 for k in bad)
        wait_until(counted, 3.0, f"malformed counts, got {cell.last_status()['malformed']}")
        assert controller.alive()
        running(cell)  # still the same process, running


def test_rate_500_hz(procs: ProcessManager, cfg_path: Path, cell: Cell) -> None:
    # This test's arm publishes its joint state at 125 Hz: at 500 Hz a limit of a few
    # ticks (2 ms each) would (rightly) keep the controller stopped, so allow 48 here.
    data = yaml.safe_load(cfg_path.read_text())
    data["controller"]["joint_state_max_age_ticks"] = 48
    fast = cfg_path.with_name("controller-500.yaml")
    fast.write_text(yaml.safe_dump(data))
    proc = start_controller(procs, fast, "--rate", "500", "--algorithm", "vac")
    try:
        running(cell, timeout=30.0)
        wait_until(lambda: cell.last_status()["loop"]["rate_hz"] == 500.0, 5.0, "500 Hz")
        st0 = cell.last_status()
        t0 = time.monotonic()
        time.sleep(1.0)
        st = cell.last_status()
        msgs = cell.cmds_since(t0)
        assert msgs[-1]["algorithm"] == "vac"
        # the deadlines pass at 500 Hz (run or, on a loaded machine, skipped) ...
        deadlines = deadline_count(st0, st)
        assert deadlines / (st["t_pub"] - st0["t_pub"]) == pytest.approx(500, rel=0.1)
        # ... and most of them run a tick (each publishing its command)
        assert st["loop"]["ticks"] - st0["loop"]["ticks"] >= 0.25 * deadlines
        assert len(msgs) >= 10
    finally:
        assert proc.stop() == 0


def test_sigterm_decelerates_then_publishes_zero_stopped(procs: ProcessManager, cfg_path: Path,
                                                         cell: Cell, tmp_path: Path) -> None:
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock_path = str(tmp_path / "notify.sock")
    ns.bind(sock_path)
    ns.settimeout(30.0)
    proc = procs.start("controller", proxgate_argv(
        "controller", "--config", str(cfg_path), "--speed", "1.0"),
        env={"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "200000"})
    try:
        got: list[str] = []
        while not any(m.startswith("READY=1") for m in got):
            got.append(ns.recv(4096).decode())
        running(cell, timeout=30.0)
        alive = cell.session.liveliness().get(topics.alive(ROBOT, "controller"), timeout=2.0)
        assert [str(r.ok.key_expr) for r in alive if r.ok is not None] == \
            [topics.alive(ROBOT, "controller")]
        # WatchdogSec=0.2 s: pinged from the control loop at least every 0.1 s
        t0 = time.monotonic()
        pings = 0
        while pings < 5:
            pings += ns.recv(4096).decode() == "WATCHDOG=1"
        assert time.monotonic() - t0 < 2.0
        t_term = time.monotonic()
        proc.signal(signal.SIGTERM)
        rest: list[str] = []
        while "STOPPING=1" not in rest:
            rest.append(ns.recv(4096).decode())
        assert proc.wait(10) == 0
        assert "proxgate controller: stopped after" in proc.log()
        time.sleep(0.2)
        msgs = cell.cmds_since(t_term)
        last = msgs[-1]
        assert last["mode"] == "stopped" and last["qd"] == [0.0] * 6
        assert last["reason"] == "shutdown"
        # decelerating from speed within the acceleration limit, not a jump to zero
        assert any(m["mode"] == "stopping" and m["reason"] == "shutdown" for m in msgs)
        assert_within_acceleration(msgs)
        seqs = [m["seq"] for m in msgs]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        gone = cell.session.liveliness().get(topics.alive(ROBOT, "controller"), timeout=1.0)
        assert [r for r in gone if r.ok is not None] == []
    finally:
        ns.close()
        proc.stop()


def test_cli_help_and_config_errors(procs: ProcessManager, tmp_path: Path) -> None:
    out = subprocess.run(proxgate_argv("controller", "--help"), capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0
    for opt in ("--config", "--router", "--algorithm", "vac+qp+fuzzy+vlim", "--rate",
                "--speed", "--duration", "--exit-when-done", "SIGTERM"):
        assert opt in out.stdout, opt
    # an unknown link: refused at load, naming the file and the key
    bad = tmp_path / "bad.yaml"
    bad.write_text(config.DEFAULT_CONFIG.read_text().replace(
        "link: forearm_link,   position: [0.06, 0.0, 0.30]",
        "link: forarm_link,   position: [0.06, 0.0, 0.30]", 1))
    p = procs.start("controller-bad", proxgate_argv("controller", "--config", str(bad)))
    assert p.wait(60) == 2
    assert str(bad) in p.log() and "boards[4].link" in p.log() and "forearm_link" in p.log()
    # an out-of-range override: the schema's error
    p = procs.start("controller-fast", proxgate_argv("controller", "--rate", "600"))
    assert p.wait(60) == 2
    assert "controller.rate_hz" in p.log()
    p = procs.start("controller-alg", proxgate_argv("controller", "--algorithm", "pid"))
    assert p.wait(60) == 2


# ---------------------------------------------------------------------------
# The shell's hand-over and timing, without zenoh


class _FakeCore:
    def __init__(self) -> None:
        self.got: list[tuple[str, dict, float]] = []
        self.bad: list[tuple[str, str]] = []

    def on_proximity(self, msg: dict, t: float) -> None:
        self.got.append(("proximity", msg, t))

    def on_health(self, msg: dict, t: float) -> None:
        self.got.append(("health", msg, t))

    def on_joint_state(self, msg: dict, t: float) -> None:
        if not isinstance(msg.get("q"), list):
            raise topics.PayloadError("q: expected a list")
        self.got.append(("joints", msg, t))

    def count_malformed(self, key: str, reason: str) -> None:
        self.bad.append((key, reason))


def test_inbox_hands_over_everything_in_arrival_order() -> None:
    from controller import cli

    inbox = cli.Inbox(ROBOT)
    core = _FakeCore()
    k = lambda *p: topics.key(ROBOT, *p)  # noqa: E731
    inbox.put(k("health", 4), topics.dumps({"v": 1, "board": 4, "state": "lost"}), 1.0)
    inbox.put(k("proximity", 4), topics.dumps({"v": 1, "board": 4, "health": "ok"}), 2.0)
    inbox.put(k("state", "joints"), topics.dumps({"v": 1, "q": [0] * 6}), 3.0)
    inbox.put(k("state", "joints"), topics.dumps({"v": 1, "q": "bad"}), 4.0)
    inbox.put(k("state", "joints"), topics.dumps({"v": 1, "q": [1] * 6}), 5.0)
    inbox.put(k("proximity", 2), b"{not json", 6.0)
    inbox.put(k("proximity", 3), topics.dumps({"v": 1, "board": 5}), 7.0)
    inbox.put(k("health", 1), topics.dumps({"v": 2, "board": 1}), 8.0)
    cli._feed(core, inbox, [0])
    assert [(kind, t) for kind, _, t in core.got] == [
        ("health", 1.0), ("proximity", 2.0), ("joints", 3.0), ("joints", 5.0)]
    assert core.got[-1][1]["q"] == [1] * 6  # the latest wins
    keys = [key for key, _ in core.bad]
    assert keys == ["state/joints", "proximity/2", "proximity/3", "health/1"]
    assert "does not match the key" in core.bad[2][1]
    # taken once: the next tick starts empty
    cli._feed(core, inbox, [0])
    assert len(core.got) == 4 and len(core.bad) == 4


def test_inbox_overflow_is_counted(monkeypatch: pytest.MonkeyPatch) -> None:
    from controller import cli

    monkeypatch.setattr(cli, "MAX_QUEUE", 3)
    inbox = cli.Inbox(ROBOT)
    for i in range(5):
        inbox.put(topics.proximity(ROBOT, 1), topics.dumps({"v": 1, "board": 1}), float(i))
    core = _FakeCore()
    seen = [0]
    cli._feed(core, inbox, seen)
    assert len(core.got) == 3
    assert core.bad == [("(overflow)", "controller input queue full: message dropped")] * 2
    assert seen == [2]


def test_loop_timing_statistics() -> None:
    from controller import cli

    lt = cli.LoopTiming(0.008)
    for i in range(200):
        lt.record(jitter_s=1e-4 if i % 100 else 5e-3, compute_s=2e-3 if i != 7 else 9e-3)
    st = lt.status()
    assert st["ticks"] == 200 and st["rate_hz"] == 125.0
    assert st["overruns"] == 1  # the 9 ms tick exceeded the 8 ms period
    assert st["jitter_max_us"] == pytest.approx(5000.0)
    assert st["compute_max_us"] == pytest.approx(9000.0)
    assert st["jitter_p50_us"] == pytest.approx(100.0)
    assert st["compute_p50_us"] == pytest.approx(2000.0)
