"""The gateway's pure core: CAN frames in, (zenoh key, payload) pairs out.

``Gateway(cfg)`` holds every board's calibration, classifier, speed estimator, alive
counter check and health state machine.  It never reads a clock: the shell
(``gateway.cli``) or a lock-step simulation passes the time, on a monotonic clock, to
``on_message`` and ``poll`` (which runs the timeouts and the 1 Hz publications).  The
frames' kernel stamps (wall clock) are data only (``t_rx``): no timeout compares them.
Nothing raises on bad input: every frame is counted as decoded (by kind) or as
dropped (by reason), see ``counts()``.

Payloads are documented in docs/topics.md; ``encode(key, payload)`` renders them as JSON
(a fast template for the per-frame proximity messages), and ``on_message_encoded`` returns
them already rendered, byte for byte the same (the daemon's path, which skips building a
dict for the common data frame).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import can

from common import topics
from common.config import Config
from gateway import canerr
from gateway import health as hm
from gateway.calibration import (
    DEFAULT_NOISE_FF,
    DEFAULT_TRACK_TAU_S,
    DEFAULT_VERIFY_SAMPLES,
    BoardCalibration,
)
from gateway.classifier import (
    DEBOUNCE,
    HUMAN,
    HUMAN_ENTER_PPM,
    HUMAN_EXIT_PPM,
    METAL_ENTER_PPM,
    METAL_EXIT_PPM,
    NONE,
    MaterialClassifier,
)
from gateway.speed import ALPHA, MAX_GAP_S, MAX_JUMP_MM, ApproachSpeed
from protocol import codec, e2e, units

SCHEMA_VERSION = 1

#: Why a frame was dropped: the codec's reasons plus the gateway's stateful checks.
DROP_REASONS = (*codec.REASONS, "counter", "sequence", "rate", "unknown_board")
#: Frames that decoded, by kind.
DECODED_KINDS = ("data", "status", "ack", "command")
#: Drop reasons that are held against the board whose id the frame carries.
BOARD_FAULT_REASONS = frozenset({"remote_frame", "dlc", "crc", "bad_value", "counter",
                                 "sequence", "rate"})
#: E2E P01 check state -> drop reason (the usable states are not dropped)
_E2E_DROP = {e2e.REPEATED: "counter", e2e.ERROR: "counter", e2e.WRONG_SEQUENCE: "sequence"}
COMMANDS = tuple(codec.COMMAND_CODES)
#: Samples a board averages for a re-baseline (protocol/proxgate.dbc, PgAck.Value).
REBASELINE_SAMPLES = 16
BASELINE_STATES = ("missing", "verifying", "ok", "mismatch")
REBASELINE_HOWTO = ("`proxgate calibrate --board N`, whose first step re-baselines, or "
                    "{\"v\":1,\"command\":\"rebaseline\"} on gateway/command/N")


@dataclass(frozen=True)
class GatewayParams:
    """Tunables of the gateway that are not per-robot config (docs/gateway.md)."""

    noise_ff: float = DEFAULT_NOISE_FF
    verify_samples: int = DEFAULT_VERIFY_SAMPLES
    presence_exit_ratio: float = 0.8
    baseline_track_tau_s: float = DEFAULT_TRACK_TAU_S
    metal_enter_ppm: float = METAL_ENTER_PPM
    metal_exit_ppm: float = METAL_EXIT_PPM
    human_enter_ppm: float = HUMAN_ENTER_PPM
    human_exit_ppm: float = HUMAN_EXIT_PPM
    debounce: int = DEBOUNCE
    speed_alpha: float = ALPHA
    speed_max_gap_s: float = MAX_GAP_S
    speed_max_jump_mm: float = MAX_JUMP_MM
    # a board may send at most rate_limit_factor x its data rate (token bucket, burst
    # frames); the excess is dropped as "rate" and counts toward a fault ("babble")
    rate_limit_factor: float = 2.0
    rate_burst: int = 20
    command_timeout_s: float = 1.0
    health_period_s: float = 1.0
    stats_period_s: float = 1.0


Output = list[tuple[str, dict[str, Any]]]


class _Board:
    __slots__ = ("id", "k_prox", "k_health", "k_ack", "cal", "clf", "speed", "health",
                 "e2e_data", "e2e_status", "t_seen_data", "t_seen_status", "tokens", "tok_t",
                 "rate_limit", "burst", "prox_seq",
                 "health_seq", "ack_seq", "frames", "frames_at_stats", "bad", "gaps",
                 "ind_cache", "ind_base", "ind_k", "rate_hz", "stale_periods",
                 "learning", "t_last_rx", "baseline", "tol_ff", "tol_ppm")

    def __init__(self, cfg: Config, bid: int, p: GatewayParams, t0: float):
        robot = cfg.robot
        s = cfg.sensors
        self.id = bid
        self.k_prox = topics.proximity(robot, bid)
        self.k_health = topics.health(robot, bid)
        self.k_ack = topics.key(robot, "gateway", "command_ack", bid)
        self.cal = BoardCalibration(cfg.board(bid).calibration, s.max_range_mm,
                                    noise_ff=p.noise_ff, verify_samples=p.verify_samples,
                                    exit_ratio=p.presence_exit_ratio,
                                    track_tau_s=p.baseline_track_tau_s)
        self.clf = MaterialClassifier(p.metal_enter_ppm, p.metal_exit_ppm, p.human_enter_ppm,
                                      p.human_exit_ppm, p.debounce)
        self.speed = ApproachSpeed(p.speed_alpha, max_gap_s=p.speed_max_gap_s,
                                   max_jump_mm=p.speed_max_jump_mm)
        self.stale_periods = s.stale_periods
        self.health = hm.BoardHealth(bid, t0, stale_s=s.stale_periods / s.rate_hz,
                                     heartbeat_timeout_s=s.heartbeat_timeout_s,
                                     fault_bad_frames=s.fault_bad_frames,
                                     fault_window_s=s.fault_window_s)
        self.tol_ff = cfg.gateway.baseline_tolerance_ff
        self.tol_ppm = cfg.gateway.baseline_tolerance_ppm
        #: BASELINE_STATES: missing (none stored: not ok until an operator re-baselines),
        #: verifying (stored, the first samples are being compared with it), ok, mismatch
        #: (the readings at start disagreed: not ok until an operator re-baselines)
        self.baseline = "verifying" if self.cal.ready else "missing"
        # AUTOSAR E2E P01 receivers of the data and of the status frames (docs/protocol.md)
        self.e2e_data = e2e.P01Check(cfg.gateway.e2e_max_delta_counter_init)
        self.e2e_status = e2e.P01Check(cfg.gateway.e2e_max_delta_counter_init)
        # when a frame of the kind last passed the CRC (used or not): after a silence the
        # check restarts (P01's WaitForFirstData) instead of calling the jump wrong
        self.t_seen_data = -math.inf
        self.t_seen_status = -math.inf
        self.burst = float(p.rate_burst)
        self.tokens = self.burst
        self.tok_t: float | None = None
        self.rate_hz = 0.0
        self.set_rate(s.rate_hz, p.rate_limit_factor, p.speed_max_gap_s)
        self.prox_seq = 0
        self.health_seq = 0
        self.ack_seq = 0
        self.frames = 0
        self.frames_at_stats = 0
        self.bad: dict[str, int] = {}
        self.gaps = 0
        self.ind_cache: dict[int, float] = {}
        self.ind_base = self.cal.ind_baseline_raw
        self.ind_k = (self.ind_base + 0.5) ** 2 if self.ind_base is not None else 0.0
        self.t_last_rx: float | None = None
        self.learning = True
        self.set_baseline_state(self.baseline)

    def set_rate(self, rate_hz: float, factor: float, max_gap_s: float) -> None:
        """The board's data rate in effect: every per-period threshold follows it."""
        if rate_hz > 0 and rate_hz != self.rate_hz:
            self.rate_hz = rate_hz
            self.rate_limit = factor * rate_hz
            self.health.stale_s = self.stale_periods / rate_hz
            # bridge a few missing frames, at any rate
            gap = max(max_gap_s, 5.0 / rate_hz)
            self.speed.max_gap_s = gap
            self.cal.track_max_gap_s = gap

    def reset_tracking(self) -> None:
        self.clf.reset()
        self.speed.reset()
        self.baselines_changed()

    def baselines_changed(self) -> None:
        cal = self.cal
        if self.ind_base != cal.ind_baseline_raw:
            self.ind_base = cal.ind_baseline_raw
            self.ind_cache.clear()
            self.ind_k = (self.ind_base + 0.5) ** 2 if self.ind_base is not None else 0.0

    def set_baseline_state(self, state: str) -> None:
        self.baseline = state
        # every frame goes the checked way until the baseline is known good
        self.learning = state != "ok"
        self.health.baseline_ready = state == "ok"
        self.health.baseline_mismatch = state == "mismatch"

    def ind_ppm(self, ind_raw: int) -> float:
        """Inductance shift (ppm) of ``ind_raw`` against the baseline."""
        if _CLOSED_FORMS_OK:
            x = ind_raw + 0.5
            return (self.ind_k / (x * x) - 1.0) * 1e6
        c = self.ind_cache
        ppm = c.get(ind_raw)
        if ppm is None:
            if len(c) >= 4096:
                c.clear()
            ppm = c[ind_raw] = units.ind_shift_ppm(ind_raw, self.ind_base)
        return ppm


