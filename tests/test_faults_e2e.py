"""Faults on the real-time stack (issue 5): separate processes over the can-hub, natively.

One stack for the module (no obstacles, the default pick-and-place trajectory; a fresh
controller moves the arm again); each test injects one fault and measures the reaction
from message timestamps (every process stamps with the same host clock), never from the
test's own sleeps:

(e) malformed messages on every proxgate key: counted where they are consumed, nothing
    crashes, everything keeps publishing;
(a) the controller is SIGKILLed while the arm moves: the robot's command guard
    (``command_timeout_ticks`` 3) decelerates at its first tick past 2.5 ticks after the
    last command's arrival, so within 3.5 ticks of it, plus the measured lateness of that
    robot tick;
(b) the gateway is killed and restarted: the controller stops, and resumes only once every
    board's proximity came from the new gateway;
(c) a board goes silent: no command in mode run later than 50 ms after the gateway's
    receive time of that board's last frame;
(d) a board babbles: every frame of the other boards is decoded (the hub's per-id counts
    against the gateway's decoded counts, and the firmware's own sent counts).
"""

from __future__ import annotations

import functools
import math
import re
import signal
import time
from pathlib import Path

import pytest

from common import topics
from common.config import load as load_config
from protocol.codec import DATA_BASE, STATUS_BASE
from proxgate.canhub import query_stats
from proxgate.sim import realtime

A = [0.0, -1.9, 1.9, -1.571, -1.571, 0.0]
B = [1.2, -1.9, 1.9, -1.571, -1.571, 0.0]
TICK = 1.0 / 125.0
# The stack's processes get priority over whatever else runs on a shared machine, as the
# robot PC's real-time drop-ins give them (docs/realtime.md): the figures are the stack's.
NICE = -10
# A robot tick's physics step and publication, between its guard decision and t_meas.
STEP_S = 0.002


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory):
    # Two waypoints: the controller re-plans through every waypoint left whenever it
    # resumes, inside a tick (about 7 ms per waypoint here), so a long list would stall
    # its loop after each fail-safe stop.  A fresh controller moves the arm from wherever
    # it is back to A, then to B.
    cfg = load_config(None, {"trajectory": {"waypoints": [A, B], "max_tcp_speed_m_s": 0.3}})
    s = realtime.Stack(cfg, None, workdir=tmp_path_factory.mktemp("faults"), nice=NICE)
    try:
        s.start()
        yield s
    except BaseException:
        s.failed = True
        raise
    finally:
        alive = {n for n, p in s.procs.items() if p.alive()}
        codes = s.close()
        if s.failed:
            print(s.logs(8000))
        # every process still running at the end exits cleanly on SIGTERM
        assert all(codes[n] == 0 for n in alive), codes


@pytest.fixture
def st(stack: realtime.Stack, request: pytest.FixtureRequest):
    """The module's stack, checked alive before and after the test; on failure its logs and
    how loaded the machine was meanwhile."""
    stack.check_alive()
    cpu0 = realtime.cpu_times()
    yield stack
    rep = getattr(request.node, "rep_call", None)
    if rep is not None and rep.failed:
        stack.failed = True
        print(stack.logs(6000))
        print(f"during the test: {realtime.machine_load(cpu0, realtime.cpu_times())}")
    stack.check_alive()


def cap(stack: realtime.Stack) -> realtime.Capture:
    assert stack.capture is not None
    return stack.capture


