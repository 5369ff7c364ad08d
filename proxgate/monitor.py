"""``proxgate monitor``: a live terminal view of the cell, built from zenoh alone.

``MonitorState`` is the pure core: it ingests ``(key, payload, t)`` samples and liveliness
changes ``(key, alive, t)`` and renders, at any time ``t``, a snapshot dict (``--json``) or
a rich table: the boards (distance, material, health, rate), the controller (mode,
algorithm, tank energy, K, D, QP), the command, the robot (joint speeds, TCP speed,
watchdog) and the proxgate processes alive.  Data older than its topic's staleness limit,
or whose publishing process's liveliness token went away, is marked STALE; malformed
messages are counted (per topic), never trusted.  The shell subscribes at the router
(``--router`` works from another machine), feeds the core from a queue, and redraws.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import queue
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from common import bus, topics
from common.config import Config
from common.process import StopFlag, add_config_args, load_config

# Seconds without a message after which a topic's data is stale (its nominal period times
# a few): proximity 100 Hz, health 1 Hz, controller/command/joints 125 Hz, robot/status 10 Hz.
STALE_AFTER_S: dict[str, float] = {
    "proximity": 0.5, "health": 3.0, "gateway": 3.0, "controller": 0.5, "command": 0.5,
    "joints": 0.5, "robot": 1.5,
}
PUBLISHER = {"proximity": "gateway", "health": "gateway", "gateway": "gateway",
             "controller": "controller", "command": "controller", "joints": "robot",
             "robot": "robot"}
EXPECTED_PROCESSES = ("router", "gateway", "controller", "robot")
HEALTH_STATES = ("unknown", "ok", "stale", "lost", "fault")


class Malformed(ValueError):
    pass


def _num(msg: dict[str, Any], name: str, optional: bool = True,
         nullable: bool = True) -> float | None:
    if name not in msg:
        if optional:
            return None
        raise Malformed(f"missing {name}")
    v = msg[name]
    if v is None and nullable:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise Malformed(f"{name}: expected a finite number, got {v!r}")
    return float(v)


def _str(msg: dict[str, Any], name: str, optional: bool = True) -> str | None:
    v = msg.get(name)
    if v is None:
        if optional:
            return None
        raise Malformed(f"missing {name}")
    if not isinstance(v, str):
        raise Malformed(f"{name}: expected a string, got {v!r}")
    return v


def _vec(msg: dict[str, Any], name: str, optional: bool = True) -> list[float] | None:
    if name not in msg and optional:
        return None
    try:
        return topics.finite_vector(msg, name, 6)
    except topics.PayloadError as e:
        raise Malformed(str(e)) from None


@dataclass
class _Stream:
    """The latest valid message of one key, its arrival times and count."""

    msg: dict[str, Any] | None = None
    t_last: float | None = None
    t_first: float | None = None
    count: int = 0
    arrivals: deque[float] = field(default_factory=deque)

    def add(self, msg: dict[str, Any], t: float, window: float) -> None:
        self.msg, self.t_last = msg, t
        if self.t_first is None:
            self.t_first = t
        self.count += 1
        self.arrivals.append(t)
        while self.arrivals and self.arrivals[0] <= t - window:
            self.arrivals.popleft()

    def rate(self, t: float, window: float) -> float:
        """Messages per second over the last ``window`` seconds (or since the first one,
        for a stream younger than that)."""
        # arrivals are in receive order, i.e. sorted
        n = bisect.bisect_right(self.arrivals, t) - bisect.bisect_right(self.arrivals,
                                                                         t - window)
        if self.t_first is None or n <= 0:
            return 0.0
        span = min(window, t - self.t_first)
        return n / span if span > 0 else 0.0

    def age(self, t: float) -> float | None:
        return None if self.t_last is None else max(0.0, t - self.t_last)


class MonitorState:
    """Everything the monitor knows, from zenoh samples alone (pure; time is an argument).

    ``boards``: (id, name) of the configured boards, shown even before any data.
    ``stale_after``: seconds per topic kind (``STALE_AFTER_S`` keys) or one number for all.
    """

    def __init__(self, robot: str = "ur10", boards: Sequence[tuple[int, str]] = (),
                 stale_after: dict[str, float] | float | None = None,
                 rate_window_s: float = 2.0):
        self.robot = robot
        self.prefix = topics.key(robot, "")
        self.board_names = {int(b): str(n) for b, n in boards}
        if isinstance(stale_after, (int, float)):
            self.stale_after = {k: float(stale_after) for k in STALE_AFTER_S}
        else:
            self.stale_after = {**STALE_AFTER_S, **(stale_after or {})}
        self.window = float(rate_window_s)
        self.proximity: dict[int, _Stream] = {}
        self.health: dict[int, _Stream] = {}
        self.single: dict[str, _Stream] = {k: _Stream() for k in
                                           ("controller", "command", "joints", "robot",
                                            "gateway", "task")}
        self.topics: dict[str, _Stream] = {}
        self.processes: dict[str, dict[str, Any]] = {}
        self.malformed: dict[str, int] = {}
        self.last_malformed: dict[str, Any] | None = None
        self.foreign = 0  # samples outside proxgate/<robot>/ (ignored)
        self.connected: bool | None = None
        self.connected_since: float | None = None
        self.messages = 0

    @classmethod
    def from_config(cls, cfg: Config, **kw: Any) -> MonitorState:
        return cls(cfg.robot, [(b.id, b.name) for b in cfg.boards], **kw)

    # ------------------------------------------------------------------ ingest

    def ingest(self, key: str, payload: bytes | bytearray | memoryview | str,
               t: float) -> bool:
        """One sample received at ``t``; False if it was malformed or not ours."""
        if not key.startswith(self.prefix):
            self.foreign += 1
            return False
        rest = key[len(self.prefix):].split("/")
        kind = rest[0] if rest else ""
        try:
            msg = topics.loads(payload)
            stream = self._route(rest, msg)
        except (topics.PayloadError, Malformed) as e:
            self._bad(key, kind, str(e), t)
            return False
        self.messages += 1
        self.topics.setdefault(key, _Stream()).add({}, t, self.window)
        if stream is not None:
            stream.add(msg, t, self.window)
        return True

    def _route(self, rest: list[str], msg: dict[str, Any]) -> _Stream | None:
        kind = rest[0]
        if kind in ("proximity", "health"):
            if len(rest) != 2 or not rest[1].isdigit():
                raise Malformed(f"{kind}: key must end in a board number")
            board = int(rest[1])
            b = msg.get("board")
            if isinstance(b, bool) or b != board:
                raise Malformed(f"board {b!r} does not match the key's board {board}")
            if kind == "proximity":
                d = _num(msg, "distance_mm", optional=False)
                if d is not None and d < 0:
                    raise Malformed(f"distance_mm: negative {d}")
                _str(msg, "material", optional=False)
                _num(msg, "approach_speed_mm_s")
                _str(msg, "health")
                return self.proximity.setdefault(board, _Stream())
            state = _str(msg, "state", optional=False)
            if state not in HEALTH_STATES:
                raise Malformed(f"state: expected one of {HEALTH_STATES}, got {state!r}")
            _str(msg, "reason")
            return self.health.setdefault(board, _Stream())
        sub = "/".join(rest)
        if sub == "controller/status":
            _str(msg, "mode", optional=False)
            for f in ("tank_energy_j", "damping_ratio", "nearest_mm"):
                _num(msg, f)
            return self.single["controller"]
        if sub == "cmd/joint_velocity":
            _vec(msg, "qd", optional=False)
            _str(msg, "mode", optional=False)
            return self.single["command"]
        if sub == "state/joints":
            _vec(msg, "qd", optional=False)
            return self.single["joints"]
        if sub == "robot/status":
            _num(msg, "tcp_speed_m_s")
            _vec(msg, "qd")
            return self.single["robot"]
        if sub == "gateway/stats":
            return self.single["gateway"]
        if sub == "task/status":
            _str(msg, "goal_id", optional=False)
            _str(msg, "status", optional=False)
            _num(msg, "remaining_rad")
            return self.single["task"]
        return None  # other proxgate topics: counted and rated only

    def _bad(self, key: str, kind: str, reason: str, t: float) -> None:
        k = kind or "(empty)"
        self.malformed[k] = self.malformed.get(k, 0) + 1
        self.last_malformed = {"key": key, "reason": reason, "t": t}

    def liveliness(self, key: str, alive: bool, t: float) -> None:
        """A liveliness token ``proxgate/<robot>/alive/<process>`` appeared or went away."""
        prefix = topics.alive(self.robot, "")
        if not key.startswith(prefix) or not key[len(prefix):]:
            return
        name = key[len(prefix):]
        p = self.processes.get(name)
        if p is None or p["alive"] != bool(alive):
            self.processes[name] = {"alive": bool(alive), "since": t}

    def set_connected(self, connected: bool, t: float) -> None:
        if connected != self.connected:
            self.connected, self.connected_since = connected, t

    # ------------------------------------------------------------------ snapshot

    def _publisher_gone(self, kind: str) -> bool:
        p = self.processes.get(PUBLISHER.get(kind, ""))
        return p is not None and not p["alive"]

    def _fresh(self, s: _Stream, kind: str, t: float) -> dict[str, Any]:
        age = s.age(t)
        stale = age is None or age > self.stale_after[kind] or self._publisher_gone(kind)
        return {"seen": s.t_last is not None, "stale": stale,
                "age_s": None if age is None else round(age, 3),
                "rate_hz": round(s.rate(t, self.window), 2)}

    def snapshot(self, t: float) -> dict[str, Any]:
        """Everything, as a JSON-serialisable dict, with staleness computed at ``t``."""
        boards: dict[str, Any] = {}
        for b in sorted(set(self.board_names) | set(self.proximity) | set(self.health)):
            p = self.proximity.get(b, _Stream())
            h = self.health.get(b, _Stream())
            m = p.msg or {}
            row = {"name": self.board_names.get(b, f"board{b}"), **self._fresh(p, "proximity", t),
                   "distance_mm": m.get("distance_mm"), "material": m.get("material"),
                   "approach_speed_mm_s": m.get("approach_speed_mm_s"),
                   "health": None, "health_reason": None, "health_stale": True}
            if h.msg is not None:
                hf = self._fresh(h, "health", t)
                row.update(health=h.msg["state"], health_reason=h.msg.get("reason"),
                           health_stale=hf["stale"])
            elif "health" in m:
                row.update(health=m["health"], health_stale=row["stale"])
            boards[str(b)] = row
        c = self.single["controller"]
        cm = c.msg or {}
        controller = {**self._fresh(c, "controller", t), **{
            k: cm.get(k) for k in (
                "mode", "algorithm", "reason", "tank_energy_j", "stiffness_n_m",
                "damping_ns_m", "damping_ratio", "qp_status", "qp_ok", "qp_active",
                "nearest_mm", "nearest_material", "nearest_board", "boards_bad", "passive",
                "v_allowed_m_s")}}
        cmd = self.single["command"]
        cmdm = cmd.msg or {}
        command = {**self._fresh(cmd, "command", t), "mode": cmdm.get("mode"),
                   "reason": cmdm.get("reason"), "algorithm": cmdm.get("algorithm"),
                   "qd": cmdm.get("qd")}
        j, r = self.single["joints"], self.single["robot"]
        jm, rm = j.msg or {}, r.msg or {}
        rf = self._fresh(r, "robot", t)
        robot = {**self._fresh(j, "joints", t), "qd": jm.get("qd"), "source": jm.get("source"),
                 "tcp_speed_m_s": rm.get("tcp_speed_m_s"), "watchdog": rm.get("watchdog"),
                 "backend": rm.get("backend"), "connected": rm.get("connected"),
                 "status_seen": rf["seen"], "status_stale": rf["stale"],
                 "status_age_s": rf["age_s"]}
        g = self.single["gateway"]
        gateway = {**self._fresh(g, "gateway", t), **{
            k: (g.msg or {}).get(k) for k in ("frames_total", "kernel_drops", "dropped")}}
        tm = self.single["task"].msg or {}
        task = {"seen": self.single["task"].t_last is not None, **{
            k: tm.get(k) for k in ("goal_id", "status", "reason", "remaining_rad",
                                   "queued")}}
        procs = {name: dict(self.processes.get(name, {"alive": False, "since": None}),
                            seen=name in self.processes)
                 for name in sorted(set(EXPECTED_PROCESSES) | set(self.processes))}
        topics_out = {k: {"count": s.count, "rate_hz": round(s.rate(t, self.window), 2),
                          "age_s": round(s.age(t) or 0.0, 3)}
                      for k, s in sorted(self.topics.items())}
        return {
            "t": t, "robot_name": self.robot,
            "router": {"connected": bool(self.connected), "since": self.connected_since},
            "boards": boards, "controller": controller, "command": command, "robot": robot,
            "gateway": gateway, "processes": procs, "task": task,
            "malformed": {"total": sum(self.malformed.values()),
                          "by_topic": dict(self.malformed), "last": self.last_malformed},
            "messages": self.messages, "foreign": self.foreign, "topics": topics_out,
        }

    # ------------------------------------------------------------------ rendering

    def render(self, t: float) -> Any:
        """A rich renderable of the snapshot at ``t``, laid out for the terminal it is
        drawn on (:class:`View`)."""
        return View(self.snapshot(t))


def _f(v: Any, fmt: str = "{:.1f}", none: str = "-") -> str:
    if v is None:
        return none
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float)):
        return fmt.format(v)
    if isinstance(v, list):
        return " ".join(_f(x, fmt) for x in v) if v else "[]"
    return str(v)


def _age(row: dict[str, Any]) -> str:
    if not row.get("seen"):
        return "[dim]no data[/]"
    text = f"{row['age_s']:.2f}s"
    return f"[bold red]STALE {text}[/]" if row["stale"] else text


# below this size the compact layout is drawn (everything on one 80x24 screen)
FULL_MIN_WIDTH = 120
FULL_MIN_HEIGHT = 40


class View:
    """A snapshot drawn in the layout that fits the console: the full tables from
    ``FULL_MIN_WIDTH`` x ``FULL_MIN_HEIGHT`` up, else the compact one, which keeps every
    section (boards, controller, robot, processes) on an 80x24 terminal."""

    def __init__(self, snap: dict[str, Any]):
        self.snap = snap

    def __rich_console__(self, console: Any, options: Any) -> Any:
        full = options.max_width >= FULL_MIN_WIDTH and console.height >= FULL_MIN_HEIGHT
        yield render_snapshot(self.snap) if full else render_compact(self.snap)


HEALTH_COLOUR = {"ok": "green", "stale": "yellow", "lost": "red", "fault": "red",
                 "unknown": "dim"}


def _header(snap: dict[str, Any]) -> Any:
    from rich.text import Text

    router = snap["router"]
    return Text.from_markup(
        f"[bold]proxgate monitor[/] robot [bold]{snap['robot_name']}[/]   router: "
        + ("[green]connected[/]" if router["connected"] else "[bold red]NOT CONNECTED[/]")
        + f"   messages {snap['messages']}   malformed "
        + (f"[bold red]{snap['malformed']['total']}[/]" if snap["malformed"]["total"]
           else "0"))


def _health_cell(b: dict[str, Any]) -> str:
    h = b["health"] or "-"
    if b["health"] is not None and b["health_stale"]:
        return f"[yellow]{h}?[/]"
    return f"[{HEALTH_COLOUR.get(h, 'white')}]{h}[/]"


def _process_cell(p: dict[str, Any]) -> str:
    if not p["seen"]:
        return "[dim]not seen[/]"
    return "[green]alive[/]" if p["alive"] else "[bold red]GONE[/]"


def _gateway_line(g: dict[str, Any]) -> str:
    if not g["seen"]:
        return "gateway: [dim]no stats[/]"
    return (f"gateway: {_f(g['frames_total'], '{}')} frames, kernel drops "
            f"{_f(g['kernel_drops'], '{}')}, stats age {_age(g)}")


def _malformed_line(snap: dict[str, Any]) -> Any:
    from rich.text import Text

    m = snap["malformed"]
    if not m["total"]:
        return None
    last = m["last"] or {}
    return Text(f"malformed: {m['total']} "
                f"({', '.join(f'{k} {v}' for k, v in sorted(m['by_topic'].items()))})"
                f"; last on {last.get('key')}: {last.get('reason')}", style="red",
                overflow="ellipsis", no_wrap=True)


def _task_line(t: dict[str, Any]) -> str:
    """The current goal (task/status): id, status, distance to go."""
    from rich.markup import escape

    if not t.get("seen"):
        return "goal -"
    st = t.get("status") or "-"
    colour = {"succeeded": "green", "aborted": "red", "stuck": "red", "stopped": "yellow",
              "slowed": "yellow"}.get(st)
    st = f"[{colour}]{st}[/]" if colour else st
    rem = t.get("remaining_rad")
    return (f"goal {escape(str(t.get('goal_id'))[:12])} {st}"
            + ("" if rem is None else f" {rem:.2f} rad"))


def render_compact(snap: dict[str, Any]) -> Any:
    """Every section on one 80x24 screen: boards on the left, controller, robot and
    processes on the right, joint speeds across the bottom."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    bt = Table(box=None, pad_edge=False, padding=(0, 1), show_edge=False,
               title="boards", title_justify="left", title_style="bold")
    for col, just in (("id", "right"), ("name", "left"), ("mm", "right"), ("mat", "left"),
                      ("health", "left"), ("Hz", "right")):
        bt.add_column(col, justify=just, no_wrap=True, overflow="crop",
                      max_width=12 if col == "name" else None)
    for bid, b in snap["boards"].items():
        dist = "none" if b["seen"] and b["distance_mm"] is None else _f(b["distance_mm"])
        # the reason is in the full layout; here the state alone
        bt.add_row(bid, b["name"], dist, (b["material"] or "-")[:5], _health_cell(b),
                   _f(b["rate_hz"], "{:.0f}"),
                   style="dim" if b["stale"] else "")
    c, cmd, r = snap["controller"], snap["command"], snap["robot"]
    mode = _f(c["mode"])
    if c["seen"] and c["stale"]:
        mode = f"[bold red]STALE[/] ({mode})"
    wd = _f(r["watchdog"])
    if r["status_seen"] and r["status_stale"]:
        wd = f"[bold red]STALE[/] ({wd})"
    lines = [
        "[bold]controller[/]",
        f"{mode} {_f(c['algorithm'])}",
        f"reason {_f(c['reason'])}",
        f"tank {_f(c['tank_energy_j'], '{:.3f}')} J  zeta {_f(c['damping_ratio'], '{:.2f}')}",
        f"K {_f(c['stiffness_n_m'], '{:.0f}')} D {_f(c['damping_ns_m'], '{:.0f}')}  "
        f"QP {_f(c['qp_status'])} act {len(c['qp_active'] or [])}",
        _task_line(snap.get("task") or {}),
        f"near {_f(c['nearest_mm'])} mm {_f(c['nearest_material'])} "
        f"b{_f(c['nearest_board'], '{}')}",
        f"status {_f(c['rate_hz'], '{:.0f}')} Hz {_age(c)}",
        f"cmd {_f(cmd['mode'])} {_f(cmd['rate_hz'], '{:.0f}')} Hz {_age(cmd)}",
        "[bold]robot[/]",
        f"TCP {_f(r['tcp_speed_m_s'], '{:.3f}')} m/s  wd {wd}",
        f"{_f(r['backend'])} / {_f(r['source'])}",
        f"state {_f(r['rate_hz'], '{:.0f}')} Hz {_age(r)}",
        "[bold]processes[/]",
    ]
    procs = list(snap["processes"].items())
    for i in range(0, len(procs), 2):
        lines.append("  ".join(f"{n} {_process_cell(p)}" for n, p in procs[i:i + 2]))
    side = Table.grid()
    side.add_column(no_wrap=True, overflow="ellipsis")
    for line in lines:
        side.add_row(Text.from_markup(line, overflow="ellipsis"))
    body = Table.grid(padding=(0, 2))
    body.add_column(no_wrap=True, min_width=38)
    body.add_column(no_wrap=True, max_width=36)
    body.add_row(bt, side)
    parts: list[Any] = [
        _header(snap), Text.from_markup(_gateway_line(snap["gateway"])), body,
        Text.from_markup(f"qd robot {_f(r['qd'], '{:+.2f}')}", overflow="ellipsis"),
        Text.from_markup(f"qd cmd   {_f(cmd['qd'], '{:+.2f}')}", overflow="ellipsis"),
    ]
    m = _malformed_line(snap)
    if m is not None:
        parts.append(m)
    return Group(*parts)


