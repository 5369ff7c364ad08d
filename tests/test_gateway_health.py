"""Per-board health state machine."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from gateway.health import FAULT, LOST, OK, STALE, UNKNOWN, BoardHealth

STALE_S = 0.03
HB_S = 1.5


def mk(t0: float = 0.0) -> BoardHealth:
    return BoardHealth(3, t0, stale_s=STALE_S, heartbeat_timeout_s=HB_S, fault_bad_frames=5,
                       fault_window_s=1.0)


def running(t0: float = 0.0) -> BoardHealth:
    h = mk(t0)
    h.baseline_ready = True
    h.on_status(t0, "operational", "1.0.0", 25.0, 0)
    h.on_data(t0)
    assert h.evaluate(t0)
    assert h.state == OK
    return h


def test_starts_unknown_then_ok_with_data_heartbeat_and_baseline() -> None:
    h = mk()
    assert (h.state, h.reason) == (UNKNOWN, "no_data")
    h.on_status(0.1, "operational")
    h.on_data(0.1)
    h.evaluate(0.1)
    assert (h.state, h.reason) == (UNKNOWN, "baseline")
    h.baseline_ready = True
    assert h.evaluate(0.11)
    assert (h.state, h.since) == (OK, 0.11)
    assert not h.evaluate(0.12)  # no change, nothing to publish


def test_silent_board_goes_stale_then_lost() -> None:
    h = running()
    assert not h.evaluate(0.029)
    assert h.evaluate(0.031) and h.state == STALE and h.since == 0.031
    assert not h.evaluate(1.0)
    assert h.evaluate(1.51) and (h.state, h.reason) == (LOST, "no_heartbeat")
    # it comes back
    h.on_status(2.0, "operational")
    h.on_data(2.0)
    assert h.evaluate(2.0) and h.state == OK


def test_never_heard_board_is_lost_after_the_heartbeat_timeout() -> None:
    h = mk(10.0)
    assert not h.evaluate(11.0)
    assert h.evaluate(11.6) and h.state == LOST


def test_data_without_heartbeat_is_lost() -> None:
    h = running()
    for k in range(200):
        h.on_data(k * 0.01)
    h.evaluate(1.99)
    assert h.state == LOST


def test_sensor_error_flag_is_fault_held_for_the_window() -> None:
    h = running()
    h.on_data(0.01, ["cap_watchdog"])
    assert h.evaluate(0.01) and (h.state, h.reason) == (FAULT, "sensor_error:cap_watchdog")
    h.on_data(0.5)
    h.on_status(0.5, "operational")
    assert not h.evaluate(0.5)
    h.on_data(1.02)
    h.on_status(1.02, "operational")
    assert h.evaluate(1.02) and h.state == OK


def test_board_fault_state() -> None:
    h = running()
    h.on_status(0.01, "fault")
    assert h.evaluate(0.01) and (h.state, h.reason) == (FAULT, "board_fault")


def test_repeated_bad_frames_within_window_is_fault() -> None:
    h = running()
    for k in range(4):
        h.on_bad_frame(0.001 * k, "crc")
        h.on_data(0.001 * k)
        assert not h.evaluate(0.001 * k)
    h.on_bad_frame(0.005, "crc")
    assert h.evaluate(0.005) and (h.state, h.reason) == (FAULT, "bad_frames:crc")
    h.on_data(1.004)
    h.on_status(1.004, "operational")
    assert h.evaluate(1.006) and h.state == OK  # the oldest of the 5 left the window


def test_spread_bad_frames_are_not_a_fault() -> None:
    h = running()
    for k in range(20):
        t = k * 0.3
        h.on_bad_frame(t, "crc")
        h.on_data(t)
        h.on_status(t, "operational")
        h.evaluate(t)
        assert h.state == OK


def test_babble_reason() -> None:
    h = running()
    for k in range(5):
        h.on_bad_frame(0.001 * k, "rate")
    h.evaluate(0.005)
    assert (h.state, h.reason) == (FAULT, "babble")


def test_reboot_is_noticed() -> None:
    h = running()
    h.evaluate(0.6)
    assert h.state == STALE
    h.on_status(0.6, "boot")
    assert h.evaluate(0.6) and (h.state, h.reason) == (UNKNOWN, "reboot")
    assert h.reboots == 1
    h.on_data(0.61)
    h.on_status(0.62, "operational")
    h.on_data(0.63)
    assert h.evaluate(0.63) and h.state == OK
    # boot at start-up (never operational before) is no reboot
    h2 = mk()
    h2.on_status(0.0, "boot")
    h2.evaluate(0.0)
    assert h2.reboots == 0 and h2.reason != "reboot"


def test_next_deadline_is_when_the_state_can_change() -> None:
    h = running()
    dl = h.next_deadline()
    assert dl == STALE_S
    assert not h.evaluate(dl)
    assert h.evaluate(dl + 1e-6)


events = st.lists(st.tuples(
    st.floats(0.0, 0.2),  # time step
    st.sampled_from(["data", "data_err", "bad", "hb_op", "hb_boot", "hb_fault", "none"])),
    max_size=80)


@given(events)
def test_state_invariants_over_random_event_sequences(evs: list[tuple[float, str]]) -> None:
    h = mk()
    h.baseline_ready = True
    t = 0.0
    for dt, ev in evs:
        t += dt
        if ev == "data":
            h.on_data(t)
        elif ev == "data_err":
            h.on_data(t, ["ind_watchdog"])
        elif ev == "bad":
            h.on_bad_frame(t, "crc")
        elif ev == "hb_op":
            h.on_status(t, "operational")
        elif ev == "hb_boot":
            h.on_status(t, "boot")
        elif ev == "hb_fault":
            h.on_status(t, "fault")
        before = (h.state, h.reason)
        changed = h.evaluate(t)
        assert changed == ((h.state, h.reason) != before)
        hb = h.t_last_heartbeat if h.t_last_heartbeat is not None else h.t_start
        # ok only with fresh data and a fresh heartbeat
        if h.state == OK:
            assert h.t_last_data is not None and t - h.t_last_data <= STALE_S
            assert t - hb <= HB_S
            assert h.board_state != "fault" and not h.rebooting
        if t - hb > HB_S:
            assert h.state == LOST
        if h.board_state == "fault" and t - hb <= HB_S:
            assert h.state == FAULT
