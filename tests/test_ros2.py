"""``proxgate ros2``: proxgate's topics in rmw_zenoh's format (docs/ros2.md).

The expected strings are written from ros2/rmw_zenoh (docs/design.md and
rmw_zenoh_cpp/src/detail/: liveliness_utils.cpp, attachment_helpers.cpp, qos.cpp), not
produced by the code under test; payloads are decoded by rosbags; and a third-party
implementation of rmw_zenoh's format (zenoh-ros2-sdk) subscribes to the running bridge.
"""

from __future__ import annotations

import json
import math
import os
import struct
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import SLOWDOWN, proxgate_argv

from common import config, topics
from proxgate import ros2

MSGS = Path(__file__).parent / "data" / "ros2_msgs"  # upstream .msg files (common_interfaces)
# std_msgs/msg/String's RIHS01 hash as rmw_zenoh's examples print it
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
ZID = "aac3178e146ba6f1fc6e6a4085e77f21"


def test_data_keyexpr_is_rmw_zenohs() -> None:
    ts = ros2.typestore()
    assert ts.hash_rihs01("std_msgs/msg/String") == STRING_HASH
    assert ros2.topic_keyexpr(0, "/chatter", "std_msgs/msg/String", STRING_HASH) == \
        f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    # leading and trailing '/' stripped, inner ones kept (liveliness_utils.cpp strip_slashes)
    assert ros2.topic_keyexpr(7, "/proxgate/proximity/upper_arm_px", "sensor_msgs/msg/Range",
                              "RIHS01_x") == \
        "7/proxgate/proximity/upper_arm_px/sensor_msgs::msg::dds_::Range_/RIHS01_x"


def test_liveliness_tokens_are_rmw_zenohs() -> None:
    assert ros2.node_token(0, ZID, 0, "/", "listener") == \
        f"@ros2_lv/0/{ZID}/0/0/NN/%/%/listener"
    assert ros2.node_token(3, ZID, 0, "/cell1/arm", "proxgate") == \
        f"@ros2_lv/3/{ZID}/0/0/NN/%/%cell1%arm/proxgate"
    # a reliable, volatile, keep-last-10 publisher (rclcpp's default QoS): only the depth
    # differs from rmw_zenoh's defaults (reliable, volatile, keep last 42, infinite, auto)
    assert ros2.publisher_token(0, ZID, 0, 10, "/", "talker", "/chatter",
                                "std_msgs/msg/String", STRING_HASH, ros2.Qos()) == \
        (f"@ros2_lv/0/{ZID}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
         f"{STRING_HASH}/::,10:,:,:,,")
    # best effort, transient local, keep all: rmw enum values 2, 1, 2
    assert ros2.qos_keyexpr(ros2.Qos(reliability=2, durability=1, history=2, depth=42)) == \
        "2:1:2,:,:,:,,"


def test_attachment_layout() -> None:
    gid = bytes(range(16))
    att = ros2.attachment(5, 1_700_000_000_123_456_789, gid)
    # int64 LE sequence number, int64 LE source timestamp [ns], VLE length 16, 16 bytes
    assert att == (b"\x05\x00\x00\x00\x00\x00\x00\x00"
                   + (1_700_000_000_123_456_789).to_bytes(8, "little") + b"\x10" + gid)
    with pytest.raises(ValueError):
        ros2.attachment(1, 1, b"short")


def _cfg(**ros2_kw: Any) -> config.Config:
    return config.loads(
        Path(config.__file__).parent.parent.joinpath("configs/default.yaml").read_text()
        + "\nros2: " + repr({"enabled": True, **ros2_kw}).replace("'", '"') + "\n")


def _decode(ts: Any, items: list[tuple[str, str, Any]]) -> list[tuple[str, str, Any]]:
    """Serialize with rosbags and decode the CDR back: what a ROS 2 subscriber gets."""
    out = []
    for topic, ros_type, m in items:
        raw = bytes(ts.serialize_cdr(m, ros_type))
        assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little endian, rmw_zenoh's encapsulation
        out.append((topic, ros_type, ts.deserialize_cdr(raw, ros_type)))
    return out


