"""A plan over the patient's parameter uncertainty: percentile bands and exceedance odds.

Samples come either from an identification (multivariate normal of the fitted parameters
with their Jacobian covariance) or from a prior spread around the patient's passive models
(planning assumption, documented in :class:`PriorSpread`: the spasticity prior of
PMC7775510 spans 12–16× healthy MCP stiffness at MAS 2–3 and rest angles 35–64°, i.e. a
stiffness factor known to about ±30–40 % and a rest angle to about ±10°). Every sample is
run by :func:`twin.analysis.batch.simulate_batch`; the result holds 5/50/95 % bands over time (crank
and joint angles, fingertip and largest cuff force, crank speed), bands of the force–angle
map per crank-angle bin, and per limit the share of samples that exceed it, with a 95 %
Wilson interval on that share.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..exceptions import SpecError
from ..passive import DoubleExponentialPassive
from ..tabulated import TabulatedDynamics
from .batch import BatchDynamics, BatchParameters, simulate_batch
from .inverse import PlanLimits

__all__ = [
    "PERCENTILES",
    "PriorSpread",
    "UncertaintyResult",
    "identified_samples",
    "prior_samples",
    "run_uncertainty",
]

PERCENTILES = (5.0, 50.0, 95.0)


@dataclass(frozen=True)
class PriorSpread:
    """Spread of the prior around the patient's passive models (a planning assumption).

    Attributes:
        stiffness_log_sd: σ of ln(stiffness scale), per joint, independent (0.35 ≈ ±35 %).
        rest_shift_sd: σ of the rest-angle shift, common to the joints [rad].
        friction_rel_sd: Relative σ of b and f_c (log-normal).
        contact_rel_sd: Relative σ of the contact stiffness (log-normal).
    """

    stiffness_log_sd: float = 0.35
    rest_shift_sd: float = math.radians(8.0)
    friction_rel_sd: float = 0.2
    contact_rel_sd: float = 0.1


def prior_samples(
    table: TabulatedDynamics,
    samples: int,
    spread: PriorSpread | None = None,
    seed: int = 0,
    passive: Sequence | None = None,
) -> BatchParameters:
    """``samples`` parameter sets drawn from the prior spread around the table's models."""
    spread = spread or PriorSpread()
    rng = np.random.default_rng(seed)
    base = BatchParameters.nominal(table, samples, passive)
    n_h = base.stiffness_scale.shape[1]
    return base.replace(
        stiffness_scale=np.exp(rng.normal(0.0, spread.stiffness_log_sd, (samples, n_h))),
        rest_shift=np.repeat(rng.normal(0.0, spread.rest_shift_sd, (samples, 1)), n_h, axis=1),
        viscous=base.viscous * np.exp(rng.normal(0.0, spread.friction_rel_sd, samples)),
        coulomb=base.coulomb * np.exp(rng.normal(0.0, spread.friction_rel_sd, samples)),
        contact_stiffness=base.contact_stiffness
        * np.exp(rng.normal(0.0, spread.contact_rel_sd, samples)),
    )


def identified_samples(
    table: TabulatedDynamics, identification, samples: int, seed: int = 0
) -> tuple[BatchParameters, tuple]:
    """Parameter sets drawn from an identification's estimate and covariance.

    The batch's base passive models are the identified ones; each draw is expressed
    relative to them (scale ratio, shift difference), which is the same model.

    Returns:
        ``(params, base passive models)`` to pass to :func:`run_uncertainty`.
    """
    draws = identification.draw(samples, seed)
    base_models = tuple(identification.passive)
    params = BatchParameters.nominal(table, samples, base_models)
    human = list(table.mechanism.human_joints)
    base = {m.joint: m for m in base_models}
    scale = np.ones((samples, len(human)))
    shift = np.zeros((samples, len(human)))
    for joint, group in identification.groups.items():
        j = human.index(joint)
        if f"scale_{group}" in draws:
            scale[:, j] = draws[f"scale_{group}"] / identification.joint_scale[joint]
        if f"shift_{group}" in draws and isinstance(base[joint], DoubleExponentialPassive):
            shift[:, j] = draws[f"shift_{group}"] - identification.joint_shift[joint]
    values = {"stiffness_scale": scale, "rest_shift": shift}
    if "viscous" in draws:
        values["viscous"] = draws["viscous"]
        values["coulomb"] = draws["coulomb"]
    return params.replace(joints=None, **values), base_models


