"""One proximity board's firmware, as a pure core driven by simulated time.

``Board.step(t)`` returns the frames due at time ``t`` (data at its rate, heartbeats at
``sensors.heartbeat_hz`` and on every state change, acks of finished re-baselines,
faults applied); ``Board.receive(msg, t)`` handles a command frame and returns the
acknowledgement. No threads, no clock: the real-time shell (``cli.py``) and the
lock-step simulation call these with their own time. ``step`` is cheap when nothing is
due (one comparison against ``next_wake``). Deterministic for a given seed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping

import can
import numpy as np

from common.config import BoardConfig, Config, SensorsConfig
from firmware_sim.faults import BABBLE_HZ, Fault
from firmware_sim.sensor_model import SensorModel, SensorParams
from protocol import codec, units

FW_VERSION = "1.0.0"
BOOT_S = 0.1  # from reset to the first data frame
REBASELINE_SAMPLES = 16
AMBIENT_C = 25.0
WARMUP_C = 6.0  # self-heating of the board after power-on ...
WARMUP_TAU_S = 300.0  # ... with this time constant
CLOCK_PPM = 30.0  # crystal tolerance: each board's clock is off by up to this much
TEMP_EVAL_S = 0.05
BABBLE_MAX_PER_STEP = 50  # catch-up bound when step() is called late
RATE_MIN_HZ, RATE_MAX_HZ = 1, codec.RATE_MAX_HZ

Truth = tuple[float | None, str]
INF = math.inf


_Message = can.Message


def _msg(t: float, arb: int, data: bytes) -> can.Message:
    # positional (timestamp, arbitration_id, is_extended_id, is_remote_frame,
    # is_error_frame, channel, dlc, data): this runs per frame
    return _Message(t, arb, False, False, False, None, len(data), data)


class Board:
    """The firmware of one board (config ``board``), seeded per board id."""

    def __init__(self, board: BoardConfig, sensors: SensorsConfig, seed: int = 0, *,
                 faults: Iterable[Fault] = (), t0: float = 0.0, fw_version: str = FW_VERSION,
                 ambient_c: float = AMBIENT_C):
        codec.parse_fw_version(fw_version)
        self.id = board.id
        self.config = board
        rng = np.random.default_rng([seed, board.id])
        self.model = SensorModel(
            SensorParams.from_calibration(board.calibration, rng, sensors.max_range_mm), rng)
        self.fw_version = fw_version
        self.ambient_c = ambient_c
        self._clock = 1.0 + CLOCK_PPM * 1e-6 * float(rng.uniform(-1.0, 1.0))
        self._phase = float(rng.uniform(0.0, 1.0))  # data slot phase, fraction of a period
        self._default_rate = float(sensors.rate_hz)
        self._hb_period = 1.0 / (sensors.heartbeat_hz * self._clock)
        self._data_id = codec.DATA_BASE + self.id
        self._cmd_id = codec.CMD_BASE + self.id
        self._t_first_power = t0
        self.truth: Truth = (None, "none")
        self.truth_source: Callable[[float], Truth] | None = None
        self.temperature_override: float | None = None
        self.temperature_source: Callable[[float], float | None] | None = None
        self._temp = ambient_c
        self._temp_t = -INF
        self.sent = {"data": 0, "status": 0, "ack": 0, "babble": 0}
        self.dropped_silent = 0
        self.boots = 0
        self._faults: list[Fault] = []
        self._reboots_done: set[int] = set()
        self._edges: list[float] = []
        self._edge_i = 0
        self._silent = self._freeze = self._bad_crc = self._bad_dlc = self._babble = False
        self._sensor_flags = 0
        self._was_frozen = False
        for f in faults:
            self.add_fault(f)
        self._power_on(t0)

    # --- configuration ------------------------------------------------------

    def add_fault(self, fault: Fault) -> None:
        if fault.board != self.id:
            raise ValueError(f"fault for board {fault.board} given to board {self.id}")
        self._faults.append(fault)
        edges = {f.at_s for f in self._faults} | {f.end_s for f in self._faults
                                                   if math.isfinite(f.end_s)}
        done = self._edges[:self._edge_i]
        self._edges = sorted(edges)
        self._edge_i = sum(1 for e in self._edges if e in done)
        self._wake = -INF

    def set_truth(self, distance_mm: float | None, material: str) -> None:
        self.truth = (distance_mm, material)

    def factory_baseline(self) -> tuple[float, float]:
        """(capacitance fF, inductive raw word) this board reads with nothing in front at
        its ambient temperature, noise-free: the baseline a calibration of the simulated
        board stores. What the simulated stack gives the gateway explicitly."""
        cap_raw, ind_raw = self.model.baseline_raw(self.ambient_c)
        return units.cap_raw_to_ff(cap_raw), float(ind_raw)

    # --- state ---------------------------------------------------------------

    def _power_on(self, t: float) -> None:
        self.boots += 1
        self._off_until = -INF
        self._booting = True
        self._boot_end = t + BOOT_S
        self._data_counter = 0
        self._status_counter = 0
        self._frozen_counter = 0
        self.mode = "normal"
        self.rate_hz = self._default_rate
        self._period = 1.0 / (self.rate_hz * self._clock)
        self.error_count = 0
        self._rb: list[tuple[int, int]] | None = None
        self._rb_token = 0
        self._next_data = INF
        self._last_data_t = t
        self._next_hb = t
        self._next_babble = INF
        self._last_data: bytes | None = None
        self._last_state: str | None = None
        self._wake = -INF

    @property
    def state(self) -> str:
        if self._off_until > -INF:
            return "off"
        if self._booting:
            return "boot"
        if self.mode == "standby":
            return "standby"
        if self._sensor_flags:
            return "fault"
        return "operational"

    @property
    def rebaselining(self) -> bool:
        return self._rb is not None

    def _temperature_fast(self, t: float) -> float:
        """``temperature_c`` re-evaluated at most every ``TEMP_EVAL_S`` (it moves slowly)."""
        if self.temperature_override is not None:
            return self.temperature_override
        if not self._temp_t <= t < self._temp_t + TEMP_EVAL_S:
            self._temp = self.temperature_c(t)
            self._temp_t = t
        return self._temp

    def temperature_c(self, t: float) -> float:
        if self.temperature_override is not None:
            return self.temperature_override
        if self.temperature_source is not None:
            v = self.temperature_source(t)
            if v is not None:
                return v
        age = max(t - self._t_first_power, 0.0)
        return self.ambient_c + WARMUP_C * (1.0 - math.exp(-age / WARMUP_TAU_S))

    @property
    def next_wake(self) -> float:
        """The earliest time at which ``step`` can return frames or change state."""
        if self._wake == -INF:
            return -INF
        return self._wake

    def _apply_faults(self, t: float) -> None:
        active = [f for f in self._faults if f.at_s <= t < f.end_s]
        kinds = {f.kind for f in active}
        was_babbling = self._babble
        self._silent = "silent" in kinds
        self._freeze = "freeze-counter" in kinds
        self._bad_crc = "bad-crc" in kinds
        self._bad_dlc = "bad-dlc" in kinds
        self._babble = "babble" in kinds
        if self._freeze and not self._was_frozen:
            self._frozen_counter = (self._data_counter - 1) % codec.COUNTER_MODULO
        self._was_frozen = self._freeze
        self._sensor_flags = codec.flags_from_names(
            [f.flag for f in active if f.kind == "sensor-error"])
        if self._babble and not was_babbling:
            self._next_babble = t
        for i, f in enumerate(self._faults):
            if f.kind == "reboot" and i not in self._reboots_done and f.at_s <= t:
                self._reboots_done.add(i)
                self._off_until = f.end_s

    def _compute_wake(self) -> None:
        edges, i = self._edges, self._edge_i
        w = edges[i] if i < len(edges) else INF
        if self._off_until > -INF:
            self._wake = w if w < self._off_until else self._off_until
            return
        if self._next_hb < w:
            w = self._next_hb
        if self._booting:
            if self._boot_end < w:
                w = self._boot_end
        elif self.mode != "standby" and self._next_data < w:
            w = self._next_data
        if self._babble and self._next_babble < w:
            w = self._next_babble
        self._wake = w

    # --- frames ----------------------------------------------------------------

    def _status(self, t: float, state: str) -> can.Message:
        arb, data = codec.encode_status(
            self.id, state, self.fw_version, self.temperature_c(t), self.error_count,
            self._status_counter, self.mode, min(int(round(self.rate_hz)), RATE_MAX_HZ))
        self._status_counter = (self._status_counter + 1) % codec.COUNTER_MODULO
        self._next_hb = t + self._hb_period
        self.sent["status"] += 1
        return _msg(t, arb, data)

    def _data(self, t: float, out: list[can.Message]) -> None:
        src = self.truth_source
        d, mat = src(t) if src is not None else self.truth
        cap, ind, flags = self.model.sample(d, mat, self._temperature_fast(t))
        flags |= self._sensor_flags
        mode = self.mode
        if mode != "normal":
            if mode == "cap_only":
                ind = 0
                flags &= codec.CAP_ERROR_FLAGS
            else:
                cap = 0
                flags &= codec.IND_ERROR_FLAGS
        if flags:
            self.error_count += 1
        counter = self._data_counter
        self._data_counter = counter + 1 if counter < codec.COUNTER_MAX else 0  # P01: 0..14
        if self._freeze:
            counter = self._frozen_counter
        arb, data = codec.encode_data(self.id, cap, ind, flags, counter, mode)
        if self._bad_crc:
            data = bytes((data[0] ^ 0x5A,)) + data[1:]
        if self._bad_dlc:
            data = data[:7]
        self._last_data = data
        self.sent["data"] += 1
        out.append(_Message(t, arb, False, False, False, None, len(data), data))
        if self._rb is not None:
            self._rb.append((cap, ind))
            if len(self._rb) >= REBASELINE_SAMPLES:
                n = len(self._rb)
                mc = int(round(sum(c for c, _ in self._rb) / n))
                mi = int(round(sum(i for _, i in self._rb) / n))
                self._rb = None
                out.append(self._ack(t, "rebaseline", "ok", mc, self._rb_token, mi))

    def _ack(self, t: float, command: str | int, result: str, value: int, token: int,
             value2: int = 0) -> can.Message:
        arb, data = codec.encode_ack(self.id, command, result, value, token, value2)
        self.sent["ack"] += 1
        return _msg(t, arb, data)

    def _filter(self, out: list[can.Message]) -> list[can.Message]:
        if self._silent and out:
            self.dropped_silent += len(out)
            return []
        return out

    # --- the two entry points -----------------------------------------------------

    def step(self, t: float) -> list[can.Message]:
        """Frames due at time ``t`` (seconds, the caller's clock)."""
        if t < self._wake:
            return []
        out: list[can.Message] = []
        if self._edge_i < len(self._edges) and t >= self._edges[self._edge_i]:
            while self._edge_i < len(self._edges) and t >= self._edges[self._edge_i]:
                self._edge_i += 1
            self._apply_faults(t)
        if self._off_until > -INF:
            if t < self._off_until:
                self._rb = None
                self._compute_wake()
                return []
            self._power_on(t)
        if self._booting and t >= self._boot_end:
            self._booting = False
            self._next_data = t + self._phase * self._period
            self._last_data_t = t
        state = self.state
        if state != self._last_state or t >= self._next_hb:
            self._last_state = state
            out.append(self._status(t, state))
        if not self._booting and self.mode != "standby" and t >= self._next_data:
            self._data(t, out)
            self._last_data_t = t
            self._next_data += self._period
            if self._next_data <= t:
                self._next_data = t + self._period
        if self._babble and t >= self._next_babble and self._last_data is not None:
            n = 0
            while t >= self._next_babble and n < BABBLE_MAX_PER_STEP:
                out.append(_msg(t, self._data_id, self._last_data))
                self._next_babble += 1.0 / BABBLE_HZ
                n += 1
            if self._next_babble <= t:
                self._next_babble = t + 1.0 / BABBLE_HZ
            self.sent["babble"] += n
        elif self._babble and self._last_data is None:
            self._next_babble = t + 1.0 / BABBLE_HZ
        self._compute_wake()
        return self._filter(out)

    def receive(self, msg: can.Message, t: float) -> list[can.Message]:
        """Handle a frame from the bus; a command to this board returns its ack."""
        if msg.arbitration_id != self._cmd_id or msg.is_extended_id or msg.is_error_frame:
            return []
        if self._off_until > -INF and t < self._off_until:
            return []  # resetting: the controller hears nothing
        try:
            cmd = codec.decode_message(msg)
        except codec.DecodeError:
            self.error_count += 1
            return []
        assert isinstance(cmd, codec.CommandFrame)
        out: list[can.Message] = []
        mode_code = codec.MODE_CODES[self.mode]
        if self._booting or self._rb is not None:
            out.append(self._ack(t, cmd.code, "busy", 0, cmd.token))
        elif cmd.command == "rebaseline":
            if self.mode == "standby":
                self.error_count += 1
                out.append(self._ack(t, cmd.code, "bad_value", 0, cmd.token))
            else:
                self._rb = []
                self._rb_token = cmd.token
        elif cmd.command == "set_mode":
            if cmd.value in codec.MODES:
                self.mode = codec.MODES[cmd.value]
                out.append(self._ack(t, cmd.code, "ok", cmd.value, cmd.token))
            else:
                self.error_count += 1
                out.append(self._ack(t, cmd.code, "bad_value", mode_code, cmd.token))
        elif cmd.command == "set_rate":
            if RATE_MIN_HZ <= cmd.value <= RATE_MAX_HZ:
                self.rate_hz = float(cmd.value)
                self._period = 1.0 / (self.rate_hz * self._clock)
                self._next_data = max(t, self._last_data_t + self._period)
                out.append(self._ack(t, cmd.code, "ok", cmd.value, cmd.token))
            else:
                self.error_count += 1
                out.append(self._ack(t, cmd.code, "bad_value",
                                     min(int(round(self.rate_hz)), RATE_MAX_HZ), cmd.token))
        else:
            self.error_count += 1
            out.append(self._ack(t, cmd.code, "unknown_command", 0, cmd.token))
        state = self.state
        if state != self._last_state and not self._booting:
            self._last_state = state
            out.append(self._status(t, state))
        self._compute_wake()
        return self._filter(out)


class Firmware:
    """All simulated boards of a config, stepped together."""

    def __init__(self, cfg: Config, seed: int = 0, boards: Iterable[int] | None = None,
                 faults: Iterable[Fault] = (), t0: float = 0.0):
        ids = list(cfg.board_ids if boards is None else boards)
        unknown = [b for b in ids if b not in cfg.board_ids]
        if unknown:
            raise ValueError(f"boards {unknown} are not in the config {cfg.path} "
                             f"(boards: {list(cfg.board_ids)})")
        faults = list(faults)
        for f in faults:
            if f.board not in ids:
                raise ValueError(f"fault {f.kind} at {f.at_s} s for board {f.board}, "
                                 f"which is not simulated (boards: {ids})")
        self.boards: dict[int, Board] = {
            b: Board(cfg.board(b), cfg.sensors, seed, t0=t0,
                     faults=[f for f in faults if f.board == b]) for b in ids}
        self._list = list(self.boards.values())

    def factory_baselines(self) -> dict[int, tuple[float, float]]:
        """``Board.factory_baseline`` of every simulated board."""
        return {b: board.factory_baseline() for b, board in self.boards.items()}

    def set_truth(self, truth: Mapping[int, Truth]) -> None:
        """Truth per board id; boards not in the mapping keep theirs."""
        for b, tr in truth.items():
            board = self.boards.get(b)
            if board is not None:
                board.truth = tr

    def step(self, t: float) -> list[can.Message]:
        out: list[can.Message] = []
        for b in self._list:
            if t >= b._wake:
                out += b.step(t)
        return out

    def receive(self, msg: can.Message, t: float) -> list[can.Message]:
        b = self.boards.get(msg.arbitration_id - codec.CMD_BASE)
        return b.receive(msg, t) if b is not None else []

    @property
    def next_wake(self) -> float:
        w = INF
        for b in self._list:
            if b._wake < w:
                w = b._wake
        return w


def with_factory_baselines(cfg: Config, seed: int = 0) -> Config:
    """``cfg`` with every board's baseline that is 0 in it (none given) replaced by the
    simulated board's ``factory_baseline`` for ``seed``: the simulated stack hands the
    gateway its boards' baselines explicitly, as a calibration would, instead of letting it
    read them off the bus. The boards simulated from the result are the same boards (a
    given baseline is what the simulator uses as the board's parasitic capacitance)."""
    boards = []
    for b in cfg.boards:
        cal = b.calibration
        if cal.cap_baseline_ff > 0 and cal.ind_baseline > 0:
            boards.append(b)
            continue
        cap, ind = Board(b, cfg.sensors, seed).factory_baseline()
        boards.append(dataclasses.replace(b, calibration=dataclasses.replace(
            cal, cap_baseline_ff=cal.cap_baseline_ff or round(cap, 6),
            ind_baseline=cal.ind_baseline or ind)))
    return dataclasses.replace(cfg, boards=tuple(boards))