_FLAG_NAMES: dict[int, list[str]] = {}
_FLAG_JSON: dict[int, bytes] = {}
for _f in range(codec.FLAGS_MASK + 1):
    _FLAG_NAMES[_f] = codec.flag_names(_f)
    _FLAG_JSON[_f] = json.dumps(_FLAG_NAMES[_f], separators=(",", ":")).encode()



_decode_data = codec.decode_data
_E2E_OK, _E2E_LOST, _E2E_INITIAL = e2e.OK, e2e.OK_SOME_LOST, e2e.INITIAL


def _closed_forms() -> tuple[float, float, bool]:
    """The front ends' raw -> physical conversions in closed form, checked against
    ``protocol.units`` (the reference): capacitance = K / (raw + 1/2)^2 - T, and
    inductance proportional to 1 / (raw + 1/2)^2.  If ``units`` ever changes its model
    the check fails and the gateway calls ``units`` instead (slower, still right)."""
    r1, r2 = 300_000.5, 900_000.5
    c1, c2 = units.cap_raw_to_ff(r1 - 0.5), units.cap_raw_to_ff(r2 - 0.5)
    k = (c1 - c2) / (1.0 / (r1 * r1) - 1.0 / (r2 * r2))
    tank = k / (r1 * r1) - c1
    ok = True
    for r in (1, 1000, 123_457, units.NOMINAL_CAP_RAW, codec.CAP_RAW_MAX):
        x = r + 0.5
        ok &= math.isclose(k / (x * x) - tank, units.cap_raw_to_ff(r), rel_tol=1e-11,
                           abs_tol=1e-6)
    for r, b in ((1, 2), (units.NOMINAL_IND_RAW, units.NOMINAL_IND_RAW - 17),
                 (codec.IND_RAW_MAX, 1_000_000)):
        ppm = ((b + 0.5) ** 2 / (r + 0.5) ** 2 - 1.0) * 1e6
        ok &= math.isclose(ppm, units.ind_shift_ppm(r, b), rel_tol=1e-9, abs_tol=1e-6)
    return k, tank, ok


