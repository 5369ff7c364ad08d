"""proxgate replay: recorded CAN logs through the gateway and controller cores.

One lock-step run of a scenario with an obstacle (static-metal: the forearm passes a
metal box at ~115 mm) is recorded once per module with ``record_lockstep``; the tests
replay it (as MCAP and as a candump log), check that the commands come out exactly as
recorded and byte-identical from run to run, and that differences are found and named.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest
from conftest import REPO, SLOWDOWN, proxgate_argv

from common import config as cfgmod
from common import topics
from proxgate import mcap_io
from proxgate import replay as rp

DURATION_S = 3.2  # long enough for the forearm to pass the box (nearest ~114 mm)
ROBOT = "ur10"


def _run(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(proxgate_argv("replay", *args), capture_output=True, text=True,
                          timeout=timeout * SLOWDOWN, cwd=REPO)


@pytest.fixture(scope="module")
def incident(tmp_path_factory: pytest.TempPathFactory) -> dict:
    from robot_iface.world import load_scenario, scenario_config

    d = tmp_path_factory.mktemp("incident")
    scenario = load_scenario("static-metal")
    cfg = scenario_config(scenario)
    path = rp.record_lockstep(cfg, scenario, d / "incident.mcap", DURATION_S, seed=7)
    # the recorded config: the scenario's, with the simulated boards' baselines given
    cfg = cfgmod.loads(rp.read_mcap(path).config_text, str(path))
    cmds = [r.payload for r in mcap_io.iter_zenoh_messages(path, topics.joint_velocity_cmd(ROBOT))]
    return {"dir": d, "path": path, "cfg": cfg, "recorded": cmds}


def _lines(path: Path) -> list[bytes]:
    return path.read_bytes().splitlines()


# ---------------------------------------------------------------------------
# the recording


def test_config_survives_yaml_for_the_recording() -> None:
    from robot_iface.world import load_scenario, scenario_config

    cfg = scenario_config(load_scenario("two-hands-two-links"))
    text = rp.config_to_yaml(cfg)
    back = cfgmod.loads(text, cfg.path)
    assert back == cfg
    assert back.trajectory.waypoints == cfg.trajectory.waypoints  # the scenario's, not default
    assert back.trajectory != cfgmod.load().trajectory


def test_lockstep_recording_has_the_record_layout(incident: dict) -> None:
    from mcap.reader import make_reader

    s = mcap_io.summarize(incident["path"])
    ticks = int(round(DURATION_S * incident["cfg"].controller.rate_hz))
    assert s["topics"][topics.joint_state(ROBOT)]["count"] == ticks
    assert s["topics"][topics.joint_state(ROBOT)]["schema"] == "proxgate.state.joints.v1"
    assert s["topics"][topics.joint_velocity_cmd(ROBOT)]["count"] == ticks
    assert s["topics"][topics.joint_velocity_cmd(ROBOT)]["schema"] == \
        "proxgate.cmd.joint_velocity.v1"
    can_topic = s["topics"][f"can/{rp.LOCKSTEP_BUS}"]
    assert can_topic["schema"] == mcap_io.CAN_SCHEMA_NAME
    # 11 boards x 100 Hz of data frames plus heartbeats, over the run
    assert can_topic["count"] > 11 * 100 * (DURATION_S - 0.2)
    with open(incident["path"], "rb") as f:
        reader = make_reader(f)
        atts = {a.name: a.data for a in reader.iter_attachments()}
    assert cfgmod.loads(atts["config.yaml"].decode(), incident["cfg"].path) == incident["cfg"]
    inputs = rp.read_mcap(incident["path"])
    assert inputs.metadata["source"] == "lockstep" and inputs.metadata["seed"] == "7"
    assert inputs.metadata["scenario"] == "static-metal"
    # frames are the gateway's inputs: on the 1 ms grid, in order
    ts = [m.timestamp for m in inputs.frames]
    assert ts == sorted(ts) and all(abs(t * 1000 - round(t * 1000)) < 1e-6 for t in ts)


# ---------------------------------------------------------------------------
# replaying the MCAP


def test_replay_reproduces_the_recorded_commands_exactly(incident: dict) -> None:
    out = incident["dir"] / "a.jsonl"
    status = incident["dir"] / "status.jsonl"
    p = _run(str(incident["path"]), "--out", str(out), "--status-out", str(status), "--json")
    assert p.returncode == 0, p.stdout + p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    c = summary["compare"]
    assert c["match"] is True and c["first_divergence"] is None
    assert c["replayed"] == c["recorded"] == len(incident["recorded"])
    assert c["max_abs_qd_diff"] == 0.0 and c["mode_mismatches"] == 0
    # exactly: every replayed payload is the recorded one, byte for byte
    assert _lines(out) == incident["recorded"]
    # a meaningful incident: the arm ran and came within the desired distance of the box
    assert summary["modes"]["run"] > 300
    assert summary["nearest_mm"] is not None and summary["nearest_mm"] < 150.0
    assert "MATCH" in p.stdout
    incident["a"] = out
    # the controller's status of every tick, beside its command
    st = [json.loads(x) for x in _lines(status)]
    cmds = [json.loads(x) for x in _lines(out)]
    assert [(s["t_pub"], s["mode"], s["qd_cmd"]) for s in st] == \
        [(c["t_pub"], c["mode"], c["qd"]) for c in cmds]
    near = [s["nearest_mm"] for s in st if s["mode"] == "run" and s["nearest_mm"] is not None]
    assert min(near) == summary["nearest_mm"]
    assert any(a.startswith("vlim") for s in st for a in s["qp_active"])  # it slowed down


def test_two_replays_are_byte_identical(incident: dict) -> None:
    first = incident.get("a")
    if first is None:  # this test alone: make the first replay here
        first = incident["dir"] / "a0.jsonl"
        assert _run(str(incident["path"]), "--out", str(first)).returncode == 0
    out = incident["dir"] / "b.jsonl"
    p = _run(str(incident["path"]), "--out", str(out))
    assert p.returncode == 0, p.stdout + p.stderr
    assert out.read_bytes() == first.read_bytes()
    # and in this process, through the function, the same again
    inputs = rp.read_mcap(incident["path"])
    r = rp.replay(incident["cfg"], inputs.frames, inputs.joint_states,
                  [c["t_pub"] for c in inputs.reference])
    assert b"".join(topics.dumps(c) + b"\n" for c in r.commands) == out.read_bytes()


def test_a_difference_is_found_and_located(incident: dict, tmp_path: Path) -> None:
    ref = [json.loads(x) for x in incident["recorded"]]
    i = 250
    ref[i]["qd"][2] += 1e-6
    ref[i + 40]["mode"] = "stopping"
    path = tmp_path / "tampered.jsonl"
    path.write_text("".join(json.dumps(c) + "\n" for c in ref))
    p = _run(str(incident["path"]), "--compare", str(path), "--json")
    assert p.returncode == 1, p.stdout + p.stderr
    c = json.loads(p.stdout.strip().splitlines()[-1])["compare"]
    assert c["match"] is False
    assert c["first_divergence"]["tick"] == i
    assert c["first_divergence"]["t"] == ref[i]["t_pub"]
    assert c["max_abs_qd_diff"] == pytest.approx(1e-6, rel=1e-3)
    assert c["mode_mismatches"] == 1
    assert f"first divergence: tick {i} at t={ref[i]['t_pub']}" in p.stdout
    # within a tolerance above the change, only the mode differs
    p = _run(str(incident["path"]), "--compare", str(path), "--tolerance", "1e-5", "--json")
    assert p.returncode == 1
    c = json.loads(p.stdout.strip().splitlines()[-1])["compare"]
    assert c["first_divergence"]["tick"] == i + 40 and "mode" in c["first_divergence"]["what"]


def test_another_algorithm_diverges_from_the_recording(incident: dict) -> None:
    inputs = rp.read_mcap(incident["path"])
    ticks = [c["t_pub"] for c in inputs.reference]
    r = rp.replay(incident["cfg"], inputs.frames, inputs.joint_states, ticks, "vac")
    cmp = rp.compare(r.commands, inputs.reference)
    assert not cmp.ok and cmp.max_abs_qd_diff > 1e-3
    # the same algorithm as recorded: no difference at all
    r2 = rp.replay(incident["cfg"], inputs.frames, inputs.joint_states, ticks,
                   inputs.reference[0]["algorithm"])
    assert rp.compare(r2.commands, inputs.reference, 0.0).ok


def test_health_is_recomputed_from_the_frames(incident: dict) -> None:
    """A board's frames missing from the log (as after a cable fault) stop the arm in the
    replay, although the recorded joint states and ticks are unchanged."""
    inputs = rp.read_mcap(incident["path"])
    t_cut = 2.0
    frames = [m for m in inputs.frames
              if not (m.timestamp > t_cut and m.arbitration_id & 0xF == 5)]
    ticks = [c["t_pub"] for c in inputs.reference]
    r = rp.replay(incident["cfg"], frames, inputs.joint_states, ticks)
    after = [c for c in r.commands if c["t_pub"] > t_cut + 0.1]
    assert after and all(c["mode"] in ("stopping", "stopped") for c in after)
    assert all("board 5" in c["reason"] for c in after)
    assert after[-1]["mode"] == "stopped" and after[-1]["qd"] == [0.0] * 6
    # up to the cut the replay is the recording, command for command
    n = sum(1 for c in r.commands if c["t_pub"] <= t_cut)
    assert r.commands[:n] == inputs.reference[:n]


def test_malformed_joint_states_are_counted_not_fatal(incident: dict) -> None:
    inputs = rp.read_mcap(incident["path"])
    ticks = [c["t_pub"] for c in inputs.reference][:50]
    js = list(inputs.joint_states[:50])
    js[10] = (js[10][0], b"{broken")
    js[11] = (js[11][0], b'{"v":1,"seq":1,"t_pub":0.1,"t_meas":0.1,"q":[0],"qd":[0]}')
    r = rp.replay(incident["cfg"], inputs.frames, js, ticks)
    assert r.controller_malformed == {"state/joints": 2}
    assert len(r.commands) == 50


def _rewrite_recording(inputs: rp.ReplayInputs, directory: Path, offset: float) -> None:
    """The recording again, as ``proxgate record`` writes a long session: rotated files,
    the bus channel's name, times ``offset`` seconds later (wall-clock stamps)."""
    rec = mcap_io.McapRecorder(directory, "proxgate-ur10", max_seconds=1.0,
                               metadata={"robot": ROBOT},
                               attachments=[("config.yaml", "application/yaml",
                                             (inputs.config_text or "").encode())])
    events: list[tuple[float, int, Any]] = []
    for m in inputs.frames:
        events.append((m.timestamp + offset, 0, can.Message(
            timestamp=m.timestamp + offset, arbitration_id=m.arbitration_id, data=m.data,
            is_extended_id=False, dlc=m.dlc)))
    for key, items, fields in ((topics.joint_state(ROBOT), [json.loads(r) for _, r in
                                                             inputs.joint_states],
                                ("t_pub", "t_meas")),
                               (topics.joint_velocity_cmd(ROBOT), inputs.reference,
                                ("t_pub", "t_state"))):
        for msg in items:
            msg = {**msg, **{f: msg[f] + offset for f in fields}}
            events.append((msg["t_pub"], 1, (key, topics.dumps(msg))))
    events.sort(key=lambda e: (e[0], e[1]))
    for t, kind, ev in events:
        if kind == 0:
            rec.write_can(ev, "vcan0", int(round(t * 1e9)))
        else:
            rec.write_zenoh(ev[0], ev[1], int(round(t * 1e9)))
    assert len(rec.close()) >= 3


