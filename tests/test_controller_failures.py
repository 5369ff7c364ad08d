"""A control tick that does not execute (the QP or the damped least squares fails, or the
command is not finite) is a controlled-stop tick and leaves the controller's virtual state
(admittance, tank, passivity monitor, reference time) as if it had not happened."""

from __future__ import annotations

from typing import Any

import numpy as np
import piqp
import pytest

from common import config
from controller import kernels
from controller.core import ControllerCore

BOARD = 5                     # a forearm board; a metal obstacle 60 mm in front of it


class _FailingSolver:
    """piqp's DenseSolver whose next solves report ``status``: the failure a real solve
    can end in, injected where SafetyQP calls piqp."""

    def __init__(self, solver: Any, status: int) -> None:
        self._s, self._status = solver, status

    def update(self, **kw: Any) -> None:
        self._s.update(**kw)

    def solve(self) -> int:
        self._s.solve()
        return self._status

    @property
    def result(self) -> Any:
        return self._s.result


def _msgs(core: ControllerCore, cfg: config.Config, q: np.ndarray, qd: np.ndarray,
          t: float) -> None:
    core.on_joint_state({"v": 1, "seq": 0, "t_pub": t, "t_meas": t, "q": q.tolist(),
                         "qd": qd.tolist(), "source": "test"}, t)
    for b in cfg.board_ids:
        d = 60.0 if b == BOARD else None
        core.on_proximity({"v": 1, "seq": 0, "t_pub": t, "board": b, "t_rx": t,
                           "counter": 0, "distance_mm": d,
                           "material": "metal" if d is not None else "none",
                           "approach_speed_mm_s": 0.0, "cap_ff": 0.0, "ind_shift_ppm": 0.0,
                           "sensor_flags": [], "health": "ok"}, t)


def _virtual_state(core: ControllerCore, status: dict[str, Any]) -> dict[str, Any]:
    v = core.vac
    return {"z": v.z.copy(), "zd": v.zd.copy(), "k": v.k, "d": v.d, "alpha": v.alpha,
            "tank": core.tank.energy, "traj_time_s": status["traj_time_s"],
            "passivity_violations": status["passivity_violations"]}


@pytest.mark.parametrize("algorithm,failure", [
    ("vac+qp+fuzzy+vlim", "numerics"), ("vac+qp", "max_iter"), ("vac", "dls")])
def test_a_failed_solve_stops_and_leaves_the_state_untouched(
        monkeypatch: pytest.MonkeyPatch, algorithm: str, failure: str) -> None:
    cfg = config.load()           # the default trajectory: the reference time advances
    core = ControllerCore(cfg, algorithm=algorithm)
    dt = 1.0 / cfg.controller.rate_hz
    a = cfg.controller.max_joint_acceleration_rad_s2
    q, qd = np.array(cfg.trajectory.waypoints[0], dtype=float), np.zeros(6)
    k = 0

    def tick() -> tuple[dict[str, Any], dict[str, Any]]:
        nonlocal q, qd, k
        t = k * dt
        _msgs(core, cfg, q, qd, t)
        cmd, status = core.step(t)
        qd = np.array(cmd["qd"])
        q = q + qd * dt
        k += 1
        return cmd, status

    status: dict[str, Any] = {}
    for _ in range(40):           # the board pushes: admittance moving, K lowered
        cmd, status = tick()
    assert cmd["mode"] == "run" and np.abs(qd).max() > 0.01
    before = _virtual_state(core, status)
    assert np.abs(before["zd"]).max() > 1e-3 and before["k"] < cfg.controller.stiffness_n_m
    prev = qd.copy()

    real = core.qp._solver if core.qp is not None else None
    if failure == "dls":
        monkeypatch.setattr(kernels, "dls_solve", lambda *args: False)
    else:
        status_code = {"numerics": piqp.PIQP_NUMERICS,
                       "max_iter": piqp.PIQP_MAX_ITER_REACHED}[failure]
        core.qp._solver = _FailingSolver(real, status_code)
    cmd, status = tick()
    after = _virtual_state(core, status)

    # a controlled-stop tick: toward zero within eq. 18, no joint reversing
    assert cmd["mode"] == "stopping"
    assert cmd["reason"] == ("dls failed" if failure == "dls" else f"qp {failure}")
    assert np.all(np.abs(qd) <= np.abs(prev) + 1e-12) and np.all(qd * prev >= 0.0)
    assert np.abs(qd - prev).max() <= a * dt * (1 + 1e-9)
    assert not np.allclose(qd, prev)
    # and nothing virtual moved: same admittance state, stiffness, damping, tank energy,
    # reference time and monitor as before the tick
    for key, val in before.items():
        np.testing.assert_array_equal(after[key], val, err_msg=key)
    if core.qp is not None:
        assert core.qp.failures_by_status == {failure: 1}

    # solver back: the next tick runs from that state, passive (eq. 12 across the gap)
    monkeypatch.undo()
    if real is not None:
        core.qp._solver = real
    cmd, status = tick()
    assert cmd["mode"] == "run" and status["passive"] is True
    assert status["traj_time_s"] == pytest.approx(before["traj_time_s"] + dt)
