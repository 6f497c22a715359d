"""Simulate a plan for a patient: API units in, twin (SI) in the middle, API units out.

* The patient profile is fitted by :mod:`patients.scaling` (phalanx lengths → fitted
  :class:`twin.Mechanism`, passive models); the fitted device, the contact model and the
  tabulation :meth:`twin.ReducedDynamics.tabulate` are cached per (patient id, patient
  version, contact scenario) in an LRU, so a warm simulation only integrates.
* Simulations run in a dedicated thread pool (``Settings.simulation_workers`` threads),
  never on the event loop; the tabulation of one key is built once even under concurrent
  requests (per-key lock).
* Results: decimated time series, the force–angle map (fingertip and largest cuff force
  vs crank angle, with crank velocity for colour), predicted MCP/PIP/DIP ranges and
  warnings where the plan leaves the patient's ROM or exceeds the force/speed limits.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.core.config import Settings
from app.models import ElasticContact, FreeContact, IsometricContact, Segment
from patients.model import PatientPublic

__all__ = [
    "DEG",
    "FittedPatient",
    "Planner",
    "SimulationOutcome",
    "TwinInputError",
    "compute_warnings",
    "contact_from_api",
    "crank_friction",
    "profile_from_plan",
    "rest_angle",
]

#: Degrees per radian.
DEG = 180.0 / math.pi
_ROM_TOLERANCE_DEG = 0.5
#: The table stops this far inside the reachable crank range [rad]: the closure near the
#: singular ends is ill-conditioned (the run ends at the table edge as an end stop).
_TABLE_MARGIN_RAD = 0.01
#: Grid points of a tabulation (uniform in θ).
_TABLE_POINTS = 1025


@dataclass
class FittedPatient:
    """A patient version fitted to the device (SI inside).

    Attributes:
        patient_id: patient id.
        version: patient version.
        mechanism: fitted :class:`twin.Mechanism`.
        passive: passive joint torque models (twin objects).
        rom_deg: patient ROM ``{joint: (min, max)}``, deg.
        limits: ``max_fingertip_force_n`` (N), ``max_cuff_force_n`` (N),
            ``max_crank_speed_deg_s`` (deg/s).
        cuff_labels: label per loop (the phalanx the cuff presses on).
        usable_crank_range_deg: crank interval keeping every joint in the ROM, deg.
        friction: crank friction model: the patient's measured one, or ``None`` (the
            device's nominal: no crank friction term; see :func:`crank_friction`).
        dynamics: tabulations by contact key.
        rest: rest-pose crank angle by contact key, rad.
        lock: guards the mechanism's Pinocchio work data (one thread at a time).
    """

    patient_id: str
    version: int
    mechanism: Any
    passive: tuple[Any, ...]
    rom_deg: dict[str, tuple[float, float]]
    limits: dict[str, float]
    cuff_labels: list[str]
    usable_crank_range_deg: tuple[float, float] | None = None
    friction: Any = None
    dynamics: dict[str, Any] = field(default_factory=dict)
    rest: dict[str, float] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)


@dataclass
class SimulationOutcome:
    """What one simulation produced (API units).

    Attributes:
        summary: peaks and ranges (N, deg, deg/s), mode, cache hit.
        warnings: list of ``{code, message, value, limit, ...}``.
        result: series, force–angle map, joint ranges, patient ROM.
        compute_ms: wall time of fitting + integration, ms.
        duration_s: simulated time, s.
    """

    summary: dict[str, Any]
    warnings: list[dict[str, Any]]
    result: dict[str, Any]
    compute_ms: float
    duration_s: float


def profile_from_plan(segments: list[dict[str, Any]], repetitions: int) -> Any:
    """A :class:`twin.ProfileSequence` from API segments (N·m, s)."""
    from twin import ProfileSequence, RampHoldRelease

    parts = []
    for raw in segments:
        seg = Segment.model_validate(raw)
        parts.append(
            RampHoldRelease(
                peak_torque=seg.peak_torque_nm,
                ramp_up=seg.ramp_up_s,
                hold=seg.hold_s,
                ramp_down=seg.ramp_down_s,
                rest=seg.rest_s,
            )
        )
    return ProfileSequence(parts, repetitions=int(repetitions))


def contact_from_api(contact: dict[str, Any], mechanism: Any) -> Any:
    """A twin contact model (SI) from the API scenario (mm, N/mm, deg)."""
    from twin import ElasticObject, FreeMotion, IsometricHold

    kind = contact.get("kind", "free")
    if kind == "elastic":
        c = ElasticContact.model_validate(contact)
        return ElasticObject.touching_at(
            mechanism,
            c.contact_crank_angle_deg / DEG,
            radius=c.size_mm / 2000.0,
            stiffness=c.stiffness_n_per_mm * 1000.0,
            damping=c.damping_n_s_per_mm * 1000.0,
        )
    if kind == "isometric":
        c2 = IsometricContact.model_validate(contact)
        # a rigid hold: the stored wall stiffness/damping fields are accepted and ignored
        return IsometricHold(crank_angle=c2.crank_angle_deg / DEG)
    FreeContact.model_validate(contact)
    return FreeMotion()


class TwinInputError(ValueError):
    """A simulation input the fitted device cannot take (``field`` names the API field)."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(message)


