"""Identify crank friction and the patient's passive stiffness from a measured session.

The data format and its checks are in :mod:`twin.analysis.measured` (re-exported here):
``time_s, crank_angle_rad, motor_torque_Nm[, fingertip_force_N]`` in SI units, or the
JointState records of a recorded rosbag2 session.

Method — equation error on the reduced equation with the tabulated θ-terms::

    τ_m = I(θ) θ̈ + Γ(θ) θ̇² + G(θ) + b θ̇ + f_c tanh(θ̇/ε)
          + Σ_i B_i(θ) [s_g(i) τ_i⁰(q_i(θ) − δ_g(i)) + d_i B_i(θ) θ̇] + τ_ext

θ, θ̇ and θ̈ come from a Savitzky–Golay fit (cubic, ~51 ms window) of the encoder signal;
I, Γ, G, q_i, B_i are read from the patient-fitted table at the smoothed θ, and the
parameters — b, f_c and per group g of human joints a stiffness scale s_g and a rest-angle
shift δ_g over the patient's prior model τ_i⁰ — are fitted by bounded nonlinear least
squares (scipy TRF, analytic Jacobian). Why equation error and not a fit by simulation:
the torque is the noisy channel (current sensing, ~mN·m) while the encoder is precise
(~1e-4 rad), so after smoothing the regressors carry little noise (θ̈ error × I_eff is
~1e-5 N·m) and the residuals are the torque noise — white, which is what the Jacobian
covariance σ̂²(JᵀJ)⁻¹ assumes (the seeded-trials test checks the coverage). A fit by
simulation would integrate the model per evaluation (≈ 50 ms per 10 s run, ×P per
Jacobian) and its residuals are serially correlated through the dynamics.

Joint groups: one crank and one torque see the passive joints only through their sum
Σ B_i τ_i as a function of θ, and the three contributions have nearly the same shape along
the linkage: with a scale and a shift per joint the estimates are correlated beyond 0.99
and their intervals span several times their values. By default PIP and DIP therefore
share one scale and one shift (both are crossed by the long flexors); the MCP has its own
(correlations then stay below ~0.99 and the intervals are a few percent wide). Asking for
groups the data cannot separate raises :class:`NotIdentifiable` naming them. Joint damping
stays at the prior (collinear with b).
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from ..exceptions import SpecError
from ..friction import CrankFriction
from ..passive import DoubleExponentialPassive, ExponentialPassive
from ..tabulated import TabulatedDynamics
from .measured import COLUMNS, DatasetError, MeasuredDataset, synthetic_dataset

__all__ = [
    "COLUMNS",
    "DEFAULT_GROUPS",
    "DatasetError",
    "FittedParameter",
    "Identification",
    "MeasuredDataset",
    "NotIdentifiable",
    "identify",
    "synthetic_dataset",
]

#: Default parameter groups of the human joints (scale and shift shared within a group).
DEFAULT_GROUPS: dict[str, str] = {"mcp": "mcp", "pip": "pip_dip", "dip": "pip_dip"}
MIN_CRANK_TRAVEL_RAD = math.radians(6.0)
#: Velocity [rad/s] above which a sample counts as moving, and the share needed per sign.
MOVING_RAD_S = 0.05
MIN_MOVING_SHARE = 0.05
#: Largest correlation between two fitted parameters, and relative error of a scale.
MAX_CORRELATION = 0.995
MAX_RELATIVE_SCALE_ERROR = 0.5
_SCALE_BOUNDS = (0.02, 100.0)
_SHIFT_BOUNDS = (math.radians(-40.0), math.radians(70.0))
_FRICTION_BOUNDS = ((0.0, 0.5), (0.0, 0.5))  # b [N·m·s/rad], f_c [N·m]


class NotIdentifiable(DatasetError):
    """The data do not determine the requested parameters (named in the message)."""

    def __init__(self, message: str, parameters: Sequence[str] = ()):
        self.parameters = tuple(parameters)
        super().__init__("not_identifiable", message)


# ---------------------------------------------------------------------------- result
@dataclass(frozen=True)
class FittedParameter:
    """One identified parameter with its confidence interval.

    Attributes:
        name: ``viscous``, ``coulomb``, ``scale_<group>`` or ``shift_<group>``.
        unit: Unit of the values.
        value: Estimate.
        standard_error: Jacobian-based standard error.
        low: Lower end of the per-parameter interval at the result's confidence.
        high: Upper end.
        joint_low: Lower end of the simultaneous (Bonferroni) interval.
        joint_high: Upper end of the simultaneous interval.
        at_bound: The estimate sits on a bound (the interval is then not reliable).
    """

    name: str
    unit: str
    value: float
    standard_error: float
    low: float
    high: float
    joint_low: float
    joint_high: float
    at_bound: bool = False


@dataclass(frozen=True)
class Identification:
    """What :func:`identify` found.

    Attributes:
        parameters: The fitted parameters (friction first, then scales, then shifts).
        covariance: Their covariance (P, P) in the parameters' units.
        confidence: Confidence level of the intervals (e.g. 0.95).
        friction: The identified crank friction.
        passive: The identified passive models, one per base model (SI).
        joint_scale: Stiffness scale per human joint (dimensionless).
        joint_shift: Rest-angle shift per human joint [rad].
        groups: Parameter group of each human joint.
        residual_rms: RMS of the torque residual [N·m].
        r_squared: Share of the torque variance explained.
        lag1_autocorrelation: Of the residuals (near 0 for white residuals).
        time: Times of the fitted samples [s].
        measured: Measured torque [N·m].
        predicted: Model torque at the estimate [N·m].
        crank_angle: Smoothed crank angle of the fitted samples [rad].
        dataset: Provenance (source, sha256, samples, duration_s, rate_hz).
        warnings: Sentences worth a look (bounds hit, correlated residuals).
    """

    parameters: tuple[FittedParameter, ...]
    covariance: np.ndarray
    confidence: float
    friction: CrankFriction
    passive: tuple
    joint_scale: dict[str, float]
    joint_shift: dict[str, float]
    groups: dict[str, str]
    residual_rms: float
    r_squared: float
    lag1_autocorrelation: float
    time: np.ndarray = field(repr=False)
    measured: np.ndarray = field(repr=False)
    predicted: np.ndarray = field(repr=False)
    crank_angle: np.ndarray = field(repr=False)
    dataset: dict[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def parameter(self, name: str) -> FittedParameter:
        """The fitted parameter called ``name``."""
        for p in self.parameters:
            if p.name == name:
                return p
        raise KeyError(f"{name!r} not fitted; fitted: {[p.name for p in self.parameters]}")

    @property
    def names(self) -> list[str]:
        """Names of the fitted parameters in covariance order."""
        return [p.name for p in self.parameters]

    @property
    def values(self) -> np.ndarray:
        """Estimates in covariance order."""
        return np.array([p.value for p in self.parameters])

    def draw(self, samples: int, seed: int = 0) -> dict[str, np.ndarray]:
        """Parameter samples from N(estimate, covariance), clipped to the fit's bounds.

        Returns:
            Name → (samples,) array.
        """
        rng = np.random.default_rng(seed)
        draws = rng.multivariate_normal(self.values, self.covariance, size=samples)
        out = {}
        for k, name in enumerate(self.names):
            low, high = _bounds_of(name)
            out[name] = np.clip(draws[:, k], low, high)
        return out

    def to_dict(self, points: int = 400) -> dict[str, Any]:
        """JSON-ready summary (decimated series for plots)."""
        idx = np.unique(np.linspace(0, len(self.time) - 1, min(points, len(self.time))).astype(int))
        return {
            "confidence": self.confidence,
            "parameters": [p.__dict__ for p in self.parameters],
            "correlation": _correlation(self.covariance).round(4).tolist(),
            "friction": {
                "viscous_nms_per_rad": self.friction.viscous,
                "coulomb_nm": self.friction.coulomb,
                "epsilon_rad_s": self.friction.epsilon,
            },
            "joint_scale": self.joint_scale,
            "joint_shift_deg": {j: math.degrees(v) for j, v in self.joint_shift.items()},
            "groups": self.groups,
            "residual_rms_nm": self.residual_rms,
            "r_squared": self.r_squared,
            "lag1_autocorrelation": self.lag1_autocorrelation,
            "dataset": self.dataset,
            "warnings": list(self.warnings),
            "series": {
                "time_s": self.time[idx].round(5).tolist(),
                "measured_torque_nm": self.measured[idx].round(6).tolist(),
                "predicted_torque_nm": self.predicted[idx].round(6).tolist(),
                "crank_angle_deg": np.degrees(self.crank_angle[idx]).round(3).tolist(),
            },
        }

    def report_png(self, title: str = "exotwin identification") -> bytes:
        """A PNG fit report: measured vs predicted over time, residuals, and a scatter."""
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.figure import Figure

        figure = Figure(figsize=(10, 8), dpi=90)
        top, middle, bottom = figure.subplots(3, 1)
        top.plot(self.time, self.measured, lw=0.6, color="0.55", label="measured")
        top.plot(self.time, self.predicted, lw=1.0, color="C0", label="predicted (fit)")
        top.set_ylabel("motor torque [N·m]")
        top.legend(loc="upper right")
        top.set_title(title)
        residual = self.measured - self.predicted
        middle.plot(self.time, residual * 1e3, lw=0.5, color="C3")
        middle.axhline(0.0, color="k", lw=0.5)
        middle.set_ylabel("residual [mN·m]")
        middle.set_xlabel("time [s]")
        bottom.scatter(self.measured, self.predicted, s=2, alpha=0.3)
        lims = [min(self.measured.min(), self.predicted.min()), max(self.measured.max(), 0)]
        lims[1] = max(lims[1], float(self.predicted.max()))
        bottom.plot(lims, lims, color="k", lw=0.6)
        bottom.set_xlabel("measured torque [N·m]")
        bottom.set_ylabel("predicted torque [N·m]")
        text = ", ".join(
            f"{p.name} {p.value:.4g} [{p.low:.3g}, {p.high:.3g}] {p.unit}" for p in self.parameters
        )
        figure.text(0.01, 0.005, f"{self.confidence:.0%} intervals: {text}", fontsize=6, wrap=True)
        figure.tight_layout(rect=(0, 0.03, 1, 1))
        buffer = io.BytesIO()
        figure.savefig(buffer, format="png")
        return buffer.getvalue()


def _correlation(covariance: np.ndarray) -> np.ndarray:
    se = np.sqrt(np.diag(covariance))
    return covariance / np.outer(se, se)


def _bounds_of(name: str) -> tuple[float, float]:
    if name == "viscous":
        return _FRICTION_BOUNDS[0]
    if name == "coulomb":
        return _FRICTION_BOUNDS[1]
    return _SCALE_BOUNDS if name.startswith("scale_") else _SHIFT_BOUNDS


# ---------------------------------------------------------------------------- fit
def _elastic_and_slope(model, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Resisting elastic torque τ⁰(q) [N·m] and dτ⁰/dq [N·m/rad] of a base model."""
    if isinstance(model, DoubleExponentialPassive):
        e1 = np.exp(-model.B * (q - model.E))
        e2 = np.exp(model.D * (q - model.F))
        return (
            -(model.A * (e1 - 1.0) - model.C * (e2 - 1.0)),
            model.A * model.B * e1 + model.C * model.D * e2,
        )
    e = np.exp(model.alpha * q)
    return model.stiffness * (e - 1.0), model.stiffness * model.alpha * e


