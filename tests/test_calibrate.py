"""proxgate calibrate: the curve fit, the session, the config edit, and the whole procedure
against the simulated firmware, whose true curve is known (firmware_sim takes it from
the config it runs with: here amplitudes and a decay length unlike the defaults)."""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import SLOWDOWN, FirmwareThread, ProcessManager, Router, proxgate_argv
from hypothesis import given, settings
from hypothesis import strategies as st

from common import config as cfgmod
from common import topics
from common.config import ConfigError
from firmware_sim.board import Firmware
from gateway.core import Gateway
from gateway.fit import FitError, SweepPoint, fit_curve
from proxgate import calibrate as cal
from proxgate.canhub import wait_for_hub

BOARD = 3
ROBOT_NAME = "ur10"
TRUE_CAL = {"cap_amplitude_ff": {"human": 380.0, "metal": 1000.0, "plastic": 55.0},
            "cap_decay_mm": 50.0}
SWEEP = {"human": (20.0, 35.0, 50.0, 70.0, 90.0, 120.0, 150.0, 180.0),
         "metal": (20.0, 50.0, 90.0, 130.0, 180.0),
         "plastic": (20.0, 50.0, 90.0, 130.0)}


def _default_data() -> dict[str, Any]:
    return yaml.safe_load(cfgmod.DEFAULT_CONFIG.read_text())


def true_config() -> cfgmod.Config:
    """The simulated boards' physics: every board with the TRUE_CAL curve."""
    data = _default_data()
    for b in data["boards"]:
        b["calibration"] = dict(TRUE_CAL)
    return cfgmod.loads(yaml.safe_dump(data), "<true>")


# ---------------------------------------------------------------------------
# the fit (pure)


def _points(amps: dict[str, float], decay: float, dists: tuple[float, ...], sigma: float,
            rng: np.random.Generator | None = None) -> list[SweepPoint]:
    out = []
    for m, a in amps.items():
        for d in dists:
            y = a * math.exp(-d / decay)
            if rng is not None:
                y += sigma * float(rng.standard_normal())
            out.append(SweepPoint(m, d, y, sigma, 100))
    return out


def test_fit_recovers_an_exact_curve() -> None:
    amps = {"human": 420.0, "metal": 900.0}
    f = fit_curve(_points(amps, 45.0, (20, 40, 80, 120, 180), 0.05))
    for m, a in amps.items():
        assert f.amplitude_ff[m] == pytest.approx(a, rel=1e-9)
    assert f.decay_mm == pytest.approx(45.0, rel=1e-9)
    assert f.max_abs_residual_mm < 1e-6 and f.chi2 < 1e-12
    assert f.distance_mm(f.shift_ff(77.0, "metal"), "metal") == pytest.approx(77.0)


@settings(max_examples=40, deadline=None)
@given(a_h=st.floats(100, 1000), a_m=st.floats(300, 2000), decay=st.floats(20, 80),
       sigma=st.floats(0.01, 0.3), seed=st.integers(0, 2**32 - 1))
def test_fit_is_within_its_error_bars(a_h: float, a_m: float, decay: float, sigma: float,
                                      seed: int) -> None:
    rng = np.random.default_rng(seed)
    amps = {"human": a_h, "metal": a_m}
    dists = tuple(d for d in (15, 30, 50, 75, 100, 130, 160, 190)
                  if a_h * math.exp(-d / decay) > 10 * sigma)
    if len(dists) < 3:
        return
    f = fit_curve(_points(amps, decay, dists, sigma, rng))
    for m, a in amps.items():
        assert abs(f.amplitude_ff[m] - a) <= 5 * f.amplitude_sigma_ff[m]
    assert abs(f.decay_mm - decay) <= 5 * f.decay_sigma_mm
    # the log-linear start is already close; the refinement only polishes it
    assert f.initial_decay_mm == pytest.approx(decay, rel=0.1)


def test_residuals_in_mm_are_what_the_curve_reads() -> None:
    pts = _points({"human": 400.0}, 40.0, (20, 50, 80, 140, 180), 1e-4)
    # the target at "100 mm" was really at 105 mm; a large sigma keeps it out of the fit
    pts.append(SweepPoint("human", 100.0, 400.0 * math.exp(-105.0 / 40.0), 100.0, 100))
    f = fit_curve(pts)
    r = next(p for p in f.residuals if p.distance_mm == 100.0)
    assert r.fit_distance_mm == pytest.approx(105.0, abs=1e-3)
    assert r.residual_mm == pytest.approx(5.0, abs=1e-3)
    assert r.residual_ff == pytest.approx(400.0 * math.exp(-2.5) - r.shift_ff, rel=1e-6)
    assert f.max_abs_residual_mm == pytest.approx(5.0, abs=1e-3)