def test_translator_range_follows_rep117() -> None:
    cfg = _cfg()
    tr = ros2.Translator(cfg)
    b = cfg.boards[2]
    base = {"v": 1, "seq": 1, "t_pub": 100.5, "board": b.id, "t_rx": 100.25,
            "material": "human", "health": "ok"}
    [(topic, typ, m)] = _decode(tr.ts, tr.on(f"proximity/{b.id}",
                                             {**base, "distance_mm": 84.21}, 0.0))
    assert (topic, typ) == (f"/proximity/{b.name}", "sensor_msgs/msg/Range")
    assert m.header.frame_id == b.name
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (100, 250_000_000)
    assert m.range == pytest.approx(0.08421, rel=1e-6)
    assert m.max_range == pytest.approx(0.2) and m.min_range == 0.0
    assert m.field_of_view == pytest.approx(math.radians(90))  # the 45 deg half-angle cone
    [(_, _, far)] = _decode(tr.ts, tr.on(f"proximity/{b.id}",
                                         {**base, "distance_mm": None, "material": "none"},
                                         0.0))
    assert far.range == math.inf  # REP 117: nothing within range
    [(_, _, bad)] = _decode(tr.ts, tr.on(f"proximity/{b.id}",
                                         {**base, "distance_mm": 0.0, "health": "stale"}, 0.0))
    assert math.isnan(bad.range)  # REP 117: not a valid reading
    assert tr.on("proximity/99", {**base, "board": 99, "distance_mm": 5.0}, 0.0) == []
    assert tr.on(f"proximity/{b.id}", {**base, "distance_mm": "near"}, 0.0) == []
    assert tr.malformed == {"proximity/99": 1, f"proximity/{b.id}": 1}


def test_translator_joints_command_controller_and_diagnostics() -> None:
    cfg = _cfg(namespace="/cell1")
    tr = ros2.Translator(cfg)
    q = [0.1, -1.9, 1.9, -1.5, -1.571, 0.2]
    [(t, _, js)] = _decode(tr.ts, tr.on("state/joints", {
        "v": 1, "seq": 0, "t_pub": 5.0, "t_meas": 5.0, "q": q, "qd": [0.0] * 6,
        "source": "pybullet", "tau": [1.0] * 6}, 5.0))
    assert t == "/cell1/joint_states"
    assert list(js.name) == ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                             "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
    assert list(js.position) == q and list(js.effort) == [1.0] * 6
    [(t, _, cmd)] = _decode(tr.ts, tr.on("cmd/joint_velocity", {
        "v": 1, "seq": 0, "t_pub": 5.0, "qd": [0.01] * 6, "mode": "run"}, 5.0))
    assert t == "/cell1/joint_velocity_cmd" and list(cmd.data) == [0.01] * 6
    status = {"v": 1, "seq": 0, "t_pub": 5.0, "mode": "run", "reason": "",
              "tank_energy_j": 1.25, "stiffness_n_m": 800.0, "damping_ns_m": 178.9,
              "qp_active": ["obstacle:3", "joint:1"], "v_allowed_m_s": 0.15}
    out = dict((t, m) for t, _, m in _decode(tr.ts, tr.on("controller/status", status, 5.0)))
    kv = {v.key: v.value for v in out["/cell1/controller/state"].values}
    assert kv["tank_energy_j"] == "1.25" and kv["qp_active"] == "obstacle:3,joint:1"
    assert out["/cell1/controller/state"].level == ros2.OK
    # 0.15 m/s allowed of the trajectory's 0.3 m/s
    assert out["/cell1/speed_scaling_factor"].data == pytest.approx(0.5)
    tr.on("health/1", {"v": 1, "seq": 0, "t_pub": 5.0, "board": 1, "state": "lost",
                       "reason": "no_heartbeat"}, 5.0)
    tr.on("health/2", {"v": 1, "seq": 0, "t_pub": 5.0, "board": 2, "state": "ok",
                       "reason": ""}, 5.0)
    [(t, _, diag)] = _decode(tr.ts, tr.diagnostics(6.0))
    assert t == "/diagnostics"  # absolute: the ROS convention, whatever the namespace
    levels = {s.name: s.level for s in diag.status}
    assert len(diag.status) == len(cfg.boards) + 2
    assert levels[f"proxgate: board 1 ({cfg.boards[0].name})"] == ros2.ERROR
    assert levels[f"proxgate: board 2 ({cfg.boards[1].name})"] == ros2.OK
    assert levels[f"proxgate: board 3 ({cfg.boards[2].name})"] == ros2.STALE  # none yet
    assert levels["proxgate: gateway"] == ros2.STALE
    assert levels["proxgate: controller"] == ros2.OK
    # a board silent for longer than 3 s is stale, whatever it last said
    [(_, _, later)] = _decode(tr.ts, tr.diagnostics(9.5))
    assert {s.name: s.level for s in later.status}[
        f"proxgate: board 2 ({cfg.boards[1].name})"] == ros2.STALE


