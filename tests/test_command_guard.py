"""The command guard: validation of cmd/joint_velocity, clamping, and the watchdog."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import config, topics
from robot_iface.command_guard import (
    ACTIVE,
    DECELERATING,
    REJECT_REASONS,
    STOPPED,
    UR10_QD_MAX,
    WAITING,
    CommandGuard,
)

DT = 0.008
QD_MAX = np.array(UR10_QD_MAX)
ACC = 8.0


def cmd(seq: int, qd, t: float, mode: str = "run", t_state: float | None = None) -> dict:
    return {"v": 1, "seq": seq, "t_pub": t, "qd": list(qd), "algorithm": "test",
            "mode": mode, "reason": "", "t_state": t if t_state is None else t_state}


def guard(**kw) -> CommandGuard:
    return CommandGuard(QD_MAX, DT, kw.pop("timeout_ticks", 3), kw.pop("accel_max", ACC), **kw)


def run_valid(g: CommandGuard, qd, ticks: int, seq0: int = 0) -> float:
    """Send one valid command per tick for ``ticks`` ticks; returns the last tick time."""
    t = 0.0
    for k in range(ticks):
        t = (seq0 + k) * DT
        assert g.accept(cmd(seq0 + k, qd, t), t)
        g.output(t)
    return t


def test_waiting_outputs_zero_until_a_command():
    g = guard()
    assert g.state == WAITING
    assert np.array_equal(g.output(0.0), np.zeros(6))
    assert g.state == WAITING


def test_valid_command_is_applied_as_sent():
    g = guard()
    qd = [0.5, -0.2, 0.1, 0.0, 0.3, -1.0]
    assert g.accept(cmd(0, qd, 0.0), 0.0)
    assert np.allclose(g.output(0.0), qd)
    assert g.state == ACTIVE
    assert g.stats["accepted"] == 1 and g.stats["rejected_total"] == 0


def test_holds_for_two_missing_ticks_decelerates_on_the_third():
    g = guard()
    qd = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    t_last = run_valid(g, qd, 5)
    assert np.allclose(g.output(t_last + DT), qd)
    assert np.allclose(g.output(t_last + 2 * DT), qd)
    out = g.output(t_last + 3 * DT)
    assert g.state == DECELERATING
    assert out[0] == pytest.approx(1.0 - ACC * DT)
    assert g.stats["timeouts"] == 1


def test_deceleration_reaches_zero_within_the_acceleration_limit_and_stays():
    g = guard()
    qd = np.array([2.0, -1.0, 0.5, 0.0, 3.0, -3.0])
    t = run_valid(g, qd, 3)
    prev = qd.copy()
    ticks = 0
    while True:
        t += DT
        out = g.output(t)
        assert np.all(np.abs(out - prev) <= ACC * DT + 1e-12)
        # the direction of motion is kept while slowing: out is a non-negative multiple
        scale = out[0] / qd[0]
        assert np.allclose(out, scale * qd) and 0.0 <= scale <= 1.0
        prev = out
        ticks += 1
        if not np.any(out):
            break
        assert ticks < 1000
    assert g.state == STOPPED
    # 2 ticks held, then the fastest joint's 3.0 rad/s shed at 8 rad/s^2: ceil(3 / 0.064)
    assert ticks == 2 + math.ceil(3.0 / (ACC * DT))
    for _ in range(10):
        t += DT
        assert not np.any(g.output(t))
    assert g.stats["timeouts"] == 1


def test_watchdog_works_from_the_arrival_times_not_from_calls():
    """Output called twice per tick must not make the watchdog fire early."""
    g = guard()
    assert g.accept(cmd(0, [1, 0, 0, 0, 0, 0], 0.0), 0.0)
    for t in (0.001, 0.002, DT, DT + 0.001, 2 * DT):
        assert g.output(t)[0] == 1.0
    assert g.output(3 * DT)[0] < 1.0


def test_new_command_after_stop_resumes():
    g = guard()
    t = run_valid(g, [1, 0, 0, 0, 0, 0], 3)
    for _ in range(60):
        t += DT
        g.output(t)
    assert g.state == STOPPED
    assert g.accept(cmd(100, [0.2, 0, 0, 0, 0, 0], t), t)
    assert g.output(t)[0] == pytest.approx(0.2)
    assert g.state == ACTIVE


def _reasons(g: CommandGuard) -> dict[str, int]:
    return {k: v for k, v in g.stats["rejected"].items() if v}


@pytest.mark.parametrize("payload, reason", [
    (b"not json", "malformed"),
    (b"[1, 2, 3]", "malformed"),
    (b'{"v": 2, "seq": 0, "qd": [0, 0, 0, 0, 0, 0], "mode": "run", "t_state": 0}', "version"),
    ({"v": 2, "seq": 0, "qd": [0] * 6, "mode": "run", "t_state": 0.0}, "version"),
    ({"v": 1, "qd": [0] * 6, "mode": "run", "t_state": 0.0}, "malformed"),
    ({"v": 1, "seq": True, "qd": [0] * 6, "mode": "run", "t_state": 0.0}, "malformed"),
    ({"v": 1, "seq": 0, "qd": [0] * 6, "mode": "run"}, "malformed"),
    ({"v": 1, "seq": 0, "qd": [0] * 6, "mode": "run", "t_state": "now"}, "malformed"),
    ({"v": 1, "seq": 0, "qd": [0] * 5, "mode": "run", "t_state": 0.0}, "shape"),
    ({"v": 1, "seq": 0, "qd": [0] * 7, "mode": "run", "t_state": 0.0}, "shape"),
    ({"v": 1, "seq": 0, "qd": "000000", "mode": "run", "t_state": 0.0}, "shape"),
    ({"v": 1, "seq": 0, "qd": [0, 0, 0, 0, 0, "0"], "mode": "run", "t_state": 0.0}, "shape"),
    ({"v": 1, "seq": 0, "qd": [0, 0, 0, 0, 0, True], "mode": "run", "t_state": 0.0}, "shape"),
    ({"v": 1, "seq": 0, "qd": [0, 0, float("nan"), 0, 0, 0], "mode": "run", "t_state": 0.0},
     "non_finite"),
    ({"v": 1, "seq": 0, "qd": [0, 0, 0, float("-inf"), 0, 0], "mode": "run", "t_state": 0.0},
     "non_finite"),
    (b'{"v": 1, "seq": 0, "qd": [0, NaN, 0, 0, 0, 0], "mode": "run", "t_state": 0}',
     "non_finite"),
    (b'{"v": 1, "seq": 0, "qd": [0, Infinity, 0, 0, 0, 0], "mode": "run", "t_state": 0}',
     "non_finite"),
    ({"v": 1, "seq": 0, "qd": [0] * 6, "mode": "fast", "t_state": 0.0}, "mode"),
    ({"v": 1, "seq": 0, "qd": [0] * 6, "t_state": 0.0}, "mode"),
    ({"v": 1, "seq": 0, "qd": [0] * 6, "mode": "run", "t_state": -1.0}, "stale"),
    ({"v": 1, "seq": 0, "qd": [0] * 6, "mode": "run", "t_state": 1.0}, "future"),
    ({"v": 1, "seq": 0, "qd": [4.0, 0, 0, 0, 0, 0], "mode": "run", "t_state": 0.0},
     "over_limit"),
])
def test_each_bad_command_is_rejected_and_counted_under_its_reason(payload, reason):
    g = guard()
    assert reason in REJECT_REASONS
    assert not g.accept(payload, 0.0)
    assert _reasons(g) == {reason: 1}
    assert g.stats["accepted"] == 0
    assert g.stats["last_reject"] == reason
    assert not np.any(g.output(0.0))
    assert g.state == WAITING


def test_out_of_order_and_repeated_seq_are_rejected():
    g = guard()
    assert g.accept(cmd(5, [0.1] * 6, 0.0), 0.0)
    assert not g.accept(cmd(5, [0.2] * 6, 0.001), 0.001)
    assert not g.accept(cmd(4, [0.3] * 6, 0.002), 0.002)
    assert _reasons(g) == {"out_of_order": 2}
    assert np.allclose(g.output(0.002), 0.1)
    assert g.accept(cmd(9, [0.4] * 6, 0.003), 0.003)  # gaps in seq are fine
    assert np.allclose(g.output(0.003), 0.4)


def test_rejected_commands_do_not_feed_the_watchdog():
    g = guard()
    t = run_valid(g, [1.0, 0, 0, 0, 0, 0], 2)
    for k in range(1, 4):
        g.accept(cmd(100 + k, [float("nan")] * 6, t + k * DT), t + k * DT)
        out = g.output(t + k * DT)
    assert g.state == DECELERATING and out[0] < 1.0
    assert g.stats["rejected"]["non_finite"] == 3


def test_stale_state_is_judged_on_the_robot_clock():
    g = guard(timeout_ticks=3)
    t = 10.0
    assert g.accept(cmd(0, [0.1] * 6, t, t_state=t - 3 * DT + 1e-6), t)
    assert not g.accept(cmd(1, [0.1] * 6, t, t_state=t - 3 * DT - 1e-3), t)
    assert not g.accept(cmd(2, [0.1] * 6, t, t_state=t + 2 * DT), t)
    assert _reasons(g) == {"stale": 1, "future": 1}


def test_over_limit_within_reject_ratio_is_scaled_keeping_direction():
    g = guard()
    qd = QD_MAX * np.array([1.2, 0.5, -1.1, 0.0, 0.2, -0.3])
    assert g.accept(cmd(0, qd, 0.0), 0.0)
    out = g.output(0.0)
    assert np.all(np.abs(out) <= QD_MAX + 1e-12)
    assert out[0] == pytest.approx(QD_MAX[0])  # the worst joint lands on its limit
    assert np.allclose(out, qd / 1.2)
    assert g.stats["clamped"] == 1 and g.stats["accepted"] == 1


def test_stopping_is_obeyed_and_stopped_ramps_to_zero():
    g = guard()
    t = run_valid(g, [1.0, 0, 0, 0, 0, 0], 3)
    t += DT
    assert g.accept(cmd(3, [0.7, 0, 0, 0, 0, 0], t, mode="stopping"), t)
    assert g.output(t)[0] == pytest.approx(0.7)
    t += DT
    assert g.accept(cmd(4, [0.7, 0, 0, 0, 0, 0], t, mode="stopped"), t)
    outs = []
    for k in range(20):
        if k:
            t += DT
            assert g.accept(cmd(4 + k, [0.7, 0, 0, 0, 0, 0], t, mode="stopped"), t)
        outs.append(g.output(t)[0])
    assert outs[0] == pytest.approx(0.7 - ACC * DT)
    assert all(b <= a for a, b in zip(outs, outs[1:], strict=False))
    assert outs[-1] == 0.0 and g.state == STOPPED
    assert g.stats["timeouts"] == 0  # a commanded stop is not a timeout


def test_restarted_controller_is_accepted_only_after_the_watchdog_with_new_state():
    g = guard()
    t = run_valid(g, [0.5] * 6, 10)  # seq 0..9
    # a delayed old message after the timeout: lower seq and an old t_state
    t += 4 * DT
    g.output(t)
    assert g.state == DECELERATING
    assert not g.accept(cmd(3, [0.5] * 6, t, t_state=t - 6 * DT), t)
    assert not g.accept(cmd(3, [0.5] * 6, t, t_state=5 * DT), t)
    # a new controller starting over at seq 0 with a fresh state
    assert g.accept(cmd(0, [0.2] * 6, t, t_state=t - DT), t)
    assert g.stats["seq_resets"] == 1
    assert np.allclose(g.output(t), 0.2)
    # before a timeout a lower seq is never a restart
    assert not g.accept(cmd(0, [0.2] * 6, t + DT), t + DT)


def test_raw_bytes_are_decoded_and_accepted():
    g = guard()
    raw = topics.dumps(cmd(0, [0.1, 0.2, 0.3, 0.0, 0.0, 0.0], 1.0))
    assert g.accept(raw, 1.0)
    assert np.allclose(g.output(1.0), [0.1, 0.2, 0.3, 0, 0, 0])


def test_from_config_takes_tick_timeout_and_deceleration_from_the_config():
    cfg = config.load(overrides={"robot_iface": {"command_timeout_ticks": 5},
                                 "controller": {"max_joint_acceleration_rad_s2": 4.0}})
    g = CommandGuard.from_config(cfg)
    assert g.dt == pytest.approx(1 / 125)
    assert g.timeout_ticks == 5
    assert np.allclose(g.accel_max, 4.0)
    assert np.allclose(g.qd_max, UR10_QD_MAX)


@pytest.mark.parametrize("kw", [
    {"qd_max": [1.0, 0.0]}, {"qd_max": []}, {"qd_max": [float("inf")]}, {"dt": 0.0},
    {"dt": float("nan")}, {"timeout_ticks": 0}, {"accel_max": -1.0},
    {"reject_ratio": 0.5},
])
def test_bad_parameters_raise(kw):
    args = {"qd_max": QD_MAX, "dt": DT, "timeout_ticks": 3, "accel_max": ACC}
    extra = {k: v for k, v in kw.items() if k not in args}
    args.update({k: v for k, v in kw.items() if k in args})
    with pytest.raises(ValueError):
        CommandGuard(**args, **extra)


# ---------------------------------------------------------------------------
# Properties over random streams


finite = st.floats(-5.0, 5.0, allow_nan=False)
any_float = st.one_of(finite, st.just(float("nan")), st.just(float("inf")),
                      st.just(float("-inf")))
event = st.one_of(
    st.tuples(st.just("valid"), st.lists(finite, min_size=6, max_size=6),
              st.sampled_from(["run", "stopping", "stopped"])),
    st.tuples(st.just("junk"), st.lists(any_float, min_size=0, max_size=8),
              st.sampled_from(["run", "bogus"])),
    st.tuples(st.just("garbage"), st.binary(max_size=40), st.just("")),
    st.tuples(st.just("silence"), st.integers(1, 8), st.just("")),
)


@settings(max_examples=150, deadline=None)
@given(st.lists(event, max_size=60))
def test_output_is_always_bounded_and_a_timeout_never_speeds_up(events):
    g = guard()
    t = 0.0
    seq = 0
    prev = np.zeros(6)
    t_valid = None
    calls = 0
    for kind, data, mode in events:
        ticks = data if kind == "silence" else 1
        if kind == "valid":
            calls += 1
            if g.accept(cmd(seq, data, t, mode=mode), t):
                t_valid = t
        elif kind == "junk":
            calls += 1
            if g.accept({"v": 1, "seq": seq, "t_pub": t, "qd": data, "mode": mode,
                         "t_state": t}, t):
                t_valid = t
        elif kind == "garbage":
            calls += 1
            g.accept(bytes(data), t)
        seq += 1
        for _ in range(ticks):
            out = g.output(t)
            assert out.shape == (6,) and np.all(np.isfinite(out))
            assert np.all(np.abs(out) <= QD_MAX + 1e-9)
            if g.state in (DECELERATING, STOPPED):
                # slowing down: never faster, never more than the deceleration per tick
                assert np.all(np.abs(out) <= np.abs(prev) + 1e-12)
                assert np.all(np.abs(out - prev) <= ACC * DT + 1e-9)
            if t_valid is None:
                assert not np.any(out)
            elif t - t_valid >= 3 * DT and g.stats["last_mode"] != "stopped":
                assert g.state in (DECELERATING, STOPPED)
            prev = out
            t = round(t + DT, 9)
    s = g.stats
    assert s["accepted"] + s["rejected_total"] == calls
    assert sum(s["rejected"].values()) == s["rejected_total"]