_CAP_K, _CAP_T, _CLOSED_FORMS_OK = _closed_forms()
_CAP_CACHE: dict[int, float] = {}
_CAP_CACHE_MAX = 1 << 16
_QUIET_MARGIN_S = 1e-6
_NO_FLAGS: list[str] = []
_CAP_ERR = codec.CAP_ERROR_FLAGS
_IND_ERR = codec.IND_ERROR_FLAGS
_K_DATA = "data"


def _cap_ff(raw: int) -> float:
    if _CLOSED_FORMS_OK:
        x = raw + 0.5
        return _CAP_K / (x * x) - _CAP_T
    c = _CAP_CACHE.get(raw)
    if c is None:
        if len(_CAP_CACHE) >= _CAP_CACHE_MAX:
            _CAP_CACHE.clear()
        c = _CAP_CACHE[raw] = units.cap_raw_to_ff(raw)
    return c


class Gateway:
    """The gateway's state for one robot's boards.  Not thread-safe: one caller."""

    def __init__(self, cfg: Config, params: GatewayParams | None = None,
                 t0: float | None = None,
                 baselines: Mapping[int, tuple[float, float]] | None = None):
        """``baselines``: board -> (capacitive fF, inductive raw word), the stored ones."""
        self.cfg = cfg
        self.params = p = params or GatewayParams()
        self.robot = cfg.robot
        self._t0 = t0
        self._boards: dict[int, _Board] = {
            b.id: _Board(cfg, b.id, p, 0.0 if t0 is None else t0) for b in cfg.boards}
        for bid, (cap_ff, ind_raw) in (baselines or {}).items():
            bd = self._boards.get(bid)
            if bd is not None:
                bd.cal.set_baseline(cap_ff, ind_raw)
                bd.baselines_changed()
                bd.set_baseline_state("verifying" if bd.cal.ready else "missing")
        #: board -> (cap fF, ind raw) adopted from this gateway's own re-baseline, for the
        #: shell to store (gateway.baselines); the shell empties it
        self.baseline_updates: dict[int, tuple[float, float]] = {}
        #: one-line messages for the operator (the shell prints and empties it)
        self.notices: list[str] = []
        # the CAN link (docs/gateway.md, "CAN link"): up, or why not
        self.link = "up"
        self._bus_off = False
        self.bus_state = "error_active"
        self.can_errors: dict[str, int] = {}
        self.can_error_counters: tuple[int, int] | None = None
        self.link_downs: dict[str, int] = {}
        self._by_data_id = {codec.DATA_BASE + b: bd for b, bd in self._boards.items()}
        self._prox_keys = frozenset(bd.k_prox for bd in self._boards.values())
        self.k_stats = topics.gateway_stats(cfg.robot)
        self.frames_total = 0
        self.decoded = dict.fromkeys(DECODED_KINDS, 0)
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.kernel_drops = 0
        self.commands_sent = 0
        self.commands_rejected = 0
        self.acks_unmatched = 0
        self.rebaseline_acks_ignored = 0
        self._stats_seq = 0
        self._token = 0
        # (board, token) -> (command, value, t_sent, request seq, deadline)
        self._pending: dict[tuple[int, int], tuple[str, int, float, int | None, float]] = {}
        self._expired: dict[tuple[int, int], tuple[str, int, float, int | None, float]] = {}
        self._next_health = None if t0 is None else t0 + p.health_period_s
        self._next_stats = None if t0 is None else t0 + p.stats_period_s
        self._t_stats: float | None = t0
        self._t_last = 0.0 if t0 is None else t0
        # poll has nothing to do from _quiet_from until before _quiet_until: set by a poll
        # that did the work, undone by anything that may change what the next poll finds
        # (see _on_data)
        self._quiet_from = math.inf
        self._quiet_until = -math.inf
        self._render = False
        #: wall clock minus the core's clock, for the payloads' ``t_pub`` and ``since``
        #: (the shell sets it; 0 in lock-step simulations, where both are one clock)
        self.wall_offset = 0.0

    # ------------------------------------------------------------------ helpers

    def _start(self, t: float) -> None:
        self._t0 = t
        for bd in self._boards.values():
            h = bd.health
            h.t_start = h.since = t
        self._next_health = t + self.params.health_period_s
        self._next_stats = t + self.params.stats_period_s
        self._t_stats = t

    @property
    def board_ids(self) -> tuple[int, ...]:
        return tuple(self._boards)

    def health_state(self, board: int) -> str:
        return self._boards[board].health.state

    def calibration(self, board: int) -> BoardCalibration:
        return self._boards[board].cal

    def baseline_state(self, board: int) -> str:
        """``missing``, ``verifying``, ``ok`` or ``mismatch`` (docs/gateway.md)."""
        return self._boards[board].baseline

    def set_kernel_drops(self, total: int) -> None:
        """The shell's kernel drop count (SO_RXQ_OVFL), reported in the stats."""
        self.kernel_drops = int(total)

    def counts(self) -> dict[str, Any]:
        """Frame accounting: ``total == sum(decoded) + sum(dropped)`` always holds."""
        return {"total": self.frames_total, "decoded": dict(self.decoded),
                "dropped": dict(self.dropped)}

    def _drop(self, reason: str, aid: int, t: float) -> Output:
        self.dropped[reason] += 1
        if reason in BOARD_FAULT_REASONS:
            kind = codec.frame_kind(aid)
            bd = self._boards.get(kind[1]) if kind is not None else None
            if bd is not None and kind[0] != "command":
                bd.bad[reason] = bd.bad.get(reason, 0) + 1
                h = bd.health
                h.on_bad_frame(t, reason)
                if h.evaluate(t):
                    return [self._health_msg(bd, t)]
        return []

    # ------------------------------------------------------------------ frames

    def on_message_encoded(self, msg: can.Message,
                           t: float | None = None) -> list[tuple[str, bytes]]:
        """``on_message`` with every payload rendered as ``encode`` does: what the shell
        puts on zenoh.  The common data frame skips building the dict."""
        self._render = True
        try:
            out = self.on_message(msg, t)
        finally:
            self._render = False
        if len(out) == 1 and type(out[0][1]) is bytes:
            return out  # type: ignore[return-value]
        return [(k, p if type(p) is bytes else self.encode(k, p)) for k, p in out]

    def on_message(self, msg: can.Message, t: float | None = None) -> Output:
        """Check and decode one frame; return what to publish.

        ``t`` is the core's clock (monotonic seconds) when the frame was received; every
        timeout, rate and speed runs on it. Default: the frame's timestamp (lock-step
        simulations have one clock). ``msg.timestamp`` (the kernel's receive stamp, wall
        clock) is data only: ``t_rx`` in the payloads; a step of the wall clock cannot hide
        a stale or lost board.
        """
        t_rx = msg.timestamp
        if t is None:
            t = t_rx
        self._t_last = t
        quiet, self._quiet_until = self._quiet_until, -math.inf
        if self._t0 is None:
            self._start(t)
        aid = msg.arbitration_id
        if self._bus_off and not msg.is_error_frame:
            # a valid frame after a bus-off: the controller is back on the bus (restarted
            # without telling us); the boards still need fresh frames of their own
            try:
                codec.decode(aid, msg.data, is_extended_id=msg.is_extended_id,
                             is_remote_frame=msg.is_remote_frame)
            except Exception:  # noqa: BLE001 - judged below like any other frame
                pass
            else:
                return self.on_link_up(t, "bus_off") + self.on_message(msg, t)
        self.frames_total += 1
        bd = self._by_data_id.get(aid)
        if bd is not None and not (msg.is_error_frame or msg.is_remote_frame
                                   or msg.is_extended_id):
            # the 100 Hz data frames: codec.decode_data, the one fast decode; anything it
            # does not accept goes through codec.decode for the verdict
            f = _decode_data(aid, msg.data)
            if f is not None:
                return self._on_data(bd, f[1], f[2], f[3], f[4], t_rx, t, quiet)
        if msg.is_error_frame:
            return self._on_error_frame(aid, msg.data, t)
        try:
            fr = codec.decode(aid, msg.data, is_extended_id=msg.is_extended_id,
                              is_remote_frame=msg.is_remote_frame,
                              is_error_frame=msg.is_error_frame)
        except codec.DecodeError as e:
            return self._drop(e.reason, aid, t)
        except Exception:  # noqa: BLE001 - a frame must never crash the gateway
            return self._drop("bad_value", aid, t)
        if type(fr) is codec.DataFrame:
            bd = self._by_data_id.get(aid)
            if bd is None:
                return self._drop("unknown_board", aid, t)
            return self._on_data(bd, fr.cap_raw, fr.ind_raw, fr.flags, fr.counter, t_rx, t)
        bd = self._boards.get(fr.board)
        if type(fr) is codec.CommandFrame:
            # another tool commanding a board: legitimate bus traffic, nothing to do
            self.decoded["command"] += 1
            return []
        if bd is None:
            return self._drop("unknown_board", aid, t)
        if type(fr) is codec.StatusFrame:
            if fr.state == "boot":
                # counters restart at boot: both receivers wait for their first frame
                bd.e2e_status.reset()
                bd.e2e_data.reset()
            elif t - bd.t_seen_status > bd.health.heartbeat_timeout_s:
                bd.e2e_status.reset()
            bd.t_seen_status = t
            st = bd.e2e_status.check(fr.counter)
            if st not in e2e.USABLE:
                # a repeated heartbeat is no sign of life (docs/protocol.md)
                return self._drop(_E2E_DROP[st], aid, t)
            self.decoded["status"] += 1
            return self._on_status(bd, fr, t_rx, t)
        self.decoded["ack"] += 1
        return self._on_ack(bd, fr, t_rx, t)

    def _on_data(self, bd: _Board, cap_raw: int, ind_raw: int, flags: int, cnt: int,
                 t_rx: float, t: float, quiet: float = -math.inf) -> Output:
        # E2E check first: a repeated frame (frozen counter, a babbling transmit loop
        # re-sending its last frame) is dropped without using the board's rate budget
        chk = bd.e2e_data
        if t - bd.t_seen_data > bd.health.stale_s:
            chk.reset()  # silent for a while (link down, board off): a new start
        bd.t_seen_data = t
        st = chk.check(cnt)
        if st is not _E2E_OK:
            if st is _E2E_LOST:
                bd.gaps += chk.lost
            elif st is not _E2E_INITIAL:
                return self._drop(_E2E_DROP[st], codec.DATA_BASE + bd.id, t)
        # babble guard: token bucket on the receive stamps
        tt = bd.tok_t
        if tt is None:
            bd.tok_t = t
        elif t > tt:
            tok = bd.tokens + (t - tt) * bd.rate_limit
            bd.tokens = tok if tok < bd.burst else bd.burst
            bd.tok_t = t
        if bd.tokens < 1.0:
            return self._drop("rate", codec.DATA_BASE + bd.id, t)
        bd.tokens -= 1.0
        self.decoded["data"] += 1
        bd.frames += 1
        if flags or not cap_raw or not ind_raw or bd.learning:
            return self._on_data_checked(bd, cap_raw, ind_raw, flags, cnt, t_rx, t)
        if bd.health.state == "ok":
            # _measure's common case: the board's last data time moves on, nothing else of
            # its health, so no state can change sooner than the last poll found
            self._quiet_until = quiet
        # the common case: both words valid, baselines known
        if _CLOSED_FORMS_OK:
            x = cap_raw + 0.5
            cap_ff = _CAP_K / (x * x) - _CAP_T
            x = ind_raw + 0.5
            ppm = (bd.ind_k / (x * x) - 1.0) * 1e6
        else:
            cap_ff = _cap_ff(cap_raw)
            ppm = bd.ind_ppm(ind_raw)
        return self._measure(bd, cnt, cap_ff, ind_raw, ppm, _NO_FLAGS, None, t_rx, t)

    def _on_data_checked(self, bd: _Board, cap_raw: int, ind_raw: int, flags: int, cnt: int,
                         t_rx: float, t: float) -> Output:
        """A data frame with error flags, a disabled channel, or before the baselines."""
        cal = bd.cal
        flag_names = _FLAG_NAMES[flags]
        errs = flag_names or None
        cap_ok = cap_raw > 0 and not flags & _CAP_ERR
        ind_ok = ind_raw > 0 and not flags & _IND_ERR
        if cap_raw == 0:
            # capacitive channel disabled (set_mode ind_only): no distance, a fault
            errs = [*flag_names, "cap_disabled"]
        cap_ff = _cap_ff(cap_raw) if cap_raw > 0 else 0.0
        if bd.baseline == "verifying" and cap_ok and ind_ok:
            # start-up: the stored baseline is compared with the first readings, never
            # replaced by them (someone may stand in front of the board)
            r = cal.verify(cap_ff, ind_raw, bd.tol_ff, bd.tol_ppm)
            if r is not None:
                bd.set_baseline_state("ok" if r else "mismatch")
                if not r:
                    self.notices.append(
                        f"board {bd.id}: the readings at start disagree with its stored "
                        f"baseline by more than {bd.tol_ff:g} fF / {bd.tol_ppm:g} ppm "
                        f"(something in front of it, or it changed): not ok (reason "
                        f"baseline) until re-baselined with nothing within "
                        f"{cal.max_range_mm:g} mm ({REBASELINE_HOWTO})")
        ppm = bd.ind_ppm(ind_raw) if ind_ok and bd.ind_base is not None else 0.0
        if cap_ok and cal.cap_baseline_ff is not None:
            return self._measure(bd, cnt, cap_ff, ind_raw if ind_ok else 0, ppm, flag_names,
                                 errs, t_rx, t)
        # cannot measure (no baseline yet, capacitive word invalid): the nearest, most
        # careful reading, with a health state that is not ok
        bd.speed.reset()
        bd.clf.reset()
        return self._publish(bd, cnt, cap_ff, ppm, 0.0, HUMAN, False, 0.0, flag_names, errs,
                             t_rx, t)

    def _measure(self, bd: _Board, cnt: int, cap_ff: float, ind_raw: int, ppm: float,
                 flag_names: list[str], errs: list[str] | None, t_rx: float,
                 t: float) -> Output:
        cal = bd.cal
        shift = cap_ff - cal.cap_baseline_ff
        clf = bd.clf
        prev = clf.material
        present = shift > (cal.exit_threshold_ff if prev != NONE else cal.threshold_ff)
        mat = clf.update(present, ppm)
        if mat == NONE:
            dist = None
            if errs is None and not bd.learning and cal.track(t, cap_ff, ind_raw):
                bd.baselines_changed()
        else:
            cal.track_pause()
            # the material is a hint (for the controller's velocity limits): the distance
            # is read with the most conservative curve whatever the class, since a metal
            # verdict cannot rule out a hand holding the metal
            dist = cal.distance(shift, cal.conservative)
        speed = bd.speed.update(t, dist)
        h = bd.health
        if errs is not None or h.state != "ok":
            return self._publish(bd, cnt, cap_ff, ppm, dist, mat, clf.confirmed, speed,
                                 flag_names, errs, t_rx, t)
        # the common case, inline (the per-frame budget is a few microseconds)
        if h.t_last_data is None or t > h.t_last_data:
            h.t_last_data = t
        bd.t_last_rx = t_rx
        seq = bd.prox_seq
        bd.prox_seq = seq + 1
        tp = t + self.wall_offset
        if self._render and _isfinite(tp + t_rx + speed + cap_ff + ppm):
            # on_message_encoded: the JSON straight from the values (what encode renders)
            if dist is None:
                return [(bd.k_prox, _PROX_NULL_T % (seq, tp, bd.id, t_rx, cnt, _MAT_B[mat],
                                                    _BOOL_B[clf.confirmed], speed, cap_ff,
                                                    ppm))]
            return [(bd.k_prox, _PROX_D_T % (seq, tp, bd.id, t_rx, cnt, dist, _MAT_B[mat],
                                             _BOOL_B[clf.confirmed], speed, cap_ff, ppm))]
        return [(bd.k_prox, {
            "v": 1, "seq": seq, "t_pub": tp, "board": bd.id, "t_rx": t_rx, "counter": cnt,
            "distance_mm": dist, "material": mat, "material_confirmed": clf.confirmed,
            "approach_speed_mm_s": speed, "cap_ff": cap_ff, "ind_shift_ppm": ppm,
            "sensor_flags": flag_names, "health": "ok",
        })]

    def _publish(self, bd: _Board, cnt: int, cap_ff: float, ppm: float,
                 dist: float | None, mat: str, confirmed: bool, speed: float,
                 flag_names: list[str], errs: list[str] | None, t_rx: float,
                 t: float) -> Output:
        h = bd.health
        out: Output = []
        # before the health message: the one this frame turns ok names this frame as the
        # last one received, not the one before it (before a link loss, say)
        bd.t_last_rx = t_rx
        if errs is None and h.state == "ok":
            if h.t_last_data is None or t > h.t_last_data:
                h.t_last_data = t
        else:
            h.on_data(t, errs)
            if h.evaluate(t):
                out.append(self._health_msg(bd, t))
        seq = bd.prox_seq
        bd.prox_seq = seq + 1
        out.append((bd.k_prox, {
            "v": 1, "seq": seq, "t_pub": t + self.wall_offset, "board": bd.id, "t_rx": t_rx,
            "counter": cnt,
            "distance_mm": dist, "material": mat, "material_confirmed": confirmed,
            "approach_speed_mm_s": speed, "cap_ff": cap_ff,
            "ind_shift_ppm": ppm, "sensor_flags": flag_names, "health": h.state,
        }))
        return out

    def _on_status(self, bd: _Board, fr: codec.StatusFrame, t_rx: float, t: float) -> Output:
        h = bd.health
        was_rebooting = h.rebooting
        h.on_status(t, fr.state, fr.fw_version, fr.temperature_c, fr.error_count)
        if h.rebooting and not was_rebooting:
            # the obstacle track restarts with the board
            bd.speed.reset()
            bd.clf.reset()
        if fr.rate_hz:
            bd.set_rate(float(fr.rate_hz), self.params.rate_limit_factor,
                        self.params.speed_max_gap_s)
        if h.evaluate(t):
            return [self._health_msg(bd, t)]
        return []

    def _on_ack(self, bd: _Board, fr: codec.AckFrame, t_rx: float, t: float) -> Output:
        # Only this gateway's own pending request, matched by board, token and command and
        # answered before its deadline, may change a baseline: another tool's re-baseline
        # (or a late answer) would make whatever is in front of the board part of it.
        key = (bd.id, fr.token)
        pend = self._pending.get(key)
        own = late = False
        if pend is not None and pend[0] == fr.command:
            del self._pending[key]
            own = t <= pend[4]
            late = not own
        else:
            pend = self._expired.get(key)
            if pend is not None and pend[0] == fr.command:
                del self._expired[key]
                late = True
            else:
                pend = None
        if pend is None:
            self.acks_unmatched += 1
            req_seq = None
            latency = None
        else:
            req_seq = pend[3]
            latency = t - pend[2]
        out: Output = []
        if fr.command == "rebaseline" and fr.result == "ok":
            if own:
                cap = _safe(units.cap_raw_to_ff, fr.value)
                ind = float(fr.value2) if fr.value2 > 0 else None
                cal = bd.cal
                cal.set_baseline(cap, ind)
                bd.reset_tracking()
                if cal.ready:
                    # an operator's decision: the new baseline is good, and stored
                    bd.set_baseline_state("ok")
                    self.baseline_updates[bd.id] = (cal.cap_baseline_ff,  # type: ignore[assignment]
                                                    cal.ind_baseline_raw)
                h = bd.health
                if h.evaluate(t):
                    out.append(self._health_msg(bd, t))
            else:
                self.rebaseline_acks_ignored += 1
        out.append(self._ack_msg(bd, t, fr.command, fr.result, fr.value, fr.value2, fr.token,
                                 req_seq, latency, late=late))
        return out

    # ------------------------------------------------------------------ the link

    def _on_error_frame(self, can_id: int, data: bytes, t: float) -> Output:
        """A SocketCAN error frame: counted (dropped as ``error_frame``, by class in the
        stats); bus-off makes every board lost, a restart ends that (docs/gateway.md)."""
        self.dropped["error_frame"] += 1
        classes = canerr.classify(can_id, data)
        for c in classes:
            self.can_errors[c] = self.can_errors.get(c, 0) + 1
        cnt = canerr.error_counters(can_id, data)
        if cnt is not None:
            self.can_error_counters = cnt
        prev = self.bus_state
        self.bus_state = canerr.next_bus_state(prev, classes)
        out: Output = []
        if self.bus_state == "bus_off" and not self._bus_off:
            out = self.on_link_down(t, "bus_off")
        elif prev == "bus_off" and self.bus_state != "bus_off":
            out = self.on_link_up(t, "bus_off")
        if self.bus_state != prev and not out:
            # error passive / warning / active again: every board's health says so
            out = [self._health_msg(bd, t) for bd in self._boards.values()]
        return out

    def on_link_down(self, t: float, reason: str = "link_down") -> Output:
        """The CAN link is gone (``link_down``: the interface went down, ENETDOWN;
        ``bus_off``: the controller left the bus): every board is lost at once, its checks
        and tracks restart; published now."""
        self._quiet_until = -math.inf
        if reason == "bus_off":
            self._bus_off = True
        else:
            self.link = reason
        self.link_downs[reason] = self.link_downs.get(reason, 0) + 1
        out: Output = []
        for bd in self._boards.values():
            h = bd.health
            h.link_down = reason
            bd.e2e_data.reset()
            bd.e2e_status.reset()
            bd.speed.reset()
            bd.clf.reset()
            h.evaluate(t)
            out.append(self._health_msg(bd, t))
        return out

    def on_link_up(self, t: float, reason: str = "link_down") -> Output:
        """The link (or, ``bus_off``, the controller) is back. The boards stay not ok until
        fresh frames of their own arrive: a heartbeat within the heartbeat timeout from
        now, and data."""
        self._quiet_until = -math.inf
        if reason == "bus_off":
            if not self._bus_off:
                return []
            self._bus_off = False
            if self.bus_state == "bus_off":
                self.bus_state = "error_active"
        else:
            self.link = "up"
        if self._bus_off or self.link != "up":
            return []
        out: Output = []
        for bd in self._boards.values():
            h = bd.health
            h.link_down = ""
            h.t_last_data = None
            h.t_last_heartbeat = None
            h.t_start = t
            bd.t_seen_data = bd.t_seen_status = -math.inf
            h.evaluate(t)
            out.append(self._health_msg(bd, t))
        return out

    @property
    def link_state(self) -> str:
        """``up``, ``link_down`` or ``bus_off``."""
        return "bus_off" if self._bus_off else self.link

    # ------------------------------------------------------------------ time

    def poll(self, t: float) -> Output:
        """Timeouts and periodic publications at time ``t``; call at least every few ms."""
        self._t_last = t
        if self._quiet_from <= t < self._quiet_until:
            return []
        if self._t0 is None:
            self._start(t)
        out: Output = []
        periodic = self._next_health is not None and t >= self._next_health
        for bd in self._boards.values():
            if bd.health.evaluate(t) or periodic:
                out.append(self._health_msg(bd, t))
        if periodic:
            self._next_health = max(self._next_health + self.params.health_period_s,
                                    t + 0.5 * self.params.health_period_s)
        if self._pending:
            for k, (cmd, value, _t_sent, req_seq, deadline) in list(self._pending.items()):
                if t > deadline:
                    # remembered for a while: a late ack still names its request
                    self._expired[k] = self._pending.pop(k)
                    while len(self._expired) > 64:
                        del self._expired[next(iter(self._expired))]
                    out.append(self._ack_msg(self._boards[k[0]], t, cmd, "timeout", value, 0,
                                             k[1], req_seq, None))
        if self._next_stats is not None and t >= self._next_stats:
            out.append((self.k_stats, self.stats(t)))
            self._next_stats = max(self._next_stats + self.params.stats_period_s,
                                   t + 0.5 * self.params.stats_period_s)
        # every state now is what its facts say at t; none changes before its deadline (the
        # margin: the deadline adds times where the state's own tests subtract them)
        self._quiet_from = t
        self._quiet_until = self.next_deadline() - _QUIET_MARGIN_S
        return out

    def next_deadline(self) -> float:
        """Earliest time ``poll`` has something to do (for the shell's receive timeout)."""
        cands = [bd.health.next_deadline() for bd in self._boards.values()]
        if self._next_health is not None:
            cands.append(self._next_health)
        if self._next_stats is not None:
            cands.append(self._next_stats)
        cands.extend(p[4] for p in self._pending.values())
        return min(cands)

    # ------------------------------------------------------------------ commands

    def command(self, board: int, command: str, value: int = 0, t: float | None = None,
                request_seq: int | None = None) -> can.Message:
        """The CAN frame that sends ``command`` to ``board``; its ack is matched later.

        ``t``: the send time (for the ack timeout); default the latest time this core saw.
        Raises ``ValueError`` for an unknown board, command or out-of-range value.
        """
        if t is None:
            t = self._t_last
        self._quiet_until = -math.inf
        if board not in self._boards:
            raise ValueError(f"board {board!r} is not in the config (boards "
                             f"{sorted(self._boards)})")
        if command not in codec.COMMAND_CODES:
            raise ValueError(f"command {command!r}: expected one of {list(COMMANDS)}")
        self._token = (self._token + 1) & 0xFF
        aid, data = codec.encode_command(board, command, value, self._token)
        tmo = self.params.command_timeout_s
        if command == "rebaseline":
            # the board averages its next REBASELINE_SAMPLES data samples before it answers
            tmo += REBASELINE_SAMPLES / self._boards[board].rate_hz
        self._pending[(board, self._token)] = (command, value, t, request_seq, t + tmo)
        self.commands_sent += 1
        return can.Message(arbitration_id=aid, data=data, is_extended_id=False, timestamp=t)

    def on_command_request(self, board: int | str, raw: bytes | str,
                           t: float) -> tuple[can.Message | None, Output]:
        """A request from ``gateway/command/<board>`` (docs/topics.md): the frame to send,
        or ``None`` and a ``rejected`` acknowledgement saying why."""
        self._t_last = t
        try:
            bid: int | None = int(board)
        except (TypeError, ValueError):
            bid = None
        bd = self._boards.get(bid) if bid is not None else None
        req_seq = None
        cmd = None
        try:
            msg = topics.loads(raw, required=("command",))
            s = msg.get("seq")
            req_seq = s if isinstance(s, int) and not isinstance(s, bool) else None
            cmd = msg["command"]
            if bd is None:
                raise ValueError(f"board {board!r} is not in the config")
            value = msg.get("value", 0)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"value: expected an integer, got {value!r}")
            return self.command(bd.id, cmd, value, t, req_seq), []
        except (ValueError, TypeError) as e:
            self.commands_rejected += 1
            if bd is None:
                return None, []
            return None, [self._ack_msg(bd, t, str(cmd), "rejected", 0, 0, None, req_seq,
                                        None, error=str(e))]

    # ------------------------------------------------------------------ payloads

    def _health_msg(self, bd: _Board, t: float) -> tuple[str, dict[str, Any]]:
        h = bd.health
        seq = bd.health_seq
        bd.health_seq = seq + 1
        cal = bd.cal
        return bd.k_health, {
            "v": 1, "seq": seq, "t_pub": t + self.wall_offset, "board": bd.id,
            "state": h.state, "reason": h.reason, "since": h.since + self.wall_offset,
            "t_last_frame": bd.t_last_rx,
            "board_state": h.board_state, "fw_version": h.fw_version,
            "temperature_c": h.temperature_c, "board_errors": h.board_errors,
            "reboots": h.reboots, "bad_frames": h.bad_frames,
            "cap_baseline_ff": cal.cap_baseline_ff, "ind_baseline_raw": cal.ind_baseline_raw,
            "baseline": bd.baseline,
            "link": self.link_state, "bus_state": self.bus_state,
        }

    def _ack_msg(self, bd: _Board, t: float, command: str, result: str, value: int,
                 value2: int, token: int | None, req_seq: int | None,
                 latency: float | None, error: str | None = None,
                 late: bool = False) -> tuple[str, dict]:
        seq = bd.ack_seq
        bd.ack_seq = seq + 1
        p: dict[str, Any] = {"v": 1, "seq": seq, "t_pub": t + self.wall_offset,
                             "board": bd.id,
                             "command": command, "result": result, "value": value,
                             "value2": value2, "token": token, "request_seq": req_seq,
                             "latency_s": latency}
        if error is not None:
            p["error"] = error
        if late:
            p["late"] = True  # after a "timeout" for the same request
        return bd.k_ack, p

    def stats(self, t: float) -> dict[str, Any]:
        """The ``gateway/stats`` payload at ``t`` (advances the frames/s window)."""
        dt = t - self._t_stats if self._t_stats is not None and t > self._t_stats else 0.0
        fps: dict[str, float] = {}
        for bid, bd in self._boards.items():
            n = bd.frames - bd.frames_at_stats
            fps[str(bid)] = round(n / dt, 2) if dt > 0 else 0.0
            bd.frames_at_stats = bd.frames
        self._t_stats = t
        seq = self._stats_seq
        self._stats_seq = seq + 1
        return {
            "v": 1, "seq": seq, "t_pub": t + self.wall_offset,
            "uptime_s": t - self._t0 if self._t0 is not None else 0.0,
            "frames_total": self.frames_total,
            "decoded": dict(self.decoded),
            "dropped": dict(self.dropped),
            "kernel_drops": self.kernel_drops,
            "frames_per_s": fps,
            "frames": {str(b): bd.frames for b, bd in self._boards.items()},
            "bad_frames": {str(b): dict(bd.bad) for b, bd in self._boards.items() if bd.bad},
            "counter_gaps": {str(b): bd.gaps for b, bd in self._boards.items() if bd.gaps},
            "can": {"link": self.link_state, "bus_state": self.bus_state,
                    "errors": dict(self.can_errors), "link_downs": dict(self.link_downs),
                    "error_counters": (None if self.can_error_counters is None else
                                       {"tx": self.can_error_counters[0],
                                        "rx": self.can_error_counters[1]})},
            "commands": {"sent": self.commands_sent, "rejected": self.commands_rejected,
                         "pending": len(self._pending), "acks_unmatched": self.acks_unmatched,
                         "rebaseline_acks_ignored": self.rebaseline_acks_ignored},
        }

    def encode(self, key: str, payload: dict[str, Any]) -> bytes:
        """JSON bytes of a payload this gateway produced (fast path for proximity)."""
        if key in self._prox_keys:
            return encode_proximity(payload)
        return _dumps(payload)