def test_fit_refuses_what_cannot_be_fitted() -> None:
    with pytest.raises(FitError, match="no sweep points"):
        fit_curve([])
    with pytest.raises(FitError, match="two distances"):
        fit_curve([SweepPoint("human", 50.0, 100.0, 0.1), SweepPoint("metal", 50.0, 200.0, 0.1)])
    with pytest.raises(FitError, match="metal: no point shows a capacitance"):
        fit_curve(_points({"human": 400.0}, 45.0, (20, 60), 0.1)
                  + [SweepPoint("metal", 40.0, -0.2, 0.1)])
    with pytest.raises(FitError, match="does not fall with distance"):
        fit_curve([SweepPoint("human", 20.0, 10.0, 0.1), SweepPoint("human", 80.0, 50.0, 0.1)])
    with pytest.raises(FitError, match="sigma must be > 0"):
        fit_curve([SweepPoint("human", 20.0, 10.0, 0.0), SweepPoint("human", 80.0, 5.0, 0.1)])


# ---------------------------------------------------------------------------
# sweep, prompts, holds, drift correction (pure)


def test_sweep_specs() -> None:
    assert cal.parse_sweep("human:20,40.5,180") == ("human", (20.0, 40.5, 180.0))
    for bad in ("human", "wood:20,30", "human:", "human:20,x", "metal:0,50", "metal:50,250",
                "metal:20,20"):
        with pytest.raises(ConfigError) as e:
            cal.parse_sweep(bad)
        assert e.value.file == "--sweep"


def test_plan_and_prompts() -> None:
    steps = cal.plan({"human": (20.0, 60.0), "metal": (30.0,)})
    assert [(s.kind, s.material, s.distance_mm) for s in steps] == [
        ("baseline", None, None), ("point", "human", 20.0), ("point", "human", 60.0),
        ("point", "metal", 30.0), ("baseline", None, None)]
    assert steps[1].prompt(3) == "[2/5] hold a human target at 20 mm from board 3 and " \
        "press Enter"
    assert steps[0].prompt(3).startswith("[1/5] baseline (start): remove every object")
    assert steps[-1].prompt(3).startswith("[5/5] baseline (end)")


def _prox(board: int, cap: float, flags: list[str] | None = None) -> dict[str, Any]:
    return {"v": 1, "seq": 0, "t_pub": 0.0, "board": board, "cap_ff": cap,
            "sensor_flags": flags or []}


def test_hold_window_keeps_only_valid_samples_in_the_window() -> None:
    step = cal.plan({"human": (20.0,)})[1]
    w = cal.HoldWindow(step, 3, t0=10.0, settle_s=0.5, hold_s=1.0)
    assert not w.feed(_prox(3, 999.0), 10.2)  # settling: ignored
    for i in range(100):
        t = 10.5 + i * 0.01
        w.feed(_prox(3, 8100.0 + (1.0 if i % 2 else -1.0)), t)
    w.feed(_prox(4, 7000.0), 11.0)
    w.feed(_prox(3, 8100.0, ["cap_watchdog"]), 11.0)
    w.feed(_prox(3, float("nan")), 11.0)
    w.feed({"board": 3, "cap_ff": True, "sensor_flags": []}, 11.0)
    assert w.feed(_prox(3, 8100.0), 11.5)  # the end
    assert w.feed(_prox(3, 5.0), 11.6)  # beyond: not used
    h = w.result()
    assert h.samples == 101 and h.rejected == 4
    assert h.mean_ff == pytest.approx(8100.0, abs=0.02)
    assert h.std_ff == pytest.approx(1.0, abs=0.01)
    assert h.t_begin == 10.5 and h.t_end == 11.5


def _feed_hold(session: cal.Session, step: cal.Step, t0: float, cap_of_t: Any,
               rate: float = 100.0) -> cal.Hold:
    w = session.window(step, t0)
    t = t0
    while not w.feed(_prox(session.board, cap_of_t(t)), t):
        t = round(t + 1.0 / rate, 9)
    return w.result()


