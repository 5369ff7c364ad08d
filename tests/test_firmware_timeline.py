"""firmware_sim.timeline: scripted ground truth, faults, temperature; world/truth payloads."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from common.config import ConfigError
from common.topics import PayloadError
from firmware_sim.faults import Fault
from firmware_sim.timeline import load_timeline, parse_timeline, parse_world_truth

REPO = Path(__file__).resolve().parent.parent
TIMELINES = sorted((REPO / "configs" / "timelines").glob("*.yaml"))

TL = parse_timeline(yaml.safe_load("""
duration_s: 10
boards:
  3:
    - {t: 0.0, distance_mm: null, material: none}
    - {t: 1.0, distance_mm: 180, material: human}
    - {t: 3.0, distance_mm: 40, material: human}
    - {t: 4.0, distance_mm: 100, material: metal}
    - {t: 5.0, distance_mm: null}
    - {t: 6.0, distance_mm: 20, material: plastic}
  7:
    - {t: 0.0, distance_mm: 60, material: metal}
  8:
    - {t: 2.0, distance_mm: 60, material: metal}
faults:
  - {board: 5, kind: silent, at_s: 2.0, duration_s: 3.0}
  - {board: 9, kind: reboot, at_s: 4.0}
  - {board: 2, kind: sensor-error, at_s: 1.0, flag: ind_amplitude}
temperature:
  all: [{t: 0, celsius: 25}, {t: 10, celsius: 35}]
  3: [{t: 0, celsius: 20}]
"""), "tl.yaml")


def test_keypoint_semantics():
    assert TL.truth(3, 0.5) == (None, "none")
    assert TL.truth(3, 1.0) == (180.0, "human")
    assert TL.truth(3, 2.0) == (110.0, "human")  # linear
    assert TL.truth(3, 3.5) == (70.0, "human")  # linear to the next point, material held
    assert TL.truth(3, 4.5) == (100.0, "metal")  # held until a null keypoint
    assert TL.truth(3, 5.5) == (None, "none")
    assert TL.truth(3, 99.0) == (20.0, "plastic")  # the last holds
    assert TL.truth(7, 0.0) == TL.truth(7, 50.0) == (60.0, "metal")
    assert TL.truth(8, 1.9) == (None, "none")  # before the first keypoint
    assert TL.truth(4, 2.0) == (None, "none")  # not listed
    assert TL.duration_s == 10.0


def test_faults_and_temperature():
    assert TL.faults == [Fault(5, "silent", 2.0, 3.0), Fault(9, "reboot", 4.0, None),
                         Fault(2, "sensor-error", 1.0, None, "ind_amplitude")]
    assert TL.temperature_c(1, 5.0) == 30.0
    assert TL.temperature_c(3, 5.0) == 20.0
    assert parse_timeline({}, "x").temperature_c(1, 0.0) is None


@given(st.floats(1.0, 3.0))
def test_interpolation_stays_between_keypoints(t):
    d, mat = TL.truth(3, t)
    assert 40.0 <= d <= 180.0 and mat == "human"


@pytest.mark.parametrize("text,key", [
    ("boards: {3: [{t: 0, distance_mm: 10, material: wood}]}", "boards.3[0].material"),
    ("boards: {3: [{t: 1}, {t: 0}]}", "boards.3[1].t"),
    ("boards: {3: [{distance_mm: 3}]}", "boards.3[0].t"),
    ("boards: {3: [{t: 0, distance: 3}]}", "boards.3[0].distance"),
    ("boards: {3: [{t: 0, distance_mm: -3, material: human}]}", "boards.3[0].distance_mm"),
    ("boards: {3: [{t: 0, distance_mm: 30}]}", "boards.3[0].material"),
    ("boards: {16: [{t: 0}]}", "boards.16"),
    ("boards: {12: [{t: 0}]}", "boards.12"),
    ("boards: {3: []}", "boards.3"),
    ("boards: [1, 2]", "boards"),
    ("faults: [{board: 3, kind: explode, at_s: 1}]", "faults[0].kind"),
    ("faults: [{board: 3, kind: silent}]", "faults[0].at_s"),
    ("faults: [{board: 3, kind: silent, at_s: 1, duration_s: 0}]", "faults[0].duration_s"),
    ("faults: [{board: 3, kind: sensor-error, at_s: 1, flag: smoke}]", "faults[0].flag"),
    ("faults: [{board: 12, kind: silent, at_s: 1}]", "faults[0].board"),
    ("duration_s: -1", "duration_s"),
    ("duration: 1", "duration"),
    ("[1, 2]", "(file)"),
    ("temperature: {all: [{t: 0, celsius: 20}, {t: 0, celsius: 30}]}", "temperature.all[1].t"),
    ("temperature: {3: [{t: 0}]}", "temperature.3[0].celsius"),
])
def test_errors_name_the_file_and_key(text, key):
    with pytest.raises(ConfigError) as e:
        parse_timeline(yaml.safe_load(text), "bad.yaml", board_ids=tuple(range(1, 12)))
    assert e.value.file == "bad.yaml" and e.value.key == key


def test_load_errors(tmp_path):
    with pytest.raises(ConfigError, match="readable"):
        load_timeline(tmp_path / "missing.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("boards: {3: [\n")
    with pytest.raises(ConfigError, match="valid YAML"):
        load_timeline(p)


@pytest.mark.parametrize("path", TIMELINES, ids=lambda p: p.name)
def test_shipped_timelines_are_valid(path):
    tl = load_timeline(path, tuple(range(1, 12)))
    assert tl.tracks or tl.faults


def test_world_truth_payload():
    msg = {"v": 1, "seq": 3, "t_pub": 1.0, "sensors": {
        "3": {"distance_mm": 42.5, "material": "human"},
        "4": {"distance_mm": None, "material": "none"},
        "5": {"distance_mm": 30, "material": "none"},
        "6": {"distance_mm": -2, "material": "metal"}}}
    assert parse_world_truth(msg) == {3: (42.5, "human"), 4: (None, "none"),
                                      5: (None, "none"), 6: (0.0, "metal")}
    for bad in ({}, {"sensors": []}, {"sensors": {"x": {}}}, {"sensors": {"3": 5}},
                {"sensors": {"3": {"distance_mm": "near", "material": "human"}}},
                {"sensors": {"3": {"distance_mm": 1, "material": "wood"}}},
                {"sensors": {"3": {"distance_mm": True, "material": "human"}}}):
        with pytest.raises(PayloadError):
            parse_world_truth(bad)
