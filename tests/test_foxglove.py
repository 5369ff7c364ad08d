"""``proxgate foxglove``: its WebSocket protocol (foxglove.websocket.v1, the Foxglove
WebSocket protocol spec) checked with a plain WebSocket client (the websockets package),
and its 3D scene decoded by the schemas the server advertises (tests/protobuf_wire.py)
against the URDF's own meshes, pinocchio's forward kinematics of the URDF and the
obstacles put on ``world/obstacles``."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
import time
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np
from conftest import SLOWDOWN, free_port, proxgate_argv
from protobuf_wire import Schema

from common import bus, config, topics
from common.config import ZenohConfig
from common.robot_model import ur10_urdf_path

# foxglove-sdk 0.30 speaks the Foxglove WebSocket protocol under the subprotocol name
# foxglove.sdk.v1 (the same messages as foxglove.websocket.v1, which older servers use)
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def test_foxglove_server_advertises_and_streams(procs: Any, router: str) -> None:
    import websockets

    cfg = config.load(None)
    port = free_port()
    p = procs.start("foxglove", proxgate_argv("foxglove", "--router", router,
                                              "--port", str(port)))
    p.wait_for(r"ws://127.0.0.1:", timeout=180 * SLOWDOWN)
    s = bus.open_session(ZenohConfig(router=router))

    def feed(seq: int) -> None:
        t = time.time()
        s.put(topics.joint_state(cfg.robot), topics.dumps({
            "v": 1, "seq": seq, "t_pub": t, "t_meas": t, "q": Q,
            "qd": [0.0] * 6, "source": "pybullet"}))
        s.put(topics.controller_status(cfg.robot), topics.dumps({
            "v": 1, "seq": seq, "t_pub": t, "mode": "run", "tank_energy_j": 1.5,
            "stiffness_n_m": 900.0, "qd_cmd": [0.0] * 6}))
        s.put(topics.proximity(cfg.robot, 1), topics.dumps({
            "v": 1, "seq": seq, "t_pub": t, "board": 1, "t_rx": t, "distance_mm": 60.0,
            "material": "human", "health": "ok"}))
        s.put(topics.world_obstacles(cfg.robot), topics.dumps({
            "v": 1, "seq": seq, "t_pub": t, "t_sim": 0.0, "obstacles": OBSTACLES}))

    async def client() -> tuple[dict[str, Any], dict[str, Any], dict[int, list[bytes]]]:
        async with websockets.connect(f"ws://127.0.0.1:{port}",
                                      subprotocols=SUBPROTOCOLS,
                                      compression=None, max_size=None) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            info, adv = None, {}
            while info is None or not {"/scene", "/controller", "/tf"} <= set(adv):
                m = json.loads(await asyncio.wait_for(ws.recv(), 10 * SLOWDOWN))
                if m["op"] == "serverInfo":
                    info = m
                elif m["op"] == "advertise":
                    adv.update({c["topic"]: c for c in m["channels"]})
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": adv["/controller"]["id"]},
                {"id": 2, "channelId": adv["/scene"]["id"]},
                {"id": 3, "channelId": adv["/tf"]["id"]}]}))
            got: dict[int, list[bytes]] = {1: [], 2: [], 3: []}
            deadline = time.monotonic() + 30 * SLOWDOWN
            seq = 0
            # the arm's meshes come every 2 s: at least 3 s of scene updates
            while (time.monotonic() < deadline and (len(got[2]) < 70 or not got[1]
                                                     or not got[3])):
                feed(seq)
                seq += 1
                try:
                    m = await asyncio.wait_for(ws.recv(), 0.05)
                except TimeoutError:
                    continue
                if isinstance(m, bytes) and m[0] == 0x01:  # messageData
                    sub_id, _log_time = struct.unpack_from("<IQ", m, 1)
                    got[sub_id].append(m[13:])
            return info, adv, got

    try:
        info, adv, got = asyncio.run(client())
    finally:
        s.close()
    assert info["name"] == "proxgate"
    assert adv["/controller"]["encoding"] == "json"
    assert adv["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert adv["/scene"]["encoding"] == "protobuf"
    assert adv["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    ctrl = json.loads(got[1][-1])
    assert ctrl["mode"] == "run" and ctrl["tank_energy_j"] == 1.5

    scene = Schema(base64.b64decode(adv["/scene"]["schema"]))
    updates = [scene.decode("foxglove.SceneUpdate", b) for b in got[2]]
    entities = {e["id"]: e for u in updates for e in u.get("entities", [])}
    # the arm: each URDF link's collision mesh, the file's own bytes, locked to the link
    share = ur10_urdf_path().parents[4]
    for link in ET.parse(ur10_urdf_path()).getroot().iter("link"):
        mesh = link.find("collision/geometry/mesh")
        if mesh is None:
            continue
        e = entities[f"link/{link.get('name')}"]
        assert e["frame_id"] == link.get("name") and e.get("frame_locked") is True
        (model,) = e["models"]
        assert model["media_type"] == "model/stl"
        path = mesh.get("filename").replace("package://", f"{share}/")
        assert model["data"] == open(path, "rb").read()
    # the obstacles as put on world/obstacles: the box, and the human arm's two capsules
    # (a cylinder and two spheres each), the forearm's centre 0.175 m behind the hand,
    # along world +y here
    ob = entities["obstacles"]
    (cube,) = ob["cubes"]
    assert vec(cube["size"]) == [0.1, 0.2, 0.3]
    assert np.allclose(vec(cube["pose"]["position"]), OBSTACLES[0]["position"])
    assert len(ob["cylinders"]) == 2 and len(ob["spheres"]) == 4
    fore = max(ob["cylinders"], key=lambda c: c["size"]["z"])
    assert vec(fore["size"]) == [0.09, 0.09, 0.25]
    assert np.allclose(vec(fore["pose"]["position"]), [0.6, -0.4 + 0.175, 0.5])
    caps = sorted(vec(sp["pose"]["position"])[1] for sp in ob["spheres"])
    assert np.allclose(caps, [-0.45, -0.35, -0.35, -0.1])  # the caps along y: hand, forearm
    assert len(entities["boards"]["cylinders"]) == len(cfg.boards)
    # the links' frames: pinocchio's forward kinematics of the URDF at the fed joints
    tf = Schema(base64.b64decode(adv["/tf"]["schema"]))
    frames = {x["child_frame_id"]: x for x in tf.decode("foxglove.FrameTransforms",
                                                         got[3][-1])["transforms"]}
    import pinocchio as pin
    model = pin.buildModelFromUrdf(str(ur10_urdf_path()))
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.array(Q))
    for name in ("forearm_link", "wrist_3_link"):
        ref = data.oMf[model.getFrameId(name)]
        x = frames[name]
        assert x["parent_frame_id"] == "world"
        assert np.allclose(vec(x["translation"]), ref.translation, atol=1e-9)
        r = x["rotation"]
        quat = pin.Quaternion(r.get("w", 0.0), r.get("x", 0.0), r.get("y", 0.0),
                              r.get("z", 0.0))
        assert np.allclose(quat.toRotationMatrix(), ref.rotation, atol=1e-9)


Q = [0.0, -1.9, 1.9, -1.57, -1.57, 0.0]
OBSTACLES = [
    {"name": "box", "material": "metal", "motion": "static", "shape": "box",
     "position": [0.5, 0.2, 0.3], "orientation": [0.0, 0.0, 0.0, 1.0], "size_m": [0.1, 0.2, 0.3]},
    # turned 90 deg about x: its local -z (from the hand to the forearm) is world +y
    {"name": "hand", "material": "human", "motion": "static", "shape": "human_arm",
     "position": [0.6, -0.4, 0.5], "orientation": [0.5 ** 0.5, 0.0, 0.0, 0.5 ** 0.5], "parts": [
         {"shape": "capsule", "radius_m": 0.04, "length_m": 0.1, "offset_m": [0.0, 0.0, 0.0]},
         {"shape": "capsule", "radius_m": 0.045, "length_m": 0.25,
          "offset_m": [0.0, 0.0, -0.175]}]}]


def vec(v: dict[str, float]) -> list[float]:
    """A decoded Vector3 / Point3 (protobuf leaves zeros out)."""
    return [v.get("x", 0.0), v.get("y", 0.0), v.get("z", 0.0)]