def test_rotated_and_wall_clock_recordings_replay(incident: dict, tmp_path: Path) -> None:
    inputs = rp.read_mcap(incident["path"])
    cfg = incident["cfg"]
    rotated = tmp_path / "rotated"
    _rewrite_recording(inputs, rotated, 0.0)
    back = rp.read_mcap(rotated, bus="vcan0")
    r = rp.replay(cfg, back.frames, back.joint_states, [c["t_pub"] for c in back.reference])
    assert rp.compare(r.commands, inputs.reference, 0.0).ok  # a directory: exactly the same
    # on the wall clock (epoch seconds) the times have ~0.2 us resolution: the commands
    # differ by rounding only, and every mode is the same
    epoch = tmp_path / "epoch"
    offset = 1_765_000_000.0
    _rewrite_recording(inputs, epoch, offset)
    back = rp.read_mcap(epoch)
    assert back.frames[0].timestamp > offset
    ticks = [c["t_pub"] for c in back.reference]
    r = rp.replay(cfg, back.frames, back.joint_states, ticks)
    c = rp.compare(r.commands, back.reference, 1e-3)
    assert c.ok and c.mode_mismatches == 0 and c.replayed == len(inputs.reference)
    r2 = rp.replay(cfg, back.frames, back.joint_states, ticks)
    assert r2.commands == r.commands