@dataclass
class UncertaintyResult:
    """Bands and exceedance probabilities of one plan over many parameter samples.

    Attributes:
        samples: Number of samples.
        time: Output times (n,) [s].
        bands: Name → (3, n) percentiles 5/50/95 over time: ``crank_angle`` [rad],
            ``joint:<name>`` [rad], ``fingertip_force`` [N], ``cuff_force`` [N] (largest
            loop), ``crank_speed`` [rad/s].
        force_angle: ``crank_angle`` bin centres (b,) [rad], ``fingertip_force`` and
            ``cuff_force`` (3, b) [N] percentiles over every sample and time in the bin,
            ``count`` (b,).
        exceedance: Limit name → ``probability``, ``count``, ``interval`` (95 % Wilson),
            ``limit``, ``unit`` (SI).
        compute_s: Wall time of the batch run and the statistics [s].
        integrate_s: Wall time of the integration alone [s].
    """

    samples: int
    time: np.ndarray
    bands: dict[str, np.ndarray]
    force_angle: dict[str, np.ndarray]
    exceedance: dict[str, dict]
    compute_s: float
    integrate_s: float
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready result in interface units (deg, deg/s, N)."""
        deg = math.degrees

        def band(name: str, factor: float, digits: int) -> dict:
            p5, p50, p95 = (np.round(row * factor, digits).tolist() for row in self.bands[name])
            return {"p5": p5, "p50": p50, "p95": p95}

        joints = [n.split(":", 1)[1] for n in self.bands if n.startswith("joint:")]
        exceedance = {}
        for name, item in self.exceedance.items():
            unit, limit = item["unit"], item["limit"]
            if unit == "rad":
                unit, limit = "deg", [deg(x) for x in limit]
            elif unit == "rad/s":
                unit, limit = "deg/s", deg(limit)
            exceedance[name] = {**item, "unit": unit, "limit": limit}
        fa = self.force_angle
        return {
            "samples": self.samples,
            "time_s": np.round(self.time, 4).tolist(),
            "crank_angle_deg": band("crank_angle", deg(1.0), 3),
            "joint_angles_deg": {j: band(f"joint:{j}", deg(1.0), 3) for j in joints},
            "fingertip_force_n": band("fingertip_force", 1.0, 4),
            "cuff_force_n": band("cuff_force", 1.0, 4),
            "crank_speed_deg_s": band("crank_speed", deg(1.0), 2),
            "force_angle_map": {
                "crank_angle_deg": np.round(np.degrees(fa["crank_angle"]), 3).tolist(),
                "fingertip_force_n": {
                    f"p{int(p)}": np.round(row, 4).tolist()
                    for p, row in zip(PERCENTILES, fa["fingertip_force"], strict=True)
                },
                "cuff_force_n": {
                    f"p{int(p)}": np.round(row, 4).tolist()
                    for p, row in zip(PERCENTILES, fa["cuff_force"], strict=True)
                },
                "count": fa["count"].tolist(),
            },
            "exceedance": exceedance,
            "compute_ms": self.compute_s * 1e3,
            "integrate_ms": self.integrate_s * 1e3,
            **self.extra,
        }


def _wilson(count: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = count / n
    denominator = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    low = 0.0 if count == 0 else max(0.0, centre - half)
    return (low, 1.0 if count == n else min(1.0, centre + half))


def _exceed(mask: np.ndarray, limit, unit: str) -> dict:
    count, n = int(np.count_nonzero(mask)), len(mask)
    return {
        "probability": count / n if n else 0.0,
        "count": count,
        "interval": list(_wilson(count, n)),
        "limit": limit,
        "unit": unit,
    }


def run_uncertainty(
    table: TabulatedDynamics,
    profile: Callable[[float], float],
    params: BatchParameters,
    limits: PlanLimits,
    duration: float | None = None,
    theta0: float | None = None,
    dt: float = 1e-3,
    output_points: int = 200,
    bins: int = 40,
    passive: Sequence | None = None,
    dynamics: BatchDynamics | None = None,
    cancelled: Callable[[], bool] | None = None,
    workers: int | None = None,
) -> UncertaintyResult:
    """Run ``profile`` for every sample of ``params`` and summarise.

    Args:
        table: The patient-fitted tabulated twin (with the session's contact).
        profile: Motor-torque plan (N·m over s).
        params: The samples (e.g. :func:`prior_samples`, :func:`identified_samples`).
        limits: Limits whose exceedance is counted.
        duration: Simulated time [s] (default: the profile's).
        theta0: Initial crank angle [rad] (default: each sample's own rest angle; a sample
            whose rest pose is inside the contact starts where the contact begins, counted
            in ``extra["started_at_contact"]``). An explicit angle inside the contact is
            refused (:class:`~twin.exceptions.StartsInContact`), as :func:`twin.simulate`.
        dt: Step [s].
        output_points: Time samples of the bands (cuff forces are evaluated there;
            speed, fingertip force and joint angles are checked at every step).
        bins: Crank-angle bins of the force–angle map.
        passive: Base passive models (default: the table's).
        dynamics: A prebuilt batch model.
        cancelled: Asked between blocks of samples (:func:`~twin.analysis.batch.simulate_batch`);
            true stops the run with :class:`~twin.exceptions.Cancelled`.
        workers: Threads of the compiled batch (default
            :func:`~twin.analysis.batch.default_workers`); the result does not depend on it.

    Raises:
        SpecError: Bad arguments.
        Cancelled: ``cancelled()`` answered true.
    """
    started = time.perf_counter()
    if duration is None:
        duration = float(getattr(profile, "duration", 0.0))
    if not duration or duration <= 0:
        raise SpecError("duration must be given for a profile without one")
    if output_points < 2 or bins < 2:
        raise SpecError("output_points and bins must be ≥ 2")
    dynamics = dynamics if dynamics is not None else BatchDynamics(table, passive)
    at_contact = 0
    start: float | np.ndarray
    if theta0 is None:  # each sample at its own rest angle, or at the contact if inside it
        rest = dynamics.rest_angles(params)
        start = dynamics.contact_start(rest)
        at_contact = int(np.count_nonzero(start != rest))
    else:
        start = float(theta0)
    run = simulate_batch(
        table,
        profile,
        duration,
        params,
        dt,
        start,
        dynamics=dynamics,
        cancelled=cancelled,
        workers=workers,
    )
    integrated = time.perf_counter() - started
    steps = len(run.time)
    index = np.unique(np.linspace(0, steps - 1, min(output_points, steps)).round().astype(int))
    out = run.outputs(index)
    cuff = out["cuff_forces"].max(axis=2)  # (n, S)
    bands = {
        "crank_angle": np.percentile(run.crank_angle[index], PERCENTILES, axis=1),
        "fingertip_force": np.percentile(out["fingertip_force"], PERCENTILES, axis=1),
        "cuff_force": np.percentile(cuff, PERCENTILES, axis=1),
        "crank_speed": np.percentile(np.abs(run.crank_velocity[index]), PERCENTILES, axis=1),
    }
    for j, joint in enumerate(run.human_joints):
        bands[f"joint:{joint}"] = np.percentile(out["joint_angles"][:, :, j], PERCENTILES, axis=1)
    angles = run.crank_angle[index].ravel()
    edges = np.linspace(angles.min(), angles.max() + 1e-12, bins + 1)
    which = np.clip(np.searchsorted(edges, angles, side="right") - 1, 0, bins - 1)
    forces = np.stack([out["fingertip_force"].ravel(), cuff.ravel()])  # (2, n·S)
    fa_tip = np.full((3, bins), np.nan)
    fa_cuff = np.full((3, bins), np.nan)
    counts = np.bincount(which, minlength=bins)
    order = np.argsort(which, kind="stable")
    splits = np.split(order, np.cumsum(counts)[:-1])
    for b, members in enumerate(splits):
        if len(members):  # both forces in one call (row by row: the same percentiles)
            fa_tip[:, b], fa_cuff[:, b] = np.percentile(forces[:, members], PERCENTILES, axis=1).T
    checks = {
        "max_fingertip_force": (
            run.peak_fingertip_force > limits.max_fingertip_force,
            limits.max_fingertip_force,
            "N",
        ),
        "max_cuff_force": (cuff.max(axis=0) > limits.max_cuff_force, limits.max_cuff_force, "N"),
        "max_crank_speed": (
            run.peak_speed > limits.max_crank_speed,
            limits.max_crank_speed,
            "rad/s",
        ),
    }
    exceedance = {name: _exceed(*check) for name, check in checks.items()}
    any_limit = np.logical_or.reduce([check[0] for check in checks.values()])
    slack = math.radians(0.5)
    for joint, (low, high) in limits.rom.items():
        if joint not in run.human_joints:
            continue
        j = run.human_joints.index(joint)
        mask = (run.joint_max[:, j] > high + slack) | (run.joint_min[:, j] < low - slack)
        exceedance[f"rom:{joint}"] = _exceed(mask, [low, high], "rad")
        any_limit |= mask
    stopped = np.isfinite(run.end_stop_time)
    exceedance["end_stop"] = _exceed(stopped, float(duration), "s")
    any_limit |= stopped
    exceedance["any"] = _exceed(any_limit, None, "")
    centres = 0.5 * (edges[:-1] + edges[1:])
    return UncertaintyResult(
        samples=run.samples,
        time=run.time[index],
        bands=bands,
        force_angle={
            "crank_angle": centres,
            "fingertip_force": fa_tip,
            "cuff_force": fa_cuff,
            "count": counts,
        },
        exceedance=exceedance,
        compute_s=time.perf_counter() - started,
        integrate_s=integrated,
        extra={"started_at_contact": at_contact},
    )