def render_snapshot(snap: dict[str, Any]) -> Any:
    """The full layout (a terminal of at least ``FULL_MIN_WIDTH`` x ``FULL_MIN_HEIGHT``)."""
    from rich import box
    from rich.console import Group
    from rich.markup import escape
    from rich.table import Table
    from rich.text import Text

    head = _header(snap)
    bt = Table(title="boards", box=box.SIMPLE_HEAD, title_justify="left", pad_edge=False,
               show_edge=False, title_style="bold")
    reasons = any(b["health_reason"] for b in snap["boards"].values())
    cols = ["id", "name", "dist mm", "material", "appr mm/s", "health", "rate Hz", "age"]
    if reasons:
        cols.insert(6, "reason")
    for col in cols:
        bt.add_column(col, no_wrap=True, justify="right" if col in (
            "id", "dist mm", "appr mm/s", "rate Hz") else "left")
    for bid, b in snap["boards"].items():
        dist = "none" if b["seen"] and b["distance_mm"] is None else _f(b["distance_mm"])
        row = [bid, b["name"], dist, _f(b["material"]), _f(b["approach_speed_mm_s"]),
               _health_cell(b), _f(b["rate_hz"]), _age(b)]
        if reasons:
            row.insert(6, _f(b["health_reason"]))
        bt.add_row(*row, style="dim" if b["stale"] else "")
    c, cmd = snap["controller"], snap["command"]
    ct = Table(title="controller", show_header=False, title_justify="left", box=None,
               pad_edge=False, title_style="bold")
    ct.add_column("k")
    ct.add_column("v")
    mode = _f(c["mode"])
    if c["seen"] and c["stale"]:
        mode = f"[bold red]STALE[/] (last {mode})"
    ct.add_row("mode / algorithm", f"{mode} / {_f(c['algorithm'])}")
    ct.add_row("reason", _f(c["reason"]))
    ct.add_row("tank energy J", _f(c["tank_energy_j"], "{:.3f}"))
    ct.add_row("K N/m  D Ns/m  zeta", f"{_f(c['stiffness_n_m'])}  {_f(c['damping_ns_m'])}  "
               f"{_f(c['damping_ratio'], '{:.2f}')}")
    ct.add_row("QP", f"{_f(c['qp_status'])} active {_f(c['qp_active'])}")
    ct.add_row("nearest", f"{_f(c['nearest_mm'])} mm {_f(c['nearest_material'])} "
               f"(board {_f(c['nearest_board'], '{}')})")
    ct.add_row("status rate / age", f"{_f(c['rate_hz'])} Hz / {_age(c)}")
    ct.add_row("command", f"{_f(cmd['mode'])}  qd {_f(cmd['qd'], '{:+.3f}')}")
    ct.add_row("command rate / age", f"{_f(cmd['rate_hz'])} Hz / {_age(cmd)}")
    tk = snap.get("task") or {}
    ct.add_row("goal", _task_line(tk)[5:] + (f"  {escape(tk['reason'])}" if tk.get("reason")
                                             else ""))
    r = snap["robot"]
    rt = Table(title="robot", show_header=False, title_justify="left", box=None,
               pad_edge=False, title_style="bold")
    rt.add_column("k")
    rt.add_column("v")
    rt.add_row("joint speeds rad/s", _f(r["qd"], "{:+.3f}"))
    rt.add_row("TCP speed m/s", _f(r["tcp_speed_m_s"], "{:.3f}"))
    wd = _f(r["watchdog"])
    if r["status_seen"] and r["status_stale"]:
        wd = f"[bold red]STALE[/] (last {wd})"
    rt.add_row("watchdog", wd)
    rt.add_row("backend / source", f"{_f(r['backend'])} / {_f(r['source'])}")
    rt.add_row("state rate / age", f"{_f(r['rate_hz'])} Hz / {_age(r)}")
    pt = Table(title="processes", show_header=False, title_justify="left", box=None,
               pad_edge=False, title_style="bold")
    pt.add_column("process")
    pt.add_column("state")
    for name, p in snap["processes"].items():
        pt.add_row(name, _process_cell(p))
    low = Table.grid(padding=(0, 4))
    low.add_row(rt, pt)
    parts: list[Any] = [head, Text.from_markup(_gateway_line(snap["gateway"])), bt, ct, low]
    m = _malformed_line(snap)
    if m is not None:
        parts.append(m)
    return Group(*parts)