def test_session_corrects_a_linear_drift_and_rejects_bad_holds() -> None:
    amps, decay = {"human": 400.0, "metal": 800.0}, 40.0
    sweep = {"human": (20.0, 60.0, 120.0), "metal": (30.0, 90.0)}
    s = cal.Session(3, sweep, rate_hz=100.0, settle_s=0.2, hold_s=1.0)
    drift = 0.05  # fF/s: the board warming up

    def base(t: float) -> float:
        return 8000.0 + drift * t

    t = 0.0
    for step in s.steps:
        if step.kind == cal.BASELINE:
            h = _feed_hold(s, step, t, base)
        else:
            shift = amps[step.material] * math.exp(-step.distance_mm / decay)
            h = _feed_hold(s, step, t, lambda tt, sh=shift: base(tt) + sh)
        assert s.accept(h) == []
        t = h.t_end + 3.0  # the operator takes 3 s to move the target
    res = s.result(position_sigma_mm=0.0)
    assert res.drift_ff == pytest.approx(drift * (res.baseline_end.t_mid
                                                  - res.baseline_start.t_mid), rel=1e-6)
    for p in res.points:
        assert p.shift_ff == pytest.approx(amps[p.material] * math.exp(-p.distance_mm / decay),
                                           abs=1e-6)
    assert res.fit.decay_mm == pytest.approx(decay, rel=1e-6)
    vals = res.calibration_values(cfgmod.Calibration())
    assert vals["cap_amplitude_ff"] == {"human": 400.0, "metal": 800.0, "plastic": 40.0}
    assert vals["cap_decay_mm"] == 40.0
    assert vals["cap_baseline_ff"] == pytest.approx(base(res.baseline_end.t_mid), abs=1e-3)
    assert "cap_baseline_ff" not in res.calibration_values(cfgmod.Calibration(), False)

    # a target that moves during the hold, a board that falls silent
    step = s.steps[1]
    moving = _feed_hold(s, step, 0.0, lambda tt: 8100.0 + 40.0 * tt)
    assert "hold the target still" in s.problems(moving)[0]
    w = s.window(step, 0.0)
    for i in range(10):
        w.feed(_prox(3, 8100.0), 0.2 + 0.01 * i)
    assert "only 10 valid samples" in s.problems(w.result())[0]


# ---------------------------------------------------------------------------
# against the simulated firmware, in lock-step (firmware core -> CAN -> gateway core)


class Bench:
    """One board of the firmware core read through the gateway core, at 1 ms steps; the
    proximity payloads go through JSON as on zenoh."""

    def __init__(self, true_cfg: cfgmod.Config, gw_cfg: cfgmod.Config, seed: int,
                 temperature_c: float | None = None):
        self.fw = Firmware(true_cfg, seed=seed, boards=[BOARD])
        self.board = self.fw.boards[BOARD]
        self.board.temperature_override = temperature_c
        self.truth: tuple[float | None, str] = (None, "none")
        self.board.truth_source = lambda t: self.truth
        self.gw = Gateway(gw_cfg)
        self.key = topics.proximity(gw_cfg.robot, BOARD)
        self.k = 0
        self.t = 0.0

    def rebaseline(self) -> None:
        """The operator's re-baseline with nothing in front (what calibrate's first step
        asks the gateway for): the gateway has no other way to get a baseline."""
        for m in self.fw.receive(self.gw.command(BOARD, "rebaseline", 0, self.t), self.t):
            self.gw.on_message(m, self.t)
        end = self.t + 1.0
        while self.gw.baseline_state(BOARD) != "ok" and self.t < end:
            self.run(self.t + 0.01)
        assert self.gw.baseline_state(BOARD) == "ok"

    def run(self, until: float, on_prox: Any = None) -> None:
        while self.t < until:
            self.k += 1
            t = self.t = round(self.k * 0.001, 9)
            for m in self.fw.step(t):
                for key, p in self.gw.on_message(m, t):
                    if key == self.key and on_prox is not None:
                        on_prox(topics.loads(self.gw.encode(key, p)), t)
            self.gw.poll(t)

    def sweep(self, session: cal.Session, position_sigma_mm: float = 0.0
              ) -> cal.CalibrationResult:
        self.run(0.5)  # boot
        for step in session.steps:
            self.truth = (None, "none") if step.kind == cal.BASELINE else \
                (step.distance_mm, step.material)
            w = session.window(step, self.t)
            done = [False]

            def on(p: dict[str, Any], t: float, w: cal.HoldWindow = w,
                   done: list[bool] = done) -> None:
                done[0] = done[0] or w.feed(p, t)

            while not done[0]:
                self.run(self.t + 0.01, on)
            assert session.accept(w.result()) == []
            self.run(self.t + 1.0)  # the operator moves the target
        return session.result(position_sigma_mm)


@pytest.fixture(scope="module")
def lockstep_fit() -> tuple[cal.CalibrationResult, Bench]:
    bench = Bench(true_config(), cfgmod.load(None), seed=5)
    session = cal.Session(BOARD, SWEEP, settle_s=0.3, hold_s=1.0)
    return bench.sweep(session), bench