_PROX_T = (b'{"v":1,"seq":%d,"t_pub":%.6f,"board":%d,"t_rx":%.6f,"counter":%d,'
           b'"distance_mm":%s,"material":"%s","material_confirmed":%s,'
           b'"approach_speed_mm_s":%.1f,"cap_ff":%.3f,'
           b'"ind_shift_ppm":%.1f,"sensor_flags":%s,"health":"%s"}')
# the same with the fields of a frame without sensor flags and with health ok (the
# common case, rendered by _measure for on_message_encoded)
_PROX_D_T = (b'{"v":1,"seq":%d,"t_pub":%.6f,"board":%d,"t_rx":%.6f,"counter":%d,'
             b'"distance_mm":%.2f,"material":"%s","material_confirmed":%s,'
             b'"approach_speed_mm_s":%.1f,"cap_ff":%.3f,'
             b'"ind_shift_ppm":%.1f,"sensor_flags":[],"health":"ok"}')
_PROX_NULL_T = _PROX_D_T.replace(b'"distance_mm":%.2f', b'"distance_mm":null')
_MAT_B = {"none": b"none", "human": b"human", "metal": b"metal"}
_HEALTH_B = {s: s.encode() for s in hm.STATES}
_BOOL_B = {True: b"true", False: b"false"}
_isfinite = math.isfinite


