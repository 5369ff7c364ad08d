"""The zenoh access control of configs/zenoh-acl.json5, enforced by a real `proxgate router`.

Only the controller's identity gets a command to the robot interface; other identities
(an authenticated user without a role, the monitor, the gateway, the robot itself) are
refused on the command key, and sessions without (valid) credentials cannot connect.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
import zenoh
from conftest import SLOWDOWN, free_port, proxgate_argv

from common import bus, topics
from common.config import DEFAULT_CONFIG, REPO_ROOT, AuthConfig, ConfigError, ZenohConfig

ACL = REPO_ROOT / "configs" / "zenoh-acl.json5"
ROBOT = "ur10"
USERS = ("gateway", "controller", "robot", "monitor", "record", "calibrate", "intruder",
         "task")
CMD = topics.joint_velocity_cmd(ROBOT)


def wait_port(port: int, proc: subprocess.Popen, timeout: float = 15.0 * SLOWDOWN) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"router exited: {proc.stderr.read()}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise TimeoutError(f"router not listening on {port}")


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    """A router with the ACL and a dictionary of test users; yields (endpoint, pwfiles)."""
    d = tmp_path_factory.mktemp("acl")
    pw = {u: f"pw-{u}-{i}" for i, u in enumerate(USERS)}
    (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in pw.items()))
    files = {}
    for u, p in pw.items():
        files[u] = d / f"{u}.password"
        files[u].write_text(p + "\n")
    (d / "wrong.password").write_text("not-the-password\n")
    files["wrong"] = d / "wrong.password"
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    conf = yaml.safe_load(DEFAULT_CONFIG.read_text())
    conf["zenoh"].update(router=ep, access_control=str(ACL),
                         auth={"dictionary_file": str(d / "users.txt")})
    (d / "router.yaml").write_text(yaml.safe_dump(conf))
    proc = subprocess.Popen([sys.executable, "-m", "proxgate.cli", "router", "--config",
                             str(d / "router.yaml")], stderr=subprocess.PIPE, text=True)
    try:
        wait_port(port, proc)
        yield ep, files
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def session(ep: str, files: dict, user: str | None, pw_user: str | None = None,
            fail_fast: bool = False) -> zenoh.Session:
    auth = AuthConfig()
    if user:
        auth = AuthConfig(user=user, password_file=str(files[pw_user or user]))
    zc = ZenohConfig(router=ep, auth=auth)
    conf = bus.zenoh_config(zc)
    if fail_fast:
        conf.insert_json5("connect/timeout_ms", "1500")
        conf.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(conf)


class Inbox:
    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def payloads(self) -> list[bytes]:
        with self.lock:
            return [p for _, p in self.items]

    def wait_for(self, payload: bytes, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if payload in self.payloads():
                return True
            time.sleep(0.02)
        return False


def cmd(sender: str) -> bytes:
    return topics.dumps({"v": 1, "seq": 0, "t_pub": time.time(), "qd": [0.1] * 6,
                         "algorithm": "vac", "mode": "run", "reason": sender, "t_state": 0.0})


def test_only_the_controller_gets_a_command_to_the_robot(cell):
    ep, files = cell
    robot = session(ep, files, "robot")
    inbox = Inbox()
    sub = robot.declare_subscriber(CMD, inbox)
    # a second robot session: a session's own puts reach its subscribers without the router
    others = {u: session(ep, files, u)
              for u in ("intruder", "monitor", "gateway", "record", "robot")}
    controller = session(ep, files, "controller")
    try:
        # every identity is connected to the router (so a refusal is the ACL, not the link)
        for s in [robot, controller, *others.values()]:
            assert list(s.info.routers_zid()), "session not connected to the router"
        # declared publishers too (what the daemons use; they send only to subscribers
        # the router announced)
        pubs = {name: s.declare_publisher(CMD) for name, s in others.items()}
        ctl_pub = controller.declare_publisher(CMD)
        time.sleep(0.3)
        for name, s in others.items():
            s.put(CMD, cmd(name))
            pubs[name].put(cmd(name + "-publisher"))
        # the controller's commands are sent last: once they arrive, earlier ones had time to
        controller.put(CMD, cmd("controller"))
        last = cmd("controller-publisher")
        ctl_pub.put(last)
        assert inbox.wait_for(last), "the authorised controller's command did not arrive"
        time.sleep(0.3)
        got = [json.loads(p)["reason"] for p in inbox.payloads()]
        assert got == ["controller", "controller-publisher"], got
        for pub in [ctl_pub, *pubs.values()]:
            pub.undeclare()
    finally:
        sub.undeclare()
        for s in [controller, robot, *others.values()]:
            s.close()


def test_only_the_operator_tool_can_rearm_the_robot(cell):
    # robot/rearm lets a UR arm move again after a safety stop: only `calibrate` (the
    # operator tool's identity, `proxgate robot-rearm`) may put it, and only over loopback
    ep, files = cell
    key = topics.robot_rearm("ur10")
    robot = session(ep, files, "robot")
    inbox = Inbox()
    sub = robot.declare_subscriber(key, inbox)
    others = {u: session(ep, files, u)
              for u in ("intruder", "monitor", "gateway", "record", "controller", "robot")}
    operator = session(ep, files, "calibrate")
    try:
        for s in [robot, operator, *others.values()]:
            assert list(s.info.routers_zid()), "session not connected to the router"
        time.sleep(0.3)
        for name, s in others.items():
            s.put(key, topics.dumps({"v": 1, "seq": 0, "t_pub": time.time(), "id": name}))
        last = topics.dumps({"v": 1, "seq": 0, "t_pub": time.time(), "id": "calibrate"})
        operator.put(key, last)
        assert inbox.wait_for(last), "the operator's re-arm did not arrive"
        time.sleep(0.3)
        assert [json.loads(p)["id"] for p in inbox.payloads()] == ["calibrate"]
    finally:
        sub.undeclare()
        for s in [operator, robot, *others.values()]:
            s.close()


@pytest.mark.parametrize("user,pw_user", [(None, None), ("controller", "wrong"),
                                          ("nobody", "controller")])
def test_sessions_without_valid_credentials_cannot_connect_or_command(cell, user, pw_user):
    ep, files = cell
    if user == "nobody":
        files = {**files, "nobody": files["controller"]}
    robot = session(ep, files, "robot")
    inbox = Inbox()
    sub = robot.declare_subscriber(CMD, inbox)
    try:
        with pytest.raises(zenoh.ZError):
            s = session(ep, files, user, pw_user, fail_fast=True)
            try:  # only reached if the router let it in: its command must still not arrive
                s.put(CMD, cmd("anonymous"))
                time.sleep(0.5)
            finally:
                s.close()
        controller = session(ep, files, "controller")
        try:
            last = cmd("controller")
            controller.put(CMD, last)
            assert inbox.wait_for(last)
        finally:
            controller.close()
        assert [json.loads(p)["reason"] for p in inbox.payloads()] == ["controller"]
    finally:
        sub.undeclare()
        robot.close()


def test_monitor_reads_everything_and_liveliness_only_of_own_process(cell):
    ep, files = cell
    monitor = session(ep, files, "monitor")
    gateway = session(ep, files, "gateway")
    intruder = session(ep, files, "intruder")
    controller = session(ep, files, "controller")
    monitor2 = session(ep, files, "monitor")  # its puts must cross the router
    inbox = Inbox()
    alive: list[tuple[str, str]] = []
    sub = monitor.declare_subscriber(topics.key(ROBOT, "**"), inbox)
    lsub = monitor.liveliness().declare_subscriber(
        topics.alive(ROBOT, "**"), lambda s: alive.append((str(s.kind), str(s.key_expr))),
        history=True)
    tokens = []
    try:
        time.sleep(0.3)
        tokens.append(gateway.liveliness().declare_token(topics.alive(ROBOT, "gateway")))
        # an identity may not claim another process's liveliness
        tokens.append(gateway.liveliness().declare_token(topics.alive(ROBOT, "controller")))
        tokens.append(intruder.liveliness().declare_token(topics.alive(ROBOT, "robot")))
        prox = topics.dumps({"v": 1, "seq": 0, "t_pub": 0.0, "board": 3})
        gateway.put(topics.proximity(ROBOT, 3), prox)
        controller.put(topics.proximity(ROBOT, 4), prox)  # not the controller's key
        monitor2.put(topics.proximity(ROBOT, 5), prox)  # monitors only read
        last = cmd("controller")
        controller.put(CMD, last)
        assert inbox.wait_for(last), "the monitor does not see the command key"
        time.sleep(0.3)
        keys = sorted(k for k, _ in inbox.items)
        assert keys == sorted([topics.proximity(ROBOT, 3), CMD]), keys
        seen = {k for kind, k in alive if kind.endswith("PUT")}
        assert topics.alive(ROBOT, "gateway") in seen
        assert topics.alive(ROBOT, "router") in seen  # the router's own token
        assert topics.alive(ROBOT, "controller") not in seen
        assert topics.alive(ROBOT, "robot") not in seen
    finally:
        for t in tokens:
            t.undeclare()
        lsub.undeclare()
        sub.undeclare()
        for s in (monitor, monitor2, gateway, intruder, controller):
            s.close()


def test_unauthorised_session_cannot_send_goals_or_references(cell):
    """Only the ``task`` identity's goals, cancels and references reach the controller;
    the controller's acks cross the router, the application's forged one does not."""
    ep, files = cell
    controller = session(ep, files, "controller")
    app = session(ep, files, "task")
    others = {u: session(ep, files, u) for u in ("intruder", "monitor", "gateway", "robot")}
    keys = [topics.task_goal(ROBOT), topics.task_cancel(ROBOT), topics.task_reference(ROBOT)]
    inbox, back = Inbox(), Inbox()
    subs = [controller.declare_subscriber(topics.key(ROBOT, "task", "*"), inbox),
            others["monitor"].declare_subscriber(topics.task_ack(ROBOT), back)]
    try:
        for s in [controller, app, *others.values()]:
            assert list(s.info.routers_zid()), "session not connected to the router"
        time.sleep(0.3)

        def req(sender: str) -> bytes:
            return topics.dumps({"v": 1, "seq": 0, "t_pub": 0.0, "goal_id": sender,
                                 "waypoints": [[0.0] * 6], "qd": [0.0] * 6})

        for name, s in others.items():
            for k in keys:
                s.put(k, req(name))
        app.put(topics.task_ack(ROBOT), req("forged-ack"))   # the application only asks
        for k in keys:
            app.put(k, req("task"))
        ack = req("controller-ack")
        controller.put(topics.task_ack(ROBOT), ack)
        assert back.wait_for(ack), "the controller's ack did not cross the router"
        assert inbox.wait_for(req("task")), "the authorised goal did not arrive"
        time.sleep(0.3)
        got = sorted((k.rsplit("/", 1)[1], json.loads(p)["goal_id"]) for k, p in inbox.items)
        assert got == [("ack", "controller-ack"), ("cancel", "task"), ("goal", "task"),
                       ("reference", "task")], got
        assert [json.loads(p)["goal_id"] for p in back.payloads()] == ["controller-ack"]
    finally:
        for sub in subs:
            sub.undeclare()
        for s in [controller, app, *others.values()]:
            s.close()


def test_acl_file_loads_strictly(tmp_path):
    good = bus.zenoh_config(ZenohConfig(router="tcp/127.0.0.1:1", access_control=str(ACL)),
                            mode="router")
    acl = json.loads(good.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    # a zenoh config holding an access_control object loads the same
    wrapped = tmp_path / "wrapped.json5"
    wrapped.write_text("{ // whole zenoh config\n access_control: " + ACL.read_text() + "}")
    cfg = bus.zenoh_config(ZenohConfig(access_control=str(wrapped)), mode="router")
    assert json.loads(cfg.get_json("access_control")) == acl
    # a typo is an error naming the file and the key, never a silently open router
    bad = tmp_path / "typo.json5"
    bad.write_text(ACL.read_text().replace('permission: "allow"', 'permision: "allow"', 1))
    with pytest.raises(ConfigError) as e:
        bus.zenoh_config(ZenohConfig(access_control=str(bad)), mode="router")
    assert str(bad) in str(e.value) and "zenoh.access_control" in str(e.value)
    assert "permision" in str(e.value)


def test_auth_settings_from_config_and_environment(tmp_path):
    pw = tmp_path / "c.password"
    pw.write_text("s3cret\nignored\n")
    zc = ZenohConfig(auth=AuthConfig(user="controller", password_file=str(pw),
                                     dictionary_file=str(tmp_path / "missing.txt")))
    assert bus.auth_settings(zc, environ={}) == {"user": "controller", "password": "s3cret"}
    with pytest.raises(ConfigError) as e:  # the router checks its dictionary exists
        bus.auth_settings(zc, mode="router", environ={})
    assert "zenoh.auth.dictionary_file" in str(e.value)
    other = tmp_path / "g.password"
    other.write_text("gpw")
    env = {bus.ENV_USER: "gateway", bus.ENV_PASSWORD_FILE: str(other)}
    assert bus.auth_settings(zc, environ=env) == {"user": "gateway", "password": "gpw"}
    empty = tmp_path / "empty.password"
    empty.write_text("\n")
    with pytest.raises(ConfigError) as e:
        bus.auth_settings(ZenohConfig(), environ={bus.ENV_USER: "x",
                                                  bus.ENV_PASSWORD_FILE: str(empty)})
    assert str(empty) in str(e.value)
    with pytest.raises(ConfigError):  # a user without a password is refused, not ignored
        bus.auth_settings(ZenohConfig(), environ={bus.ENV_USER: "x"})
    users = tmp_path / "users.txt"
    users.write_text("a:b\n")
    got = bus.auth_settings(zc, mode="router", environ={bus.ENV_DICTIONARY_FILE: str(users)})
    assert got["dictionary_file"] == str(users.resolve())  # a systemd credential, say


def test_config_auth_section_is_validated(tmp_path):
    from common import config

    base = yaml.safe_load(DEFAULT_CONFIG.read_text())
    ok = config.merge(base, {"zenoh": {"auth": {"user": "robot", "password_file": "/p"}}})
    cfg = config.loads(yaml.safe_dump(ok))
    assert cfg.zenoh.auth.user == "robot" and cfg.zenoh.auth.password_file == "/p"
    half = config.merge(base, {"zenoh": {"auth": {"user": "robot"}}})
    with pytest.raises(ConfigError) as e:
        config.loads(yaml.safe_dump(half), name="half.yaml")
    assert "half.yaml" in str(e.value) and "zenoh.auth.password_file" in str(e.value)
    typo = config.merge(base, {"zenoh": {"auth": {"usr": "robot"}}})
    with pytest.raises(ConfigError) as e:
        config.loads(yaml.safe_dump(typo))
    assert "zenoh.auth.usr" in str(e.value)
    assert Path(ACL).is_file()


# ---------------------------------------------------------------------------
# multi-host: mutual TLS, the certificate's common name as part of the identity


def openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)


def make_cert(d: Path, name: str, cn: str, ca: str = "ca", san: str | None = None) -> None:
    """An EC P-256 key and a certificate for ``cn`` signed by the CA ``ca``."""
    openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", str(d / f"{name}.key"), "-out", str(d / f"{name}.csr"),
            "-subj", f"/CN={cn}")
    ext = d / f"{name}.ext"
    ext.write_text(f"subjectAltName={san or 'DNS:' + cn}\n"
                   "extendedKeyUsage=serverAuth,clientAuth\n")
    openssl("x509", "-req", "-in", str(d / f"{name}.csr"), "-CA", str(d / f"{ca}.pem"),
            "-CAkey", str(d / f"{ca}.key"), "-CAcreateserial", "-days", "2",
            "-out", str(d / f"{name}.pem"), "-extfile", str(ext))


def make_ca(d: Path, name: str) -> None:
    openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
            "-keyout", str(d / f"{name}.key"), "-out", str(d / f"{name}.pem"), "-days", "2",
            "-subj", f"/CN={name}")


@pytest.fixture(scope="module")
def tls_cell(tmp_path_factory):
    """A router with loopback tcp for the robot PC's daemons and a mutual-TLS endpoint for
    remote hosts; the remote monitor must show both its password and its certificate."""
    d = tmp_path_factory.mktemp("tls")
    make_ca(d, "ca")
    make_ca(d, "other-ca")
    make_cert(d, "router", "robot-pc", san="IP:127.0.0.1,DNS:localhost")
    make_cert(d, "monitor", "monitor.cell.example")
    make_cert(d, "stranger", "stranger.cell.example")
    make_cert(d, "forged", "monitor.cell.example", ca="other-ca")
    pw = {"controller": "pw-c", "remote-monitor": "pw-m"}
    (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in pw.items()))
    for u, p in pw.items():
        (d / f"{u}.password").write_text(p)
    acl = json.loads(zenoh.Config.from_json5(
        "{access_control: " + ACL.read_text() + "}").get_json("access_control"))
    # the remote monitor: user `remote-monitor` AND a certificate for monitor.cell.example
    acl["subjects"].append({"id": "monitor-remote", "usernames": ["remote-monitor"],
                            "cert_common_names": ["monitor.cell.example"]})
    for pol in acl["policies"]:
        if pol["id"] in ("everyone-reads", "monitor"):
            pol["subjects"].append("monitor-remote")
    (d / "acl.json5").write_text(json.dumps(acl))
    local, remote = free_port(), free_port()
    conf = yaml.safe_load(DEFAULT_CONFIG.read_text())
    conf["zenoh"].update(
        router=f"tcp/127.0.0.1:{local}", listen=[f"tls/127.0.0.1:{remote}"],
        access_control=str(d / "acl.json5"), auth={"dictionary_file": str(d / "users.txt")},
        tls={"root_ca_certificate": str(d / "ca.pem"),
             "listen_certificate": str(d / "router.pem"),
             "listen_private_key": str(d / "router.key"), "enable_mtls": True})
    (d / "router.yaml").write_text(yaml.safe_dump(conf))
    proc = subprocess.Popen([sys.executable, "-m", "proxgate.cli", "router", "--config",
                             str(d / "router.yaml")], stderr=subprocess.PIPE, text=True)
    try:
        wait_port(local, proc)
        wait_port(remote, proc)
        yield d, f"tcp/127.0.0.1:{local}", f"tls/127.0.0.1:{remote}"
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def remote_session(d: Path, ep: str, cert: str | None, user: str | None = "remote-monitor"
                   ) -> zenoh.Session:
    from common.config import TlsConfig

    tls = TlsConfig(root_ca_certificate=str(d / "ca.pem"))
    if cert:
        tls = TlsConfig(root_ca_certificate=str(d / "ca.pem"),
                        connect_certificate=str(d / f"{cert}.pem"),
                        connect_private_key=str(d / f"{cert}.key"), enable_mtls=True)
    auth = AuthConfig(user=user, password_file=str(d / f"{user}.password")) if user \
        else AuthConfig()
    conf = bus.zenoh_config(ZenohConfig(router=ep, tls=tls, auth=auth))
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(conf)


def test_mutual_tls_remote_monitor_needs_its_certificate(tls_cell):
    d, local, remote = tls_cell
    controller = session(local, {"controller": d / "controller.password"}, "controller")
    monitor = remote_session(d, remote, "monitor")
    stranger = remote_session(d, remote, "stranger")  # right CA and password, wrong name
    inboxes = {"monitor": Inbox(), "stranger": Inbox()}
    subs = [monitor.declare_subscriber(CMD, inboxes["monitor"]),
            stranger.declare_subscriber(CMD, inboxes["stranger"])]
    try:
        assert list(monitor.info.routers_zid()) and list(stranger.info.routers_zid())
        time.sleep(0.3)
        last = cmd("controller")
        controller.put(CMD, last)
        assert inboxes["monitor"].wait_for(last), "the remote monitor got nothing over mTLS"
        time.sleep(0.3)
        assert inboxes["stranger"].payloads() == []
    finally:
        for s in subs:
            s.undeclare()
        for s in (controller, monitor, stranger):
            s.close()
    # no client certificate, or one from another CA: the TLS handshake fails
    for cert in (None, "forged"):
        with pytest.raises(zenoh.ZError):
            remote_session(d, remote, cert).close()


def test_the_real_daemons_work_under_the_acl(cell, procs):
    """`proxgate controller` and `proxgate robot` (pybullet) with their own identities,
    watched by `proxgate monitor` as user monitor: everything they need is allowed."""
    ep, files = cell

    def env(user: str) -> dict[str, str]:
        return {bus.ENV_USER: user, bus.ENV_PASSWORD_FILE: str(files[user])}
    procs.start("robot", proxgate_argv("robot", "--router", ep, "--backend", "pybullet"),
                env=env("robot"))
    procs.start("controller", proxgate_argv("controller", "--router", ep), env=env("controller"))
    watcher = session(ep, files, "monitor")
    up: dict[str, threading.Event] = {"robot": threading.Event(),
                                      "controller": threading.Event()}

    def on_alive(s: zenoh.Sample) -> None:
        name = str(s.key_expr).rsplit("/", 1)[-1]
        if name in up and s.kind == zenoh.SampleKind.PUT:
            up[name].set()
    lsub = watcher.liveliness().declare_subscriber(topics.alive(ROBOT, "*"), on_alive,
                                                    history=True)
    try:
        for name, ev in up.items():
            assert ev.wait(60 * SLOWDOWN), f"{name} never came up under the ACL"
    finally:
        lsub.undeclare()
        watcher.close()
    mon = procs.start("monitor", proxgate_argv("monitor", "--router", ep, "--once", "3",
                                               "--json"), env=env("monitor"))
    assert mon.wait(60 * SLOWDOWN) == 0, mon.log()
    snap = json.loads(mon.log().strip().splitlines()[-1])
    assert snap["malformed"]["total"] == 0
    procs_ = snap["processes"]
    assert procs_["robot"]["alive"] and procs_["controller"]["alive"] and \
        procs_["monitor"]["alive"] and procs_["router"]["alive"]
    assert snap["controller"]["seen"] and not snap["controller"]["stale"]
    assert snap["command"]["seen"] and not snap["command"]["stale"]
    # no boards (no gateway here): the controller holds the arm still
    assert snap["command"]["mode"] in ("stopping", "stopped")
    assert snap["robot"]["seen"] and not snap["robot"]["stale"]
    assert snap["robot"]["watchdog"] is not None and snap["robot"]["status_seen"]


def test_monitor_from_another_host_over_mutual_tls(tls_cell, procs):
    d, local, remote = tls_cell
    laptop = yaml.safe_load(DEFAULT_CONFIG.read_text())
    laptop["zenoh"].update(
        router=remote,
        auth={"user": "remote-monitor", "password_file": str(d / "remote-monitor.password")},
        tls={"root_ca_certificate": str(d / "ca.pem"),
             "connect_certificate": str(d / "monitor.pem"),
             "connect_private_key": str(d / "monitor.key"), "enable_mtls": True})
    (d / "laptop.yaml").write_text(yaml.safe_dump(laptop))
    mon = procs.start("monitor", proxgate_argv("monitor", "--config", str(d / "laptop.yaml"),
                                               "--once", "3", "--json"))
    controller = session(local, {"controller": d / "controller.password"}, "controller")
    pub = controller.declare_publisher(topics.controller_status(ROBOT))
    try:
        deadline = time.monotonic() + 30 * SLOWDOWN
        while mon.alive() and time.monotonic() < deadline:
            pub.put(topics.dumps({"v": 1, "seq": 0, "t_pub": time.time(), "mode": "stopped",
                                  "tank_energy_j": 0.5}))
            time.sleep(0.02)
    finally:
        pub.undeclare()
        controller.close()
    assert mon.wait(30 * SLOWDOWN) == 0, mon.log()
    snap = json.loads(mon.log().strip().splitlines()[-1])
    assert snap["router"]["connected"]
    assert snap["controller"]["mode"] == "stopped" and not snap["controller"]["stale"]
    assert snap["processes"]["router"]["alive"] and snap["processes"]["monitor"]["alive"]