def _starts_in_contact(
    error: Any, contact: dict[str, Any], initial_crank_angle_deg: float | None
) -> TwinInputError:
    """The therapist's words for a plan whose start pose is already inside the contact."""
    start = error.theta0 * DEG
    where = (
        f"the run would start at the chosen crank angle {start:.1f}°"
        if initial_crank_angle_deg is not None
        else f"the finger rests at crank angle {start:.1f}°"
    )
    if contact.get("kind") == "isometric":
        hold = float(contact.get("crank_angle_deg", error.contact_angle * DEG))
        return TwinInputError(
            "contact.crank_angle_deg",
            f"{where}, which is already past the hold pose at {hold:.1f}°; choose a hold "
            f"angle above {start:.1f}° (the finger must reach the hold pose during the plan)",
        )
    angle = contact.get("contact_crank_angle_deg", error.contact_angle * DEG)
    return TwinInputError(
        "contact.contact_crank_angle_deg",
        f"{where}, where the fingertip is already {error.depth * 1e3:.1f} mm inside the "
        f"object (contact at {float(angle):.1f}°); choose a contact angle above {start:.1f}° "
        "or a smaller object so the finger starts free and reaches it during the plan",
    )


def rest_angle(table: Any) -> float:
    """Crank angle of the stable rest pose at zero motor torque [rad].

    The stable equilibrium (θ̈ changes sign from + to −) nearest the straight finger on
    the tabulation grid, refined linearly; the straight finger (0, clipped to the table)
    when there is none.
    """
    grid = np.asarray(table.grid)
    acc = np.array([table.acceleration(float(th), 0.0, 0.0) for th in grid])
    crossings = np.nonzero((acc[:-1] > 0.0) & (acc[1:] <= 0.0))[0]
    if len(crossings):
        k = int(crossings[np.argmin(np.abs(grid[crossings]))])
        a0, a1 = acc[k], acc[k + 1]
        theta = float(grid[k] + (grid[k + 1] - grid[k]) * a0 / (a0 - a1))
    else:
        theta = float(np.clip(0.0, grid[0], grid[-1]))
    return theta


def _contact_key(contact: dict[str, Any]) -> str:
    return repr(sorted(contact.items()))