def test_fit_against_the_firmware_finds_its_true_curve(lockstep_fit: Any) -> None:
    res, bench = lockstep_fit
    truth = bench.board.model.p
    f = res.fit
    # the board warmed up during the sweep (~0.5 fF): the two baselines show it
    assert 0.2 < res.drift_ff < 1.5
    # within 4 standard errors of the noise (0.3 fF RMS per sample, 100 samples a hold),
    # and so within a fraction of a percent
    for m in ("human", "metal", "plastic"):
        assert abs(f.amplitude_ff[m] - truth.cap_amplitude_ff[m]) <= 4 * f.amplitude_sigma_ff[m]
        assert f.amplitude_ff[m] == pytest.approx(truth.cap_amplitude_ff[m], rel=0.01)
    assert abs(f.decay_mm - truth.cap_decay_mm) <= 4 * f.decay_sigma_mm
    assert f.decay_mm == pytest.approx(truth.cap_decay_mm, rel=0.005)
    assert f.chi2_red < 3.0  # the model and the noise explain the data
    # the baseline is the board's parasitic capacitance (+ the warm-up, 1.6 fF/degC)
    t_end = res.baseline_end.t_mid
    temp = bench.board.temperature_c(t_end)
    assert res.baseline_end.mean_ff == pytest.approx(
        truth.cap_parasitic_ff + 1.6 * (temp - 25.0), abs=0.1)
    # distances read with the fitted curve, across the range
    for m, top in (("human", 180), ("metal", 180), ("plastic", 130)):
        for d in range(20, top + 1, 5):
            shift = truth.cap_amplitude_ff[m] * math.exp(-d / truth.cap_decay_mm)
            assert f.distance_mm(shift, m) == pytest.approx(d, abs=2.0), (m, d)
    assert max(abs(r.residual_mm) for r in f.residuals) < 3.0
    assert res.warnings == []


def test_the_gateway_reads_true_distances_with_the_new_calibration(tmp_path: Path) -> None:
    """Calibrate (temperature held, so the written baseline stays right), write the config,
    then a gateway core loaded with it converts the board's capacitances to the distances
    the target is at; the old calibration did not."""
    warm = 31.0
    conf = tmp_path / "robot.yaml"
    conf.write_text(cfgmod.DEFAULT_CONFIG.read_text())
    old_cfg = cfgmod.load(conf)
    session = cal.Session(BOARD, {"human": SWEEP["human"], "metal": SWEEP["metal"]},
                          settle_s=0.3, hold_s=1.0)
    res = Bench(true_config(), old_cfg, seed=9, temperature_c=warm).sweep(session, 0.5)
    values = res.calibration_values(old_cfg.board(BOARD).calibration)
    bak, preserved = cal.write_calibration(conf, BOARD, values)
    assert preserved and bak.read_text() == cfgmod.DEFAULT_CONFIG.read_text()
    new_cfg = cfgmod.load(conf)
    got = new_cfg.board(BOARD).calibration
    assert got.cap_baseline_ff == values["cap_baseline_ff"]
    assert got.cap_amplitude_ff == values["cap_amplitude_ff"]

    def readings(cfg: cfgmod.Config, targets: list[tuple[float, str]]
                 ) -> list[tuple[float, str, float, str]]:
        bench = Bench(true_config(), cfg, seed=9, temperature_c=warm)
        bench.run(1.0)
        bench.rebaseline()
        out = []
        for d, m in targets:
            bench.truth = (d, m)
            got: list[dict[str, Any]] = []
            bench.run(bench.t + 0.5, lambda p, t, got=got: got.append(p))
            tail = got[-20:]  # settled: the classifier's debounce and speed filter done
            mean = sum(p["distance_mm"] for p in tail) / len(tail)
            out.append((d, m, mean, tail[-1]["material"]))
        return out

    targets = [(float(d), "human") for d in range(20, 181, 20)] + \
        [(d, "metal") for d in (20.0, 30.0, 40.0)]  # metal is told apart up to ~50 mm
    a = values["cap_amplitude_ff"]
    for d, m, mean, mat in readings(new_cfg, targets):
        assert mat == m
        # every distance is read with the conservative (human) curve: metal nearer than
        # it is by lambda ln(A_metal / A_human) (docs/gateway.md, "Which curve")
        want = d if m == "human" else max(
            0.0, d - values["cap_decay_mm"] * math.log(a["metal"] / a["human"]))
        assert mean == pytest.approx(want, abs=3.0), (d, m)
    errors = [abs(mean - d) for d, m, mean, _ in readings(old_cfg, targets)]
    assert max(errors) > 5.0  # the default curve is not this board's


# ---------------------------------------------------------------------------
# the config edit


def test_config_edit_changes_only_the_board(tmp_path: Path) -> None:
    text = cfgmod.DEFAULT_CONFIG.read_text()
    values = {"cap_baseline_ff": 8012.345, "cap_amplitude_ff": {"human": 381.5},
              "cap_decay_mm": 49.87}
    new, preserved = cal.update_config_text(text, BOARD, values)
    assert preserved
    old_lines, new_lines = text.splitlines(), new.splitlines()
    changed = [i for i, (a, b) in enumerate(zip(old_lines, new_lines, strict=True)) if a != b]
    assert len(changed) == 1 and "id: 3," in new_lines[changed[0]]
    assert "# 11 dual-type boards" in new  # comments kept
    data, old = yaml.safe_load(new), yaml.safe_load(text)
    assert data["boards"][2]["calibration"] == values
    data["boards"][2].pop("calibration")
    assert data == old
    # again: the calibration now exists (flow style) and is replaced in place
    again, preserved = cal.update_config_text(new, BOARD, {"cap_decay_mm": 50.5})
    assert preserved
    c = cfgmod.loads(again).board(BOARD).calibration
    assert c.cap_decay_mm == 50.5 and c.cap_baseline_ff == 8012.345
    assert c.cap_amplitude_ff["human"] == 381.5