def encode_proximity(p: dict[str, Any]) -> bytes:
    """A proximity payload as JSON, by template (~2x faster than json.dumps).

    Rounded: times to 1 us, distance 0.01 mm, speed 0.1 mm/s, capacitance 0.001 fF,
    inductance shift 0.1 ppm.  Falls back to ``topics.dumps`` for anything unusual.
    """
    d = p["distance_mm"]
    try:
        fl = p["sensor_flags"]
        flags = _FLAG_JSON[codec.flags_from_names(fl)] if fl else b"[]"
        s, c, ind, tp, tr = (p["approach_speed_mm_s"], p["cap_ff"], p["ind_shift_ppm"],
                             p["t_pub"], p["t_rx"])
        # one check for all: a sum of finite floats is finite unless it overflows
        if not _isfinite(s + c + ind + tp + tr + (0.0 if d is None else d)):
            raise ValueError
        return _PROX_T % (p["seq"], tp, p["board"], tr, p["counter"],
                          b"null" if d is None else b"%.2f" % d, _MAT_B[p["material"]],
                          _BOOL_B[p["material_confirmed"]], s, c, ind, flags,
                          _HEALTH_B[p["health"]])
    except (KeyError, ValueError, TypeError):
        return _dumps(p)


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def _dumps(p: dict[str, Any]) -> bytes:
    """``topics.dumps``; a non-finite float (never expected) becomes null, not a crash."""
    try:
        return topics.dumps(p)
    except ValueError:
        return topics.dumps(_finite(p))


def _safe(f: Any, x: Any) -> float | None:
    try:
        v = f(x)
    except (ValueError, ZeroDivisionError, OverflowError):
        return None
    return v if math.isfinite(v) else None


class FrameClock:
    """Kernel receive stamps (wall clock) onto the core's monotonic clock.

    ``t = stamp - (wall - monotonic)``, clamped to ``[previous t, now]``: the intervals
    between frames stay the kernel's (exact for the speed and rate estimates), and a step of
    the wall clock between a frame's stamping and its reading can neither put it in the
    future nor reorder it (a forward step makes it look older: the careful side).
    """

    __slots__ = ("last",)

    def __init__(self) -> None:
        self.last = -math.inf

    def __call__(self, stamp: float, wall_minus_mono: float, now: float) -> float:
        t = stamp - wall_minus_mono
        if t > now:
            t = now
        if t < self.last:
            t = self.last
        self.last = t
        return t
