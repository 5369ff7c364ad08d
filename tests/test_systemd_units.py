"""The robot PC's systemd units, as `scripts/install-robot-pc` installs them.

The installer runs into a temporary prefix (its paths rewritten into the units), then:
`systemd-analyze verify` on the installed units and drop-ins (no error, no warning); the
start order router -> gateway -> controller -> robot; Type=notify with a watchdog, a
restart policy, the config under /etc/proxgate, distinct journald identifiers; the
target grouping them; the ACL and real-time drop-ins; dry-run and re-install behaviour.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import SLOWDOWN, free_port, proxgate_argv

from common import bus, config, realtime
from proxgate import cli
from robot_iface.fake_ur import FakeUrServer

REPO = Path(__file__).resolve().parent.parent
INSTALL = REPO / "scripts" / "install-robot-pc"
ORDER = ("router", "gateway", "controller", "robot")
SERVICES = tuple(f"proxgate-{n}.service" for n in ORDER)
OPTIONAL = ("record",)  # shipped and installed, started with the target once enabled
ALL = ORDER + OPTIONAL
MAX_EXPOSURE = 4.5  # systemd-analyze security's "overall exposure level" per unit
TARGET = "proxgate.target"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze") or "/usr/bin/systemd-analyze"


def install(prefix: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(INSTALL), "--prefix", str(prefix), "--venv-from", sys.prefix,
                           *extra], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    prefix = tmp_path_factory.mktemp("robot-pc")
    r = install(prefix, "--with-acl", "--realtime")
    assert r.returncode == 0, r.stderr
    return prefix


def unitdir(root: Path) -> Path:
    return root / "etc" / "systemd" / "system"


def parse(path: Path) -> dict[str, dict[str, list[str]]]:
    """A unit with its drop-ins (``<unit>.d/*.conf`` in name order), systemd's way: keys
    may repeat (list settings accumulate), an empty assignment resets the list."""
    files = [path, *sorted((path.parent / f"{path.name}.d").glob("*.conf"))]
    out: dict[str, dict[str, list[str]]] = {}
    for f in files:
        section = None
        for raw in f.read_text().splitlines():
            line = raw.strip()
            if not line or line.startswith(("#", ";")):
                continue
            if line.startswith("[") and line.endswith("]"):
                section = out.setdefault(line[1:-1], {})
                continue
            assert section is not None, f"{f}: {raw!r} outside a section"
            k, sep, v = line.partition("=")
            assert sep, f"{f}: not a key=value line: {raw!r}"
            k, v = k.strip(), v.strip()
            if v == "":
                section[k] = []
            else:
                section.setdefault(k, []).append(v)
    return out


def words(unit: dict, section: str, key: str) -> list[str]:
    return [w for v in unit.get(section, {}).get(key, []) for w in v.split()]


def seconds(span: str) -> float:
    """A systemd time span: ``5``, ``5s``, ``500ms``, ``1min 30s``."""
    units = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0,
             "h": 3600.0, "": 1.0}
    total = 0.0
    for num, unit in re.findall(r"([\d.]+)\s*([a-z]*)", span):
        total += float(num) * units[unit]
    return total


def test_every_unit_is_shipped():
    shipped = {p.name for p in (REPO / "deploy" / "systemd").iterdir()}
    assert {f"proxgate-{n}.service" for n in ALL} | {TARGET} <= shipped, sorted(shipped)


def test_systemd_analyze_verify_is_clean(root):
    paths = [str(unitdir(root) / n) for n in (TARGET, *SERVICES,
                                                *(f"proxgate-{n}.service" for n in OPTIONAL))]
    r = subprocess.run([SYSTEMD_ANALYZE, "verify", "--man=no", *paths],
                       capture_output=True, text=True, timeout=120)
    ours = [line for line in (r.stdout + r.stderr).splitlines()
            if "proxgate" in line or str(root) in line]
    assert r.returncode == 0 and not ours, r.stdout + r.stderr


def test_start_order_is_router_gateway_controller_robot(root):
    units = {n: parse(unitdir(root) / f"proxgate-{n}.service") for n in ORDER}

    def after(name: str, seen: frozenset[str] = frozenset()) -> set[str]:
        direct = {w for w in words(units[name], "Unit", "After")
                  if w.startswith("proxgate-")}
        out = set(direct)
        for d in direct:
            n = d.removeprefix("proxgate-").removesuffix(".service")
            if n in units and n not in seen:
                out |= after(n, seen | {name})
        return out

    for earlier, later in zip(ORDER, ORDER[1:], strict=False):
        assert f"proxgate-{earlier}.service" in after(later), \
            f"{later} does not start after {earlier}"
        assert f"proxgate-{later}.service" not in after(earlier), "ordering cycle"


@pytest.mark.parametrize("name", ALL)
def test_service_is_notify_watchdog_restart_and_configured_under_etc(root, name):
    u = parse(unitdir(root) / f"proxgate-{name}.service")
    svc = u["Service"]
    assert svc.get("Type") == ["notify"]
    assert seconds(svc["WatchdogSec"][-1]) > 0
    assert svc["Restart"][-1] in ("on-failure", "always", "on-abnormal", "on-watchdog")
    exe, *args = svc["ExecStart"][-1].lstrip("-@:+!").split()
    assert exe == str(root / "opt" / "proxgate" / "venv" / "bin" / "proxgate")
    assert os.access(exe, os.X_OK)
    assert args[0] == name
    if not any(c in a for a in args for c in "%$"):  # the subcommand accepts its options
        cli.build_parser(name).parse_args(args)
    cfg_path = args[args.index("--config") + 1]
    assert cfg_path.startswith(str(root / "etc" / "proxgate")) and Path(cfg_path).is_file()
    config.load(cfg_path)  # the config the unit names is valid
    assert TARGET in words(u, "Unit", "PartOf") + words(u, "Unit", "BindsTo"), \
        "stopping proxgate.target must stop it"
    assert TARGET in words(u, "Install", "WantedBy") + words(u, "Install", "RequiredBy")


def test_journald_identifiers_are_distinct(root):
    ids = []
    for n in ALL:
        u = parse(unitdir(root) / f"proxgate-{n}.service")
        ids.append((u["Service"].get("SyslogIdentifier") or [f"(default: {n}?)"])[-1])
    # all run the same `proxgate` executable: without this journald names them alike
    assert len(set(ids)) == len(ALL) and all("proxgate" in i for i in ids), ids


def test_target_groups_the_four_services(root):
    t = parse(unitdir(root) / TARGET)
    assert set(SERVICES) <= set(words(t, "Unit", "Wants") + words(t, "Unit", "Requires"))
    assert "multi-user.target" in words(t, "Install", "WantedBy")


def test_acl_dropins_give_each_unit_its_own_identity(root):
    etc = root / "etc" / "proxgate"
    users = dict(line.split(":", 1) for line in
                 (etc / "zenoh" / "users.txt").read_text().splitlines())
    assert set(users) == {"gateway", "controller", "robot", "monitor", "record", "calibrate"}
    for user, pw in users.items():
        assert (etc / "zenoh" / f"{user}.password").read_text().strip() == pw and len(pw) >= 24
        assert (etc / "zenoh" / f"{user}.password").stat().st_mode & 0o077 == 0
    assert len(set(users.values())) == len(users)
    for n in ("gateway", "controller", "robot", "record"):
        svc = parse(unitdir(root) / f"proxgate-{n}.service")["Service"]
        env = dict(e.split("=", 1) for v in svc["Environment"] for e in v.split())
        assert env[bus.ENV_USER] == n
        cred, src = svc["LoadCredential"][-1].split(":", 1)
        assert src == str(etc / "zenoh" / f"{n}.password")
        assert env[bus.ENV_PASSWORD_FILE] == f"/run/credentials/proxgate-{n}.service/{cred}"
    router = parse(unitdir(root) / "proxgate-router.service")["Service"]
    env = dict(e.split("=", 1) for v in router["Environment"] for e in v.split())
    cred, src = router["LoadCredential"][-1].split(":", 1)
    assert src == str(etc / "zenoh" / "users.txt")
    assert env[bus.ENV_DICTIONARY_FILE] == f"/run/credentials/proxgate-router.service/{cred}"
    # the installed config names the installed ACL; the router's zenoh config builds with
    # the dictionary handed over as systemd would
    cfg = config.load(etc / "proxgate.yaml")
    assert cfg.zenoh.access_control == str(etc / "zenoh-acl.json5")
    os.environ[bus.ENV_DICTIONARY_FILE] = str(etc / "zenoh" / "users.txt")
    try:
        zc = bus.zenoh_config(cfg.zenoh, mode="router")
    finally:
        del os.environ[bus.ENV_DICTIONARY_FILE]
    assert '"dictionary_file"' in zc.get_json("transport/auth/usrpwd")
    assert '"default_permission":"deny"' in zc.get_json("access_control")


def env_of(svc: dict[str, list[str]]) -> dict[str, str]:
    return dict(e.split("=", 1) for v in svc.get("Environment", []) for e in v.split())


def test_realtime_dropins_give_fifo_to_the_loop_thread_only(root):
    prio = {}
    for n in ("robot", "gateway", "controller"):
        svc = parse(unitdir(root) / f"proxgate-{n}.service")["Service"]
        # not the whole process: zenoh's threads would get FIFO too
        assert "CPUSchedulingPolicy" not in svc and "CPUSchedulingPriority" not in svc
        prio[n] = int(env_of(svc)[realtime.ENV])
        assert realtime.priority_from_env({realtime.ENV: str(prio[n])}) == prio[n]
        assert int(svc["LimitRTPRIO"][-1]) == prio[n]  # that priority and no higher
        assert "LimitMEMLOCK" not in svc  # nothing locks memory (common/realtime.py)
        assert svc["RestrictRealtime"][-1] == "false"
        assert "sched_setscheduler" in syscalls_allowed(svc)
    assert prio["robot"] > prio["gateway"] > prio["controller"] > 0
    for n in ("router", "record"):
        svc = parse(unitdir(root) / f"proxgate-{n}.service")["Service"]
        assert realtime.ENV not in env_of(svc) and svc["RestrictRealtime"][-1] == "true"


_GROUPS: dict[str, set[str]] = {}


def expand(name: str) -> set[str]:
    """A syscall or a systemd syscall group, expanded by systemd-analyze itself."""
    if not name.startswith("@"):
        return {name}
    if name not in _GROUPS:
        r = subprocess.run([SYSTEMD_ANALYZE, "syscall-filter", "--no-pager", name],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        out: set[str] = set()
        for line in r.stdout.splitlines()[1:]:
            item = line.strip()
            if item and not item.startswith("#"):
                out |= expand(item)
        _GROUPS[name] = out
    return _GROUPS[name]


def syscalls_allowed(svc: dict[str, list[str]]) -> set[str]:
    """What a unit's SystemCallFilter= assignments allow, in order (allow-list mode)."""
    values = svc["SystemCallFilter"]
    assert not values[0].startswith("~"), "expected an allow list first"
    allowed: set[str] = set()
    for v in values:
        deny = v.startswith("~")
        items = set().union(*(expand(w) for w in v.lstrip("~").split()))
        allowed = allowed - items if deny else allowed | items
    return allowed


def exposure(*args: str) -> dict[str, float]:
    r = subprocess.run([SYSTEMD_ANALYZE, "security", "--offline=yes", "--no-pager", *args],
                       capture_output=True, text=True, timeout=120)
    found = re.findall(r"Overall exposure level for (\S+): (\d+\.\d+)", r.stdout + r.stderr)
    assert found, r.stdout + r.stderr
    return {unit: float(x) for unit, x in found}


@pytest.mark.parametrize("name", ALL)
def test_security_exposure_of_the_shipped_unit(name):
    assert os.access(SYSTEMD_ANALYZE, os.X_OK), "needs systemd-analyze (apt-get install systemd)"
    unit = REPO / "deploy" / "systemd" / f"proxgate-{name}.service"
    score = exposure(str(unit))[unit.name]
    assert score <= MAX_EXPOSURE, f"{unit.name}: exposure {score} > {MAX_EXPOSURE}"


@pytest.mark.parametrize("name", ALL)
def test_security_exposure_as_installed_with_every_dropin(root, name):
    # --root: the installed unit with its ACL and real-time drop-ins
    unit = f"proxgate-{name}.service"
    score = exposure(f"--root={root}", unit)[unit]
    assert score <= MAX_EXPOSURE, f"{unit} with drop-ins: exposure {score} > {MAX_EXPOSURE}"


def test_sandbox_keeps_what_each_unit_needs(root):
    """The sandbox must not break the units: what each one uses stays allowed."""
    for n in ALL:
        svc = parse(unitdir(root) / f"proxgate-{n}.service")["Service"]
        fams = set(words({"S": svc}, "S", "RestrictAddressFamilies"))
        # zenoh (tcp, tls), sd_notify, and netlink: glibc's getaddrinfo and the interface
        # list (seen under strace, below)
        assert {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"} <= fams, n
        assert words({"S": svc}, "S", "SystemCallFilter")[0] == "@system-service", n
        assert svc["SystemCallErrorNumber"][-1] == "EPERM", n  # a refused call fails, no kill
        assert svc.get("PrivateNetwork", ["false"])[-1] != "true", n
        # numba's JIT (controller) and libffi need writable+executable memory
        assert svc.get("MemoryDenyWriteExecute", ["false"])[-1] != "true", n
    gw = parse(unitdir(root) / "proxgate-gateway.service")["Service"]
    assert "AF_CAN" in words({"S": gw}, "S", "RestrictAddressFamilies")  # the boards' bus
    assert gw["CapabilityBoundingSet"][-1] == "CAP_NET_ADMIN"  # SO_RCVBUFFORCE only
    # the stored baselines ($STATE_DIRECTORY/baselines.json) survive restarts, writable
    # under ProtectSystem=strict
    assert gw["StateDirectory"][-1] == "proxgate"
    rec = parse(unitdir(root) / "proxgate-record.service")["Service"]
    assert "AF_CAN" in words({"S": rec}, "S", "RestrictAddressFamilies")
    assert rec["StateDirectory"][-1] == "proxgate"  # -d /var/lib/proxgate/rec is writable
    ctl = parse(unitdir(root) / "proxgate-controller.service")["Service"]
    assert ctl["CacheDirectory"][-1] == "proxgate"  # the numba kernel cache
    for n in ("router", "controller", "robot", "record"):
        svc = parse(unitdir(root) / f"proxgate-{n}.service")["Service"]
        assert svc["CapabilityBoundingSet"] == [], n  # empty: no capability at all


def test_dry_run_changes_nothing(tmp_path):
    prefix = tmp_path / "never"
    r = install(prefix, "--dry-run", "--with-acl", "--realtime")
    assert r.returncode == 0, r.stderr
    assert not prefix.exists()
    for step in ("ln -sfn", "proxgate.yaml", "proxgate.target", "zenoh-acl.json5",
                 "60-realtime.conf", "50-zenoh-identity.conf", "users.txt"):
        assert step in r.stderr, step
    r = subprocess.run([str(INSTALL), "--dry-run", "--prefix", str(prefix)],
                       capture_output=True, text=True, timeout=60)
    assert "python3 -m venv" in r.stderr and "--require-hashes" in r.stderr


def test_reinstall_keeps_config_and_passwords_and_follows_the_flags(tmp_path):
    prefix = tmp_path / "pc"
    assert install(prefix, "--with-acl", "--realtime").returncode == 0
    etc = prefix / "etc" / "proxgate"
    units = unitdir(prefix)
    conf = etc / "proxgate.yaml"
    edited = conf.read_text().replace("channel: vcan0", "channel: can0")
    conf.write_text(edited)
    pw = (etc / "zenoh" / "robot.password").read_text()
    r = install(prefix, "--with-acl")  # no --realtime this time
    assert r.returncode == 0, r.stderr
    assert conf.read_text() == edited and (etc / "proxgate.yaml.dist").is_file()
    assert "kept the existing" in r.stderr
    assert (etc / "zenoh" / "robot.password").read_text() == pw
    assert not list(units.glob("*.d/60-realtime.conf"))
    # without --with-acl no unit keeps an identity (the router has no dictionary either),
    # and the installer warns that the kept config still names the ACL
    r = install(prefix)
    assert r.returncode == 0, r.stderr
    assert "WARNING" in r.stderr and "--with-acl" in r.stderr
    for n in ORDER:
        svc = parse(units / f"proxgate-{n}.service")["Service"]
        unset = words({"S": svc}, "S", "UnsetEnvironment")
        assert {bus.ENV_USER, bus.ENV_PASSWORD_FILE, bus.ENV_DICTIONARY_FILE} <= set(unset)
        assert "LoadCredential" not in svc
    assert install(prefix, "--bogus").returncode == 2


# -- the sandbox against what the daemons really do ---------------------------------------

STRACE = shutil.which("strace")
SYSCALL_RE = re.compile(r"^\d+\s+([a-z0-9_]+)\(", re.M)
SOCKET_RE = re.compile(r"^\d+\s+socket\((AF_[A-Z0-9]+)", re.M)


def traced_run(argv: list[str], seconds: float, out: Path,
               before_stop: Any = None) -> tuple[set[str], set[str], str]:
    """Run ``argv`` under strace -f for ``seconds``, SIGTERM it; (syscalls, families, log)."""
    log = out.with_suffix(".log")
    with open(log, "wb") as lf:
        st = subprocess.Popen([STRACE, "-f", "-qq", "-o", str(out), "--", *argv],
                              stdout=lf, stderr=subprocess.STDOUT, cwd=REPO,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            time.sleep(seconds)
            if before_stop is not None:
                before_stop()
            kids = Path(f"/proc/{st.pid}/task/{st.pid}/children").read_text().split()
            for k in kids:
                os.kill(int(k), signal.SIGTERM)
            st.wait(timeout=60)
        finally:
            if st.poll() is None:
                st.kill()
                st.wait()
    text = out.read_text(errors="replace")
    return set(SYSCALL_RE.findall(text)), set(SOCKET_RE.findall(text)), log.read_text()


def daemon_argv(name: str, router: str, tmp: Path, fake_port: int) -> list[str]:
    base = {
        "router": ["router", "--router", router.replace("7447", "0"), "--listen",
                   f"tcp/127.0.0.1:{free_port()}"],
        "gateway": ["gateway", "--can", "virtual:idle", "--router", router],
        "controller": ["controller", "--router", router],
        "robot": ["robot", "--backend", "ur-cb2", "--router", router, "--ur-host",
                  "127.0.0.1", "--ur-port", str(fake_port)],
        "robot-pybullet": ["robot", "--backend", "pybullet", "--router", router],
        "record": ["record", "--router", router, "-o", str(tmp / "rec.mcap")],
    }[name]
    return proxgate_argv(*base)


@pytest.mark.parametrize("name", ["router", "gateway", "controller", "robot",
                                  "robot-pybullet", "record"])
def test_daemons_make_only_the_syscalls_and_sockets_their_sandbox_allows(
        root, name, zenoh_router, tmp_path):
    """Each daemon runs a few seconds under strace: every system call it makes is in its
    unit's SystemCallFilter= (expanded by systemd-analyze) and every socket family in
    RestrictAddressFamilies=. (A real CAN socket, AF_CAN, is allowed for the gateway and
    the recorder; here the gateway reads python-can's virtual bus.)"""
    assert STRACE, "needs strace (scripts/setup installs it)"
    unit = "robot" if name.startswith("robot") else name
    svc = parse(unitdir(root) / f"proxgate-{unit}.service")["Service"]
    allowed = syscalls_allowed(svc)
    families = set(words({"S": svc}, "S", "RestrictAddressFamilies"))
    with FakeUrServer(port=0) as fake:
        calls, fams, log = traced_run(daemon_argv(name, zenoh_router.endpoint, tmp_path,
                                                  fake.port), 8.0 * SLOWDOWN,
                                      tmp_path / "trace")
        if name == "robot":
            assert fake.connections >= 1, log
    assert "Traceback" not in log, log[-3000:]
    assert len(calls) > 20, "nothing traced"
    refused = calls - allowed
    assert not refused, f"{name}: system calls the unit's filter refuses: {sorted(refused)}"
    assert fams <= families, f"{name}: socket families {sorted(fams - families)} not allowed"
