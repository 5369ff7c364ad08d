"""``proxgate calibrate``: commission one board (its baseline and its distance curve).

The procedure, guided by prompts (or scripted with ``--sweep`` and ``--yes``):

1. nothing near the board: its baseline C0 is the mean of the raw capacitance (``cap_ff``
   of the gateway's ``proximity/<board>`` messages) over ``--hold-s``; the gateway is also
   asked to re-baseline (``gateway/command/<board>``), so it reads the board afresh;
2. per material, a target held at each sweep distance: the mean capacitance there;
3. nothing near again: a second baseline, so that a drift during the sweep (the board
   warming up: ~1.6 fF per degC) is taken out by linear interpolation in time;
4. the fit (gateway/fit.py) of C(d) - C0 = A_m exp(-d / lambda), shown with its residuals
   in fF and mm, then written into the config file as ``boards[i].calibration``
   (``cap_baseline_ff``, ``cap_amplitude_ff.<material>``, ``cap_decay_mm``), the rest of the
   file left as it was (a ``.bak`` copy is kept; the result is validated with
   ``common.config`` before it replaces the file, and read back after).

The session (``Session``, ``HoldWindow``), the drift correction and the config edit are
pure; ``run`` is the shell (zenoh, prompts, files).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import queue
import shutil
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from common import config as cfgmod
from common import topics
from common.config import MATERIALS, Calibration, Config, ConfigError
from common.process import add_config_args, load_config
from gateway.fit import CurveFit, FitError, SweepPoint, fit_curve

PROCESS = "calibrate"
DEFAULT_SWEEP: dict[str, tuple[float, ...]] = {
    "human": (20.0, 35.0, 50.0, 70.0, 90.0, 120.0, 150.0, 180.0),
    "metal": (20.0, 50.0, 90.0, 130.0, 180.0),
}
DEFAULT_HOLD_S = 2.0
DEFAULT_SETTLE_S = 0.5
DEFAULT_TIMEOUT_S = 10.0
#: A hold whose readings spread more than this (or MAX_STD_REL of the shift) moved.
DEFAULT_MAX_STD_FF = 2.0
MAX_STD_REL = 0.05
#: A hold needs at least this fraction of the samples the board's rate promises.
MIN_SAMPLE_FRACTION = 0.5
MIN_SAMPLES = 5
#: A point whose shift is below this many standard errors shows no target.
SIGNAL_SIGMAS = 3.0
#: Where the target was held, 1 sigma [mm]: a fixture at marked distances.
DEFAULT_POSITION_SIGMA_MM = 0.5
BASELINE, POINT = "baseline", "point"
REBASELINE_TIMEOUT_S = 3.0


# ---------------------------------------------------------------------------
# The sweep


def parse_sweep(spec: str, max_range_mm: float = 200.0) -> tuple[str, tuple[float, ...]]:
    """``human:20,40,60`` -> ``("human", (20.0, 40.0, 60.0))``."""
    expected = (f"MATERIAL:D1,D2,... with MATERIAL one of {list(MATERIALS)} and distances "
                f"in mm within (0, {max_range_mm:g}]")
    mat, sep, rest = spec.partition(":")
    mat = mat.strip()
    try:
        ds = tuple(float(x) for x in rest.split(",") if x.strip())
    except ValueError:
        ds = ()
    if not sep or mat not in MATERIALS or not ds or any(
            not (math.isfinite(d) and 0.0 < d <= max_range_mm) for d in ds):
        raise ConfigError("--sweep", "sweep", expected, spec)
    if len(set(ds)) != len(ds):
        raise ConfigError("--sweep", "sweep", "each distance once per material", spec)
    return mat, ds


@dataclass(frozen=True)
class Step:
    index: int  # 1-based, for the prompts
    total: int
    kind: str  # BASELINE | POINT
    material: str | None = None
    distance_mm: float | None = None

    def prompt(self, board: int) -> str:
        head = f"[{self.index}/{self.total}]"
        if self.kind == BASELINE:
            which = "start" if self.index == 1 else "end"
            return (f"{head} baseline ({which}): remove every object from board {board}'s "
                    f"field (nothing within 300 mm of it) and press Enter")
        return (f"{head} hold a {self.material} target at {self.distance_mm:g} mm from "
                f"board {board} and press Enter")


def plan(sweep: dict[str, Sequence[float]]) -> list[Step]:
    """Baseline, every (material, distance) in the order given, baseline again."""
    pts = [(m, float(d)) for m, ds in sweep.items() for d in ds]
    total = len(pts) + 2
    steps = [Step(1, total, BASELINE)]
    steps += [Step(i + 2, total, POINT, m, d) for i, (m, d) in enumerate(pts)]
    steps.append(Step(total, total, BASELINE))
    return steps


# ---------------------------------------------------------------------------
# One hold: the samples of one step


@dataclass(frozen=True)
class Hold:
    step: Step
    samples: int
    mean_ff: float
    std_ff: float
    t_mid: float
    t_begin: float
    t_end: float
    rejected: int

    @property
    def sem_ff(self) -> float:
        """Standard error of the mean."""
        return self.std_ff / math.sqrt(self.samples) if self.samples > 0 else math.inf


class HoldWindow:
    """Collects the ``cap_ff`` of one board's proximity payloads arriving in
    [t0 + settle_s, t0 + settle_s + hold_s] (arrival times on the caller's clock).

    Samples with sensor flags, of another board or without a valid capacitance are
    counted as rejected."""

    def __init__(self, step: Step, board: int, t0: float, settle_s: float, hold_s: float):
        self.step = step
        self.board = board
        self.t_begin = t0 + settle_s
        self.t_end = self.t_begin + hold_s
        self.rejected = 0
        self._t: list[float] = []
        self._c: list[float] = []

    def done(self, t: float) -> bool:
        return t >= self.t_end

    def feed(self, payload: Any, t: float) -> bool:
        """One payload received at ``t``; True once the window is complete."""
        if t < self.t_begin:
            return False
        if t > self.t_end:
            return True
        c = payload.get("cap_ff") if isinstance(payload, dict) else None
        if (payload.get("board") if isinstance(payload, dict) else None) != self.board \
                or isinstance(c, bool) or not isinstance(c, (int, float)) \
                or not math.isfinite(c) or c <= 0.0 or payload.get("sensor_flags") != []:
            self.rejected += 1
        else:
            self._t.append(t)
            self._c.append(float(c))
        return t >= self.t_end

    def result(self) -> Hold:
        n = len(self._c)
        if n == 0:
            return Hold(self.step, 0, math.nan, math.nan, (self.t_begin + self.t_end) / 2,
                        self.t_begin, self.t_end, self.rejected)
        mean = math.fsum(self._c) / n
        var = math.fsum((c - mean) ** 2 for c in self._c) / (n - 1) if n > 1 else 0.0
        return Hold(self.step, n, mean, math.sqrt(var), math.fsum(self._t) / n,
                    self.t_begin, self.t_end, self.rejected)


# ---------------------------------------------------------------------------
# The session: steps, checks, drift correction, fit


@dataclass
class CalibrationResult:
    board: int
    baseline_start: Hold
    baseline_end: Hold
    points: list[SweepPoint]
    fit: CurveFit
    warnings: list[str] = field(default_factory=list)

    @property
    def drift_ff(self) -> float:
        return self.baseline_end.mean_ff - self.baseline_start.mean_ff

    def calibration_values(self, old: Calibration, write_baseline: bool = True
                           ) -> dict[str, Any]:
        """The ``boards[i].calibration`` keys to write (rounded below the noise)."""
        amps = dict(old.cap_amplitude_ff)
        amps.update({m: round(a, 2) for m, a in self.fit.amplitude_ff.items()})
        out: dict[str, Any] = {}
        if write_baseline:
            out["cap_baseline_ff"] = round(self.baseline_end.mean_ff, 3)
        out["cap_amplitude_ff"] = {m: amps[m] for m in MATERIALS if m in amps}
        out["cap_decay_mm"] = round(self.fit.decay_mm, 3)
        return out

    def as_json(self) -> dict[str, Any]:
        def hold(h: Hold) -> dict[str, Any]:
            return {"mean_ff": h.mean_ff, "std_ff": h.std_ff, "samples": h.samples,
                    "t_mid": h.t_mid}

        return {"board": self.board, "baseline_start": hold(self.baseline_start),
                "baseline_end": hold(self.baseline_end), "drift_ff": self.drift_ff,
                "points": [p.__dict__ for p in self.points], "fit": self.fit.as_json(),
                "warnings": self.warnings}


class Session:
    """The steps of one board's commissioning and what was measured at each."""

    def __init__(self, board: int, sweep: dict[str, Sequence[float]], *,
                 rate_hz: float = 100.0, settle_s: float = DEFAULT_SETTLE_S,
                 hold_s: float = DEFAULT_HOLD_S, max_std_ff: float = DEFAULT_MAX_STD_FF):
        if not sweep or not any(sweep.values()):
            raise ValueError("the sweep has no points")
        self.board = board
        self.steps = plan(sweep)
        self.rate_hz = rate_hz
        self.settle_s = settle_s
        self.hold_s = hold_s
        self.max_std_ff = max_std_ff
        self.holds: dict[int, Hold] = {}

    def window(self, step: Step, t0: float) -> HoldWindow:
        return HoldWindow(step, self.board, t0, self.settle_s, self.hold_s)

    def problems(self, hold: Hold) -> list[str]:
        """Why a hold cannot be used (empty: it can); the step should be repeated."""
        out = []
        expected = self.hold_s * self.rate_hz
        if hold.samples < max(MIN_SAMPLES, MIN_SAMPLE_FRACTION * expected):
            out.append(f"only {hold.samples} valid samples in {self.hold_s:g} s (expected "
                       f"about {expected:.0f}; {hold.rejected} rejected): is the board "
                       "sending, without sensor errors?")
            return out
        b0 = self.holds.get(1)
        shift = abs(hold.mean_ff - b0.mean_ff) if b0 is not None and hold.step.kind == POINT \
            else 0.0
        limit = max(self.max_std_ff, MAX_STD_REL * shift)
        if hold.std_ff > limit:
            what = "something moved near the sensor" if hold.step.kind == BASELINE else \
                "hold the target still"
            out.append(f"the reading moved during the hold (standard deviation "
                       f"{hold.std_ff:.2f} fF > {limit:.2f} fF): {what}")
        return out

    def accept(self, hold: Hold) -> list[str]:
        """Keep a hold unless it has problems (returned)."""
        probs = self.problems(hold)
        if not probs:
            self.holds[hold.step.index] = hold
        return probs

    @property
    def complete(self) -> bool:
        return all(s.index in self.holds for s in self.steps)

    def result(self, position_sigma_mm: float = DEFAULT_POSITION_SIGMA_MM
               ) -> CalibrationResult:
        """Drift-corrected shifts of every point, and the fit (``FitError`` if it fails)."""
        if not self.complete:
            missing = [s.index for s in self.steps if s.index not in self.holds]
            raise FitError(f"steps {missing} were not measured")
        b0, b1 = self.holds[1], self.holds[self.steps[-1].index]
        span = b1.t_mid - b0.t_mid
        points: list[SweepPoint] = []
        warnings: list[str] = []
        for s in self.steps[1:-1]:
            h = self.holds[s.index]
            a = (h.t_mid - b0.t_mid) / span if span > 0 else 0.5
            base = b0.mean_ff + a * (b1.mean_ff - b0.mean_ff)
            sig_b = math.hypot((1.0 - a) * b0.sem_ff, a * b1.sem_ff)
            sig = math.hypot(h.sem_ff, sig_b)
            assert s.material is not None and s.distance_mm is not None
            p = SweepPoint(s.material, s.distance_mm, h.mean_ff - base, sig, h.samples)
            if p.shift_ff <= SIGNAL_SIGMAS * sig:
                warnings.append(f"{p.material} at {p.distance_mm:g} mm: no signal above the "
                                f"noise (shift {p.shift_ff:.2f} +- {sig:.2f} fF)")
            points.append(p)
        for m in {p.material for p in points}:
            mp = sorted((p for p in points if p.material == m), key=lambda p: p.distance_mm)
            for near, far in zip(mp, mp[1:], strict=False):
                if far.shift_ff >= near.shift_ff + SIGNAL_SIGMAS * math.hypot(near.sigma_ff,
                                                                               far.sigma_ff):
                    warnings.append(f"{m}: more capacitance at {far.distance_mm:g} mm than at "
                                    f"{near.distance_mm:g} mm (a point measured at the wrong "
                                    "distance?)")
        fit = fit_curve(points, position_sigma_mm)
        for r in fit.residuals:
            if r.residual_mm is not None and abs(r.residual_mm) > 5.0:
                warnings.append(f"{r.material} at {r.distance_mm:g} mm: the fitted curve reads "
                                f"{r.fit_distance_mm:.1f} mm ({r.residual_mm:+.1f} mm)")
        drift = b1.mean_ff - b0.mean_ff
        if abs(drift) > 2.0:
            warnings.append(f"the baseline drifted by {drift:+.2f} fF during the sweep "
                            "(corrected linearly; let the board warm up first for a better "
                            "fit)")
        return CalibrationResult(self.board, b0, b1, points, fit, warnings)


# ---------------------------------------------------------------------------
# Writing the config file: only the board's calibration changes


def _scalar(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return yaml.safe_dump(v).splitlines()[0]
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _flow(m: dict[str, Any]) -> str:
    return "{" + ", ".join(f"{k}: {_flow(v) if isinstance(v, dict) else _scalar(v)}"
                           for k, v in m.items()) + "}"


def _block(m: dict[str, Any], indent: int) -> list[str]:
    out = []
    for k, v in m.items():
        if isinstance(v, dict):
            out.append(" " * indent + f"{k}:")
            out += _block(v, indent + 2)
        else:
            out.append(" " * indent + f"{k}: {_scalar(v)}")
    return out


def _last_end(node: yaml.Node) -> int:
    """Index just after the last character of a node's own text (not what follows)."""
    if isinstance(node, yaml.MappingNode) and not node.flow_style and node.value:
        return max(max(_last_end(k), _last_end(v)) for k, v in node.value)
    if isinstance(node, yaml.SequenceNode) and not node.flow_style and node.value:
        return max(_last_end(v) for v in node.value)
    return node.end_mark.index


def _key(node: yaml.MappingNode, name: str) -> tuple[yaml.Node, yaml.Node] | None:
    for k, v in node.value:
        if isinstance(k, yaml.ScalarNode) and k.value == name:
            return k, v
    return None


def _surgical(text: str, index: int, merged: dict[str, Any]) -> str:
    root = yaml.compose(text)
    if not isinstance(root, yaml.MappingNode):
        raise ValueError("not a mapping")
    kv = _key(root, "boards")
    if kv is None or not isinstance(kv[1], yaml.SequenceNode):
        raise ValueError("no boards list")
    item = kv[1].value[index]
    if not isinstance(item, yaml.MappingNode):
        raise ValueError("board is not a mapping")
    cal = _key(item, "calibration")
    if cal is not None:
        v = cal[1]
        start = v.start_mark.index
        if isinstance(v, yaml.MappingNode) and not v.flow_style and v.value:
            body = "\n".join(_block(merged, v.start_mark.column)).lstrip(" ")
            return text[:start] + body + text[_last_end(v):]
        if isinstance(v, yaml.ScalarNode) and v.value == "":  # `calibration:` alone (null)
            colon = text.index(":", cal[0].end_mark.index)
            return text[:colon] + ": " + _flow(merged) + text[colon + 1:]
        return text[:start] + _flow(merged) + text[v.end_mark.index:]
    if item.flow_style:
        close = item.end_mark.index - 1
        if text[close] != "}":
            raise ValueError("flow mapping without its brace")
        return text[:close] + f", calibration: {_flow(merged)}" + text[close:]
    col = item.start_mark.column
    end = _last_end(item)
    body = "\n".join([" " * col + "calibration:", *_block(merged, col + 2)])
    return text[:end] + "\n" + body + text[end:]


def update_config_text(text: str, board_id: int, values: dict[str, Any],
                       file: str = "<config>") -> tuple[str, bool]:
    """The config text with ``boards[<id>].calibration`` updated by ``values`` (other
    calibration keys kept, amplitudes merged per material) and nothing else changed.

    Returns ``(text, preserved)``: ``preserved`` is False when the file's layout could not
    be edited in place and the whole document was re-written (comments lost).  Raises
    ``ConfigError`` when the file has no such board or the result would not validate.
    """
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(file, "(file)", "valid YAML", str(e)) from None
    boards = data.get("boards") if isinstance(data, dict) else None
    if not isinstance(boards, list):
        raise ConfigError(file, "boards", "a list of boards", boards)
    index = next((i for i, b in enumerate(boards)
                  if isinstance(b, dict) and b.get("id") == board_id), None)
    if index is None:
        raise ConfigError(file, "boards", f"a board with id {board_id}",
                          [b.get("id") for b in boards if isinstance(b, dict)])
    old = boards[index].get("calibration") or {}
    if not isinstance(old, dict):
        raise ConfigError(file, f"boards[{index}].calibration", "a mapping", old)
    merged = copy.deepcopy(old)
    for k, v in values.items():
        if isinstance(v, dict):
            base = merged.get(k) if isinstance(merged.get(k), dict) else {}
            merged[k] = {**base, **v}
        else:
            merged[k] = v
    expected = copy.deepcopy(data)
    expected["boards"][index]["calibration"] = merged
    try:
        new = _surgical(text, index, merged)
        preserved = yaml.safe_load(new) == expected
    except (ValueError, IndexError, yaml.YAMLError):
        preserved = False
    if not preserved:
        new = yaml.safe_dump(expected, sort_keys=False, default_flow_style=None, width=100)
    cfgmod.loads(new, file)  # raises ConfigError naming the key
    return new, preserved


def write_calibration(path: str | Path, board_id: int, values: dict[str, Any]
                      ) -> tuple[Path, bool]:
    """Write ``values`` into the board's calibration in the config file at ``path``.

    The old file is kept as ``<path>.bak``; the new text is validated before it atomically
    replaces the file, and the file is read back with ``common.config`` afterwards (the
    backup is restored if that does not give the values written).  Returns
    ``(backup, layout_preserved)``.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(p, "(file)", "a readable config file", str(e)) from None
    new, preserved = update_config_text(text, board_id, values, str(p))
    bak = p.with_name(p.name + ".bak")
    shutil.copy2(p, bak)
    tmp = p.with_name(f".{p.name}.calibrate-{os.getpid()}")
    try:
        with open(tmp, "w") as f:
            f.write(new)
            f.flush()
            os.fsync(f.fileno())
        shutil.copymode(p, tmp)
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
    cal = cfgmod.load(p).board(board_id).calibration
    ok = all(getattr(cal, k) == v if not isinstance(v, dict)
             else all(getattr(cal, k).get(m) == x for m, x in v.items())
             for k, v in values.items())
    if not ok:
        shutil.copy2(bak, p)
        raise ConfigError(p, f"boards[id={board_id}].calibration",
                          f"the values written {values}", "something else on reading back")
    return bak, preserved


# ---------------------------------------------------------------------------
# Command line


EPILOG = """\
examples:
  proxgate calibrate --config /etc/proxgate/proxgate.yaml --board 3
  proxgate calibrate --config robot.yaml --board 3 --sweep human:20,50,90,140,180 \\
      --sweep metal:20,60,120,180 --hold-s 2 --yes

Needs the gateway running (proxgate gateway) and the board on the bus; the target is
held at the sweep distances along the board's normal (a fixture with marked distances).
Restart the gateway afterwards to load the calibration. exit status: 0 done (or
--dry-run), 1 aborted or the fit failed (the config is then unchanged), 2 a config or
argument error. docs/operations.md, "Commissioning a board (proxgate calibrate)"."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Commission one board: record its baseline with nothing near, then the capacitance "
        "with a target held at known distances per material, fit the curve "
        "C(d) = C0 + A exp(-d / lambda) (log-linear least squares, then a refinement), show "
        "the fit and its residuals in fF and mm, and write the board's calibration "
        "(cap_baseline_ff, cap_amplitude_ff.<material>, cap_decay_mm) into the config file, "
        "keeping the rest of the file and a .bak copy. Reads the gateway's "
        "proximity/<board> messages (cap_ff) over zenoh and sends the re-baseline command "
        "on gateway/command/<board>.")
    p.epilog = EPILOG
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    add_config_args(p)
    p.add_argument("--board", metavar="N", type=int, required=True,
                   help="id of the board to calibrate (boards[i].id of the config)")
    p.add_argument("--sweep", metavar="MATERIAL:D1,D2,...", action="append", default=None,
                   help="a material (human, metal, plastic) and the distances [mm] to hold "
                   "it at (repeatable; default "
                   + " ".join(f"{m}:{','.join(f'{d:g}' for d in ds)}"
                              for m, ds in DEFAULT_SWEEP.items()) + ")")
    p.add_argument("--hold-s", metavar="S", type=float, default=DEFAULT_HOLD_S,
                   help=f"seconds of samples per point (default {DEFAULT_HOLD_S:g})")
    p.add_argument("--settle-s", metavar="S", type=float, default=DEFAULT_SETTLE_S,
                   help="seconds ignored after each Enter, while the hand leaves the "
                   f"keyboard and the target settles (default {DEFAULT_SETTLE_S:g})")
    p.add_argument("--yes", action="store_true",
                   help="non-interactive: no Enter at the prompts, no confirmation before "
                   "writing; a step that fails aborts")
    p.add_argument("--dry-run", action="store_true",
                   help="show the fit, do not write the config")
    p.add_argument("--keep-baseline", action="store_true",
                   help="do not write cap_baseline_ff into the config (the gateway keeps "
                   "the baseline its re-baseline stored in its state directory)")
    p.add_argument("--no-rebaseline", action="store_true",
                   help="do not ask the gateway to re-baseline the board after the first "
                   "baseline")
    p.add_argument("--max-std-ff", metavar="FF", type=float, default=DEFAULT_MAX_STD_FF,
                   help="a hold whose readings spread more than this (or 5%% of the shift) "
                   f"is repeated (default {DEFAULT_MAX_STD_FF:g} fF)")
    p.add_argument("--position-sigma-mm", metavar="MM", type=float,
                   default=DEFAULT_POSITION_SIGMA_MM,
                   help="how exactly the target is held at its distance, 1 sigma, used to "
                   f"weight the fit (default {DEFAULT_POSITION_SIGMA_MM:g} mm)")
    p.add_argument("--timeout", metavar="S", type=float, default=DEFAULT_TIMEOUT_S,
                   help="give up when no proximity message of the board comes for S seconds "
                   f"(default {DEFAULT_TIMEOUT_S:g})")
    p.add_argument("--json", action="store_true",
                   help="print the result as one JSON object, last line")


class _Link:
    """The zenoh side: proximity and command acks of one board into queues."""

    def __init__(self, session: Any, robot: str, board: int):
        self.session = session
        self.robot = robot
        self.board = board
        self.prox: queue.SimpleQueue[tuple[float, bytes]] = queue.SimpleQueue()
        self.acks: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._decl = [
            session.liveliness().declare_token(topics.alive(robot, PROCESS)),
            session.declare_subscriber(topics.proximity(robot, board), lambda s: self.prox.put(
                (time.time(), s.payload.to_bytes()))),
            session.declare_subscriber(topics.key(robot, "gateway", "command_ack", board),
                                       lambda s: self.acks.put(s.payload.to_bytes())),
        ]
        self._seq = 0

    def drain(self) -> None:
        for q in (self.prox, self.acks):
            while True:
                try:
                    q.get_nowait()
                except queue.Empty:
                    break

    def command(self, command: str, value: int = 0) -> int:
        seq = self._seq
        self._seq += 1
        self.session.put(topics.gateway_command(self.robot, self.board), topics.dumps(
            {"v": 1, "seq": seq, "t_pub": time.time(), "command": command, "value": value}))
        return seq

    def close(self) -> None:
        for d in reversed(self._decl):
            d.undeclare()


class _Abort(Exception):
    pass


def _ask(args: argparse.Namespace, text: str) -> str:
    print(text, flush=True)
    if args.yes:
        return ""
    try:
        return input()
    except EOFError:
        raise _Abort("no input (use --yes for a run without prompts)") from None


def _collect(link: _Link, window: HoldWindow, timeout: float) -> Hold:
    last = time.monotonic()
    while True:
        try:
            t, raw = link.prox.get(timeout=0.05)
        except queue.Empty:
            if window.done(time.time()) or time.monotonic() - last > timeout:
                break
            continue
        last = time.monotonic()
        try:
            msg = topics.loads(raw)
        except topics.PayloadError:
            if t >= window.t_begin:
                window.rejected += 1
            continue
        if window.feed(msg, t):
            break
    return window.result()


def _rebaseline(link: _Link, timeout: float) -> str:
    seq = link.command("rebaseline")
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            raw = link.acks.get(timeout=0.1)
        except queue.Empty:
            continue
        try:
            ack = topics.loads(raw)
        except topics.PayloadError:
            continue
        if ack.get("request_seq") != seq:
            continue
        if ack.get("result") != "ok":
            return (f"the gateway's re-baseline was answered {ack.get('result')}"
                    f"{': ' + str(ack['error']) if ack.get('error') else ''}")
        from protocol import units

        try:
            board_ff = units.cap_raw_to_ff(ack.get("value"))
        except (TypeError, ValueError):
            return "re-baseline done"
        return f"re-baseline done: the board's own 16-sample mean is {board_ff:.2f} fF"
    return f"no answer to the re-baseline request within {timeout:g} s (gateway too old?)"


def _table(res: CalibrationResult) -> str:
    f = res.fit
    lines = [
        f"board {res.board} baseline: {res.baseline_start.mean_ff:.3f} fF at the start, "
        f"{res.baseline_end.mean_ff:.3f} fF at the end (drift {res.drift_ff:+.3f} fF, "
        "corrected linearly)",
        f"{'material':<9}{'d [mm]':>8}{'shift [fF]':>12}{'+-':>7}{'fit [fF]':>10}"
        f"{'res [fF]':>10}{'reads [mm]':>12}{'res [mm]':>10}",
    ]
    for r in f.residuals:
        reads = f"{r.fit_distance_mm:.2f}" if r.fit_distance_mm is not None else "-"
        rmm = f"{r.residual_mm:+.2f}" if r.residual_mm is not None else "-"
        lines.append(f"{r.material:<9}{r.distance_mm:>8.1f}{r.shift_ff:>12.3f}"
                     f"{r.sigma_ff:>7.3f}{r.fit_shift_ff:>10.3f}{r.residual_ff:>+10.3f}"
                     f"{reads:>12}{rmm:>10}")
    amps = ", ".join(f"{m} {a:.2f} +- {f.amplitude_sigma_ff[m]:.2f} fF"
                     for m, a in f.amplitude_ff.items())
    chi = f"{f.chi2_red:.2f}" if f.chi2_red is not None else "n/a"
    lines.append(f"fit: decay {f.decay_mm:.3f} +- {f.decay_sigma_mm:.3f} mm, {amps} "
                 f"(log-linear start: decay {f.initial_decay_mm:.2f} mm; refined in "
                 f"{f.iterations} iterations; chi2/dof {chi});")
    rms, mx = f.rms_residual_mm, f.max_abs_residual_mm
    if rms is not None and mx is not None:
        lines.append(f"     distance residuals rms {rms:.2f} mm, max {mx:.2f} mm")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    if args.board not in cfg.board_ids:
        raise ConfigError("--board", "board", f"a board id of the config {list(cfg.board_ids)}",
                          args.board)
    for name in ("hold_s", "timeout"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"--{name.replace('_', '-')}", name, "a number of seconds > 0", v)
    if not (math.isfinite(args.settle_s) and args.settle_s >= 0):
        raise ConfigError("--settle-s", "settle_s", "a number of seconds >= 0", args.settle_s)
    if not args.dry_run and args.config is None:
        raise ConfigError("--config", "config", "the config file to write the calibration "
                          "into (or --dry-run to only show the fit)", None)
    sweep: dict[str, tuple[float, ...]] = {}
    for spec in args.sweep or []:
        mat, ds = parse_sweep(spec, cfg.sensors.max_range_mm)
        sweep[mat] = tuple(dict.fromkeys(sweep.get(mat, ()) + ds))
    sweep = sweep or dict(DEFAULT_SWEEP)
    session = Session(args.board, sweep, rate_hz=cfg.sensors.rate_hz, settle_s=args.settle_s,
                      hold_s=args.hold_s, max_std_ff=args.max_std_ff)

    from common import bus

    if threading.current_thread() is threading.main_thread():
        # SIGTERM ends the run wherever it waits (a prompt too), closing the session;
        # Ctrl-C does the same through KeyboardInterrupt
        signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        zs = bus.open_client_until(cfg.zenoh, None, deadline=time.monotonic() + args.timeout)
        if zs is None:
            print(f"proxgate calibrate: cannot reach the zenoh router at {cfg.zenoh.router}",
                  file=sys.stderr)
            return 1
        try:
            link = _Link(zs, cfg.robot, args.board)
            try:
                return _session(args, cfg, session, link)
            finally:
                link.close()
        finally:
            zs.close()
    except (_Terminated, KeyboardInterrupt) as e:
        what = "terminated" if isinstance(e, _Terminated) else "interrupted"
        done = "the calibration was written" if getattr(args, "written", False) else \
            "the config is unchanged"
        print(f"proxgate calibrate: {what}; {done}", file=sys.stderr)
        return 1 if isinstance(e, _Terminated) else 130


class _Terminated(Exception):
    pass


def _on_sigterm(*_: Any) -> None:
    raise _Terminated


def _session(args: argparse.Namespace, cfg: Config, session: Session, link: _Link) -> int:
    board = args.board
    print(f"proxgate calibrate: board {board} of {cfg.path}; waiting for its proximity "
          f"messages on {topics.proximity(cfg.robot, board)}", flush=True)
    try:
        link.prox.get(timeout=args.timeout)
    except queue.Empty:
        print(f"proxgate calibrate: no proximity message of board {board} within "
              f"{args.timeout:g} s: is proxgate gateway running, and the board on the bus?",
              file=sys.stderr)
        return 1
    try:
        for step in session.steps:
            while True:
                _ask(args, step.prompt(board))
                link.drain()
                hold = _collect(link, session.window(step, time.time()), args.timeout)
                probs = session.accept(hold)
                if not probs:
                    break
                for p in probs:
                    print(f"  step {step.index}: {p}", flush=True)
                if args.yes:
                    raise _Abort(f"step {step.index} failed")
                if _ask(args, "  repeat this step? [Y/n]").strip().lower().startswith("n"):
                    raise _Abort(f"step {step.index} not repeated")
            what = "baseline" if step.kind == BASELINE else \
                f"{step.material} {step.distance_mm:g} mm"
            print(f"  {what}: {hold.mean_ff:.3f} fF, std {hold.std_ff:.3f} fF, "
                  f"{hold.samples} samples", flush=True)
            if step.index == 1 and not args.no_rebaseline:
                print(f"  {_rebaseline(link, REBASELINE_TIMEOUT_S)}", flush=True)
    except _Abort as e:
        print(f"proxgate calibrate: aborted: {e}; the config is unchanged", file=sys.stderr)
        return 1
    try:
        res = session.result(args.position_sigma_mm)
    except FitError as e:
        print(f"proxgate calibrate: the fit failed: {e}; the config is unchanged",
              file=sys.stderr)
        return 1
    print(_table(res), flush=True)
    for w in res.warnings:
        print(f"  warning: {w}", flush=True)
    old = cfg.board(board).calibration
    values = res.calibration_values(old, write_baseline=not args.keep_baseline)
    was = (f"baseline {old.cap_baseline_ff:g} fF" if old.cap_baseline_ff
           else "no baseline in the config")
    print(f"config now: {_flow(dict(old.cap_amplitude_ff))} fF, decay {old.cap_decay_mm:g} mm, "
          f"{was}\nnew:        {_flow(values)}", flush=True)
    out: dict[str, Any] = {"config": cfg.path, "calibration": values, "written": False,
                           "backup": None, "layout_preserved": None, **res.as_json()}
    code = 0
    if not args.dry_run:
        answer = "y" if args.yes else _ask_write(args, cfg.path)
        if answer.startswith("y"):
            # all or nothing: a SIGTERM waits until the file is written and read back
            blocked = {signal.SIGTERM, signal.SIGINT}
            old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, blocked)
            try:
                bak, preserved = write_calibration(cfg.path, board, values)
                args.written = True
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
            out.update(written=True, backup=str(bak), layout_preserved=preserved)
            note = "" if preserved else " (its layout could not be kept: comments were lost)"
            print(f"wrote boards[id={board}].calibration into {cfg.path}{note}; the previous "
                  f"file is {bak}. Restart the gateway to use it.", flush=True)
        else:
            print("not written", flush=True)
            code = 1
    if args.json:
        print(json.dumps(out, separators=(",", ":"), default=str), flush=True)
    return code


def _ask_write(args: argparse.Namespace, path: str) -> str:
    try:
        return _ask(args, f"write this calibration into {path}? [y/N]").strip().lower()
    except _Abort:
        return "n"