def test_config_ros2_section() -> None:
    cfg = _cfg(domain_id=42, namespace="/a/b", topics=["range", "diagnostics"])
    assert (cfg.ros2.domain_id, cfg.ros2.namespace) == (42, "/a/b")
    assert {o.group for o in ros2.outputs(cfg)} == {"range", "diagnostics"}
    assert config.load(None).ros2.enabled is False
    for bad, key in (({"domain_id": 300}, "ros2.domain_id"),
                     ({"namespace": "a/"}, "ros2.namespace"),
                     ({"topics": ["tf"]}, "ros2.topics[0]"),
                     ({"node_name": "9x"}, "ros2.node_name")):
        with pytest.raises(config.ConfigError, match=key.replace("[", r"\[")):
            _cfg(**bad)


# ---------------------------------------------------------------------------
# the running bridge


def _publish_stack(s: zenoh.Session, robot: str, boards: list[int], seq: int) -> None:
    t = time.time()
    for b in boards:
        s.put(topics.proximity(robot, b), topics.dumps({
            "v": 1, "seq": seq, "t_pub": t, "board": b, "t_rx": t, "counter": seq % 16,
            "distance_mm": 50.0 + b, "material": "metal", "material_confirmed": True,
            "approach_speed_mm_s": 0.0, "cap_ff": 0.0, "ind_shift_ppm": -300.0,
            "sensor_flags": [], "health": "ok"}))
        s.put(topics.health(robot, b), topics.dumps({
            "v": 1, "seq": seq, "t_pub": t, "board": b, "state": "ok", "reason": ""}))
    s.put(topics.joint_state(robot), topics.dumps({
        "v": 1, "seq": seq, "t_pub": t, "t_meas": t, "q": [0.1 * seq % 1.0] * 6,
        "qd": [0.0] * 6, "source": "pybullet"}))


def _start_bridge(procs: Any, router: str, tmp_path: Path) -> Any:
    p = procs.start("ros2", proxgate_argv("ros2", "--router", router, "--enable"))
    p.wait_for(r"proxgate ros2: node /proxgate", timeout=30 * SLOWDOWN)
    return p


def test_bridge_on_zenoh_tokens_attachment_payload(procs: Any, router: str,
                                                   tmp_path: Path) -> None:
    """A plain zenoh client checks what rmw_zenoh_cpp's subscriber needs of each sample."""
    from common import bus
    from common.config import ZenohConfig

    cfg = config.load(None)
    ts = ros2.typestore()
    s = bus.open_session(ZenohConfig(router=router))
    got: list[tuple[str, bytes, bytes | None]] = []
    sub = s.declare_subscriber("0/**", lambda x: got.append(
        (str(x.key_expr), x.payload.to_bytes(),
         x.attachment.to_bytes() if x.attachment is not None else None)))
    try:
        _start_bridge(procs, router, tmp_path)
        b = cfg.boards[0]
        h = ts.hash_rihs01("sensor_msgs/msg/Range")
        tokens = []
        deadline = time.monotonic() + 20 * SLOWDOWN
        while time.monotonic() < deadline:
            tokens = [str(r.ok.key_expr) for r in s.liveliness().get("@ros2_lv/0/**",
                                                                     timeout=2.0) if r.ok]
            if len(tokens) >= len(cfg.boards) + 6:
                break
            time.sleep(0.2)
        node = [t for t in tokens if "/NN/" in t]
        assert len(node) == 1 and node[0].endswith("/0/0/NN/%/%/proxgate")
        zid = node[0].split("/")[2]
        assert f"@ros2_lv/0/{zid}/0/1/MP/%/%/proxgate/%proximity%{b.name}/" \
            f"sensor_msgs::msg::dds_::Range_/{h}/::,10:,:,:,," in tokens
        for seq in range(int(200 * SLOWDOWN)):
            _publish_stack(s, cfg.robot, [b.id], seq)
            time.sleep(0.05)
            if sum("DiagnosticArray" in k for k, _, _ in got) >= 2 and \
                    sum("Range" in k for k, _, _ in got) >= 5:
                break
        ranges = [(p, a) for k, p, a in got
                  if k == f"0/proximity/{b.name}/sensor_msgs::msg::dds_::Range_/{h}"]
        assert ranges, sorted({k for k, _, _ in got})
        seqs = []
        for payload, att in ranges:
            assert att is not None and len(att) == 33 and att[16] == 16
            seq, t_ns = struct.unpack_from("<qq", att)
            assert abs(t_ns / 1e9 - time.time()) < 60
            seqs.append(seq)
            m = ts.deserialize_cdr(payload, "sensor_msgs/msg/Range")
            assert m.range == pytest.approx((50.0 + b.id) / 1000.0)
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        diag = [p for k, p, _ in got if "DiagnosticArray" in k]
        assert diag
        d = ts.deserialize_cdr(diag[-1], "diagnostic_msgs/msg/DiagnosticArray")
        assert len(d.status) == len(cfg.boards) + 2
    finally:
        sub.undeclare()
        s.close()