# ---------------------------------------------------------------------------
# python-can logs


def _write_can_log(frames: list[can.Message], path: Path) -> None:
    with can.Logger(str(path)) as w:
        for m in frames:
            w.on_message_received(m)


def test_candump_log_replays_to_the_same_commands(incident: dict, tmp_path: Path) -> None:
    inputs = rp.read_mcap(incident["path"])
    log = tmp_path / "bus.log"
    _write_can_log(inputs.frames, log)
    assert log.read_text().startswith("(0.001000) ")  # candump -L format
    js = tmp_path / "joints.jsonl"
    js.write_bytes(b"".join(raw + b"\n" for _, raw in inputs.joint_states))
    ref = tmp_path / "recorded.jsonl"
    stop = {**json.loads(incident["recorded"][-1]), "reason": "shutdown", "mode": "stopping"}
    ref.write_bytes(b"".join(c + b"\n" for c in incident["recorded"])
                    + topics.dumps(stop) + b"\n")  # the process' exit stop: not a tick
    conf = tmp_path / "robot.yaml"
    conf.write_text(inputs.config_text or "")
    out = tmp_path / "candump.jsonl"
    p = _run(str(log), "--config", str(conf), "--joint-state", str(js), "--compare",
             str(ref), "--out", str(out), "--json")
    assert p.returncode == 0, p.stdout + p.stderr
    c = json.loads(p.stdout.strip().splitlines()[-1])["compare"]
    assert c["match"] and c["replayed"] == len(incident["recorded"])
    assert _lines(out) == incident["recorded"]