def _cuff_labels(mechanism: Any) -> list[str]:
    """Name each loop by the link its ``frame_b`` (the patient side) sits on."""
    model = mechanism.model
    labels = []
    for loop in mechanism.spec.loops:
        label = loop.name
        try:
            fid = model.getFrameId(loop.frame_b)
            joint = model.frames[fid].parentJoint
            bodies = [
                f.name for f in model.frames if f.parentJoint == joint and f.name != loop.frame_b
            ]
            body = next((b for b in bodies if model.existBodyName(b)), None)
            if body:
                label = body
        except Exception:  # pragma: no cover - any URDF naming works, labels are cosmetic
            pass
        labels.append(label)
    return labels


def compute_warnings(
    joint_series_deg: dict[str, np.ndarray],
    time_s: np.ndarray,
    fingertip_force_n: np.ndarray,
    cuff_force_n: np.ndarray,
    crank_velocity_deg_s: np.ndarray,
    rom_deg: dict[str, tuple[float, float]],
    limits: dict[str, float],
    cuff_labels: list[str],
    substep_peaks: dict[str, float] | None = None,
) -> list[dict[str, Any]]:
    """Where the simulated plan leaves the patient's ROM or exceeds a limit.

    Args:
        joint_series_deg: joint angle per human joint, deg, shape (n,).
        time_s: sample times, s.
        fingertip_force_n: fingertip force magnitude, N, shape (n,).
        cuff_force_n: cuff force magnitude per loop, N, shape (n, n_loops).
        crank_velocity_deg_s: crank velocity, deg/s, shape (n,).
        rom_deg: allowed range per joint, deg.
        limits: ``max_fingertip_force_n``, ``max_cuff_force_n``, ``max_crank_speed_deg_s``.
        cuff_labels: names of the cuffs.
        substep_peaks: peaks over every integrator sub-step (``fingertip_force_n``,
            ``cuff_force_n`` — the largest cuff —, ``crank_speed_deg_s``): the output grid
            can miss the top of a stiff transient, so a peak warning reports the larger.

    Returns:
        Warnings ``{code, message, value, limit, unit, time_s, [joint|cuff]}``.
    """
    out: list[dict[str, Any]] = []
    for joint, series in joint_series_deg.items():
        if joint not in rom_deg or len(series) == 0:
            continue
        lo, hi = rom_deg[joint]
        k_max, k_min = int(np.argmax(series)), int(np.argmin(series))
        if series[k_max] > hi + _ROM_TOLERANCE_DEG:
            out.append(
                {
                    "code": "rom_exceeded",
                    "joint": joint,
                    "value": float(series[k_max]),
                    "limit": float(hi),
                    "unit": "deg",
                    "time_s": float(time_s[k_max]),
                    "message": (
                        f"{joint.upper()} reaches {series[k_max]:.1f}° flexion at "
                        f"t = {time_s[k_max]:.2f} s, beyond the patient's passive ROM "
                        f"{lo:g}–{hi:g}°"
                    ),
                }
            )
        if series[k_min] < lo - _ROM_TOLERANCE_DEG:
            out.append(
                {
                    "code": "rom_exceeded",
                    "joint": joint,
                    "value": float(series[k_min]),
                    "limit": float(lo),
                    "unit": "deg",
                    "time_s": float(time_s[k_min]),
                    "message": (
                        f"{joint.upper()} extends to {series[k_min]:.1f}° at "
                        f"t = {time_s[k_min]:.2f} s, beyond the patient's passive ROM "
                        f"{lo:g}–{hi:g}°"
                    ),
                }
            )
    peaks = substep_peaks or {}
    f_lim = limits["max_fingertip_force_n"]
    out += _peak_warnings(
        "fingertip_force_exceeded",
        fingertip_force_n,
        f_lim,
        "N",
        time_s,
        peak=peaks.get("fingertip_force_n"),
        message=lambda v, t: (
            f"fingertip force reaches {v:.2f} N at t = {t:.2f} s, "
            f"above the patient's limit {f_lim:g} N"
        ),
    )
    c_lim = limits["max_cuff_force_n"]
    cuff_columns = [
        cuff_force_n[:, i] if cuff_force_n.ndim == 2 else np.zeros(0)
        for i in range(len(cuff_labels))
    ]
    # the sub-step peak is the largest cuff's: it goes to the cuff with the largest grid peak
    largest = max(
        range(len(cuff_columns)),
        key=lambda i: cuff_columns[i].max() if len(cuff_columns[i]) else -np.inf,
        default=None,
    )
    for i, label in enumerate(cuff_labels):

        def cuff_message(v: float, t: float, label: str = label) -> str:
            return (
                f"cuff force on the {label} reaches {v:.2f} N at t = {t:.2f} s, "
                f"above the patient's limit {c_lim:g} N"
            )

        out += _peak_warnings(
            "cuff_force_exceeded",
            cuff_columns[i],
            c_lim,
            "N",
            time_s,
            peak=peaks.get("cuff_force_n") if i == largest else None,
            message=cuff_message,
            cuff=label,
        )
    v_lim = limits["max_crank_speed_deg_s"]
    out += _peak_warnings(
        "crank_speed_exceeded",
        np.abs(crank_velocity_deg_s),
        v_lim,
        "deg/s",
        time_s,
        peak=peaks.get("crank_speed_deg_s"),
        message=lambda v, t: (
            f"crank speed reaches {v:.0f} deg/s at t = {t:.2f} s, "
            f"above the patient's limit {v_lim:g} deg/s"
        ),
    )
    return out


