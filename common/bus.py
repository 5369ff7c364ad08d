"""zenoh sessions for proxgate processes: loopback-only by default, no multicast scouting.

Every process connects as a client to the robot's router (``zenoh.router`` in the config,
``tcp/127.0.0.1:7447`` by default); ``proxgate router`` runs that router.  Sessions must be
opened after any fork (NOTES.md section 9) and closed explicitly.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import zenoh

from common.config import ConfigError, ZenohConfig

# One zenoh identity per process (systemd unit), over the config's zenoh.auth.
ENV_USER = "PROXGATE_ZENOH_USER"
ENV_PASSWORD_FILE = "PROXGATE_ZENOH_PASSWORD_FILE"
ENV_DICTIONARY_FILE = "PROXGATE_ZENOH_DICTIONARY_FILE"  # the router's, e.g. a systemd credential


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


def _read_secret(path: str, key: str) -> str:
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise ConfigError(path, key, "a readable file holding the password", str(e)) from None
    if not lines or not lines[0].strip():
        raise ConfigError(path, key, "a password on the first line", "an empty file")
    return lines[0].strip()


def auth_settings(zc: ZenohConfig, mode: str = "client",
                  environ: dict[str, str] | None = None) -> dict[str, Any]:
    """The ``transport/auth/usrpwd`` object of this process (empty: no authentication).

    ``PROXGATE_ZENOH_USER`` / ``PROXGATE_ZENOH_PASSWORD_FILE`` override ``zenoh.auth.user``
    and ``.password_file``; the router also gets ``dictionary_file`` (who may connect),
    overridden by ``PROXGATE_ZENOH_DICTIONARY_FILE``.
    """
    env = os.environ if environ is None else environ
    a = zc.auth
    user = env.get(ENV_USER) or a.user
    pw_file = env.get(ENV_PASSWORD_FILE) or a.password_file
    out: dict[str, Any] = {}
    if user or pw_file:
        if not (user and pw_file):
            raise ConfigError(f"${ENV_USER} / ${ENV_PASSWORD_FILE} / zenoh.auth", "zenoh.auth",
                              "a user and a password file together",
                              {"user": user, "password_file": pw_file})
        key = ENV_PASSWORD_FILE if env.get(ENV_PASSWORD_FILE) else "zenoh.auth.password_file"
        out["user"] = user
        out["password"] = _read_secret(pw_file, key)
    dictionary = env.get(ENV_DICTIONARY_FILE) or a.dictionary_file
    if mode == "router" and dictionary:
        key = ENV_DICTIONARY_FILE if env.get(ENV_DICTIONARY_FILE) else \
            "zenoh.auth.dictionary_file"
        if not Path(dictionary).is_file():
            raise ConfigError(dictionary, key, "a readable file of user:password lines",
                              "no such file")
        out["dictionary_file"] = str(Path(dictionary).resolve())
    return out


def _zerr(e: Exception) -> str:
    """zenoh's error text without the Rust source location, at most 300 characters."""
    msg = str(e).split(" at /", 1)[0]
    return msg if len(msg) <= 300 else msg[:297] + "..."


def _insert_access_control(conf: zenoh.Config, path: str) -> None:
    """Load an ACL file with zenoh's own (strict) JSON5 parser: either the
    ``access_control`` object itself or a zenoh config holding one.  YAML files written for
    the first version of this loader still load."""
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ConfigError(path, "zenoh.access_control", "a readable ACL file", str(e)) from None
    expected = "a zenoh access_control object in JSON5"
    try:
        conf.insert_json5("access_control", text)
        return
    except zenoh.ZError as e:
        first_error = _zerr(e)
    if re.search(r"^\s*[\"']?access_control[\"']?\s*:", re.sub(r"//.*", "", text), re.M):
        try:
            conf.insert_json5("access_control",
                              zenoh.Config.from_json5(text).get_json("access_control"))
            return
        except zenoh.ZError as e:
            raise ConfigError(path, "zenoh.access_control", expected, _zerr(e)) from None
    import yaml

    try:
        acl = yaml.safe_load(text)
        if isinstance(acl, dict):
            conf.insert_json5("access_control", json.dumps(acl))
            return
    except (yaml.YAMLError, zenoh.ZError):
        pass
    raise ConfigError(path, "zenoh.access_control", expected, first_error)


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
            _insert_access_control(conf, zc.access_control)
    else:
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("connect/endpoints", json.dumps([zc.router]))
        # keep retrying the router at start-up instead of failing at once
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    tls = _tls(zc)
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    auth = auth_settings(zc, mode)
    if auth:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
    return conf


ROUTER_HINT_S = 3.0  # a client still waiting for its router this long says so, once


def open_session(zc: ZenohConfig, mode: str = "client",
                 listen: list[str] | None = None) -> zenoh.Session:
    """Open a zenoh session.  A client waits for its router for as long as it takes (a
    daemon starts before or after the router); after ``ROUTER_HINT_S`` it says on stderr
    what it waits for.  zenoh's refusals (an endpoint in use, a malformed one) become a
    ``ConfigError`` naming the endpoint."""
    import sys
    import threading

    hint = None
    if mode == "client":
        hint = threading.Timer(ROUTER_HINT_S, lambda: print(
            f"proxgate: waiting for the zenoh router at {zc.router}: start it with "
            "`proxgate router` (or give --router ENDPOINT)", file=sys.stderr, flush=True))
        hint.daemon = True
        hint.start()
    try:
        return zenoh.open(zenoh_config(zc, mode, listen))
    except zenoh.ZError as e:
        where = listen if listen is not None else (
            [zc.router, *zc.listen] if mode == "router" else [zc.router])
        key = "zenoh.listen" if mode == "router" else "zenoh.router"
        raise ConfigError(", ".join(where), key,
                          "an endpoint zenoh can " + ("listen on (free, this host's)"
                                                      if mode == "router" else "connect to"),
                          _zerr(e)) from None
    finally:
        if hint is not None:
            hint.cancel()


def open_client_until(zc: ZenohConfig, stop: Any = None, deadline: float | None = None,
                      attempt_s: float = 1.0) -> zenoh.Session | None:
    """Open a client session, retrying every ``attempt_s`` while the router is away.

    Unlike ``open_session`` (which blocks until the router answers), this gives up and
    returns None once ``stop.is_set()`` (a ``StopFlag`` / ``threading.Event``) or the
    ``time.monotonic()`` ``deadline`` has passed, so SIGTERM works while waiting.
    """
    import time

    conf_ms = str(max(100, int(attempt_s * 1000)))
    while True:
        conf = zenoh_config(zc, "client")
        conf.insert_json5("connect/timeout_ms", conf_ms)
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            pass
        if (stop is not None and stop.is_set()) or \
                (deadline is not None and time.monotonic() >= deadline):
            return None
