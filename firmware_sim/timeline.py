"""Ground truth for the simulated boards: a scripted timeline file, or world/truth payloads.

Timeline file (YAML, docs/firmware_sim.md)::

    duration_s: 10            # optional
    boards:                   # boards not listed see nothing the whole time
      3:
        - {t: 0.0, distance_mm: null, material: none}
        - {t: 1.0, distance_mm: 180, material: human}
        - {t: 3.0, distance_mm: 40, material: human}
    faults:
      - {board: 5, kind: silent, at_s: 2.0, duration_s: 3.0}
      - {board: 9, kind: sensor-error, at_s: 4.0, flag: ind_watchdog}
    temperature:              # optional: board temperature keypoints (degC), linear
      all: [{t: 0, celsius: 25}, {t: 60, celsius: 35}]
      3: [{t: 0, celsius: 20}]

Distance is linear between two keypoints that both have one; the material is the one of
the keypoint at or before ``t``. Before the first keypoint, between a keypoint with
``distance_mm: null`` (or ``material: none``) and the next one, the board sees nothing;
from a keypoint with a distance to one without, the distance is held until then; after
the last keypoint its values hold.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from common.config import ConfigError
from common.topics import PayloadError
from firmware_sim.faults import FAULT_KINDS, Fault
from protocol import codec

MATERIALS = ("human", "metal", "plastic", "human+metal", "none")
NOTHING: tuple[float | None, str] = (None, "none")


@dataclass(frozen=True)
class Keypoint:
    t: float
    distance_mm: float | None
    material: str


class Track:
    """Keypoints of one board, evaluated at any time."""

    def __init__(self, points: list[Keypoint]):
        self.points = points
        self._ts = [p.t for p in points]

    def at(self, t: float) -> tuple[float | None, str]:
        i = bisect.bisect_right(self._ts, t) - 1
        if i < 0:
            return NOTHING
        p = self.points[i]
        if p.distance_mm is None or p.material == "none":
            return NOTHING
        if i + 1 < len(self.points):
            q = self.points[i + 1]
            if q.distance_mm is not None and q.material != "none" and q.t > p.t:
                a = (t - p.t) / (q.t - p.t)
                return p.distance_mm + a * (q.distance_mm - p.distance_mm), p.material
        return p.distance_mm, p.material


class Ramp:
    """Piecewise-linear scalar (temperature), held before the first and after the last."""

    def __init__(self, points: list[tuple[float, float]]):
        self.ts = [p[0] for p in points]
        self.vs = [p[1] for p in points]

    def at(self, t: float) -> float:
        i = bisect.bisect_right(self.ts, t) - 1
        if i < 0:
            return self.vs[0]
        if i + 1 >= len(self.ts):
            return self.vs[-1]
        a = (t - self.ts[i]) / (self.ts[i + 1] - self.ts[i])
        return self.vs[i] + a * (self.vs[i + 1] - self.vs[i])


@dataclass
class Timeline:
    path: str
    tracks: dict[int, Track] = field(default_factory=dict)
    faults: list[Fault] = field(default_factory=list)
    duration_s: float | None = None
    temperature: dict[int | str, Ramp] = field(default_factory=dict)

    def truth(self, board: int, t: float) -> tuple[float | None, str]:
        tr = self.tracks.get(board)
        return tr.at(t) if tr is not None else NOTHING

    def temperature_c(self, board: int, t: float) -> float | None:
        r = self.temperature.get(board) or self.temperature.get("all")
        return r.at(t) if r is not None else None


def _num(file: str, key: str, v: Any, lo: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(file, key, "a finite number", v)
    if lo is not None and v < lo:
        raise ConfigError(file, key, f"a number >= {lo}", v)
    return float(v)


def _mapping(file: str, key: str, v: Any, allowed: set[str], required: set[str] = frozenset()
             ) -> dict:
    if not isinstance(v, dict):
        raise ConfigError(file, key or "(file)", "a mapping", v)
    for k in v:
        if k not in allowed:
            raise ConfigError(file, f"{key}.{k}" if key else str(k),
                              f"one of the keys {sorted(allowed)}", "unknown key")
    for k in required:
        if k not in v:
            raise ConfigError(file, f"{key}.{k}" if key else k, "a value (required)", None)
    return v


def _board_id(file: str, key: str, k: Any) -> int:
    try:
        b = int(k)
    except (TypeError, ValueError):
        raise ConfigError(file, key, "a board id 1..15", k) from None
    if isinstance(k, bool) or not codec.BOARD_MIN <= b <= codec.BOARD_MAX or str(b) != str(k):
        raise ConfigError(file, key, "a board id 1..15", k)
    return b


def parse_timeline(data: Any, file: str = "<timeline>",
                   board_ids: tuple[int, ...] | None = None) -> Timeline:
    """Validate a timeline; every error names the file and the key (``ConfigError``)."""
    top = _mapping(file, "", data if data is not None else {},
                   {"duration_s", "boards", "faults", "temperature"})
    tl = Timeline(path=file)
    if "duration_s" in top and top["duration_s"] is not None:
        tl.duration_s = _num(file, "duration_s", top["duration_s"], 0.0)
        if tl.duration_s <= 0:
            raise ConfigError(file, "duration_s", "a duration > 0", top["duration_s"])

    def known(key: str, b: int) -> None:
        if board_ids is not None and b not in board_ids:
            raise ConfigError(file, key, f"a board of the config {list(board_ids)}", b)

    boards = top.get("boards") or {}
    if not isinstance(boards, dict):
        raise ConfigError(file, "boards", "a mapping of board id to keypoints", boards)
    for k, pts in boards.items():
        b = _board_id(file, f"boards.{k}", k)
        known(f"boards.{k}", b)
        if not isinstance(pts, list) or not pts:
            raise ConfigError(file, f"boards.{k}", "a non-empty list of keypoints", pts)
        out: list[Keypoint] = []
        for i, p in enumerate(pts):
            key = f"boards.{k}[{i}]"
            m = _mapping(file, key, p, {"t", "distance_mm", "material"}, {"t"})
            t = _num(file, f"{key}.t", m["t"], 0.0)
            if out and t < out[-1].t:
                raise ConfigError(file, f"{key}.t", f"a time >= the previous {out[-1].t}", t)
            d = m.get("distance_mm")
            d = None if d is None else _num(file, f"{key}.distance_mm", d, 0.0)
            mat = m.get("material", "none" if d is None else None)
            if mat not in MATERIALS:
                raise ConfigError(file, f"{key}.material", f"one of {list(MATERIALS)}", mat)
            out.append(Keypoint(t, d, mat))
        tl.tracks[b] = Track(out)

    faults = top.get("faults") or []
    if not isinstance(faults, list):
        raise ConfigError(file, "faults", "a list of faults", faults)
    for i, f in enumerate(faults):
        key = f"faults[{i}]"
        m = _mapping(file, key, f, {"board", "kind", "at_s", "duration_s", "flag"},
                     {"board", "kind", "at_s"})
        b = _board_id(file, f"{key}.board", m["board"])
        known(f"{key}.board", b)
        if m["kind"] not in FAULT_KINDS:
            raise ConfigError(file, f"{key}.kind", f"one of {list(FAULT_KINDS)}", m["kind"])
        at = _num(file, f"{key}.at_s", m["at_s"], 0.0)
        dur = m.get("duration_s")
        if dur is not None:
            dur = _num(file, f"{key}.duration_s", dur, 0.0)
            if dur <= 0:
                raise ConfigError(file, f"{key}.duration_s", "a duration > 0", dur)
        flag = m.get("flag", "cap_watchdog")
        if flag not in codec.FLAG_BITS:
            raise ConfigError(file, f"{key}.flag", f"one of {list(codec.FLAG_BITS)}", flag)
        tl.faults.append(Fault(b, m["kind"], at, dur, flag))

    temps = top.get("temperature") or {}
    if not isinstance(temps, dict):
        raise ConfigError(file, "temperature", "a mapping of board id or 'all' to keypoints",
                          temps)
    for k, pts in temps.items():
        key = f"temperature.{k}"
        tk: int | str = "all" if k == "all" else _board_id(file, key, k)
        if tk != "all":
            known(key, tk)  # type: ignore[arg-type]
        if not isinstance(pts, list) or not pts:
            raise ConfigError(file, key, "a non-empty list of {t, celsius}", pts)
        rp: list[tuple[float, float]] = []
        for i, p in enumerate(pts):
            m = _mapping(file, f"{key}[{i}]", p, {"t", "celsius"}, {"t", "celsius"})
            t = _num(file, f"{key}[{i}].t", m["t"], 0.0)
            if rp and t <= rp[-1][0]:
                raise ConfigError(file, f"{key}[{i}].t", f"a time > the previous {rp[-1][0]}", t)
            rp.append((t, _num(file, f"{key}[{i}].celsius", m["celsius"], -40.0)))
        tl.temperature[tk] = Ramp(rp)
    return tl


def load_timeline(path: str | Path, board_ids: tuple[int, ...] | None = None) -> Timeline:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(p, "(file)", "a readable YAML timeline file", str(e)) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(p, "(file)", "valid YAML", str(e)) from None
    return parse_timeline(data, str(p), board_ids)


def parse_world_truth(msg: dict[str, Any]) -> dict[int, tuple[float | None, str]]:
    """The ``sensors`` of a ``world/truth`` payload (docs/topics.md), checked.

    Raises ``PayloadError`` naming the bad field; the caller counts and drops it.
    """
    sensors = msg.get("sensors")
    if not isinstance(sensors, dict):
        raise PayloadError("sensors: expected an object of board id -> truth")
    out: dict[int, tuple[float | None, str]] = {}
    for k, v in sensors.items():
        try:
            b = int(k)
        except (TypeError, ValueError):
            raise PayloadError(f"sensors.{k}: expected a board id") from None
        if not isinstance(v, dict):
            raise PayloadError(f"sensors.{k}: expected an object")
        d = v.get("distance_mm")
        mat = v.get("material", "none")
        if mat not in MATERIALS:
            raise PayloadError(f"sensors.{k}.material: expected one of {list(MATERIALS)}")
        if d is not None:
            if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d):
                raise PayloadError(f"sensors.{k}.distance_mm: expected a number or null")
            d = max(float(d), 0.0)
        out[b] = NOTHING if d is None or mat == "none" else (d, mat)
    return out
