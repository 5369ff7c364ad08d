"""Fit of a board's capacitance-to-distance curve (pure; used by ``proxgate calibrate``).

The gateway's model (gateway/calibration.py) is, per target material m::

    C(d) - C0 = A_m exp(-d / lambda)                 [fF, mm]

with one decay length lambda for every material (the electrode's field) and one
amplitude per material (how strongly the target couples).  ``fit_curve`` estimates A_m
and lambda from a sweep: the mean capacitance shift above the baseline C0 measured with a
target held at known distances.

1. Log-linear least squares: ln(shift) = ln A_m - d / lambda is linear in
   (ln A_m, 1 / lambda); each point is weighted by (shift / sigma)^2, the inverse variance
   of ln(shift) for a shift known to +-sigma.  Points whose shift is not above zero carry
   no information in the log and are left out of this step.
2. Refinement: Levenberg-Marquardt on the capacitance residuals
   (A_m exp(-d / lambda) - shift) / sigma over (ln A_m, ln lambda), every point included,
   started from step 1.  With sigma the measurement's standard error this is the maximum
   likelihood fit for Gaussian noise.  ``position_sigma_mm`` adds the uncertainty of where
   the target was held: sigma^2 += (shift * position_sigma_mm / lambda)^2.

Residuals are given in fF and in mm (the distance the fitted curve reads from each
point's shift, minus the distance the target was held at), and the parameters' standard
errors from the covariance (J^T J)^-1, scaled by the reduced chi-square when it is
above 1 (a fit worse than the noise widens its error bars).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


class FitError(ValueError):
    """The sweep cannot determine the curve (too few points, no signal, wrong trend)."""


@dataclass(frozen=True)
class SweepPoint:
    """One hold of the sweep: the mean shift above the baseline and its standard error."""

    material: str
    distance_mm: float
    shift_ff: float
    sigma_ff: float
    samples: int = 0


@dataclass(frozen=True)
class PointResidual:
    material: str
    distance_mm: float
    shift_ff: float
    sigma_ff: float
    fit_shift_ff: float
    residual_ff: float  # fitted minus measured
    #: the distance the fitted curve reads from the measured shift (None: no shift)
    fit_distance_mm: float | None
    residual_mm: float | None  # fit_distance_mm - distance_mm


@dataclass(frozen=True)
class CurveFit:
    amplitude_ff: dict[str, float]
    amplitude_sigma_ff: dict[str, float]
    decay_mm: float
    decay_sigma_mm: float
    #: the log-linear estimates the refinement started from
    initial_amplitude_ff: dict[str, float]
    initial_decay_mm: float
    chi2: float
    dof: int
    iterations: int
    residuals: tuple[PointResidual, ...]

    @property
    def chi2_red(self) -> float | None:
        return self.chi2 / self.dof if self.dof > 0 else None

    @property
    def rms_residual_mm(self) -> float | None:
        r = [p.residual_mm for p in self.residuals if p.residual_mm is not None]
        return math.sqrt(sum(x * x for x in r) / len(r)) if r else None

    @property
    def max_abs_residual_mm(self) -> float | None:
        r = [abs(p.residual_mm) for p in self.residuals if p.residual_mm is not None]
        return max(r) if r else None

    def shift_ff(self, distance_mm: float, material: str) -> float:
        return self.amplitude_ff[material] * math.exp(-distance_mm / self.decay_mm)

    def distance_mm(self, shift_ff: float, material: str) -> float | None:
        """The distance the fitted curve gives a shift (None when there is no shift)."""
        if not shift_ff > 0.0:
            return None
        return self.decay_mm * math.log(self.amplitude_ff[material] / shift_ff)

    def as_json(self) -> dict:
        return {
            "amplitude_ff": self.amplitude_ff, "amplitude_sigma_ff": self.amplitude_sigma_ff,
            "decay_mm": self.decay_mm, "decay_sigma_mm": self.decay_sigma_mm,
            "initial_amplitude_ff": self.initial_amplitude_ff,
            "initial_decay_mm": self.initial_decay_mm, "chi2": self.chi2, "dof": self.dof,
            "chi2_red": self.chi2_red, "iterations": self.iterations,
            "rms_residual_mm": self.rms_residual_mm,
            "max_abs_residual_mm": self.max_abs_residual_mm,
            "residuals": [p.__dict__ for p in self.residuals],
        }


def _check(points: Sequence[SweepPoint]) -> list[str]:
    if not points:
        raise FitError("no sweep points")
    for p in points:
        if not (math.isfinite(p.distance_mm) and p.distance_mm >= 0.0):
            raise FitError(f"{p.material} at {p.distance_mm} mm: a distance must be >= 0")
        if not math.isfinite(p.shift_ff):
            raise FitError(f"{p.material} at {p.distance_mm} mm: no valid capacitance")
        if not (math.isfinite(p.sigma_ff) and p.sigma_ff > 0.0):
            raise FitError(f"{p.material} at {p.distance_mm} mm: sigma must be > 0, got "
                           f"{p.sigma_ff}")
    materials = sorted({p.material for p in points})
    for m in materials:
        if not any(p.shift_ff > 0.0 for p in points if p.material == m):
            raise FitError(f"{m}: no point shows a capacitance above the baseline (was the "
                           "target in the sensor's field?)")
    per = {m: {p.distance_mm for p in points if p.material == m and p.shift_ff > 0.0}
           for m in materials}
    if max(len(v) for v in per.values()) < 2:
        raise FitError("the decay length needs one material measured at two distances "
                       "at least")
    return materials


def _log_linear(points: Sequence[SweepPoint], materials: list[str],
                sigma: np.ndarray) -> tuple[np.ndarray, float]:
    """ln(shift) = ln A_m - d / lambda, weighted least squares on the positive shifts."""
    rows, rhs, w = [], [], []
    col = {m: i for i, m in enumerate(materials)}
    for p, s in zip(points, sigma, strict=True):
        if p.shift_ff <= 0.0:
            continue
        r = np.zeros(len(materials) + 1)
        r[col[p.material]] = 1.0
        r[-1] = -p.distance_mm
        rows.append(r)
        rhs.append(math.log(p.shift_ff))
        w.append(p.shift_ff / s)  # 1 / (standard deviation of ln shift)
    a = np.array(rows) * np.array(w)[:, None]
    b = np.array(rhs) * np.array(w)
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    inv_decay = float(x[-1])
    if not inv_decay > 0.0:
        raise FitError("the capacitance does not fall with distance (decay length "
                       f"{'infinite' if inv_decay == 0 else 'negative'}): check the "
                       "distances and that the target was where the prompts said")
    return x[:-1], 1.0 / inv_decay


def fit_curve(points: Sequence[SweepPoint], position_sigma_mm: float = 0.0,
              max_iter: int = 200) -> CurveFit:
    """Fit A_m (per material of the points) and a common decay length (module docstring).

    Raises ``FitError`` when the points cannot determine the curve.
    """
    materials = _check(points)
    col = {m: i for i, m in enumerate(materials)}
    nm = len(materials)
    d = np.array([p.distance_mm for p in points])
    y = np.array([p.shift_ff for p in points])
    mi = np.array([col[p.material] for p in points])
    sig = np.array([p.sigma_ff for p in points])

    ln_a0, decay0 = _log_linear(points, materials, sig)
    if position_sigma_mm > 0.0:
        sig = np.sqrt(sig ** 2 + (np.maximum(y, 0.0) * position_sigma_mm / decay0) ** 2)
        ln_a0, decay0 = _log_linear(points, materials, sig)
    initial = {m: float(math.exp(ln_a0[col[m]])) for m in materials}

    onehot = np.zeros((len(points), nm))
    onehot[np.arange(len(points)), mi] = 1.0

    def model(p: np.ndarray) -> np.ndarray:
        return np.exp(p[mi] - d / math.exp(p[-1]))

    def cost(p: np.ndarray) -> float:
        r = (model(p) - y) / sig
        return float(r @ r)

    p = np.append(ln_a0, math.log(decay0))
    c = cost(p)
    mu = 1e-3
    it = 0
    while it < max_iter:
        it += 1
        f = model(p)
        r = (f - y) / sig
        jac = np.empty((len(points), nm + 1))
        jac[:, :nm] = onehot * (f / sig)[:, None]  # d f / d ln A_m
        jac[:, -1] = f * d / math.exp(p[-1]) / sig  # d f / d ln lambda
        jtj = jac.T @ jac
        g = jac.T @ r
        improved = False
        c_old = c
        for _ in range(30):
            a = jtj + mu * np.diag(np.diag(jtj))
            try:
                step = np.linalg.solve(a, -g)
            except np.linalg.LinAlgError:
                mu *= 10.0
                continue
            q = p + step
            cq = cost(q)
            if cq <= c:
                improved = True
                p, c = q, cq
                mu = max(mu / 10.0, 1e-12)
                break
            mu *= 10.0
        if not improved or np.max(np.abs(step)) < 1e-12 or c_old - c <= 1e-15 * max(c, 1.0):
            break

    f = model(p)
    jac = np.empty((len(points), nm + 1))
    jac[:, :nm] = onehot * (f / sig)[:, None]
    jac[:, -1] = f * d / math.exp(p[-1]) / sig
    dof = len(points) - (nm + 1)
    chi2 = cost(p)
    try:
        cov = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        cov = np.full((nm + 1, nm + 1), np.inf)
    if dof > 0 and chi2 / dof > 1.0:
        cov = cov * (chi2 / dof)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    decay = float(math.exp(p[-1]))
    amp = {m: float(math.exp(p[col[m]])) for m in materials}
    res = []
    for pt, s, fi in zip(points, sig, f, strict=True):
        fd = decay * math.log(amp[pt.material] / pt.shift_ff) if pt.shift_ff > 0 else None
        res.append(PointResidual(pt.material, pt.distance_mm, pt.shift_ff, float(s), float(fi),
                                 float(fi - pt.shift_ff), fd,
                                 None if fd is None else fd - pt.distance_mm))
    return CurveFit(
        amplitude_ff=amp,
        amplitude_sigma_ff={m: amp[m] * float(se[col[m]]) for m in materials},
        decay_mm=decay, decay_sigma_mm=decay * float(se[-1]),
        initial_amplitude_ff=initial, initial_decay_mm=float(decay0),
        chi2=chi2, dof=dof, iterations=it, residuals=tuple(res))
