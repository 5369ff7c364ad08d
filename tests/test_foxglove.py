"""``proxgate foxglove``: its WebSocket protocol (foxglove.websocket.v1, the Foxglove
WebSocket protocol spec) checked with a plain WebSocket client (the websockets package)."""

from __future__ import annotations

import asyncio
import json
import struct
import time
from typing import Any

from conftest import SLOWDOWN, free_port, proxgate_argv

from common import bus, config, topics
from common.config import ZenohConfig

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
            "v": 1, "seq": seq, "t_pub": t, "t_meas": t, "q": [0.0, -1.9, 1.9, -1.57, -1.57, 0],
            "qd": [0.0] * 6, "source": "pybullet"}))
        s.put(topics.controller_status(cfg.robot), topics.dumps({
            "v": 1, "seq": seq, "t_pub": t, "mode": "run", "tank_energy_j": 1.5,
            "stiffness_n_m": 900.0, "qd_cmd": [0.0] * 6}))
        s.put(topics.proximity(cfg.robot, 1), topics.dumps({
            "v": 1, "seq": seq, "t_pub": t, "board": 1, "t_rx": t, "distance_mm": 60.0,
            "material": "human", "health": "ok"}))

    async def client() -> tuple[dict[str, Any], dict[str, Any], bytes | None]:
        async with websockets.connect(f"ws://127.0.0.1:{port}",
                                      subprotocols=SUBPROTOCOLS,
                                      compression=None) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            info, adv = None, {}
            while info is None or not {"/scene", "/controller"} <= set(adv):
                m = json.loads(await asyncio.wait_for(ws.recv(), 10 * SLOWDOWN))
                if m["op"] == "serverInfo":
                    info = m
                elif m["op"] == "advertise":
                    adv.update({c["topic"]: c for c in m["channels"]})
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": adv["/controller"]["id"]},
                {"id": 2, "channelId": adv["/scene"]["id"]}]}))
            got: dict[int, bytes] = {}
            deadline = time.monotonic() + 30 * SLOWDOWN
            seq = 0
            while len(got) < 2 and time.monotonic() < deadline:
                feed(seq)
                seq += 1
                try:
                    m = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                if isinstance(m, bytes) and m[0] == 0x01:  # messageData
                    sub_id, _log_time = struct.unpack_from("<IQ", m, 1)
                    got[sub_id] = m[13:]
            return info, adv, got

    try:
        info, adv, got = asyncio.run(client())
    finally:
        s.close()
    assert info["name"] == "proxgate"
    assert adv["/controller"]["encoding"] == "json"
    assert adv["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert adv["/scene"]["encoding"] == "protobuf"
    ctrl = json.loads(got[1])
    assert ctrl["mode"] == "run" and ctrl["tank_energy_j"] == 1.5
    assert len(got[2]) > 100  # a protobuf SceneUpdate with the arm and 11 cones