BLOCK_CONFIG = """\
# a robot with block-style boards
schema: 1
boards:
  - id: 1
    link: upper_arm_link   # the first one
    position: [0.075, 0.0, 0.40]
    normal: [1, 0, 0]
  - id: 3
    link: forearm_link
    position: [0.06, 0.0, 0.30]
    normal: [1, 0, 0]
    calibration:
      ind_baseline: 1944000   # measured by hand
      cap_amplitude_ff:
        human: 400.0
        plastic: 33.0
  # trailing comment of the list
  - id: 5
    link: wrist_3_link
    position: [0.0, 0.0922, 0.0]
    normal: [0, 1, 0]
controller:
  rate_hz: 125
"""


def test_config_edit_of_block_style_keeps_other_keys(tmp_path: Path) -> None:
    values = {"cap_baseline_ff": 7990.5, "cap_amplitude_ff": {"human": 390.25, "metal": 950.0},
              "cap_decay_mm": 47.0}
    new, preserved = cal.update_config_text(BLOCK_CONFIG, 3, values)
    assert preserved
    assert "# measured by hand" not in new  # the calibration block itself is re-written
    for keep in ("# a robot with block-style boards", "# the first one",
                 "# trailing comment of the list", "controller:\n  rate_hz: 125"):
        assert keep in new
    c = cfgmod.loads(new).board(3).calibration
    assert c.ind_baseline == 1944000.0  # kept
    assert c.cap_amplitude_ff == {"human": 390.25, "metal": 950.0, "plastic": 33.0}
    assert c.cap_baseline_ff == 7990.5 and c.cap_decay_mm == 47.0
    # a block board without calibration gets one
    new5, preserved = cal.update_config_text(new, 5, values)
    assert preserved
    assert cfgmod.loads(new5).board(5).calibration.cap_decay_mm == 47.0
    assert cfgmod.loads(new5).board(3).calibration == c
    assert new5.endswith("controller:\n  rate_hz: 125\n")


ONE_BOARD = """schema: 1
boards:
  - id: 3
    link: forearm_link
    position: [0.06, 0.0, 0.30]
    normal: [1, 0, 0]
    calibration:{X}
  - id: 4
    link: forearm_link   # next
    position: [0.06, 0.0, 0.30]
    normal: [1, 0, 0]
"""


@pytest.mark.parametrize("existing", ["", " {}", " null", " {cap_decay_mm: 40.0}  # c"])
def test_config_edit_of_empty_or_flow_calibrations(existing: str) -> None:
    text = ONE_BOARD.replace("{X}", existing)
    new, preserved = cal.update_config_text(text, 3, {"cap_decay_mm": 47.5,
                                                      "cap_amplitude_ff": {"human": 400.0}})
    assert preserved and "# next" in new
    assert ("# c" in new) == ("# c" in existing)
    c = cfgmod.loads(new).board(3).calibration
    assert c.cap_decay_mm == 47.5 and c.cap_amplitude_ff["human"] == 400.0
    assert cfgmod.loads(new).board(4) == cfgmod.loads(text).board(4)


def test_config_edit_falls_back_to_a_rewrite_when_the_layout_cannot_be_kept() -> None:
    # board 4 shares board 3's calibration through an alias: editing 3 in place would
    # change (or break) 4, so the document is written anew, with 4 as it was
    text = """schema: 1
boards:
  - {id: 3, link: forearm_link, position: [0, 0, 0.3], normal: [1, 0, 0],
     calibration: &c {cap_decay_mm: 40.0}}
  - {id: 4, link: forearm_link, position: [0, 0, 0.3], normal: [0, 1, 0], calibration: *c}
"""
    new, preserved = cal.update_config_text(text, 3, {"cap_decay_mm": 47.5})
    assert not preserved
    c = cfgmod.loads(new)
    assert c.board(3).calibration.cap_decay_mm == 47.5
    assert c.board(4).calibration.cap_decay_mm == 40.0