def _peak_warnings(
    code: str,
    values: np.ndarray,
    limit: float,
    unit: str,
    time_s: np.ndarray,
    message: Callable[[float, float], str],
    peak: float | None = None,
    **extra: str,
) -> list[dict]:
    """One warning at the peak of ``values`` if it exceeds ``limit`` (none otherwise).

    ``peak`` is the peak over every integrator sub-step, when known; the warning reports
    the larger of it and the grid's, at the grid peak's time.
    """
    if not len(values):
        return []
    k = int(np.argmax(values))
    value = float(values[k]) if peak is None else max(float(values[k]), float(peak))
    if not value > limit:
        return []
    time = float(time_s[k])
    return [
        {
            "code": code,
            **extra,
            "value": value,
            "limit": float(limit),
            "unit": unit,
            "time_s": time,
            "message": message(value, time),
        }
    ]


def _r(a: np.ndarray, digits: int = 4) -> list[float | None]:
    """Rounded JSON-safe list (non-finite values become ``null``)."""
    return [float(x) if math.isfinite(x) else None for x in np.round(np.asarray(a, float), digits)]


def _f(x: float) -> float | None:
    """JSON-safe float (non-finite → ``None``)."""
    return float(x) if math.isfinite(float(x)) else None


#: How much less CPU priority (``nice`` increment) the simulation threads get than the
#: request threads, so a burst of simulations never starves cheap requests of the CPU.
SIMULATION_NICE = 10

#: How often a running cancellable background job asks whether its client has gone [s].
CANCEL_POLL_S = 0.05


def _lower_thread_priority() -> None:
    """Run the calling thread at ``nice + SIMULATION_NICE`` (Linux schedules threads one by
    one; elsewhere nothing happens)."""
    with contextlib.suppress(AttributeError, OSError):
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + SIMULATION_NICE)


