"""zenoh sessions for proxgate processes: loopback-only by default, no multicast scouting.

Every process connects as a client to the robot's router (``zenoh.router`` in the config,
``tcp/127.0.0.1:7447`` by default); ``proxgate router`` runs that router.  Sessions must be
opened after any fork (NOTES.md section 9) and closed explicitly.
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

from proxgate.config import ZenohConfig


def _tls(zc: ZenohConfig) -> dict[str, Any]:
    t = zc.tls
    tls: dict[str, Any] = {}
    for k in ("root_ca_certificate", "connect_certificate", "connect_private_key",
              "listen_certificate", "listen_private_key"):
        val = getattr(t, k)
        if val:
            tls[k] = val
    if t.enable_mtls:
        tls["enable_mtls"] = True
    return tls


def zenoh_config(zc: ZenohConfig, mode: str = "client",
                 listen: list[str] | None = None) -> zenoh.Config:
    """Build a zenoh.Config: ``client`` connects to the router, ``router`` listens on it."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", "false" if mode == "client" else "true")
    if mode == "router":
        eps = listen if listen is not None else [zc.router, *zc.listen]
        conf.insert_json5("listen/endpoints", json.dumps(eps))
        conf.insert_json5("connect/endpoints", "[]")
        if zc.access_control:
            from pathlib import Path

            import yaml  # JSON5 superset enough for our ACL files (JSON + comments)

            text = Path(zc.access_control).read_text()
            acl = yaml.safe_load(text)
            conf.insert_json5("access_control", json.dumps(acl))
    else:
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("connect/endpoints", json.dumps([zc.router]))
        # keep retrying the router at start-up instead of failing at once
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    tls = _tls(zc)
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def open_session(zc: ZenohConfig, mode: str = "client",
                 listen: list[str] | None = None) -> zenoh.Session:
    return zenoh.open(zenoh_config(zc, mode, listen))