def _finite(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _vec(x: object) -> bool:
    return isinstance(x, list) and len(x) == 6 and all(_finite(v) for v in x)


def genuine(stack: realtime.Stack, key: str, m: dict) -> bool:
    """A message from the stack's own publisher (test (e) injects malformed ones that a
    recorder keeps too): the fields the checks below use are there and well-formed."""
    if not _finite(m.get("t_pub")) or not isinstance(m.get("seq"), int):
        return False
    if key.startswith("proximity/"):
        return (key == f"proximity/{m.get('board')}" and isinstance(m.get("counter"), int)
                and _finite(m.get("t_rx")) and m["t_rx"] > stack.t_created
                and isinstance(m.get("health"), str))
    if key == "cmd/joint_velocity":
        return (m.get("algorithm") == stack.cfg.controller.algorithm and _vec(m.get("qd"))
                and m.get("mode") in ("run", "stopping", "stopped"))
    if key == "controller/status":
        return isinstance(m.get("tick"), int) and isinstance(m.get("malformed"), dict)
    if key == "state/joints":
        return m.get("source") == "pybullet" and _vec(m.get("q")) and _vec(m.get("qd")) \
            and _finite(m.get("t_meas"))
    return True


def msgs(stack: realtime.Stack, kind: str, after: float = -math.inf) -> list[dict]:
    """Genuine payloads of ``kind`` published after ``after``, in arrival order."""
    return [m for _, k, m in cap(stack).items(kind)
            if genuine(stack, k, m) and m["t_pub"] > after]


def wait(stack: realtime.Stack, kind: str, pred, timeout: float, what: str = "",
         after: float = -math.inf) -> dict:
    """The first genuine payload of ``kind`` published after ``after`` with ``pred``."""
    return cap(stack).wait_for(
        kind, lambda k, m: genuine(stack, k, m) and m["t_pub"] > after and pred(m),
        timeout, what, stack=stack)[2]


def running(stack: realtime.Stack, moving: bool = True, timeout: float = 30.0) -> None:
    """Wait until the controller commands mode run (and the arm moves); first restart
    what an earlier test left stopped."""
    for name in ("firmware-sim", "gateway", "controller"):
        if not stack.procs[name].alive():
            if name == "controller":
                stack.start_controller()
            else:
                stack.start_process(name)
    now = time.time()
    wait(stack, "cmd/joint_velocity", lambda m: m["mode"] == "run", timeout,
         "a run command", after=now)
    if moving:
        wait(stack, "state/joints", lambda m: max(map(abs, m["qd"])) > 0.05, timeout,
             "the arm moving", after=now)


def restart_firmware(stack: realtime.Stack, extra: list[str] = (),
                     expect_exit: bool = False) -> float:
    stack.stop_process("firmware-sim")
    t = time.time()
    stack.start_process("firmware-sim", list(extra), expect_exit=expect_exit)
    return t


# ---------------------------------------------------------------------------------------
# (e) malformed messages on every key


def _bad(**over: object) -> bytes:
    return topics.dumps({"v": 1, "seq": 0, "t_pub": time.time(), **over})


def malformed_payloads(t: float) -> dict[str, list[bytes]]:
    """Per key: not JSON (truncated), wrong version, NaN, wrong types; none acceptable."""
    trunc = b'{"v":1,"seq":3,"t_pub":1.0,"q":[0.0,0'
    prox = {"counter": 0, "distance_mm": None, "material": "none", "approach_speed_mm_s": 0.0,
            "health": "ok"}
    return {
        "proximity/3": [
            trunc, _bad(v=2, board=3, t_rx=t, **prox),
            b'{"v":1,"seq":0,"t_pub":1.0,"board":3,"t_rx":1.0,"counter":0,"distance_mm":NaN,'
            b'"material":"human","approach_speed_mm_s":0.0,"health":"ok"}',
            _bad(board=3, **{**prox, "t_rx": "yesterday"}),
            _bad(board=4, t_rx=t, **prox),  # board 4 on board 3's key
        ],
        "health/3": [trunc, _bad(v=2, board=3, state="ok"), _bad(board=3, state=5),
                     b"[1, 2, 3]"],
        "state/joints": [
            trunc, _bad(v=2, t_meas=t, q=A, qd=[0.0] * 6),
            b'{"v":1,"seq":0,"t_pub":1.0,"t_meas":1.0,"q":[NaN,0,0,0,0,0],'
            b'"qd":[0,0,0,0,0,0]}',
            _bad(t_meas=t, q=A[:5], qd=[0.0] * 6), _bad(t_meas="now", q=A, qd=[0.0] * 6),
        ],
        "cmd/joint_velocity": [
            trunc, _bad(v=2, qd=[0.0] * 6, mode="run", t_state=t, algorithm="vac"),
            b'{"v":1,"seq":0,"t_pub":1.0,"qd":[NaN,0,0,0,0,0],"mode":"run",'
            b'"t_state":' + str(t).encode() + b',"algorithm":"vac"}',
            _bad(qd=[0.0] * 5, mode="run", t_state=t, algorithm="vac"),
            _bad(qd=[0.0] * 6, mode="fly", t_state=t, algorithm="vac"),
            _bad(seq="x", qd=[0.0] * 6, mode="run", t_state=t, algorithm="vac"),
        ],
        "controller/status": [
            trunc, _bad(v=2, mode="run", tank_energy_j=1.0),
            b'{"v":1,"seq":0,"t_pub":1.0,"mode":"run","tank_energy_j":NaN}',
            _bad(mode="run", tank_energy_j=1.0, done="yes"),
        ],
        "world/truth": [
            trunc, _bad(v=2, sensors={}), _bad(sensors=[1, 2]),
            b'{"v":1,"seq":0,"t_pub":1.0,"sensors":{"3":{"distance_mm":NaN,'
            b'"material":"human"}}}',
            _bad(sensors={"3": {"distance_mm": 50.0, "material": "lava"}}),
        ],
        "gateway/command/3": [
            trunc, _bad(v=2, command="rebaseline"), _bad(command="selfdestruct"),
            _bad(command="rebaseline", value="x"),
        ],
        "gateway/command/99": [_bad(command="rebaseline")],
    }


def _truth_bad(stack: realtime.Stack) -> int:
    found = re.findall(r"truth_bad=(\d+)", stack.procs["firmware-sim"].log())
    return int(found[-1]) if found else 0


def test_e_malformed_messages_on_every_key_are_counted_and_ignored(st) -> None:
    running(st, moving=False)
    c = cap(st)
    t0 = time.time()
    gw0 = wait(st, "gateway/stats", lambda m: True, 5, after=t0)
    rob0 = wait(st, "robot/status", lambda m: True, 5, after=t0)["guard"]["rejected"]
    ctrl0 = wait(st, "controller/status", lambda m: True, 5, after=t0)["malformed"]
    truth_bad0 = _truth_bad(st)
    ticks = realtime.TickLogger(st.cfg, t0)
    ticks.idx["all"] = c.count()
    payloads = malformed_payloads(t0)
    pubs = {k: st.session.declare_publisher(topics.key(st.cfg.robot, k)) for k in payloads}
    for key, raws in payloads.items():
        for raw in raws:
            pubs[key].put(raw)
            time.sleep(0.003)
    for p in pubs.values():
        p.undeclare()
    t_done = time.time() + 0.2

    def delta(m: dict, prefix: str) -> int:
        return sum(n for k, n in m["malformed"].items() if k.startswith(prefix)) - \
            sum(n for k, n in ctrl0.items() if k.startswith(prefix))

    # the controller counted every one on its inputs (per key) and kept publishing
    sent_in = len(payloads["proximity/3"]) + len(payloads["health/3"]) + \
        len(payloads["state/joints"])
    status = wait(st, "controller/status", lambda m: delta(m, "") >= sent_in, 10,
                  "the controller's counts", after=t_done)
    status = wait(st, "controller/status", lambda m: True, 5, after=status["t_pub"] + 0.2)
    delta = functools.partial(delta, status)

    assert delta("proximity") == len(payloads["proximity/3"]), status["malformed"]
    assert delta("health") == len(payloads["health/3"]), status["malformed"]
    assert delta("state/joints") == len(payloads["state/joints"]), status["malformed"]
    # the robot's command guard: each under its reason, none accepted
    rob = wait(st, "robot/status", lambda m: sum(m["guard"]["rejected"].values()) -
               sum(rob0.values()) >= 6, 10, "the guard's counts", after=t_done)
    rob = wait(st, "robot/status", lambda m: True, 5, after=rob["t_pub"] + 0.2)
    rob = rob["guard"]["rejected"]
    rej = {k: n - rob0.get(k, 0) for k, n in rob.items() if n - rob0.get(k, 0)}
    timing = {"stale", "out_of_order", "future"}  # what a late genuine command may get
    assert {k: n for k, n in rej.items() if k not in timing} == \
        {"malformed": 2, "version": 1, "non_finite": 1, "shape": 1, "mode": 1}
    # the gateway: every bad command request rejected, nothing sent to a board
    gw = wait(st, "gateway/stats", lambda m: m["commands"]["rejected"] -
              gw0["commands"]["rejected"] >= 5, 10, "the gateway's counts", after=t_done)
    gw = wait(st, "gateway/stats", lambda m: True, 5, after=gw["t_pub"])
    assert gw["commands"]["rejected"] - gw0["commands"]["rejected"] == 5
    assert gw["commands"]["sent"] == gw0["commands"]["sent"]
    # the firmware-sim: bad truth counted (in its once-a-second log line)
    deadline = time.time() + 5
    while _truth_bad(st) - truth_bad0 < 5 and time.time() < deadline:
        time.sleep(0.1)
    assert _truth_bad(st) - truth_bad0 == 5
    # the runner (controller/status is consumed by the runner and by the monitor)
    ticks.feed(c)
    assert ticks.malformed == {"controller/status": 4, "state/joints": 5, "world/truth": 5,
                               "cmd/joint_velocity": 6}
    assert len(ticks.log.t) > 0
    # everyone alive and publishing afterwards
    st.check_alive()
    t1 = time.time()
    for kind in ("state/joints", "cmd/joint_velocity", "controller/status", "world/truth",
                 "robot/status", "gateway/stats"):
        wait(st, kind, lambda m: True, 3, after=t1)
    wait(st, "proximity", lambda m: True, 3, after=t1)
    assert {m["board"] for m in msgs(st, "proximity", t1)} == set(st.cfg.board_ids)


# ---------------------------------------------------------------------------------------
# (a) the controller is killed


def _kill_controller_while_moving(st: realtime.Stack) -> tuple[dict, dict, dict]:
    """SIGKILL the controller while the robot follows a moving run command; the guard's
    decelerating and stopped robot/status, and that last command.  On a loaded machine
    the controller may have fail-safe stopped just before: then once more."""
    for _ in range(3):
        # a fresh controller: a new reference from the arm's pose, so the arm moves
        st.stop_process("controller")
        st.start_controller()
        running(st)
        st.stop_process("controller", signal.SIGKILL)
        t_kill = time.time()
        sent = [m for m in msgs(st, "cmd/joint_velocity") if m["t_pub"] <= t_kill]
        end = wait(st, "robot/status", lambda m: m["watchdog"] in ("decelerating", "stopped"),
                   5, "the guard reacting", after=sent[-1]["t_pub"])
        guard = end["guard"]
        # the last command the robot took, from the killed controller (seq restarts with
        # each controller: the newest with that seq)
        last = next((m for m in reversed(sent) if m["seq"] == guard["last_seq"]), None)
        assert last is not None, f"the robot's last command {guard} was never sent"
        if last["mode"] == "run" and max(map(abs, last["qd"])) > 0.01:
            # decelerating; or stopped at once when that tick came so late that the
            # deceleration limit allowed zero in one step
            stopped = end if end["watchdog"] == "stopped" else \
                wait(st, "robot/status", lambda m: m["watchdog"] == "stopped", 5,
                     "a stopped guard", after=end["t_pub"])
            return end, stopped, last
        print(f"(a) the controller had stopped ({last['mode']}: {last['reason']}) when it was "
              "killed: again")
    raise AssertionError("the controller was never running a motion when killed")


def test_a_killed_controller_the_robot_decelerates_within_3_ticks(st) -> None:
    decel, stopped, last = _kill_controller_while_moving(st)
    t_decel = decel["t_pub"]  # = t_meas of the robot tick whose guard output decelerated
    t_rx = decel["guard"]["t_last_valid"]  # when the robot received the last command
    # that tick's joint state (published just before the status; may arrive after it)
    wait(st, "state/joints", lambda m: m["t_meas"] >= t_decel, 5, after=t_decel - 1.0)
    states = msgs(st, "state/joints")
    i = next(i for i, m in enumerate(states) if m["t_meas"] >= t_decel)
    assert states[i]["t_meas"] == t_decel
    # The figure: robot_iface.command_timeout_ticks = 3.  The guard decelerates at the
    # first robot tick more than 2.5 ticks after the last command's arrival (half a tick
    # of slack for jitter), and the arrival falls anywhere within a tick, so that is 2.5
    # to 3.5 ticks after it; plus how late that tick ran (its gap to the previous state
    # beyond one period, measured) and the step it then computed before stamping t_meas.
    late = max(0.0, states[i]["t_meas"] - states[i - 1]["t_meas"] - TICK)
    delay = t_decel - t_rx
    bound = 3.5 * TICK + late + STEP_S
    assert delay <= bound, f"decelerating {delay * 1e3:.1f} ms after the last command " \
        f"arrived (bound {bound * 1e3:.1f} ms: 3 ticks + 0.5 tick + {late * 1e3:.1f} ms " \
        f"late + {STEP_S * 1e3:.0f} ms step)"
    assert delay > 2.5 * TICK  # the guard waited for its timeout, it did not stop at once
    assert 0.0 <= t_rx - last["t_pub"] < 0.1
    # and the arm, moving until then, stops: joint speeds fall to zero, never rising
    assert max(map(abs, states[i - 1]["qd"])) > 0.01
    after = [m for m in states if t_decel <= m["t_meas"] <= stopped["t_pub"] + 0.1]
    speeds = [max(abs(v) for v in m["qd"]) for m in after]
    assert speeds[-1] < 0.01
    assert all(b <= a + 0.02 for a, b in zip(speeds, speeds[1:], strict=False))
    print(f"(a) guard decelerating {delay * 1e3:.1f} ms ({delay / TICK:.2f} ticks) after "
          f"the last command arrived ({(t_rx - last['t_pub']) * 1e3:.1f} ms after it was "
          f"sent), arm stopped {stopped['t_pub'] - t_decel:.3f} s later")


# ---------------------------------------------------------------------------------------
# (b) the gateway is killed and restarted


def test_b_gateway_restart_stops_and_resumes_only_on_fresh_boards(st) -> None:
    running(st)
    st.stop_process("gateway", signal.SIGKILL)
    t_kill = time.time()
    last_rx = max(m["t_rx"] for m in msgs(st, "proximity", t_kill - 1.0))
    stop_cmd = wait(st, "cmd/joint_velocity", lambda m: m["mode"] != "run", 5, "a stop",
                    after=last_rx)
    time.sleep(0.5)  # stays stopped while the gateway is away
    t_restart = time.time()
    late_runs = [m for m in msgs(st, "cmd/joint_velocity", last_rx + 0.050)
                 if m["t_pub"] < t_restart and m["mode"] == "run"]
    assert not late_runs, "run commands without a gateway"
    st.start_process("gateway")
    first_run = wait(st, "cmd/joint_velocity", lambda m: m["mode"] == "run", 30,
                     "a run command after the restart", after=t_restart)
    between = [m for m in msgs(st, "cmd/joint_velocity", stop_cmd["t_pub"] - 1e-9)
               if m["t_pub"] < first_run["t_pub"]]
    assert between and all(m["mode"] in ("stopping", "stopped") for m in between)
    new_prox = msgs(st, "proximity", t_restart)
    for b in st.cfg.board_ids:
        ok = [m for m in new_prox if m["board"] == b and m["health"] == "ok"]
        assert ok, f"board {b}: no proximity from the new gateway"
        assert ok[0]["t_pub"] < first_run["t_pub"], \
            f"board {b}: ran at {first_run['t_pub']:.3f} before its first fresh proximity " \
            f"{ok[0]['t_pub']:.3f}"
        assert ok[0]["t_rx"] > t_restart
    print(f"(b) stopped {(stop_cmd['t_pub'] - last_rx) * 1e3:.1f} ms after the last frame; "
          f"resumed {first_run['t_pub'] - t_restart:.2f} s after the restart")


# ---------------------------------------------------------------------------------------
# (c) a board goes silent


def test_c_a_silent_board_stops_the_commands_within_50_ms(st) -> None:
    # silences of board 5, 0.5 s each, every 1.5 s from 3 s of the firmware's run
    at = [3.0 + 1.5 * k for k in range(5)]
    t_restart = restart_firmware(st, [a for t in at for a in ("--fault", f"5:silent:{t}:0.5")])
    running(st, moving=False)
    wait(st, "proximity", lambda m: m["board"] == 5, 30, "board 5 after its last silence",
         after=t_restart + at[-1] + 1.0)
    prox5 = [m for m in msgs(st, "proximity", t_restart) if m["board"] == 5]
    cmds = msgs(st, "cmd/joint_velocity")
    measured, stalled = [], []
    for a, b in zip(prox5, prox5[1:], strict=False):
        if not 0.45 < b["t_rx"] - a["t_rx"] < 0.7:  # one of the 0.5 s silences
            continue
        t_last = a["t_rx"]
        before = [m for m in cmds if m["t_pub"] <= t_last]
        if not before or before[-1]["mode"] != "run":
            continue  # the controller was not running then (another input was late)
        # the safety property: no command in mode run later than 50 ms after the last
        # frame, until the board is back
        late_runs = [m for m in cmds if t_last + 0.050 < m["t_pub"] <= b["t_pub"]
                     and m["mode"] == "run"]
        assert not late_runs, f"{len(late_runs)} run commands while board 5 was silent, " \
            f"the first {(late_runs[0]['t_pub'] - t_last) * 1e3:.1f} ms after its last frame"
        first_stop = next(m for m in cmds if m["t_pub"] > t_last and m["mode"] != "run")
        # the controller names the silent board (the first stop may name a late joint
        # state instead, when the robot was late too)
        during = [m for m in cmds if t_last < m["t_pub"] <= b["t_pub"]]
        assert any("board 5 " in m["reason"] + " " for m in during), \
            {m["reason"] for m in during}
        d = first_stop["t_pub"] - t_last
        if any(t_last < m["t_pub"] <= t_last + 0.050 for m in cmds):
            measured.append(d)
        else:  # the controller published nothing at all meanwhile (the machine stalled)
            stalled.append(d)
            near = [m["t_pub"] - t_last for m in cmds if -0.05 < m["t_pub"] - t_last < 0.3]
            js = [m["t_meas"] - t_last for m in msgs(st, "state/joints", t_last - 0.05)
                  if m["t_meas"] < t_last + 0.3]
            stat = [(round(m["t_pub"] - t_last, 4), m["loop"]) for m in
                    msgs(st, "controller/status", t_last - 0.02) if m["t_pub"] < t_last + 0.3]
            print("STALL cmds", [round(x, 4) for x in near], "\nstates",
                  [round(x, 4) for x in js], "\nstatus", stat[:6])
    assert measured, f"no silence of board 5 while the controller ran ({len(stalled)} " \
        "during a stall of the controller)"
    for d in measured:
        assert d <= 0.050, f"commands in mode run {d * 1e3:.1f} ms after board 5's last frame"
    print("(c) stop after the last frame of the silent board: "
          + ", ".join(f"{d * 1e3:.1f} ms" for d in measured)
          + (f"; {len(stalled)} silences during a controller stall" if stalled else ""))


# ---------------------------------------------------------------------------------------
# (d) a babbling board


def _hub(st: realtime.Stack) -> dict:
    return query_stats(st.channel, st.hub_dir / st.channel if st.hub_dir else None)


def test_d_a_babbling_board_loses_no_frame_of_the_others(st) -> None:
    st.stop_process("firmware-sim")
    time.sleep(0.3)  # the bus is quiet now
    last_counter = {m["board"]: m["counter"] for m in msgs(st, "proximity")}
    gw0 = wait(st, "gateway/stats", lambda m: True, 5, after=time.time())
    hub0 = _hub(st)
    t_start = time.time()
    st.start_process("firmware-sim", ["--fault", "9:babble:1.0:2.0", "--duration", "4"],
                     expect_exit=True)
    assert st.procs["firmware-sim"].popen.wait(30) == 0
    time.sleep(0.3)
    gw1 = wait(st, "gateway/stats", lambda m: True, 5, after=time.time())
    hub1 = _hub(st)
    fw_log = st.procs["firmware-sim"].log()
    totals = re.findall(r"frames sent ((?:\d+:\d+ ?)+)", fw_log)
    assert totals, fw_log[-2000:]
    sent = {int(b): int(n) for b, n in (x.split(":") for x in totals[-1].split())}
    assert "tx_errors=0" in fw_log.strip().splitlines()[-1]

    def hub_delta(aid: int) -> int:
        k = f"{aid:x}"
        return hub1["ids"].get(k, 0) - hub0["ids"].get(k, 0)

    assert hub_delta(DATA_BASE + 9) > 4 * 100 + 2 * 1500  # it flooded its data id
    new_prox = msgs(st, "proximity", t_start)
    for b in st.cfg.board_ids:
        data, status = hub_delta(DATA_BASE + b), hub_delta(STATUS_BASE + b)
        assert sent[b] == data + status, f"board {b}: firmware sent {sent[b]}, hub got " \
            f"{data} + {status}"
        if b == 9:
            continue
        decoded = gw1["frames"][str(b)] - gw0["frames"][str(b)]
        # the new firmware's first frame repeats the old one's last counter only if that
        # was 0 (counters start at 0): the gateway rightly drops that one as a repeat
        repeat = 1 if last_counter.get(b) == 0 else 0
        assert decoded in (data, data - repeat), f"board {b}: hub {data}, decoded {decoded}"
        counters = [m["counter"] for m in new_prox if m["board"] == b]
        gaps = sum(((y - x) % 15) - 1 for x, y in zip(counters, counters[1:], strict=False))
        assert gaps == 0, f"board {b}: {gaps} frames missing in its counters"
        assert len(counters) == decoded
    assert hub1["dropped"] == hub0["dropped"]  # the hub delivered every frame
    print(f"(d) board 9 sent {hub_delta(DATA_BASE + 9)} data frames in 4 s; the others "
          f"{min(hub_delta(DATA_BASE + b) for b in st.cfg.board_ids if b != 9)}-"
          f"{max(hub_delta(DATA_BASE + b) for b in st.cfg.board_ids if b != 9)}, all decoded")
    st.start_process("firmware-sim")  # back to normal for what runs next
    running(st, moving=False)


def test_the_stack_is_still_healthy(st) -> None:
    """After every fault: all processes alive, the controller running."""
    running(st, moving=False)
    for name in realtime.ORDER:
        assert st.procs[name].alive(), name
    assert Path(st.config_path).is_file()