class Planner:
    """Fitted-device/tabulation cache plus the simulation thread pool.

    Args:
        settings: service settings (workers, cache size).
        fit: ``fit(patient_public) -> FittedPatient``; default uses
            :func:`fit_patient` (``patients.scaling``).
    """

    def __init__(
        self, settings: Settings, fit: Callable[[PatientPublic], FittedPatient] | None = None
    ) -> None:
        self.settings = settings
        self._fit = fit or fit_patient
        self._executor = ThreadPoolExecutor(
            max_workers=max(1, settings.simulation_workers),
            thread_name_prefix="exotwin-sim",
            initializer=_lower_thread_priority,
        )
        # Long analyses (the page's 500-sample uncertainty check after each run) get a pool
        # of their own, so that they never hold a worker an interactive run is waiting for.
        self._background = ThreadPoolExecutor(max_workers=1, thread_name_prefix="exotwin-bg")
        self._cache: OrderedDict[tuple[str, int], FittedPatient] = OrderedDict()
        self._lock = threading.Lock()
        self._key_locks: dict[tuple[Any, ...], threading.Lock] = {}
        self.tabulations_built = 0
        #: Background jobs stopped because their client left (see :meth:`run_background`).
        self.cancelled_jobs = 0

    def close(self) -> None:
        """Stop the thread pool (waits for running simulations)."""
        self._executor.shutdown(wait=True, cancel_futures=True)
        self._background.shutdown(wait=True, cancel_futures=True)

    # -- cache ----------------------------------------------------------------------------
    def _key_lock(self, key: tuple[Any, ...]) -> threading.Lock:
        with self._lock:
            return self._key_locks.setdefault(key, threading.Lock())

    def fitted(self, patient: PatientPublic) -> FittedPatient:
        """The fitted device of this patient version (cached)."""
        key = (str(patient.id), int(patient.version))
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        with self._key_lock(key):
            with self._lock:
                hit = self._cache.get(key)
            if hit is None:
                hit = self._fit(patient)
                with self._lock:
                    self._cache[key] = hit
                    while len(self._cache) > max(1, self.settings.tabulation_cache_size):
                        old, _ = self._cache.popitem(last=False)
                        self._key_locks.pop(old, None)
            return hit

    def tabulated(self, fitted: FittedPatient, contact: dict[str, Any]) -> tuple[Any, bool]:
        """``(TabulatedDynamics, cache_hit)`` for the fitted device and contact scenario.

        Call with ``fitted.lock`` held (the build uses the mechanism's work data).
        """
        from twin import ReducedDynamics

        ckey = _contact_key(contact)
        if ckey in fitted.dynamics:
            return fitted.dynamics[ckey], True
        dyn = ReducedDynamics(
            fitted.mechanism,
            friction=fitted.friction,
            passive=fitted.passive,
            contact=contact_from_api(contact, fitted.mechanism),
        )
        low, high = fitted.mechanism.reachable_range()
        margin = min(_TABLE_MARGIN_RAD, 0.05 * (high - low))
        table = dyn.tabulate(theta_range=(low + margin, high - margin), points=_TABLE_POINTS)
        fitted.dynamics[ckey] = table
        self.tabulations_built += 1
        return table, False

    # -- simulation -----------------------------------------------------------------------
    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``fn(*args)`` on the simulation pool without blocking the event loop."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, lambda: fn(*args))

    async def run_background(
        self,
        fn: Callable[..., Any],
        *args: Any,
        gone: Callable[[], Any] | None = None,
        cancellable: bool = False,
    ) -> Any:
        """Run a long analysis ``fn(*args)`` on the one-thread background pool (queued behind
        the other analyses, never in front of an interactive run).

        Args:
            fn: The blocking job.
            *args: Its arguments.
            gone: An async callable answering whether the client has gone (e.g.
                ``request.is_disconnected``): a job whose client left while it was queued
                is skipped (``None`` is returned) instead of computed for nobody.
            cancellable: ``fn`` takes a last argument ``cancelled`` (a callable, true once
                the client has gone: asked every :data:`CANCEL_POLL_S` while it runs) and
                raises :class:`twin.exceptions.Cancelled` when it stops on it; ``None`` is
                returned then too. The page aborts a superseded check, so the server stops
                its batch within one block of samples instead of computing it to the end.
        """
        from twin.exceptions import Cancelled

        loop = asyncio.get_running_loop()
        stop = threading.Event()

        def job() -> Any:
            if gone is not None:
                try:
                    if asyncio.run_coroutine_threadsafe(gone(), loop).result(timeout=2.0):
                        return None
                except Exception:  # cannot tell: compute it
                    pass
            if not cancellable:
                return fn(*args)
            try:
                return fn(*args, stop.is_set)
            except Cancelled:
                self.cancelled_jobs += 1
                return None

        future = loop.run_in_executor(self._background, job)
        watcher = None
        if cancellable and gone is not None:

            async def watch() -> None:
                while not future.done():
                    await asyncio.sleep(CANCEL_POLL_S)
                    try:
                        if await gone():
                            stop.set()
                            return
                    except Exception:  # cannot tell: let it run
                        return

            watcher = asyncio.create_task(watch())
        try:
            return await future
        finally:
            if watcher is not None:
                watcher.cancel()

    def simulate(
        self,
        patient: PatientPublic,
        segments: list[dict[str, Any]],
        repetitions: int,
        contact: dict[str, Any],
        dt_s: float,
        output_points: int,
        initial_crank_angle_deg: float | None = None,
    ) -> SimulationOutcome:
        """Fit (cached), tabulate (cached) and integrate one plan; API units out.

        Args:
            patient: ``patients.model.PatientPublic`` (id, version, rom, limits …).
            segments: plan segments (N·m, s).
            repetitions: plan repetitions.
            contact: contact scenario (API units).
            dt_s: integrator step, s.
            output_points: samples kept in the returned series.
            initial_crank_angle_deg: θ at t = 0, deg; ``None`` = the rest pose.

        Raises:
            twin.TwinError: the twin refused the plan (e.g. closure failed).
        """
        from twin import StartsInContact, simulate

        t0 = time.perf_counter()
        fitted = self.fitted(patient)
        profile = profile_from_plan(segments, repetitions)
        duration = float(profile.duration)
        with fitted.lock:
            table, hit = self.tabulated(fitted, contact)
            if initial_crank_angle_deg is None:
                ckey = _contact_key(contact)
                if ckey not in fitted.rest:
                    fitted.rest[ckey] = rest_angle(table)
                theta0 = fitted.rest[ckey]
            else:
                low, high = table.theta_range
                theta0 = initial_crank_angle_deg / DEG
                if not low <= theta0 <= high:
                    raise TwinInputError(
                        "initial_crank_angle_deg",
                        f"initial crank angle {initial_crank_angle_deg:g}° is outside the "
                        f"fitted device's crank range {low * DEG:.1f}° to {high * DEG:.1f}°",
                    )
            try:
                traj = simulate(
                    table,
                    profile,
                    duration,
                    dt=dt_s,
                    theta0=theta0,
                    mode="tabulated",
                )
            except StartsInContact as error:
                raise _starts_in_contact(error, contact, initial_crank_angle_deg) from error
            outcome = self._outcome(fitted, traj, output_points, duration, hit)
        outcome.compute_ms = (time.perf_counter() - t0) * 1000.0
        return outcome

    def _outcome(
        self,
        fitted: FittedPatient,
        traj: Any,
        output_points: int,
        duration: float,
        cache_hit: bool,
    ) -> SimulationOutcome:
        t = np.asarray(traj.time)
        n = len(t)
        theta_deg = np.asarray(traj.crank_angle) * DEG
        omega_deg = np.asarray(traj.crank_velocity) * DEG
        tip = np.asarray(traj.fingertip_force)
        tip_n = np.linalg.norm(tip, axis=-1)
        cuffs = np.linalg.norm(np.asarray(traj.cuff_forces), axis=-1)  # (n, loops)
        joints = {j: np.asarray(traj.joint_angles[j]) * DEG for j in fitted.mechanism.human_joints}
        warnings = compute_warnings(
            joints,
            t,
            tip_n,
            cuffs,
            omega_deg,
            fitted.rom_deg,
            fitted.limits,
            fitted.cuff_labels,
            substep_peaks={
                "fingertip_force_n": traj.peak_fingertip_force,
                "cuff_force_n": traj.peak_cuff_force,
                "crank_speed_deg_s": traj.peak_crank_speed * DEG,
            },
        )
        idx = np.unique(np.linspace(0, n - 1, min(n, output_points)).round().astype(int))
        labels = fitted.cuff_labels
        series = {
            "time_s": _r(t[idx], 5),
            "motor_torque_nm": _r(np.asarray(traj.motor_torque)[idx], 5),
            "crank_angle_deg": _r(theta_deg[idx], 3),
            "crank_velocity_deg_s": _r(omega_deg[idx], 2),
            "fingertip_force_n": _r(tip_n[idx], 4),
            "fingertip_force_x_n": _r(tip[idx, 0], 4),
            "fingertip_force_z_n": _r(tip[idx, 2], 4),
            "cuff_force_n": {lab: _r(cuffs[idx, i], 4) for i, lab in enumerate(labels)},
            "joint_angles_deg": {j: _r(v[idx], 3) for j, v in joints.items()},
        }
        largest_cuff = cuffs.max(axis=1) if cuffs.size else np.zeros(n)
        result = {
            "series": series,
            "force_angle_map": {
                "crank_angle_deg": series["crank_angle_deg"],
                "fingertip_force_n": series["fingertip_force_n"],
                "cuff_force_n": _r(largest_cuff[idx], 4),
                "crank_velocity_deg_s": series["crank_velocity_deg_s"],
            },
            "joint_ranges_deg": {
                j: {"min": _f(v.min()), "max": _f(v.max())} for j, v in joints.items()
            },
            "patient_rom_deg": {
                j: {"min": float(lo), "max": float(hi)} for j, (lo, hi) in fitted.rom_deg.items()
            },
            "limits": dict(fitted.limits),
            "cuff_labels": labels,
        }
        summary = {
            "steps": n,
            "mode": "tabulated",
            "tabulation_cache_hit": cache_hit,
            # peaks over every integrator sub-step (a stiff contact transient can fall
            # between two output steps), never below the grid's own
            "peak_fingertip_force_n": _f(max(tip_n.max(), traj.peak_fingertip_force)) if n else 0.0,
            "peak_cuff_force_n": _f(max(largest_cuff.max(), traj.peak_cuff_force)) if n else 0.0,
            "peak_crank_speed_deg_s": _f(max(np.abs(omega_deg).max(), traj.peak_crank_speed * DEG))
            if n
            else 0.0,
            "crank_range_deg": [float(theta_deg.min()), float(theta_deg.max())],
            "max_closure_residual_m": _f(np.max(traj.closure_residual)) if n else 0.0,
            "termination": traj.termination,
            "accuracy": traj.accuracy(),
            "planned_duration_s": duration,
            "usable_crank_range_deg": list(fitted.usable_crank_range_deg or ()),
        }
        if traj.termination:
            warnings.append(
                {
                    "code": "end_stop",
                    "value": float(t[-1]),
                    "limit": float(duration),
                    "unit": "s",
                    "time_s": float(t[-1]),
                    "message": f"the plan drives the device to its mechanical limit: "
                    f"{traj.termination}; the simulation stops there",
                }
            )
        return SimulationOutcome(summary, warnings, result, 0.0, float(t[-1]) if n else 0.0)

    # -- 3D view --------------------------------------------------------------------------
    def viewer_scene(
        self, patient: PatientPublic, result: dict[str, Any], label: str, frames: int = 240
    ) -> Any:
        """A :class:`app.viewer.ViewerScene` of a stored result (≤ ``frames`` samples)."""
        from app.viewer import ViewerScene, mechanism_segments

        fitted = self.fitted(patient)
        mech = fitted.mechanism
        s = result["series"]
        n = len(s["time_s"])
        idx = np.unique(np.linspace(0, n - 1, min(n, frames)).round().astype(int))
        theta = np.asarray(s["crank_angle_deg"])[idx] / DEG
        with fitted.lock:
            table, _ = self.tabulated(fitted, {"kind": "free"})
        Q = np.asarray(table.configuration(theta))
        tip = np.asarray(table.fingertip_position(theta))
        segs, colors = mechanism_segments(mech.model, Q, mech.human_joints)
        force = np.zeros((len(idx), 3))
        force[:, 0] = np.asarray(s["fingertip_force_x_n"])[idx]
        force[:, 2] = np.asarray(s["fingertip_force_z_n"])[idx]
        return ViewerScene(
            label=label,
            time_s=np.asarray(s["time_s"])[idx],
            segments=segs,
            colors=colors,
            fingertip_m=tip,
            fingertip_force_n=force,
        )

    def range_scene(
        self, patient: PatientPublic, label: str, period_s: float = 6.0, frames: int = 181
    ) -> Any:
        """A :class:`app.viewer.ViewerScene` sweeping the fitted device through the crank
        interval that keeps every joint inside the patient's ROM (and back), no force.

        Args:
            patient: stored patient version.
            label: caption.
            period_s: duration of one sweep out and back, s.
            frames: samples of the sweep.
        """
        from app.viewer import ViewerScene, mechanism_segments

        fitted = self.fitted(patient)
        mech = fitted.mechanism
        with fitted.lock:
            table, _ = self.tabulated(fitted, {"kind": "free"})
        low, high = table.theta_range
        if fitted.usable_crank_range_deg:
            u_lo, u_hi = (a / DEG for a in fitted.usable_crank_range_deg)
            low, high = max(low, u_lo), min(high, u_hi)
        phase = np.linspace(0.0, 1.0, frames)
        theta = low + (high - low) * 0.5 * (1.0 - np.cos(2.0 * np.pi * phase))
        Q = np.asarray(table.configuration(theta))
        segs, colors = mechanism_segments(mech.model, Q, mech.human_joints)
        return ViewerScene(
            label=label,
            time_s=phase * period_s,
            segments=segs,
            colors=colors,
            fingertip_m=np.asarray(table.fingertip_position(theta)),
            fingertip_force_n=np.zeros((frames, 3)),
        )