def test_config_edit_refuses_bad_results_and_leaves_the_file(tmp_path: Path) -> None:
    conf = tmp_path / "robot.yaml"
    conf.write_text(BLOCK_CONFIG)
    with pytest.raises(ConfigError) as e:
        cal.write_calibration(conf, 3, {"cap_decay_mm": -1.0})
    assert e.value.key == "boards[1].calibration.cap_decay_mm"
    with pytest.raises(ConfigError, match="a board with id 7"):
        cal.write_calibration(conf, 7, {"cap_decay_mm": 40.0})
    assert conf.read_text() == BLOCK_CONFIG
    assert not (tmp_path / "robot.yaml.bak").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.yaml"]  # no temp file left


# ---------------------------------------------------------------------------
# the command line


def _calibrate(*args: str, timeout: float = 60.0) -> Any:
    import subprocess

    return subprocess.run(proxgate_argv("calibrate", *args), capture_output=True, text=True,
                          timeout=timeout * SLOWDOWN)


def test_help_is_complete() -> None:
    p = _calibrate("--help")
    assert p.returncode == 0
    for opt in ("--board", "--config", "--router", "--sweep", "--hold-s", "--settle-s",
                "--yes", "--dry-run", "--keep-baseline", "--no-rebaseline", "--max-std-ff",
                "--position-sigma-mm", "--timeout", "--json", "exit status", ".bak"):
        assert opt in p.stdout, opt


def test_argument_errors_exit_2_naming_the_option(tmp_path: Path) -> None:
    conf = tmp_path / "robot.yaml"
    conf.write_text(cfgmod.DEFAULT_CONFIG.read_text())
    p = _calibrate("--config", str(conf), "--board", "12")
    assert p.returncode == 2 and "--board: board: expected a board id of the config" in p.stderr
    p = _calibrate("--board", "3")
    assert p.returncode == 2 and "--config" in p.stderr and "--dry-run" in p.stderr
    p = _calibrate("--config", str(conf), "--board", "3", "--sweep", "wood:20,40")
    assert p.returncode == 2 and "--sweep" in p.stderr
    p = _calibrate("--config", str(conf), "--board", "3", "--hold-s", "0")
    assert p.returncode == 2 and "--hold-s" in p.stderr


def test_no_gateway_exits_1_with_the_reason(zenoh_router: Router, tmp_path: Path) -> None:
    conf = tmp_path / "robot.yaml"
    conf.write_text(cfgmod.DEFAULT_CONFIG.read_text())
    p = _calibrate("--config", str(conf), "--router", zenoh_router.endpoint, "--board", "3",
                   "--yes", "--timeout", "1")
    assert p.returncode == 1
    assert "no proximity message of board 3" in p.stderr and "gateway running" in p.stderr
    assert conf.read_text() == cfgmod.DEFAULT_CONFIG.read_text()


def test_sigterm_while_waiting_ends_cleanly(zenoh_router: Router, procs: ProcessManager,
                                            tmp_path: Path) -> None:
    conf = tmp_path / "robot.yaml"
    conf.write_text(cfgmod.DEFAULT_CONFIG.read_text())
    p = procs.start("calibrate", proxgate_argv(
        "calibrate", "--config", str(conf), "--router", zenoh_router.endpoint, "--board", "3",
        "--timeout", "60"))
    p.wait_for("waiting for its proximity messages", timeout=30 * SLOWDOWN)
    t0 = time.monotonic()
    p.signal(signal.SIGTERM)
    assert p.wait(10 * SLOWDOWN) == 1
    assert time.monotonic() - t0 < 5 * SLOWDOWN
    assert "terminated; the config is unchanged" in p.log()
    assert conf.read_text() == cfgmod.DEFAULT_CONFIG.read_text()


class BoardThread(FirmwareThread):
    """One simulated board on a python-can virtual bus in a thread; its truth is whatever
    ``truth`` holds."""

    def __init__(self, cfg: cfgmod.Config, channel: str, seed: int):
        super().__init__(Firmware(cfg, seed=seed, boards=[BOARD]), channel)
        self.truth: tuple[float | None, str] = (None, "none")
        self.fw.boards[BOARD].truth_source = lambda t: self.truth


def _serve_gateway(router: Router, conf: Path, fwt: BoardThread, operator: Any) -> None:
    """The gateway shell in this (main) thread, for as long as ``operator`` runs in
    another: its end stops the shell with SIGTERM, as systemd would."""
    from gateway import cli as gwcli

    args = argparse.Namespace(config=str(conf), router=router.endpoint,
                              can=f"virtual:{fwt.channel}", duration=120.0 * SLOWDOWN,
                              status_every=0.0, state_dir=str(conf.parent / "state"))
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    lock = threading.Lock()
    serving = [True]

    def run_operator() -> None:
        try:
            operator()
        finally:
            with lock:
                if serving[0]:
                    os.kill(os.getpid(), signal.SIGTERM)

    op = threading.Thread(target=run_operator, daemon=True)
    try:
        fwt.thread.start()
        op.start()
        assert gwcli.run(args) == 0
    finally:
        with lock:
            serving[0] = False
            for s, h in handlers.items():
                signal.signal(s, h)
        fwt.close()
    op.join(5)