def test_zenoh_ros2_sdk_receives_range_jointstate_diagnostics(procs: Any, router: str,
                                                               tmp_path: Path) -> None:
    """zenoh-ros2-sdk (a third party's implementation of rmw_zenoh's format, with its own
    key, type-hash and liveliness code) subscribes and decodes."""
    from common import bus
    from common.config import ZenohConfig

    port = router.rsplit(":", 1)[1]
    os.environ["ZENOH_CONFIG_OVERRIDE"] = \
        'mode="client";scouting/multicast/enabled=false;listen/endpoints=[]'
    import zenoh_ros2_sdk
    from zenoh_ros2_sdk import message_registry
    from zenoh_ros2_sdk.session import ZenohSession

    message_registry._registry = message_registry.MessageRegistry(str(MSGS))
    cfg = config.load(None)
    b = cfg.boards[4]
    got: dict[str, list[Any]] = {"range": [], "js": [], "diag": []}
    subs = []
    s = bus.open_session(ZenohConfig(router=router))
    try:
        _start_bridge(procs, router, tmp_path)
        for name, topic, typ in (("range", f"/proximity/{b.name}", "sensor_msgs/msg/Range"),
                                 ("js", "/joint_states", "sensor_msgs/msg/JointState"),
                                 ("diag", "/diagnostics",
                                  "diagnostic_msgs/msg/DiagnosticArray")):
            subs.append(zenoh_ros2_sdk.ROS2Subscriber(
                topic, typ, got[name].append, router_ip="127.0.0.1", router_port=int(port),
                domain_id=0))
        for seq in range(int(300 * SLOWDOWN)):
            _publish_stack(s, cfg.robot, [b.id], seq)
            time.sleep(0.05)
            if all(len(v) >= 2 for v in got.values()):
                break
        assert got["range"] and got["js"] and got["diag"], {k: len(v) for k, v in got.items()}
        assert got["range"][-1].range == pytest.approx((50.0 + b.id) / 1000.0)
        assert got["range"][-1].header.frame_id == b.name
        assert list(got["js"][-1].name)[0] == "shoulder_pan_joint"
        names = {st.name for st in got["diag"][-1].status}
        assert f"proxgate: board {b.id} ({b.name})" in names
        assert {"proxgate: gateway", "proxgate: controller"} <= names
    finally:
        for sub in subs:
            sub.close()
        inst = ZenohSession._instance
        if inst is not None:
            inst.session.close()
            ZenohSession._instance = None
        os.environ.pop("ZENOH_CONFIG_OVERRIDE", None)
        s.close()


def test_record_profile_ros2_bag_read_by_rosbags_and_mcap_ros2(procs: Any, router: str,
                                                               tmp_path: Path) -> None:
    """``record --profile ros2``: a rosbag2 bag that rosbags' reader and the MCAP project's
    ros2 decoder (mcap-ros2-support) both read; ``replay`` recognises it."""
    import subprocess

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    from common import bus
    from common.config import ZenohConfig

    cfg = config.load(None)
    b = cfg.boards[1]
    bag = tmp_path / "bag"
    rec = procs.start("record", proxgate_argv("record", "--router", router, "--profile",
                                              "ros2", "-o", str(bag)))
    rec.wait_for(r"recording", timeout=30 * SLOWDOWN)
    s = bus.open_session(ZenohConfig(router=router))
    try:
        time.sleep(1.0)
        for seq in range(int(30 * SLOWDOWN)):
            _publish_stack(s, cfg.robot, [b.id], seq)
            time.sleep(0.05)
    finally:
        s.close()
    assert rec.stop() == 0
    with AnyReader([bag]) as r:
        topics_seen = {c.topic: c.msgtype for c in r.connections}
        ranges = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages()
                  if c.topic == f"/proximity/{b.name}"]
    assert topics_seen[f"/proximity/{b.name}"] == "sensor_msgs/msg/Range"
    assert topics_seen["/joint_states"] == "sensor_msgs/msg/JointState"
    assert topics_seen["/diagnostics"] == "diagnostic_msgs/msg/DiagnosticArray"
    assert ranges and ranges[-1].range == pytest.approx((50.0 + b.id) / 1000.0)
    [mcap_file] = list(bag.glob("*.mcap"))
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        decoded = {}
        for schema, channel, _, m in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            decoded.setdefault(channel.topic, m)
    assert decoded[f"/proximity/{b.name}"].header.frame_id == b.name
    assert list(decoded["/joint_states"].name)[0] == "shoulder_pan_joint"
    out = subprocess.run(proxgate_argv("replay", str(bag)), capture_output=True, text=True,
                         timeout=120 * SLOWDOWN)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout.strip().splitlines()[-1])
    assert summary["topics"][f"/proximity/{b.name}"] == len(ranges)