def fit_patient(patient: PatientPublic) -> FittedPatient:
    """Fit the device to a stored patient version with :func:`patients.scaling.fit_patient`.

    A private (uncached) copy is built because the planner keeps its own cache and guards
    each fitted mechanism with its own lock.

    Raises:
        patients.errors.DeviceFitError: the device cannot be fitted / moves outside the ROM.
    """
    from patients.scaling import fit_patient as _fit

    finger = _fit(patient, cache=False)
    rom: dict[str, tuple[float, float]] = {
        j: (float(lo), float(hi)) for j, (lo, hi) in patient.rom.resolved_deg().items()
    }
    limits = {
        "max_fingertip_force_n": float(patient.limits.max_fingertip_force_n),
        "max_cuff_force_n": float(patient.limits.max_cuff_force_n),
        "max_crank_speed_deg_s": float(patient.limits.max_crank_speed_deg_s),
    }
    return FittedPatient(
        patient_id=str(patient.id),
        version=int(patient.version),
        mechanism=finger.mechanism,
        passive=tuple(finger.passive),
        rom_deg=rom,
        limits=limits,
        cuff_labels=_cuff_labels(finger.mechanism),
        usable_crank_range_deg=finger.reach.usable_crank_range_deg,
        friction=crank_friction(patient),
    )


def crank_friction(patient: PatientPublic) -> Any:
    """The crank friction of a patient version's simulations: the measured one
    (``crank_friction`` of the profile, N·m·s/rad and N·m) or ``None`` — the device's
    nominal, which has no crank friction term (its URDF joint damping stays in either case).
    """
    from twin import CrankFriction

    measured = getattr(patient, "crank_friction", None)
    if measured is None:
        return None
    return CrankFriction(float(measured.viscous_nms_per_rad), float(measured.coulomb_nm))
