"""proxgate record and proxgate.mcap_io: what is recorded is what was sent, readable back.

- McapRecorder / readers (pure): channels, schemas, contents, rotation by size and time,
  truncated files, never overwriting; a hypothesis property over random traffic.
- `proxgate record` as a subprocess against a real router with publishers of several
  topics, stopped with SIGTERM, read back with mcap_io and with the plain mcap reader.
- CAN: python-can `virtual` bus in-process (recorded even while the router is away), and
  SocketCAN vcan0 in the VM (marker vcan).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
import zenoh
from conftest import SLOWDOWN, free_port
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from common import bus, topics
from common.config import ZenohConfig, load
from proxgate import mcap_io, record

ROBOT = "ur10"
T0 = 1_800_000_000_000_000_000  # ns


def check_schema(schema: dict, value) -> None:
    """The subset of JSON schema used by mcap_io: type, const, enum, required, properties,
    items, min/maxItems, additionalProperties (object form)."""
    types = schema.get("type")
    if types is not None:
        types = [types] if isinstance(types, str) else types
        py = {"object": dict, "array": list, "string": str, "boolean": bool,
              "null": type(None), "integer": int, "number": (int, float)}
        ok = any(isinstance(value, py[t]) and not (t in ("integer", "number") and
                                                    isinstance(value, bool)) for t in types)
        assert ok, f"{value!r} is not {types}"
    if "const" in schema:
        assert value == schema["const"]
    if "enum" in schema:
        assert value in schema["enum"], f"{value!r} not in {schema['enum']}"
    if isinstance(value, dict):
        for k in schema.get("required", []):
            assert k in value, f"missing {k}"
        for k, sub in schema.get("properties", {}).items():
            if k in value:
                check_schema(sub, value[k])
        extra = schema.get("additionalProperties")
        if isinstance(extra, dict):
            for k, v in value.items():
                if k not in schema.get("properties", {}):
                    check_schema(extra, v)
    if isinstance(value, list):
        assert len(value) >= schema.get("minItems", 0)
        assert len(value) <= schema.get("maxItems", len(value))
        if "items" in schema:
            for x in value:
                check_schema(schema["items"], x)


def proximity(board: int, seq: int, t: float) -> dict:
    return {"v": 1, "seq": seq, "t_pub": t, "board": board, "t_rx": t - 0.001,
            "counter": seq % 16, "distance_mm": 120.5 if seq % 2 else None,
            "material": "human" if seq % 2 else "none", "approach_speed_mm_s": 3.0,
            "cap_ff": 12.5, "ind_shift_ppm": 0.0, "sensor_flags": [], "health": "ok"}


def health(board: int, seq: int, t: float) -> dict:
    return {"v": 1, "seq": seq, "t_pub": t, "board": board, "state": "ok", "reason": "",
            "since": t, "t_last_frame": t, "board_state": "operational",
            "fw_version": "1.0", "temperature_c": 31.0, "board_errors": 0}


def joints(seq: int, t: float) -> dict:
    return {"v": 1, "seq": seq, "t_pub": t, "t_meas": t, "q": [0.1] * 6, "qd": [0.0] * 6,
            "source": "pybullet"}


def command(seq: int, t: float) -> dict:
    return {"v": 1, "seq": seq, "t_pub": t, "qd": [0.01 * seq] * 6, "algorithm": "vac",
            "mode": "run", "reason": "", "t_state": t}


def status(seq: int, t: float) -> dict:
    return {"v": 1, "seq": seq, "t_pub": t, "mode": "run", "tank_energy_j": 1.0}


def frame(i: int, t: float) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=0x100 + i % 11, is_extended_id=i % 5 == 0,
                       data=bytes((i + k) % 256 for k in range(i % 9)), is_rx=True)


def same_frame(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id == b.arbitration_id and bytes(a.data) == bytes(b.data)
            and a.dlc == b.dlc and a.is_extended_id == b.is_extended_id
            and a.is_remote_frame == b.is_remote_frame and a.is_error_frame == b.is_error_frame
            and abs(a.timestamp - b.timestamp) < 1e-6)


# ---------------------------------------------------------------------------
# pure writer / reader


def test_round_trip_channels_schemas_and_contents(tmp_path):
    rec = mcap_io.McapRecorder(tmp_path, "t", metadata={"robot": ROBOT},
                               attachments=[("config.yaml", "application/yaml", b"robot: ur10")])
    sent: list[tuple[str, bytes]] = []
    frames = []
    for i in range(50):
        t = T0 + i * 10_000_000
        for key, msg in ((topics.proximity(ROBOT, 1 + i % 3), proximity(1 + i % 3, i, t / 1e9)),
                         (topics.health(ROBOT, 2), health(2, i, t / 1e9)),
                         (topics.joint_state(ROBOT), joints(i, t / 1e9)),
                         (topics.joint_velocity_cmd(ROBOT), command(i, t / 1e9))):
            data = topics.dumps(msg)
            rec.write_zenoh(key, data, t)
            sent.append((key, data))
        f = frame(i, t / 1e9 + 0.0005)
        rec.write_can(f, "vcan0")
        frames.append(f)
    rec.write_zenoh(topics.key(ROBOT, "junk"), b"\xff\xfe not json", T0 + 10**9)
    rec.write_liveliness(topics.alive(ROBOT, "gateway"), True, T0)
    rec.write_liveliness(topics.alive(ROBOT, "gateway"), False, T0 + 2 * 10**9)
    files = rec.close()
    assert len(files) == 1 and files[0].name.startswith("t-20270115T") \
        and files[0].name.endswith("-0000.mcap")
    assert rec.raw_payloads == 1

    # the plain mcap reader sees channels with JSON schemas, the config attachment and metadata
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = {c.topic: c for c in summary.channels.values() if c.message_encoding == "json"}
        schemas = summary.schemas
        assert set(chans) == {topics.proximity(ROBOT, b) for b in (1, 2, 3)} | {
            topics.health(ROBOT, 2), topics.joint_state(ROBOT),
            topics.joint_velocity_cmd(ROBOT), "can/vcan0", topics.key(ROBOT, "alive")}
        assert schemas[chans[topics.proximity(ROBOT, 1)].schema_id].name == \
            "proxgate.proximity.v1"
        assert schemas[chans["can/vcan0"].schema_id].name == "proxgate.CanFrame"
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        counts = summary.statistics.channel_message_counts
        by_topic = {c.topic: counts[c.id] for c in summary.channels.values()}
        assert by_topic[topics.joint_velocity_cmd(ROBOT)] == 50
        assert by_topic["can/vcan0"] == 50
        raw = [c for c in summary.channels.values() if c.message_encoding != "json"]
        assert [(c.topic, c.schema_id) for c in raw] == [(topics.key(ROBOT, "junk"), 0)]
        f.seek(0)
        atts = list(make_reader(f).iter_attachments())
        assert [(a.name, a.data) for a in atts] == [("config.yaml", b"robot: ur10")]
        f.seek(0)
        meta = list(make_reader(f).iter_metadata())
        assert meta[0].name == "proxgate" and meta[0].metadata["robot"] == ROBOT
        # every JSON message validates against its channel's schema
        f.seek(0)
        for schema, _, message in make_reader(f).iter_messages():
            if schema is not None:
                check_schema(json.loads(schema.data), json.loads(message.data))

    got = [(r.key, r.payload) for r in mcap_io.iter_zenoh_messages(tmp_path)]
    assert got[:-1] == sent and got[-1] == (topics.key(ROBOT, "junk"), b"\xff\xfe not json")
    z = next(mcap_io.iter_zenoh_messages(tmp_path, topics.joint_state(ROBOT)))
    assert z.json()["seq"] == 0 and z.publish_time == pytest.approx(T0 / 1e9)
    back = list(mcap_io.iter_can_frames(tmp_path))
    assert len(back) == 50 and all(same_frame(a, b) for a, b in zip(frames, back, strict=True))
    assert list(mcap_io.iter_can_frames(tmp_path, bus="can1")) == []
    assert [(k, a) for _, k, a in mcap_io.iter_liveliness(tmp_path)] == [
        (topics.alive(ROBOT, "gateway"), True), (topics.alive(ROBOT, "gateway"), False)]


def test_rotation_by_size_keeps_every_message_and_each_file_standalone(tmp_path):
    limit = 16 * 1024
    rec = mcap_io.McapRecorder(tmp_path, "s", max_bytes=limit)
    sent = []
    for i in range(3000):
        t = T0 + i * 1_000_000
        key = topics.proximity(ROBOT, 1 + i % 11)
        data = topics.dumps(proximity(1 + i % 11, i, t / 1e9))
        rec.write_zenoh(key, data, t)
        sent.append((key, data))
        if i % 3 == 0:
            rec.write_can(frame(i, t / 1e9), "can0")
    files = rec.close()
    assert len(files) >= 4
    assert [f.name[-10:] for f in files] == [f"-{i:04d}.mcap" for i in range(len(files))]
    for f in files:
        assert f.stat().st_size <= limit, (f, f.stat().st_size)
        with open(f, "rb") as fh:  # each file has the schemas of its own channels
            for schema, channel, _ in make_reader(fh).iter_messages():
                assert schema is not None and channel.schema_id == schema.id
    assert [(r.key, r.payload) for r in mcap_io.iter_zenoh_messages(tmp_path)] == sent
    assert len(list(mcap_io.iter_can_frames(files))) == 1000


def test_rotation_by_time(tmp_path):
    rec = mcap_io.McapRecorder(tmp_path, "tt", max_seconds=1.0)
    for i in range(36):  # 3.5 s of messages every 0.1 s
        rec.write_zenoh(topics.joint_state(ROBOT), topics.dumps(joints(i, 0.0)),
                        T0 + i * 100_000_000)
    files = rec.close()
    assert len(files) == 4
    spans = []
    for f in files:
        times = [r.log_time_ns for r in mcap_io.iter_records(f)]
        spans.append((len(times), (times[-1] - times[0]) / 1e9))
    assert [n for n, _ in spans] == [10, 10, 10, 6]
    assert all(span < 1.0 for _, span in spans)
    # the start stamp in each name is its first message's time
    assert files[1].name == f"tt-{mcap_io.utc_stamp(T0 + 10**9)}-0001.mcap"


def test_killed_writer_file_is_read_up_to_the_last_flush(tmp_path):
    rec = mcap_io.McapRecorder(tmp_path, "k")
    for i in range(100):
        rec.write_zenoh(topics.joint_state(ROBOT), topics.dumps(joints(i, 0.0)), T0 + i)
    rec.flush()
    for i in range(100, 120):  # still in the open chunk when the process "dies"
        rec.write_zenoh(topics.joint_state(ROBOT), topics.dumps(joints(i, 0.0)), T0 + i)
    path = rec.current_file
    copy = tmp_path / "crashed" / "k.mcap"
    copy.parent.mkdir()
    copy.write_bytes(path.read_bytes())  # the file as a SIGKILL would leave it
    rec.close()
    seqs = [r.json()["seq"] for r in mcap_io.iter_zenoh_messages(copy)]
    assert seqs == list(range(100))
    assert [r.json()["seq"] for r in mcap_io.iter_zenoh_messages(path)] == list(range(120))


def test_never_overwrites_and_rejects_bad_options(tmp_path):
    out = tmp_path / "one.mcap"
    out.write_bytes(b"precious")
    rec = mcap_io.McapRecorder(single_file=out)
    with pytest.raises(FileExistsError):
        rec.write_zenoh(topics.joint_state(ROBOT), b"{}", T0)
    assert out.read_bytes() == b"precious"
    with pytest.raises(ValueError):
        mcap_io.McapRecorder(single_file=out, max_bytes=1 << 20)
    with pytest.raises(ValueError):
        mcap_io.McapRecorder(tmp_path, max_bytes=100)
    with pytest.raises(ValueError):
        mcap_io.McapRecorder(tmp_path, compression="brotli")


def test_key_matches():
    m = mcap_io.key_matches
    assert m("proxgate/**", "proxgate/ur10/proximity/3")
    assert m("proxgate/*/proximity/*", "proxgate/ur10/proximity/3")
    assert not m("proxgate/*/proximity/*", "proxgate/ur10/health/3")
    assert m("can/**", "can/vcan0") and m("a/**/b", "a/b") and m("a/**/b", "a/x/y/b")
    assert not m("a/*", "a/b/c") and not m("a/*", "a")


traffic = st.lists(st.tuples(
    st.sampled_from([topics.proximity(ROBOT, 1), topics.health(ROBOT, 4),
                     topics.controller_status(ROBOT), "can"]),
    st.integers(0, 50_000_000),  # gap to the previous message [ns]
    st.binary(min_size=0, max_size=200)), min_size=1, max_size=300)


@settings(max_examples=40, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(traffic, st.sampled_from([4096, 6000, 20000, None]), st.sampled_from([None, 0.3, 2.0]))
def test_property_everything_written_is_read_back_in_order(tmp_path_factory, msgs, max_bytes,
                                                            max_seconds):
    d = tmp_path_factory.mktemp("prop")
    rec = mcap_io.McapRecorder(d, "p", max_bytes=max_bytes, max_seconds=max_seconds)
    t = T0
    expect_z, expect_c = [], []
    for i, (key, gap, blob) in enumerate(msgs):
        t += gap
        if key == "can":
            f = can.Message(timestamp=t / 1e9, arbitration_id=i % 0x800, data=blob[:8])
            rec.write_can(f, "c", t)
            expect_c.append((f.arbitration_id, bytes(f.data)))
        else:
            payload = json.dumps({"v": 1, "seq": i, "t_pub": t / 1e9, "b": blob.hex()}).encode() \
                if i % 4 else blob  # some payloads are arbitrary bytes, kept raw
            rec.write_zenoh(key, payload, t)
            expect_z.append((key, payload))
    files = rec.close()
    if max_bytes:
        assert all(f.stat().st_size <= max_bytes for f in files
                   if len(list(mcap_io.iter_records(f))) > 1)
    if max_seconds:
        for f in files:
            ts = [r.log_time_ns for r in mcap_io.iter_records(f)]
            assert ts[-1] - ts[0] < max_seconds * 1e9
    assert [(z.key, z.payload) for z in mcap_io.iter_zenoh_messages(d)] == expect_z
    assert [(c.arbitration_id, bytes(c.data)) for c in mcap_io.iter_can_frames(d)] == expect_c


# ---------------------------------------------------------------------------
# the real process


def wait_alive(session: zenoh.Session, process: str, timeout: float = 20.0) -> None:
    seen = threading.Event()

    def cb(s: zenoh.Sample) -> None:
        if str(s.key_expr) == topics.alive(ROBOT, process) and s.kind == zenoh.SampleKind.PUT:
            seen.set()
    sub = session.liveliness().declare_subscriber(topics.alive(ROBOT, "*"), cb, history=True)
    try:
        assert seen.wait(timeout), f"{process} never declared its liveliness token"
    finally:
        sub.undeclare()


def test_record_process_sigterm_rotation_and_contents(router, tmp_path):
    out = tmp_path / "rec"
    proc = subprocess.Popen(
        [sys.executable, "-m", "proxgate.cli", "record", "--router", router, "-d", str(out),
         "--max-bytes", "32k", "--name", "cell"], stderr=subprocess.PIPE, text=True)
    try:
        with bus.open_session(ZenohConfig(router=router)) as s:
            wait_alive(s, "record")
            token = s.liveliness().declare_token(topics.alive(ROBOT, "gateway"))
            sent: dict[str, list[bytes]] = {}

            def put(key: str, msg: dict) -> None:
                data = topics.dumps(msg)
                s.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
                sent.setdefault(key, []).append(data)
            for i in range(400):
                t = time.time()
                put(topics.proximity(ROBOT, 1 + i % 11), proximity(1 + i % 11, i // 11, t))
                put(topics.joint_state(ROBOT), joints(i, t))
                put(topics.joint_velocity_cmd(ROBOT), command(i, t))
                put(topics.controller_status(ROBOT), status(i, t))
                if i % 100 == 0:
                    put(topics.health(ROBOT, 1 + i // 100), health(1 + i // 100, 0, t))
                    time.sleep(0.02)
            s.put(topics.key(ROBOT, "junk"), b"\x00\x01 not json")
            s.put("other/ur10/state", b"{}")  # outside proxgate/<robot>/**: not recorded
            time.sleep(0.5)
            token.undeclare()
            time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    files = sorted(out.glob("cell-*.mcap"))
    assert len(files) >= 2, (files, err)
    assert all(f.stat().st_size <= 32 * 1024 for f in files)
    summary = mcap_io.summarize(out)
    n_sent = sum(len(v) for v in sent.values())
    assert summary["topics"][topics.joint_velocity_cmd(ROBOT)]["schema"] == \
        "proxgate.cmd.joint_velocity.v1"
    assert summary["topics"][topics.controller_status(ROBOT)]["schema"] == \
        "proxgate.controller.status.v1"
    assert summary["topics"][topics.key(ROBOT, "junk")]["encodings"] == \
        ["application/octet-stream"]
    assert "other/ur10/state" not in summary["topics"]
    got: dict[str, list[bytes]] = {}
    for r in mcap_io.iter_zenoh_messages(out):
        if r.encoding == "json":
            got.setdefault(r.key, []).append(r.payload)
    assert sum(len(v) for v in got.values()) == n_sent
    # per key, every payload arrived once, byte for byte, in order
    assert got == sent
    alive = [(k.rsplit("/", 1)[1], a) for _, k, a in mcap_io.iter_liveliness(out)]
    assert ("gateway", True) in alive and ("gateway", False) in alive
    assert alive.index(("gateway", True)) < alive.index(("gateway", False))
    # the recorder's closing report counts what it wrote
    assert f"proxgate record: {summary['messages']} messages in {len(files)} file(s)" in err


def _record_args(tmp_path: Path, router_ep: str, can_spec: str, **kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    record.add_arguments(p)
    argv = ["--router", router_ep, "--can", can_spec, "-d", str(tmp_path), "--name", "can",
            "--flush-seconds", "0.2"]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return p.parse_args(argv)


def test_can_frames_recorded_in_process_even_before_the_router_is_up(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    chan = f"rec-{port}"
    args = _record_args(tmp_path, ep, f"virtual:{chan}")
    cfg = load(None, {"zenoh": {"router": ep}, "can": {"interface": "virtual",
                                                        "channel": chan}})
    stop = threading.Event()
    result: list[int] = []
    th = threading.Thread(target=lambda: result.append(record.record(cfg, args, stop)))
    th.start()
    sender = can.Bus(interface="virtual", channel=chan)
    router_session = None
    try:
        time.sleep(0.5)  # the recorder's CAN reader is up; no router exists yet
        sent = []
        for i in range(200):
            f = frame(i, time.time())
            sender.send(f)
            sent.append(f)
        rc = zenoh.Config()
        rc.insert_json5("mode", '"router"')
        rc.insert_json5("scouting/multicast/enabled", "false")
        rc.insert_json5("listen/endpoints", json.dumps([ep]))
        router_session = zenoh.open(rc)
        with bus.open_session(ZenohConfig(router=ep)) as s:
            wait_alive(s, "record")
            s.put(topics.joint_state(ROBOT), topics.dumps(joints(0, time.time())))
            for i in range(200, 300):
                f = frame(i, time.time())
                sender.send(f)
                sent.append(f)
            time.sleep(0.5)
    finally:
        stop.set()
        th.join(20)
        sender.shutdown()
        if router_session is not None:
            router_session.close()
    assert result == [0]
    back = list(mcap_io.iter_can_frames(tmp_path, bus=chan))
    assert len(back) == 300
    # python-can's virtual bus stamps on receive; identity and contents are the frames sent
    assert [(b.arbitration_id, bytes(b.data), b.is_extended_id) for b in back] == \
        [(f.arbitration_id, bytes(f.data), f.is_extended_id) for f in sent]
    assert [z.key for z in mcap_io.iter_zenoh_messages(tmp_path)] == [topics.joint_state(ROBOT)]


def test_record_cli_rejects_output_with_rotation(tmp_path):
    r = subprocess.run([sys.executable, "-m", "proxgate.cli", "record", "-o",
                        str(tmp_path / "x.mcap"), "--max-seconds", "5"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "--output" in r.stderr
    r = subprocess.run([sys.executable, "-m", "proxgate.cli", "record", "--max-bytes", "12"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "4096" in r.stderr
    (tmp_path / "kept.mcap").write_bytes(b"an earlier recording")
    r = subprocess.run([sys.executable, "-m", "proxgate.cli", "record", "-o",
                        str(tmp_path / "kept.mcap")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "never overwritten" in r.stderr
    assert (tmp_path / "kept.mcap").read_bytes() == b"an earlier recording"


@pytest.mark.vcan
def test_record_socketcan_vcan0(router, tmp_path):
    out = tmp_path / "vcan"
    proc = subprocess.Popen(
        [sys.executable, "-m", "proxgate.cli", "record", "--router", router, "--can",
         "socketcan:vcan0", "-d", str(out)], stderr=subprocess.PIPE, text=True)
    sender = can.Bus(interface="socketcan", channel="vcan0")
    try:
        with bus.open_session(ZenohConfig(router=router)) as s:
            wait_alive(s, "record", timeout=20 * SLOWDOWN)
        t0 = time.time()
        sent = [frame(i, 0.0) for i in range(100)]
        for f in sent:
            sender.send(f)
            time.sleep(0.001)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        sender.shutdown()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    back = list(mcap_io.iter_can_frames(out, bus="vcan0"))
    assert [(b.arbitration_id, bytes(b.data)) for b in back] == \
        [(f.arbitration_id, bytes(f.data)) for f in sent]
    # kernel receive timestamps on the epoch, in order
    assert all(t0 - 1 <= b.timestamp <= time.time() for b in back)
    assert [b.timestamp for b in back] == sorted(b.timestamp for b in back)


def test_the_real_stacks_payloads_match_the_recorded_schemas_and_the_monitor():
    """Every payload the real cores publish (gateway, controller, robot, in the lock-step
    simulation) validates against its recorded JSON schema and is accepted by the
    monitor, which sees all eleven boards, the controller and the arm."""
    from proxgate.monitor import MonitorState
    from proxgate.sim.lockstep import LockstepStack
    from robot_iface.world import load_scenario, scenario_config

    scenario = load_scenario("static-metal")
    cfg = scenario_config(scenario)
    tapped: list[tuple[str, bytes, float]] = []

    class Tap(LockstepStack):
        def _deliver_raw(self, outputs, t):
            tapped.extend((key, raw, t) for key, raw in outputs)
            super()._deliver_raw(outputs, t)

    stack = Tap(cfg, scenario)
    try:
        for _ in range(int(1.0 * cfg.controller.rate_hz)):
            stack.step()
            t = stack.t
            tapped.append((topics.joint_state(cfg.robot),
                           topics.dumps(stack.arm.joint_state(t)), t))
            tapped.append((topics.joint_velocity_cmd(cfg.robot),
                           topics.dumps(stack.last_cmd), t))
            tapped.append((topics.controller_status(cfg.robot),
                           topics.dumps(stack.last_status), t))
            tapped.append((topics.world_truth(cfg.robot), topics.dumps(stack.last_truth), t))
    finally:
        stack.close()
    kinds = {mcap_io.topic_kind(k) for k, _, _ in tapped}
    assert {"proximity", "health", "state/joints", "cmd/joint_velocity",
            "controller/status", "world/truth"} <= kinds
    mon = MonitorState.from_config(cfg)
    for key, raw, t in tapped:
        _, schema = mcap_io.schema_for_key(key)
        check_schema(schema, json.loads(raw))
        assert mon.ingest(key, raw, t), (key, mon.last_malformed)
    snap = mon.snapshot(tapped[-1][2])
    assert snap["malformed"]["total"] == 0
    assert all(b["seen"] for b in snap["boards"].values()) and len(snap["boards"]) == 11
    assert snap["controller"]["mode"] in ("run", "stopping", "stopped")
    assert snap["controller"]["tank_energy_j"] is not None
    assert len(snap["robot"]["qd"]) == 6 and not snap["robot"]["stale"]
