"""Stored baselines: one file per robot in the gateway's state directory (docs/gateway.md).

``<state_dir>/baselines.json``::

    {"v": 1, "robot": "ur10",
     "boards": {"3": {"cap_baseline_ff": 8012.3, "ind_baseline_raw": 1927034.0,
                      "t": 1765530000.0, "source": "rebaseline"}}}

Written by the gateway when it adopts the acknowledgement of its own ``rebaseline``
request (an operator's, or ``proxgate calibrate``'s first step), and by the simulated
stack from its boards' calibration; read once at start. Never written from readings the
gateway took on its own.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from common.config import Config

FILE_NAME = "baselines.json"
DEFAULT_STATE_DIR = "/var/lib/proxgate"
VERSION = 1


class BaselineFileError(ValueError):
    """The baselines file is unreadable or malformed: ``file: key: expected ..., got ...``."""


@dataclass(frozen=True)
class StoredBaseline:
    cap_baseline_ff: float
    ind_baseline_raw: float
    t: float = 0.0
    source: str = ""


def state_dir(cfg: Config, override: str | None = None) -> Path:
    """``override`` (--state-dir), else ``gateway.state_dir``, else ``$STATE_DIRECTORY``
    (systemd's StateDirectory=, the first entry), else /var/lib/proxgate."""
    for d in (override, cfg.gateway.state_dir,
              (os.environ.get("STATE_DIRECTORY") or "").split(":")[0]):
        if d:
            return Path(d)
    return Path(DEFAULT_STATE_DIR)


def path(cfg: Config, override: str | None = None) -> Path:
    return state_dir(cfg, override) / FILE_NAME


def load(file: Path, robot: str) -> dict[int, StoredBaseline]:
    """The stored baselines (empty when the file does not exist); raises
    ``BaselineFileError`` naming the file and key for anything malformed."""
    try:
        raw = file.read_text()
    except FileNotFoundError:
        return {}
    except OSError as e:
        raise BaselineFileError(f"{file}: cannot read: {e}") from None
    try:
        doc = json.loads(raw)
    except json.JSONDecodeError as e:
        raise BaselineFileError(f"{file}: expected JSON, got an error at line {e.lineno}: "
                                f"{e.msg}") from None
    if not isinstance(doc, dict) or doc.get("v") != VERSION:
        raise BaselineFileError(f"{file}: v: expected {VERSION}, got "
                                f"{doc.get('v') if isinstance(doc, dict) else doc!r}")
    if doc.get("robot") != robot:
        raise BaselineFileError(f"{file}: robot: expected {robot!r} (the config's), got "
                                f"{doc.get('robot')!r}")
    boards = doc.get("boards")
    if not isinstance(boards, dict):
        raise BaselineFileError(f"{file}: boards: expected a mapping, got {boards!r}")
    out: dict[int, StoredBaseline] = {}
    for k, b in boards.items():
        try:
            bid = int(k)
        except ValueError:
            raise BaselineFileError(f"{file}: boards.{k}: expected a board id") from None
        if not isinstance(b, dict):
            raise BaselineFileError(f"{file}: boards.{k}: expected a mapping, got {b!r}")
        vals = []
        for key in ("cap_baseline_ff", "ind_baseline_raw"):
            x = b.get(key)
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) \
                    or x <= 0:
                raise BaselineFileError(f"{file}: boards.{k}.{key}: expected a positive "
                                        f"number, got {x!r}")
            vals.append(float(x))
        t = b.get("t", 0.0)
        out[bid] = StoredBaseline(vals[0], vals[1],
                                  float(t) if isinstance(t, (int, float)) else 0.0,
                                  str(b.get("source", "")))
    return out


def save(file: Path, robot: str, baselines: Mapping[int, StoredBaseline]) -> None:
    """Write atomically (a temporary file in the same directory, then rename)."""
    doc = {"v": VERSION, "robot": robot, "boards": {
        str(b): {"cap_baseline_ff": s.cap_baseline_ff, "ind_baseline_raw": s.ind_baseline_raw,
                 "t": s.t, "source": s.source} for b, s in sorted(baselines.items())}}
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(f".{file.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        f.write(json.dumps(doc, indent=1) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, file)


def update(file: Path, robot: str, changes: Mapping[int, tuple[float, float]],
           source: str, t: float | None = None) -> dict[int, StoredBaseline]:
    """Merge ``changes`` (board -> (cap fF, ind raw)) into the file; the new contents."""
    cur = load(file, robot)
    now = time.time() if t is None else t
    for b, (cap, ind) in changes.items():
        cur[b] = StoredBaseline(float(cap), float(ind), now, source)
    save(file, robot, cur)
    return cur
