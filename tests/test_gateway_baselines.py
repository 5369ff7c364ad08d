"""Stored baselines: a person in front of a board while the gateway restarts.

The board is the firmware simulator's (its physics, with noise); its stored baseline is
the one a calibration of it wrote. The gateway restarts while someone stands in front of
the board: nothing the gateway publishes may then say "nothing there" or "farther than
the truth" with health ok, and the person must never become part of a baseline.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common import config, topics
from firmware_sim.board import Board
from firmware_sim.sensor_model import MIXED
from gateway import baselines
from gateway.cli import load_baselines, store_baseline_updates
from gateway.core import Gateway
from protocol import units

CFG = config.load()
BOARD = 3
PROX = topics.proximity(CFG.robot, BOARD)
HEALTH = topics.health(CFG.robot, BOARD)


def firmware(seed: int = 11) -> Board:
    b = Board(CFG.board(BOARD), CFG.sensors, seed)
    b.temperature_override = b.ambient_c
    return b


def run(gw: Gateway, board: Board, t0: float, t1: float, truth: tuple) -> list[tuple[str, dict]]:
    out = []
    t = t0
    board.truth = truth
    while t < t1:
        for m in board.step(t):
            out += gw.on_message(m)
        out += gw.poll(t)
        t = round(t + 0.001, 6)
    return out


@pytest.mark.parametrize("material", ["human", MIXED])
@pytest.mark.parametrize("d", [5.0, 60.0, 120.0, 180.0, 199.0])
def test_a_person_in_front_during_a_restart_never_reads_none_or_farther_with_health_ok(
        d: float, material: str, tmp_path: Path) -> None:
    board = firmware()
    file = tmp_path / baselines.FILE_NAME
    cap, ind = board.factory_baseline()
    baselines.save(file, CFG.robot, {BOARD: baselines.StoredBaseline(cap, ind, 0.0, "test")})
    # the gateway restarts at t = 5 s; the person has been there since t = 0
    run(Gateway(CFG, t0=0.0), board, 0.0, 5.0, (d, material))
    stored, _ = load_baselines(CFG, file)
    gw = Gateway(CFG, t0=5.0, baselines=stored)
    out = run(gw, board, 5.0, 8.0, (d, material))
    prox = [p for k, p in out if k == PROX]
    assert len(prox) > 200
    for p in prox:
        if p["health"] == "ok":
            assert p["distance_mm"] is not None and p["distance_mm"] <= d, p
    # the disagreement was seen (the test is not vacuous) and is published
    health = [p for k, p in out if k == HEALTH]
    assert (health[-1]["state"], health[-1]["reason"], health[-1]["baseline"]) == \
        ("fault", "baseline", "mismatch")
    # and it stays so after the person leaves: nothing is learned silently
    out = run(gw, board, 8.0, 10.0, (None, "none"))
    assert all(p["health"] != "ok" for k, p in out if k == PROX)
    assert gw.calibration(BOARD).cap_baseline_ff == pytest.approx(cap)
    assert gw.notices and "re-baselined" in gw.notices[0]


def test_with_nobody_there_the_stored_baseline_is_verified_and_readings_are_true(
        tmp_path: Path) -> None:
    board = firmware()
    cap, ind = board.factory_baseline()
    gw = Gateway(CFG, t0=0.0, baselines={BOARD: (cap, ind)})
    out = run(gw, board, 0.0, 1.0, (None, "none"))
    assert gw.baseline_state(BOARD) == "ok"
    out = run(gw, board, 1.0, 1.5, (80.0, "human"))
    p = [p for k, p in out if k == PROX][-1]
    assert p["health"] == "ok" and p["distance_mm"] == pytest.approx(80.0, abs=1.5)


def test_an_operator_rebaseline_is_stored_and_loaded_at_the_next_start(tmp_path: Path) -> None:
    file = tmp_path / "state" / baselines.FILE_NAME
    stored, notes = load_baselines(CFG, file)
    assert stored == {} and "no stored baseline" in notes[0] and "rebaseline" in notes[0]
    board = firmware()
    gw = Gateway(CFG, t0=0.0, baselines=stored)
    run(gw, board, 0.0, 0.5, (None, "none"))
    assert gw.health_state(BOARD) != "ok"
    # the operator's request through the gateway, answered by the firmware
    for m in board.receive(gw.command(BOARD, "rebaseline", 0, 0.5), 0.5):
        gw.on_message(m)
    t = 0.5
    while gw.baseline_state(BOARD) != "ok" and t < 1.5:
        for m in board.step(t):
            gw.on_message(m)
        t = round(t + 0.001, 6)
    assert gw.baseline_state(BOARD) == "ok"
    line = store_baseline_updates(gw, file, CFG.robot)
    assert line is not None and str(file) in line
    doc = json.loads(file.read_text())
    assert doc["boards"][str(BOARD)]["source"] == "rebaseline"
    cap, ind = board.factory_baseline()
    stored, notes = load_baselines(CFG, file)
    assert stored[BOARD][0] == pytest.approx(cap, abs=0.3)  # 16 noisy samples averaged
    assert abs(units.ind_shift_ppm(int(stored[BOARD][1]), ind)) < 2.0
    assert str(BOARD) not in notes[0].split("]")[0].split("[")[1].split(", ")
    # the next start uses it
    gw2 = Gateway(CFG, t0=2.0, baselines=stored)
    run(gw2, board, 2.0, 2.5, (None, "none"))
    assert gw2.baseline_state(BOARD) == "ok" and gw2.health_state(BOARD) == "ok"


def test_a_malformed_baselines_file_names_the_file_and_key(tmp_path: Path) -> None:
    file = tmp_path / baselines.FILE_NAME
    file.write_text(json.dumps({"v": 1, "robot": CFG.robot,
                                "boards": {"3": {"cap_baseline_ff": -1, "ind_baseline_raw": 5}}}))
    with pytest.raises(baselines.BaselineFileError, match=r"boards\.3\.cap_baseline_ff"):
        load_baselines(CFG, file)
    file.write_text(json.dumps({"v": 1, "robot": "other", "boards": {}}))
    with pytest.raises(baselines.BaselineFileError, match="robot"):
        load_baselines(CFG, file)


def test_state_dir_precedence(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "sd"))
    assert baselines.state_dir(CFG) == tmp_path / "sd"
    cfg = config.load(overrides={"gateway": {"state_dir": str(tmp_path / "cfg")}})
    assert baselines.state_dir(cfg) == tmp_path / "cfg"
    assert baselines.state_dir(cfg, str(tmp_path / "cli")) == tmp_path / "cli"
    monkeypatch.delenv("STATE_DIRECTORY")
    assert baselines.state_dir(CFG) == Path(baselines.DEFAULT_STATE_DIR)