PROMPT = re.compile(r"^(\[\d+/\d+\] .*|  repeat this step\? \[Y/n\]|"
                    r"write this calibration into .*\? \[y/N\])$", re.M)
TARGET = re.compile(r"hold a (\w+) target at ([\d.]+) mm")


def _check_written(log: str, conf: Path, original: str, truth: Any) -> dict[str, Any]:
    out = json.loads(log.strip().splitlines()[-1])
    assert out["written"] is True and out["layout_preserved"] is True
    f = out["fit"]
    for m in ("human", "metal"):
        assert abs(f["amplitude_ff"][m] - truth.cap_amplitude_ff[m]) <= \
            4 * f["amplitude_sigma_ff"][m] + 0.01 * truth.cap_amplitude_ff[m]
    assert f["decay_mm"] == pytest.approx(truth.cap_decay_mm, rel=0.02)
    assert f["max_abs_residual_mm"] < 3.0
    assert "distance residuals rms" in log and "res [mm]" in log
    # the file: the board's calibration is the one printed, the rest as it was, a backup
    assert Path(out["backup"]).read_text() == original
    new = cfgmod.load(conf)
    c = new.board(BOARD).calibration
    assert c.cap_amplitude_ff == out["calibration"]["cap_amplitude_ff"]
    assert c.cap_decay_mm == out["calibration"]["cap_decay_mm"]
    assert c.cap_baseline_ff == out["calibration"]["cap_baseline_ff"]
    assert c.cap_baseline_ff == pytest.approx(truth.cap_parasitic_ff, abs=2.0)
    assert [b for b in new.boards if b.id != BOARD] == \
        [b for b in cfgmod.load(None).boards if b.id != BOARD]
    return out


def test_cli_end_to_end_over_zenoh(zenoh_router: Router, procs: ProcessManager,
                                   tmp_path: Path) -> None:
    """``proxgate calibrate --yes`` as a process, against the gateway shell and the
    firmware core on python-can's virtual bus in this process; an operator thread places
    the target as each prompt appears (within the settle time)."""
    conf = tmp_path / "robot.yaml"
    original = cfgmod.DEFAULT_CONFIG.read_text()
    conf.write_text(original)
    fwt = BoardThread(true_config(), f"calibrate-{zenoh_router.port}", seed=11)
    proc = procs.start("calibrate", proxgate_argv(
        "calibrate", "--config", str(conf), "--router", zenoh_router.endpoint,
        "--board", str(BOARD), "--sweep", "human:20,60,120,180", "--sweep", "metal:20,80,160",
        "--hold-s", "1", "--settle-s", "0.8", "--yes", "--json", "--timeout", "20"))
    handled: list[str] = []

    def operator() -> None:
        seen = 0
        while proc.alive():
            found = PROMPT.findall(proc.log())
            for text in found[seen:]:
                m = TARGET.search(text)
                fwt.truth = (float(m.group(2)), m.group(1)) if m else (None, "none")
                handled.append(text)
            seen = len(found)
            time.sleep(0.02)

    _serve_gateway(zenoh_router, conf, fwt, operator)
    assert proc.wait(10) == 0, proc.log()
    log = proc.log()
    assert len(handled) == 9 and "re-baseline done" in log
    _check_written(log, conf, original, fwt.fw.boards[BOARD].model.p)
    # calibrate's re-baseline is stored by the gateway, for its next start
    stored = json.loads((conf.parent / "state" / "baselines.json").read_text())
    assert stored["boards"][str(BOARD)]["source"] == "rebaseline"