def test_can_log_with_a_fixed_pose_ticks_at_the_config_rate(incident: dict) -> None:
    inputs = rp.read_mcap(incident["path"])
    frames = inputs.frames[:1200]  # about the first second
    cfg = incident["cfg"]
    ticks = rp.rate_ticks(frames, cfg.controller.rate_hz)
    dt = 1.0 / cfg.controller.rate_hz
    assert ticks[0] == frames[0].timestamp and ticks[-1] <= frames[-1].timestamp
    assert frames[-1].timestamp - ticks[-1] < dt
    assert all(abs(b - a - dt) < 1e-9 for a, b in zip(ticks, ticks[1:], strict=False))
    q = list(cfg.trajectory.waypoints[0])
    r = rp.replay(cfg, frames, rp.fixed_pose_states(q, ticks), ticks)
    assert [c["t_pub"] for c in r.commands] == ticks
    assert all(c["t_state"] == c["t_pub"] for c in r.commands)  # always a fresh state
    assert all(math.isfinite(v) for c in r.commands for v in c["qd"])
    # once the boards' given baselines are verified the controller runs
    assert r.commands[0]["mode"] == "stopped" and r.commands[-1]["mode"] == "run"


def test_blf_and_asc_logs_are_read(incident: dict, tmp_path: Path) -> None:
    frames = rp.read_mcap(incident["path"]).frames[:300]
    for ext in ("blf", "asc"):
        path = tmp_path / f"bus.{ext}"
        _write_can_log(frames, path)
        back = rp.read_can_log(path)
        assert [(m.arbitration_id, bytes(m.data)) for m in back] == \
            [(m.arbitration_id, bytes(m.data)) for m in frames]
        # these formats keep times relative to the first frame
        t0 = frames[0].timestamp
        assert all(abs((b.timestamp - back[0].timestamp) - (a.timestamp - t0)) < 2e-6
                   for a, b in zip(frames, back, strict=True))


def test_cli_with_fixed_pose_and_no_reference(incident: dict, tmp_path: Path) -> None:
    inputs = rp.read_mcap(incident["path"])
    log = tmp_path / "short.log"
    _write_can_log(inputs.frames[:600], log)
    conf = tmp_path / "robot.yaml"
    conf.write_text(inputs.config_text or "")
    p = _run(str(log), "--config", str(conf), "--q", "0.9,-1.4,2.2,-2.371,-1.571,0",
             "--json")
    assert p.returncode == 0, p.stdout + p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert s["compare"] is None and "no recorded commands to compare with" in p.stdout
    assert s["ticks"] == len(rp.rate_ticks(sorted(inputs.frames[:600],
                                                  key=lambda m: m.timestamp), 125.0))


# ---------------------------------------------------------------------------
# errors and help


