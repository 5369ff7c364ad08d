"""Metal must not hide a human: a hand holding a metal tool, from the firmware simulator's
physics (firmware_sim.sensor_model, material ``human+metal``) through the gateway core.

The inductive channel sees the tool and the classifier may say ``metal``; the published
distance must still never be farther than the hand (the truth)."""

from __future__ import annotations

import math

import pytest

from common import config, topics
from firmware_sim.board import Board
from firmware_sim.sensor_model import MIXED
from gateway.core import Gateway

CFG = config.load()
BOARD = 3


def run(truth_mm: float, material: str = MIXED, seed: int = 7) -> list[dict]:
    board = Board(CFG.board(BOARD), CFG.sensors, seed)
    board.temperature_override = 25.0
    gw = Gateway(CFG, t0=0.0, baselines=explicit_baselines(board))
    key = topics.proximity(CFG.robot, BOARD)
    out: list[dict] = []
    t = 0.0
    while t < 1.0:
        board.truth = (truth_mm if t >= 0.3 else None, material if t >= 0.3 else "none")
        for m in board.step(t):
            out += [p for k, p in gw.on_message(m) if k == key and m.timestamp >= 0.35]
        t = round(t + 0.001, 6)
    return out


def explicit_baselines(board: Board) -> dict[int, tuple[float, float]]:
    from protocol import units

    cap_raw, ind_raw = board.model.baseline_raw(25.0)
    return {BOARD: (units.cap_raw_to_ff(cap_raw), float(ind_raw))}


@pytest.mark.parametrize("d", [2.0, 10.0, 25.0, 50.0, 90.0, 140.0, 190.0])
def test_a_hand_holding_a_metal_tool_is_never_read_farther_than_it_is(d: float) -> None:
    got = run(d)
    assert len(got) > 50
    assert all(p["health"] == "ok" for p in got)
    assert all(p["distance_mm"] is not None and p["distance_mm"] <= d for p in got), \
        max(p["distance_mm"] or math.inf for p in got)
    if d <= 25.0:
        # the tool is close to the coil: the classifier says metal, as a hint only
        assert got[-1]["material"] == "metal"


def test_the_mixed_target_is_what_hid_the_hand_with_the_metal_curve() -> None:
    # the physics the test relies on: at 25 mm the inductive shift is metal's, and the
    # metal curve would read the hand farther than it is (the hazard being tested)
    from firmware_sim.sensor_model import SensorModel, SensorParams

    cal = CFG.board(BOARD).calibration
    import numpy as np

    m = SensorModel(SensorParams(8000.0, dict(cal.cap_amplitude_ff), cal.cap_decay_mm, 12.0),
                    np.random.default_rng(0))
    shift = m.cap_ff(25.0, MIXED) - m.cap_ff(None, "none")
    ppm = (m.ind_uh(25.0, MIXED) / m.ind_uh(None, "none") - 1.0) * 1e6
    assert ppm < -200.0  # metal by the classifier's threshold
    d_metal = cal.cap_decay_mm * math.log(cal.cap_amplitude_ff["metal"] / shift)
    assert d_metal > 25.0 + 5.0