def test_cli_end_to_end_as_processes_over_the_can_hub(zenoh_router: Router,
                                                     zenoh_session: Any,
                                                     procs: ProcessManager,
                                                     tmp_path: Path) -> None:
    """Every part its own process, as on the robot PC: ``proxgate can-hub``, ``proxgate
    firmware-sim`` (the board's truth from zenoh world/truth, published here as each
    prompt appears), ``proxgate gateway`` and ``proxgate calibrate --yes``."""
    env = {"PROXGATE_CANHUB_DIR": str(tmp_path / "h")}
    channel = "calibrate"
    ep = zenoh_router.endpoint
    true_conf = tmp_path / "true.yaml"
    data = _default_data()
    for b in data["boards"]:
        b["calibration"] = dict(TRUE_CAL)
    true_conf.write_text(yaml.safe_dump(data))
    conf = tmp_path / "robot.yaml"
    original = cfgmod.DEFAULT_CONFIG.read_text()
    conf.write_text(original)
    procs.start("can-hub", proxgate_argv("can-hub", "--channel", channel), env=env)
    wait_for_hub(channel, directory=tmp_path / "h" / channel, timeout=20 * SLOWDOWN)
    seed = 13
    procs.start("firmware-sim", proxgate_argv(
        "firmware-sim", "--config", str(true_conf), "--can", f"hub:{channel}", "--router", ep,
        "--boards", str(BOARD), "--seed", str(seed)), env=env)
    gw = procs.start("gateway", proxgate_argv(
        "gateway", "--config", str(conf), "--can", f"hub:{channel}", "--router", ep,
        "--state-dir", str(tmp_path / "state"),
        "--status-every", "0"), env=env)
    gw.wait_for("proxgate gateway: up", timeout=30 * SLOWDOWN)
    proc = procs.start("calibrate", proxgate_argv(
        "calibrate", "--config", str(conf), "--router", ep, "--board", str(BOARD),
        "--sweep", "human:20,60,120,180", "--sweep", "metal:20,80,160", "--hold-s", "1",
        "--settle-s", "0.8", "--yes", "--json", "--timeout", "30"), env=env)
    key = topics.world_truth(ROBOT_NAME)
    seq = 0
    seen = 0
    truth: tuple[float | None, str] = (None, "none")
    last_put = 0.0
    end = time.monotonic() + 120 * SLOWDOWN
    while proc.alive() and time.monotonic() < end:
        found = PROMPT.findall(proc.log())
        for text in found[seen:]:
            m = TARGET.search(text)
            truth = (float(m.group(2)), m.group(1)) if m else (None, "none")
            last_put = 0.0
        seen = len(found)
        if time.monotonic() - last_put > 0.25:  # the latest truth, again now and then
            zenoh_session.put(key, topics.dumps({
                "v": 1, "seq": seq, "t_pub": time.time(),
                "sensors": {str(BOARD): {"distance_mm": truth[0], "material": truth[1]}}}))
            seq += 1
            last_put = time.monotonic()
        time.sleep(0.02)
    assert proc.wait(10) == 0, proc.log()
    log = proc.log()
    assert seen == 9 and "re-baseline done" in log
    # the firmware's true curve: the same seed and config give the same board
    board = Firmware(cfgmod.load(true_conf), seed=seed, boards=[BOARD]).boards[BOARD]
    _check_written(log, conf, original, board.model.p)


def test_cli_interactive_repeats_a_step_and_asks_before_writing(zenoh_router: Router,
                                                                  tmp_path: Path) -> None:
    """The prompts answered on stdin: the target is placed, then Enter; the first try of
    one point is spoilt (the target moves during the hold), refused and repeated; the
    write is confirmed with y."""
    import subprocess

    conf = tmp_path / "robot.yaml"
    original = cfgmod.DEFAULT_CONFIG.read_text()
    conf.write_text(original)
    fwt = BoardThread(true_config(), f"calibrate-i-{zenoh_router.port}", seed=12)
    log_path = tmp_path / "calibrate.log"
    settle, hold = 0.3, 1.0
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(proxgate_argv(
            "calibrate", "--config", str(conf), "--router", zenoh_router.endpoint,
            "--board", str(BOARD), "--sweep", "human:30,90,170", "--sweep", "metal:20,100",
            "--hold-s", str(hold), "--settle-s", str(settle), "--json", "--timeout", "20"),
            stdin=subprocess.PIPE, stdout=logf, stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    answered: list[str] = []

    def operator() -> None:
        assert proc.stdin is not None
        seen = 0
        spoilt = False
        while proc.poll() is None:
            found = PROMPT.findall(log_path.read_text())
            for text in found[seen:]:
                answer = "\n"
                if text.startswith("write this calibration"):
                    answer = "y\n"
                elif text.startswith("["):
                    m = TARGET.search(text)
                    fwt.truth = (float(m.group(2)), m.group(1)) if m else (None, "none")
                    time.sleep(0.1)
                answered.append(text)
                proc.stdin.write(answer.encode())
                proc.stdin.flush()
                if text.startswith("[3/") and not spoilt:
                    spoilt = True
                    time.sleep(settle + 0.4)
                    fwt.truth = (140.0, "human")  # the target slips away mid-hold
            seen = len(found)
            time.sleep(0.02)

    try:
        _serve_gateway(zenoh_router, conf, fwt, operator)
        assert proc.wait(10 * SLOWDOWN) == 0, log_path.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    log = log_path.read_text()
    assert "step 3: the reading moved during the hold" in log and "hold the target still" in log
    steps = [a for a in answered if a.startswith("[")]
    assert [a[:5] for a in steps] == ["[1/7]", "[2/7]", "[3/7]", "[3/7]", "[4/7]", "[5/7]",
                                      "[6/7]", "[7/7]"]
    assert "  repeat this step? [Y/n]" in answered
    assert answered[-1].startswith("write this calibration into")
    _check_written(log, conf, original, fwt.fw.boards[BOARD].model.p)
