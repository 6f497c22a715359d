"""A patient's profile → that patient's finger in the exoskeleton (the twin objects).

Pipeline (SI inside, degrees/mm only in messages and reports):

1. phalanx lengths L1–L3 in mm: measured ones, else Buchholz et al. 1992 ratios × hand
   length (:mod:`patients.anthropometry`);
2. ``twin.DeviceGeometry.nominal().fitted(L1, L2, L3)`` in metres, plus the device
   adjustments of the profile (cuff slid along the proximal phalanx, motor mount rotated);
3. ``twin.Mechanism.from_device(geometry)`` — the fitted URDF and closure spec;
4. a sweep over the reachable crank range: the joint angles the device produces, the part
   of the crank range that keeps every joint inside the patient's passive ROM, and how much
   of the functional ADL range (Bain et al. 2015) it covers;
5. the passive torque models of the twin per human joint (measured fit, else the
   documented prior of :mod:`patients.stiffness`).

:func:`fit_patient` caches the result per stored (patient id, version) in an in-process
LRU, so a plan does not rebuild the mechanism. A cached :class:`twin.Mechanism` is shared:
it keeps Pinocchio work data, so use one fitted finger from one thread at a time (or call
:func:`fit_patient` with ``cache=False`` for a private copy).
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from patients.anthropometry import phalanx_lengths_mm
from patients.errors import DeviceFitError, RomUnreachable
from patients.literature import FUNCTIONAL_ROM_DEG, JOINTS
from patients.model import DoubleExponentialFit, PatientData, PatientPublic
from patients.stiffness import resolve_passive
from twin import (
    ClosureFailed,
    DeviceGeometry,
    DoubleExponentialPassive,
    ExponentialPassive,
    Mechanism,
    TwinError,
)

__all__ = [
    "CACHE_SIZE",
    "MIN_USABLE_CRANK_DEG",
    "FittedFinger",
    "ReachReport",
    "cache_info",
    "clear_cache",
    "device_geometry",
    "fit_patient",
    "passive_torques",
    "reach_report",
]

#: Fitted fingers kept in the in-process cache.
CACHE_SIZE = 64
#: Smallest crank travel (degrees) inside the patient's ROM for the device to be usable.
MIN_USABLE_CRANK_DEG = 10.0
#: Crank sweep resolution, degrees.
_SWEEP_STEP_DEG = 0.5
#: Tolerance on the patient's ROM when classifying sweep samples, degrees.
_ROM_SLACK_DEG = 0.5
_MM = 1e-3

PassiveModel = DoubleExponentialPassive | ExponentialPassive


@dataclass(frozen=True)
class ReachReport:
    """What the fitted device can do for this patient, in degrees.

    Attributes:
        crank_range_deg: Reachable crank interval of the fitted linkage.
        joint_ranges_deg: Smallest and largest angle of each joint over that interval
            (the ends of the crank range included).
        joint_angles_at_ends_deg: Joint angles at the two ends of the crank range.
        patient_rom_deg: The patient's passive ROM (measured, else AAOS).
        usable_crank_range_deg: The crank interval in which every joint stays inside the
            patient's ROM (the longest such interval); plans must stay in it.
        usable_joint_ranges_deg: Joint ranges over the usable crank interval.
        functional_coverage: Per joint, fraction (0–1) of the Bain et al. 2015 functional
            range (clipped to the patient's ROM) that the usable interval covers.
        notes: Sentences for the therapist (shortfalls worth knowing).
    """

    crank_range_deg: tuple[float, float]
    joint_ranges_deg: dict[str, tuple[float, float]]
    joint_angles_at_ends_deg: tuple[dict[str, float], dict[str, float]]
    patient_rom_deg: dict[str, tuple[float, float]]
    usable_crank_range_deg: tuple[float, float]
    usable_joint_ranges_deg: dict[str, tuple[float, float]]
    functional_coverage: dict[str, float]
    notes: tuple[str, ...]

    def summary(self) -> str:
        """The report in one paragraph for people."""
        lo, hi = self.usable_crank_range_deg
        joints = _ranges_text(self.usable_joint_ranges_deg)
        text = f"Within the patient's range of motion the device moves {joints} "
        text += f"(crank {_deg(lo)} to {_deg(hi)})."
        return " ".join([text, *self.notes])


@dataclass(frozen=True)
class FittedFinger:
    """The exoskeleton fitted to one patient's finger.

    Attributes:
        key: Cache key, ``(patient_id, version)`` for a stored profile.
        phalanx_lengths_mm: ``(L1, L2, L3)`` used, mm.
        geometry: The fitted device geometry (metres).
        mechanism: The closed-chain twin mechanism.
        passive: Passive torque model per human joint (twin objects, SI).
        passive_sources: Where each joint's passive model comes from, one sentence each.
        reach: Reachable and usable ranges.
    """

    key: tuple[str, int] | None
    phalanx_lengths_mm: tuple[float, float, float]
    geometry: DeviceGeometry
    mechanism: Mechanism
    passive: tuple[PassiveModel, ...]
    passive_sources: dict[str, str]
    reach: ReachReport


def _lengths_text(lengths_mm: tuple[float, float, float]) -> str:
    return "proximal {:.1f} mm, middle {:.1f} mm, distal {:.1f} mm".format(*lengths_mm)


def device_geometry(data: PatientData) -> DeviceGeometry:
    """The nominal device fitted to this finger, with the profile's device adjustments.

    Args:
        data: The patient profile.

    Returns:
        Geometry in metres.

    Raises:
        DeviceFitError: The twin refuses the fitted geometry.
    """
    lengths = phalanx_lengths_mm(data)
    try:
        geometry = DeviceGeometry.nominal().fitted(*(length * _MM for length in lengths))
        a1, h1 = geometry.cuff_pin
        return replace(
            geometry,
            cuff_pin=(a1 + data.device.cuff_offset_mm * _MM, h1),
            crank_reference_angle=geometry.crank_reference_angle
            + math.radians(data.device.crank_reference_offset_deg),
        )
    except TwinError as error:
        raise DeviceFitError(
            f"The exoskeleton cannot be fitted to this finger ({_lengths_text(lengths)}): "
            f"the device geometry is invalid ({error})."
        ) from error


def passive_torques(
    data: PatientData, joints: tuple[str, ...] = JOINTS
) -> tuple[PassiveModel, ...]:
    """Twin passive torque models for the human joints, in ``joints`` order.

    Args:
        data: The patient profile.
        joints: The mechanism's human joint names (``mech.human_joints``); each must be
            ``mcp``, ``pip`` or ``dip``.

    Returns:
        :class:`twin.DoubleExponentialPassive` or :class:`twin.ExponentialPassive` per joint.
    """
    resolved = resolve_passive(data)
    out: list[PassiveModel] = []
    for joint in joints:
        if joint not in resolved:
            raise DeviceFitError(
                f"the mechanism's human joint {joint!r} is not one of {list(JOINTS)}"
            )
        fit = resolved[joint].fit
        if isinstance(fit, DoubleExponentialFit):
            out.append(
                DoubleExponentialPassive.from_published(
                    joint,
                    fit.a_nmm,
                    fit.b_per_deg,
                    fit.c_nmm,
                    fit.d_per_deg,
                    fit.e_deg,
                    fit.f_deg,
                    damping=fit.damping_nms_per_rad,
                )
            )
        else:
            out.append(
                ExponentialPassive(
                    joint,
                    stiffness=fit.stiffness_nmm * 1e-3,
                    alpha=fit.alpha_per_deg * 180.0 / math.pi,
                    damping=fit.damping_nms_per_rad,
                )
            )
    return tuple(out)


def _longest_run(mask: np.ndarray) -> tuple[int, int] | None:
    best: tuple[int, int] | None = None
    start = None
    for i, ok in enumerate([*mask.tolist(), False]):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            if best is None or i - start > best[1] - best[0] + 1:
                best = (start, i - 1)
            start = None
    return best


def _sweep(mechanism: Mechanism, thetas: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Closed configurations along ``thetas`` [rad]: warm-started, else from the branch table.

    Near a singular end of the range a warm start can jump branches; those samples are
    re-solved from the mechanism's own assembly-branch guess, and dropped if that fails too.
    """
    kept: list[float] = []
    configurations: list[np.ndarray] = []
    q: np.ndarray | None = None
    for theta in thetas:
        try:
            q_new = mechanism.close(float(theta), q)
        except ClosureFailed:
            try:
                q_new = mechanism.close(float(theta))
            except ClosureFailed:
                continue
        kept.append(float(theta))
        configurations.append(q_new)
        q = q_new
    if len(kept) < 2:
        raise ClosureFailed(float(thetas[0]), math.nan, None, "no closed configuration found")
    return np.array(kept), configurations


def _deg(value: float) -> str:
    return f"{round(value) + 0}°"  # "+ 0" turns -0 into 0


def _ranges_text(ranges: dict[str, tuple[float, float]]) -> str:
    return ", ".join(f"{j.upper()} {_deg(a)} to {_deg(b)}" for j, (a, b) in ranges.items())


def reach_report(mechanism: Mechanism, data: PatientData) -> ReachReport:
    """Sweep the fitted mechanism and compare it with the patient's ROM.

    Args:
        mechanism: The fitted mechanism (human joints ``mcp``, ``pip``, ``dip``).
        data: The patient profile.

    Returns:
        The report.

    Raises:
        DeviceFitError: The linkage does not assemble, or is singular (locks) so that the
            crank can hardly move.
        RomUnreachable: Less than :data:`MIN_USABLE_CRANK_DEG` of crank travel keeps every
            joint inside the patient's passive ROM.
    """
    lengths = phalanx_lengths_mm(data)
    try:
        lo, hi = mechanism.reachable_range()
        count = max(3, int(math.degrees(hi - lo) / _SWEEP_STEP_DEG) + 1)
        thetas, configurations = _sweep(mechanism, np.linspace(lo, hi, count))
    except TwinError as error:
        raise DeviceFitError(
            f"The exoskeleton cannot be fitted to this finger ({_lengths_text(lengths)}): "
            f"the linkage does not assemble in the straight-finger pose ({error})."
        ) from error
    joints: list[str] = [j for j in mechanism.human_joints if j in JOINTS]
    angles = np.degrees(
        np.array([[mechanism.joint_angle(q, j) for j in joints] for q in configurations])
    )
    crank_deg = (math.degrees(lo), math.degrees(hi))
    ranges: dict[str, tuple[float, float]] = {
        j: (float(angles[:, i].min()), float(angles[:, i].max())) for i, j in enumerate(joints)
    }
    ends = (
        {j: float(angles[0, i]) for i, j in enumerate(joints)},
        {j: float(angles[-1, i]) for i, j in enumerate(joints)},
    )
    if crank_deg[1] - crank_deg[0] < MIN_USABLE_CRANK_DEG:
        raise DeviceFitError(
            f"The exoskeleton fitted to this finger ({_lengths_text(lengths)}) locks: its "
            f"linkage is singular and the motor can only turn from {_deg(crank_deg[0])} to "
            f"{_deg(crank_deg[1])}, moving {_ranges_text(ranges)}. Check the measured "
            "lengths or choose another device size."
        )
    rom: dict[str, tuple[float, float]] = {
        j: r for j, r in data.rom.resolved_deg().items() if j in joints
    }
    inside = np.ones(len(thetas), dtype=bool)
    for i, j in enumerate(joints):
        inside &= (angles[:, i] >= rom[j][0] - _ROM_SLACK_DEG) & (
            angles[:, i] <= rom[j][1] + _ROM_SLACK_DEG
        )
    run = _longest_run(inside)
    usable_span = 0.0 if run is None else math.degrees(thetas[run[1]] - thetas[run[0]])
    if run is None or usable_span < MIN_USABLE_CRANK_DEG:
        raise RomUnreachable(
            f"The exoskeleton fitted to this finger ({_lengths_text(lengths)}) cannot move it "
            f"within the patient's passive range of motion ({_ranges_text(rom)}): over its "
            f"whole crank range ({_deg(crank_deg[0])} to {_deg(crank_deg[1])}) it moves "
            f"{_ranges_text(ranges)}, and less than {_deg(MIN_USABLE_CRANK_DEG)} of crank "
            "travel keeps every joint inside the patient's range. Re-measure the range of "
            "motion or adjust the device.",
            crank_range_deg=crank_deg,
            joint_ranges_deg=ranges,
            patient_rom_deg=rom,
        )
    usable = angles[run[0] : run[1] + 1]
    usable_ranges = {
        j: (float(usable[:, i].min()), float(usable[:, i].max())) for i, j in enumerate(joints)
    }
    coverage: dict[str, float] = {}
    notes: list[str] = []
    for j in joints:
        f_lo, f_hi = FUNCTIONAL_ROM_DEG[j]  # type: ignore[index]
        t_lo, t_hi = max(f_lo, rom[j][0]), min(f_hi, rom[j][1])
        if t_hi <= t_lo:
            coverage[j] = 0.0
            continue
        u_lo, u_hi = usable_ranges[j]
        coverage[j] = max(0.0, min(u_hi, t_hi) - max(u_lo, t_lo)) / (t_hi - t_lo)
        if coverage[j] < 0.999:
            notes.append(
                f"{j.upper()}: the device reaches {_deg(u_lo)} to {_deg(u_hi)} of the "
                f"{_deg(t_lo)} to {_deg(t_hi)} functional range (Bain 2015) within the patient's "
                f"ROM ({coverage[j]:.0%})."
            )
    return ReachReport(
        crank_range_deg=crank_deg,
        joint_ranges_deg=ranges,
        joint_angles_at_ends_deg=ends,
        patient_rom_deg=rom,
        usable_crank_range_deg=(
            math.degrees(thetas[run[0]]),
            math.degrees(thetas[run[1]]),
        ),
        usable_joint_ranges_deg=usable_ranges,
        functional_coverage=coverage,
        notes=tuple(notes),
    )


def _build(data: PatientData, key: tuple[str, int] | None) -> FittedFinger:
    geometry = device_geometry(data)
    try:
        mechanism = Mechanism.from_device(geometry)
    except TwinError as error:
        raise DeviceFitError(
            f"The exoskeleton cannot be fitted to this finger "
            f"({_lengths_text(phalanx_lengths_mm(data))}): {error}"
        ) from error
    reach = reach_report(mechanism, data)
    sources: dict[str, str] = {j: r.source for j, r in resolve_passive(data).items()}
    return FittedFinger(
        key=key,
        phalanx_lengths_mm=phalanx_lengths_mm(data),
        geometry=geometry,
        mechanism=mechanism,
        passive=passive_torques(data, tuple(j for j in mechanism.human_joints if j in JOINTS)),
        passive_sources=sources,
        reach=reach,
    )


_cache: OrderedDict[object, FittedFinger] = OrderedDict()
_lock = threading.Lock()
_stats = {"hits": 0, "misses": 0}


def _cache_key(profile: PatientData) -> object:
    if isinstance(profile, PatientPublic):
        return (profile.id, profile.version)
    data = PatientData.model_validate(dict(profile)).model_dump_json()
    return ("unsaved", hashlib.sha256(data.encode()).hexdigest())


def fit_patient(profile: PatientData, *, cache: bool = True) -> FittedFinger:
    """Fit the device to a profile (cached per stored patient id and version).

    Args:
        profile: A stored version (:class:`patients.model.PatientPublic`, cached under
            ``(id, version)``) or an unsaved profile (cached by content).
        cache: ``False`` builds a private, uncached copy.

    Returns:
        The fitted finger.

    Raises:
        DeviceFitError: The device cannot be fitted (message in plain words).
        RomUnreachable: It cannot move the finger within the patient's ROM.
    """
    key = _cache_key(profile)
    stored_key = key if isinstance(profile, PatientPublic) else None
    if not cache:
        return _build(profile, stored_key)  # type: ignore[arg-type]
    with _lock:
        hit = _cache.get(key)
        if hit is not None:
            _cache.move_to_end(key)
            _stats["hits"] += 1
            return hit
        _stats["misses"] += 1
    fitted = _build(profile, stored_key)  # type: ignore[arg-type]
    with _lock:
        _cache[key] = fitted
        _cache.move_to_end(key)
        while len(_cache) > CACHE_SIZE:
            _cache.popitem(last=False)
    return fitted


def cache_info() -> dict[str, int]:
    """``{"hits", "misses", "size"}`` of the fitted-finger cache."""
    with _lock:
        return {**_stats, "size": len(_cache)}


def clear_cache() -> None:
    """Empty the fitted-finger cache (and reset its counters)."""
    with _lock:
        _cache.clear()
        _stats.update(hits=0, misses=0)