def _scaled(model, scale: float, shift: float):
    if isinstance(model, DoubleExponentialPassive):
        return DoubleExponentialPassive(
            model.joint,
            A=model.A * scale,
            B=model.B,
            C=model.C * scale,
            D=model.D,
            E=model.E + shift,
            F=model.F + shift,
            damping=model.damping,
        )
    return ExponentialPassive(model.joint, model.stiffness * scale, model.alpha, model.damping)


def _shift(model, shifts: Mapping[str, float], group: str) -> float:
    """Rest-angle shift [rad] of a model's group (the paper's form has no rest angle: 0)."""
    return shifts.get(group, 0.0) if isinstance(model, DoubleExponentialPassive) else 0.0


def _window(dt: float, window_s: float, n: int) -> int:
    w = max(7, round(window_s / dt) | 1)
    return min(w, (n // 4) | 1)


def identify(
    table: TabulatedDynamics,
    dataset: MeasuredDataset,
    passive: Sequence | None = None,
    groups: Mapping[str, str] | None = None,
    fit_friction: bool = True,
    confidence: float = 0.95,
    window_s: float = 0.051,
) -> Identification:
    """Fit crank friction and passive stiffness to a measured session.

    Args:
        table: The patient-fitted tabulated twin (its contact model is used when the
            dataset has no force column; friction and the baked passive channel are not).
        dataset: The measurement.
        passive: The patient's prior passive models (default: the table's).
        groups: Human joint → parameter group (default :data:`DEFAULT_GROUPS`, restricted
            to joints with a model); ``{"mcp": "mcp", "pip": "pip", "dip": "dip"}`` asks
            for every joint separately.
        fit_friction: Fit b and f_c (else they stay at the table's values).
        confidence: Level of the reported intervals, in (0, 1).
        window_s: Savitzky–Golay window [s].

    Returns:
        The identification.

    Raises:
        DatasetError: The data cannot identify the parameters (the reason is named).
        NotIdentifiable: The requested parameters are not separable in these data.
        SpecError: Bad arguments (confidence, window).
    """
    if not 0.5 <= confidence < 1.0:
        raise SpecError(f"confidence must be in [0.5, 1), got {confidence!r}")
    if not window_s > 0:
        raise SpecError(f"window_s must be > 0 s, got {window_s!r}")
    dyn = table.dynamics
    mech = dyn.mechanism
    human = list(mech.human_joints)
    models = list(dyn.passive if passive is None else passive)
    if not models:
        raise NotIdentifiable("the table has no passive models to scale")
    low, high = table.theta_range
    _check_range(dataset, low, high)

    dt = dataset.sample_interval
    w = _window(dt, window_s, len(dataset))
    theta = savgol_filter(dataset.crank_angle, w, 3)
    theta_dot = savgol_filter(dataset.crank_angle, w, 3, deriv=1, delta=dt)
    theta_ddot = savgol_filter(dataset.crank_angle, w, 3, deriv=2, delta=dt)
    keep = slice(w // 2, len(theta) - w // 2)
    theta, theta_dot, theta_ddot = theta[keep], theta_dot[keep], theta_ddot[keep]
    theta = np.clip(theta, low, high)
    measured = dataset.motor_torque[keep]
    _check_excitation(theta, theta_dot, fit_friction)

    rhs = table.rhs_channels(theta)
    q_index = [mech.model.joints[mech.model.getJointId(j)].idx_q for j in human]
    q_all = table.configuration(theta)[:, q_index]
    B_all = table.motion_direction(theta)[:, list(mech.human_joint_indices)]
    known = rhs[:, 0] * theta_ddot + rhs[:, 1] * theta_dot**2 + rhs[:, 2]
    if dataset.fingertip_force is not None:
        lever = np.linalg.norm(table.fingertip_lever(theta), axis=1)
        known = known + dataset.fingertip_force[keep] * lever
    elif dyn.has_contact:
        force = dyn.contact.force_magnitude(rhs[:, 5], rhs[:, 6] * theta_dot)
        known = known + force * rhs[:, 6]

    chosen = dict(DEFAULT_GROUPS if groups is None else groups)
    joints = [m.joint for m in models]
    for joint in chosen:
        if joint not in human:
            raise NotIdentifiable(f"unknown joint {joint!r} in groups; human joints: {human}")
    names_s = list(dict.fromkeys(chosen.get(j, j) for j in joints))
    shiftable = {
        chosen.get(m.joint, m.joint) for m in models if isinstance(m, DoubleExponentialPassive)
    }
    names_d = [g for g in names_s if g in shiftable]
    per_joint = []
    for model in models:
        j = human.index(model.joint)
        g = chosen.get(model.joint, model.joint)
        damping_torque = model.damping * B_all[:, j] ** 2 * theta_dot
        known = known + damping_torque
        per_joint.append((model, q_all[:, j], B_all[:, j], names_s.index(g), g))
    friction = dyn.friction
    eps = friction.epsilon
    tanh = np.tanh(theta_dot / eps)
    n_f = 2 if fit_friction else 0
    if not fit_friction:
        known = known + friction.viscous * theta_dot + friction.coulomb * tanh
    names = (["viscous", "coulomb"] if fit_friction else []) + [f"scale_{g}" for g in names_s]
    names += [f"shift_{g}" for g in names_d]
    P, N = len(names), len(measured)

    def unpack(p):
        scales = p[n_f : n_f + len(names_s)]
        shifts = dict(zip(names_d, p[n_f + len(names_s) :], strict=True))
        return scales, shifts

    def residual(p):
        scales, shifts = unpack(p)
        out = known - measured
        if fit_friction:
            out = out + p[0] * theta_dot + p[1] * tanh
        for model, q, B, k, g in per_joint:
            elastic, _ = _elastic_and_slope(model, q - _shift(model, shifts, g))
            out = out + B * scales[k] * elastic
        return out

    def jacobian(p):
        scales, shifts = unpack(p)
        J = np.zeros((N, P))
        if fit_friction:
            J[:, 0], J[:, 1] = theta_dot, tanh
        for model, q, B, k, g in per_joint:
            elastic, slope = _elastic_and_slope(model, q - _shift(model, shifts, g))
            J[:, n_f + k] += B * elastic
            if g in shifts and isinstance(model, DoubleExponentialPassive):
                J[:, n_f + len(names_s) + names_d.index(g)] -= B * scales[k] * slope
        return J

    x0 = np.r_[
        [friction.viscous, friction.coulomb][:n_f], np.ones(len(names_s)), np.zeros(len(names_d))
    ]
    bounds = np.array([_bounds_of(n) for n in names]).T
    x0 = np.clip(x0, bounds[0] + 1e-12, bounds[1] - 1e-12)
    scale = np.r_[[1e-3, 1e-3][:n_f], np.ones(len(names_s)), np.full(len(names_d), 0.1)]
    solution = least_squares(
        residual,
        x0,
        jac=jacobian,
        bounds=bounds,
        x_scale=scale,
        ftol=1e-12,
        xtol=1e-12,
        gtol=1e-12,
        max_nfev=200,
    )
    r = solution.fun
    J = jacobian(solution.x)
    covariance = _covariance(J, r, names)
    se = np.sqrt(np.diag(covariance))
    quantile = stats.t.ppf(0.5 + confidence / 2.0, N - P)
    joint_quantile = stats.t.ppf(1.0 - (1.0 - confidence) / (2.0 * P), N - P)
    warnings = []
    parameters = []
    for k, name in enumerate(names):
        lo, hi = bounds[0][k], bounds[1][k]
        value = float(solution.x[k])
        at_bound = bool(value <= lo + 1e-9 * max(1.0, abs(lo)) or value >= hi - 1e-9 * abs(hi))
        if at_bound:
            warnings.append(f"{name} = {value:g} sits on its bound: its interval is not reliable")
        unit = {"viscous": "N·m·s/rad", "coulomb": "N·m"}.get(
            name, "" if "scale" in name else "rad"
        )
        parameters.append(
            FittedParameter(
                name,
                unit,
                value,
                float(se[k]),
                value - quantile * se[k],
                value + quantile * se[k],
                value - joint_quantile * se[k],
                value + joint_quantile * se[k],
                at_bound,
            )
        )
    _check_identifiable(parameters, covariance)
    lag1 = float(np.corrcoef(r[:-1], r[1:])[0, 1]) if N > 2 else 0.0
    if abs(lag1) > 0.5:
        warnings.append(
            f"residuals are serially correlated (lag-1 {lag1:.2f}): the model misses part of "
            "the dynamics and the intervals are optimistic"
        )
    scales, shifts = unpack(solution.x)
    fitted_models, joint_scale, joint_shift = [], {}, {}
    for model, _, _, k, g in per_joint:
        joint_scale[model.joint] = float(scales[k])
        joint_shift[model.joint] = float(_shift(model, shifts, g))
        fitted_models.append(_scaled(model, float(scales[k]), joint_shift[model.joint]))
    fitted_friction = (
        CrankFriction(float(solution.x[0]), float(solution.x[1]), eps) if fit_friction else friction
    )
    variance = float(np.var(measured))
    return Identification(
        parameters=tuple(parameters),
        covariance=covariance,
        confidence=confidence,
        friction=fitted_friction,
        passive=tuple(fitted_models),
        joint_scale=joint_scale,
        joint_shift=joint_shift,
        groups={m.joint: chosen.get(m.joint, m.joint) for m in models},
        residual_rms=float(np.sqrt(np.mean(r**2))),
        r_squared=float(1.0 - np.mean(r**2) / variance) if variance > 0 else 0.0,
        lag1_autocorrelation=lag1,
        time=dataset.time[keep],
        measured=measured,
        predicted=measured + r,
        crank_angle=theta,
        dataset={
            "source": dataset.source,
            "sha256": dataset.sha256,
            "samples": len(dataset),
            "duration_s": dataset.duration,
            "rate_hz": 1.0 / dt,
            "fitted_samples": N,
            "smoothing_window_samples": w,
        },
        warnings=tuple(warnings),
    )


def _covariance(J: np.ndarray, r: np.ndarray, names: list[str]) -> np.ndarray:
    N, P = J.shape
    norms = np.linalg.norm(J, axis=0)
    if np.any(norms == 0.0):
        dead = [n for n, v in zip(names, norms, strict=True) if v == 0.0]
        raise NotIdentifiable(
            f"the data carry no information on {dead}: the joints they act on do not move "
            "or the crank never moves in the needed direction",
            dead,
        )
    Js = J / norms
    singular = np.linalg.svd(Js, compute_uv=False)
    if singular[-1] < 1e-9 * singular[0]:
        raise NotIdentifiable(
            f"the parameters {names} are linearly dependent in these data "
            f"(condition number {singular[0] / max(singular[-1], 1e-300):.2g})",
            names,
        )
    inverse = np.linalg.inv(Js.T @ Js) / np.outer(norms, norms)
    sigma2 = float(r @ r) / max(N - P, 1)
    return inverse * sigma2


def _check_identifiable(parameters: list[FittedParameter], covariance: np.ndarray) -> None:
    corr = _correlation(covariance)
    names = [p.name for p in parameters]
    P = len(names)
    for i in range(P):
        for k in range(i + 1, P):
            if abs(corr[i, k]) > MAX_CORRELATION:
                raise NotIdentifiable(
                    f"{names[i]} and {names[k]} cannot be told apart in these data "
                    f"(correlation {corr[i, k]:+.4f}): group the joints they belong to "
                    "(e.g. PIP with DIP) or record a wider, two-way motion",
                    (names[i], names[k]),
                )
    for p in parameters:
        if p.name.startswith("scale_") and p.standard_error > MAX_RELATIVE_SCALE_ERROR * abs(
            p.value
        ):
            raise NotIdentifiable(
                f"{p.name} = {p.value:.3g} ± {p.standard_error:.2g} (standard error): the data "
                f"do not determine it within {MAX_RELATIVE_SCALE_ERROR:.0%}; the joint moves too "
                "little, or group it with another joint",
                (p.name,),
            )


def _check_range(dataset: MeasuredDataset, low: float, high: float) -> None:
    lo, hi = float(dataset.crank_angle.min()), float(dataset.crank_angle.max())
    if lo < low - 0.05 or hi > high + 0.05:
        as_rad = (math.radians(lo), math.radians(hi))
        plausible_motion = hi - lo >= math.degrees(MIN_CRANK_TRAVEL_RAD)  # as degrees
        if low - 0.05 <= as_rad[0] and as_rad[1] <= high + 0.05 and plausible_motion:
            raise DatasetError(
                "units",
                f"crank_angle_rad spans {lo:.4g} to {hi:.4g}, outside the device's reachable "
                f"crank range [{low:.3f}, {high:.3f}] rad; the values fit as degrees "
                f"({as_rad[0]:.3f} to {as_rad[1]:.3f} rad): convert degrees to radians",
                "crank_angle_rad",
            )
        raise DatasetError(
            "outside_range",
            f"crank_angle_rad spans {lo:.4g} to {hi:.4g} rad, outside the fitted device's "
            f"crank range [{low:.3f}, {high:.3f}] rad: wrong patient/device, or an encoder "
            "zero offset",
            "crank_angle_rad",
        )
    if hi - lo < MIN_CRANK_TRAVEL_RAD:
        raise DatasetError(
            "no_motion",
            f"the crank moved only {math.degrees(hi - lo):.2f}° ({lo:.4f} to {hi:.4f} rad); "
            f"identification needs at least {math.degrees(MIN_CRANK_TRAVEL_RAD):.0f}° of travel",
            "crank_angle_rad",
        )


def _check_excitation(theta: np.ndarray, theta_dot: np.ndarray, fit_friction: bool) -> None:
    if not fit_friction:
        return
    n = len(theta_dot)
    for sign, word in ((1.0, "flexion"), (-1.0, "extension")):
        share = float(np.count_nonzero(sign * theta_dot > MOVING_RAD_S)) / n
        if share < MIN_MOVING_SHARE:
            raise DatasetError(
                "one_direction",
                f"the crank moves in {word} (|θ̇| > {MOVING_RAD_S} rad/s) in only {share:.1%} "
                f"of the samples (need {MIN_MOVING_SHARE:.0%}): friction cannot be told apart "
                "from the passive torque; record a flexion and a release (extension) phase",
                "crank_angle_rad",
            )