# ---------------------------------------------------------------------- shell


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_args(p)
    p.epilog = ("Run on the robot PC or on any machine that reaches the router "
                "(--router tcp/ROBOT-PC:7447, or a tls/ endpoint). Data older than its "
                "topic's limit, or whose publisher's liveliness token went away, is shown "
                "STALE. Exit code with --once: 0, or 1 if the router was never reached.")
    p.add_argument("--once", metavar="S", type=float, default=None,
                   help="collect for S seconds, print one snapshot and exit")
    p.add_argument("--json", action="store_true",
                   help="print snapshots as JSON (one line each) instead of the table")
    p.add_argument("--interval", metavar="S", type=float, default=0.25,
                   help="seconds between redraws (JSON lines: between snapshots; default 0.25)")
    p.add_argument("--stale-after", metavar="S", type=float, default=None,
                   help="one staleness limit in seconds for every topic (default per topic: "
                   + ", ".join(f"{k} {v:g}" for k, v in STALE_AFTER_S.items()) + ")")
    p.add_argument("--name", metavar="NAME", default="monitor",
                   help="process name of this monitor's liveliness token (default monitor)")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    if args.once is not None and not args.once >= 0:
        print("proxgate monitor: --once needs a number of seconds >= 0", file=sys.stderr)
        return 2
    if not args.interval > 0:
        print("proxgate monitor: --interval must be > 0", file=sys.stderr)
        return 2
    stop = StopFlag().install()
    state = MonitorState.from_config(cfg, stale_after=args.stale_after)
    inbox: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
    deadline = time.monotonic() + args.once if args.once is not None else None
    session = None
    decls: list[Any] = []
    live = None
    if args.once is None and not args.json:
        from rich.live import Live

        live = Live(state.render(time.time()), auto_refresh=False, screen=False,
                    redirect_stderr=False)
        live.start()
    try:
        next_draw = 0.0
        next_link = 0.0
        while not stop.is_set():
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                break
            if session is None:
                left = 1.0 if deadline is None else deadline - now
                session = bus.open_client_until(cfg.zenoh, stop, deadline=0.0,
                                                attempt_s=min(1.0, max(0.1, left)))
                if session is not None:
                    decls = _declare(session, cfg.robot, args.name, inbox)
            while True:
                try:
                    item = inbox.get_nowait()
                except queue.Empty:
                    break
                if item[0] == "s":
                    state.ingest(item[1], item[2], item[3])
                else:
                    state.liveliness(item[1], item[2], item[3])
            t = time.time()
            if now >= next_link:
                state.set_connected(session is not None and bool(
                    list(session.info.routers_zid())), t)
                next_link = now + 0.5
            if deadline is None and now >= next_draw:
                if live is not None:
                    live.update(state.render(t), refresh=True)
                else:
                    print(json.dumps(state.snapshot(t)), flush=True)
                next_draw = now + args.interval
            stop.wait(0.05)
        if session is not None:
            while True:
                try:
                    item = inbox.get_nowait()
                except queue.Empty:
                    break
                if item[0] == "s":
                    state.ingest(item[1], item[2], item[3])
                else:
                    state.liveliness(item[1], item[2], item[3])
            state.set_connected(bool(list(session.info.routers_zid())), time.time())
    finally:
        if live is not None:
            live.stop()
        for d in reversed(decls):
            d.undeclare()
        if session is not None:
            session.close()
    if args.once is not None:
        snap = state.snapshot(time.time())
        if args.json:
            print(json.dumps(snap), flush=True)
        else:
            from rich.console import Console

            Console(width=None if sys.stdout.isatty() else FULL_MIN_WIDTH,
                    height=None if sys.stdout.isatty() else FULL_MIN_HEIGHT).print(View(snap))
        return 0 if snap["router"]["connected"] else 1
    return 0


def _declare(session: Any, robot: str, name: str,
             inbox: queue.SimpleQueue[tuple[Any, ...]]) -> list[Any]:
    import zenoh

    put = inbox.put
    return [
        session.declare_subscriber(
            topics.key(robot, "**"),
            lambda s: put(("s", str(s.key_expr), s.payload.to_bytes(), time.time()))),
        session.liveliness().declare_subscriber(
            topics.alive(robot, "*"),
            lambda s: put(("l", str(s.key_expr), s.kind == zenoh.SampleKind.PUT, time.time())),
            history=True),
        session.liveliness().declare_token(topics.alive(robot, name)),
    ]
