"""The one config schema: defaults load, every error names file, key and expectation."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from common import config

DEFAULT = yaml.safe_load(config.DEFAULT_CONFIG.read_text())


def write(tmp_path: Path, data: dict) -> Path:
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_default_config_has_eleven_boards_on_known_links() -> None:
    c = config.load()
    assert c.robot == "ur10"
    assert len(c.boards) == 11
    assert len(set(c.board_ids)) == 11
    links = [b.link for b in c.boards]
    assert links.count("upper_arm_link") == 4
    assert links.count("forearm_link") == 4
    assert c.zenoh.router == "tcp/127.0.0.1:7447"
    assert c.zenoh.multicast_scouting is False
    for b in c.boards:
        assert abs(sum(x * x for x in b.normal) - 1.0) < 1e-9


@pytest.mark.parametrize(
    "path, value, key, expected",
    [
        (("can", "bitrate"), "fast", "can.bitrate", "an integer"),
        (("controller", "algorithm"), "pid", "controller.algorithm", "one of"),
        (("controller", "rate_hz"), 1000, "controller.rate_hz", "<= 500"),
        (("zenoh", "router"), "127.0.0.1:7447", "zenoh.router", "zenoh endpoint"),
        (("sensors", "heartbeat_timeout_s"), 0.2, "sensors.heartbeat_timeout_s", "longer"),
        (("controller", "stiffnes_n_m"), 5, "controller.stiffnes_n_m", "one of the keys"),
        (("boards",), [], "boards", "non-empty list"),
    ],
)
def test_wrong_values_name_file_key_and_expectation(tmp_path, path, value, key, expected) -> None:
    data = yaml.safe_load(config.DEFAULT_CONFIG.read_text())
    node = data
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    p = write(tmp_path, data)
    with pytest.raises(config.ConfigError) as ei:
        config.load(p)
    e = ei.value
    assert e.file == str(p)
    assert e.key == key
    assert expected in e.expected
    assert str(p) in str(e) and key in str(e)


def test_board_errors_are_indexed(tmp_path) -> None:
    data = yaml.safe_load(config.DEFAULT_CONFIG.read_text())
    data["boards"][3]["normal"] = [0, 0, 0]
    with pytest.raises(config.ConfigError, match=r"boards\[3\]\.normal"):
        config.load(write(tmp_path, data))
    data["boards"][3]["normal"] = [1, 0, 0]
    data["boards"][4]["id"] = data["boards"][0]["id"]
    with pytest.raises(config.ConfigError, match=r"boards\[4\]\.id"):
        config.load(write(tmp_path, data))


def test_overrides_are_validated_and_applied() -> None:
    c = config.load(None, {"can": config.parse_can_spec("virtual:hil")})
    assert (c.can.interface, c.can.channel) == ("virtual", "hil")
    with pytest.raises(config.ConfigError, match="INTERFACE:CHANNEL"):
        config.parse_can_spec("vcan0")
    with pytest.raises(config.ConfigError, match="controller.mass_kg"):
        config.load(None, {"controller": {"mass_kg": -1}})


def test_unreadable_and_invalid_yaml_files(tmp_path) -> None:
    with pytest.raises(config.ConfigError, match="readable"):
        config.load(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("boards: [\n")
    with pytest.raises(config.ConfigError, match="valid YAML"):
        config.load(bad)


def test_normals_are_normalised(tmp_path) -> None:
    data = yaml.safe_load(config.DEFAULT_CONFIG.read_text())
    data["boards"][0]["normal"] = [2, 0, 0]
    c = config.load(write(tmp_path, data))
    assert c.boards[0].normal == (1.0, 0.0, 0.0)


def test_cli_reports_config_errors_with_exit_2(tmp_path, capsys) -> None:
    from proxgate import cli

    data = dict(DEFAULT)
    data["robot"] = 5
    rc = cli.main(["router", "--config", str(write(tmp_path, data))])
    assert rc == 2
    assert "robot: expected a non-empty string" in capsys.readouterr().err