def test_compare_counts_and_modes() -> None:
    def cmd(t: float, qd: float, mode: str = "run") -> dict:
        return {"t_pub": t, "qd": [qd] * 6, "mode": mode, "reason": ""}

    a = [cmd(i * 0.008, 0.1) for i in range(10)]
    assert rp.compare(a, a).ok
    b = [dict(c) for c in a]
    b[3] = cmd(0.024, 0.1 + 2e-9)
    c = rp.compare(a, b)
    assert not c.ok and c.first_divergence["tick"] == 3
    assert c.max_abs_qd_diff == pytest.approx(2e-9, rel=1e-3)
    assert rp.compare(a, b, tolerance=1e-8).ok
    c = rp.compare(a, a[:7])
    assert not c.ok and c.compared == 7 and c.first_divergence["tick"] == 7
    assert "10 commands replayed, 7 recorded" in c.first_divergence["what"]
    b = [dict(x) for x in a]
    b[5] = cmd(0.04, 0.1, "stopping")
    b[6] = cmd(0.048, 0.1, "stopped")
    c = rp.compare(a, b)
    assert c.mode_mismatches == 2 and c.first_divergence["tick"] == 5


def test_bad_inputs_exit_2_with_the_reason(incident: dict, tmp_path: Path) -> None:
    p = _run(str(tmp_path / "missing.mcap"))
    assert p.returncode == 2 and "no such file" in p.stderr
    log = tmp_path / "bus.log"
    _write_can_log(rp.read_mcap(incident["path"]).frames[:50], log)
    p = _run(str(log))
    assert p.returncode == 2 and "give --joint-state FILE or --q" in p.stderr
    p = _run(str(log), "--q", "1,2,3")
    assert p.returncode == 2 and "--q" in p.stderr and "6 comma-separated" in p.stderr
    bad = tmp_path / "joints.jsonl"
    bad.write_text('{"v":1,"seq":0,"t_pub":0.0,"q":[0,0,0,0,0,0],"qd":[0,0,0,0,0,0]}\n'
                   "not json\n")
    p = _run(str(log), "--joint-state", str(bad))
    assert p.returncode == 2 and f"{bad}: line 2: not JSON" in p.stderr
    empty = tmp_path / "empty.log"
    empty.write_text("")
    p = _run(str(empty), "--q", "0,0,0,0,0,0")
    assert p.returncode == 2 and "no CAN frames" in p.stderr
    garbage = tmp_path / "garbage.blf"
    garbage.write_bytes(b"\x00not a blf file" * 10)
    p = _run(str(garbage), "--q", "0,0,0,0,0,0")
    assert p.returncode == 2 and "cannot read the CAN log" in p.stderr


def test_a_killed_recording_keeps_its_config_and_bad_references_are_skipped(
        incident: dict, tmp_path: Path) -> None:
    data = incident["path"].read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[:len(data) // 2])  # the writer died: no summary, a partial chunk
    inputs = rp.read_mcap(cut)
    assert inputs.metadata["scenario"] == "static-metal"
    assert cfgmod.loads(inputs.config_text or "", incident["cfg"].path) == incident["cfg"]
    # recorded commands that cannot be a reference are counted and left out
    rec = mcap_io.McapRecorder(single_file=tmp_path / "odd.mcap", metadata={"robot": ROBOT})
    good = json.loads(incident["recorded"][0])
    key = topics.joint_velocity_cmd(ROBOT)
    for i, payload in enumerate([topics.dumps(good), b"{broken",
                                 topics.dumps({**good, "qd": [0.0] * 5}),
                                 topics.dumps({**good, "mode": "fly"}),
                                 topics.dumps({**good, "reason": "shutdown"})]):
        rec.write_zenoh(key, payload, 1000 + i)
    rec.close()
    odd = rp.read_mcap(tmp_path / "odd.mcap")
    assert odd.reference == [good] and odd.reference_skipped == 4


def test_help_is_complete() -> None:
    p = subprocess.run(proxgate_argv("replay", "--help"), capture_output=True, text=True,
                       timeout=60 * SLOWDOWN, cwd=REPO)
    assert p.returncode == 0
    for opt in ("--config", "--algorithm", "--joint-state", "--q", "--compare", "--tolerance",
                "--out", "--status-out", "--bus", "--json", "exit status", "candump", "MCAP"):
        assert opt in p.stdout, opt


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
