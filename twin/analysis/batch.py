"""Many parameter samples of one tabulated twin, each run error controlled.

The per-sample parameters are the ones a patient and a session are uncertain about:

* per human joint: a stiffness scale s_i (dimensionless) and a rest-angle shift δ_i [rad]
  applied to the base passive model, τ_i = s_i τ_i⁰(q_i − δ_i) + d_i q̇_i, and the damping
  d_i [N·m·s/rad];
* crank friction b [N·m·s/rad] and f_c [N·m] (the tanh scale ε is the table's);
* contact stiffness k [N/m] and damping c [N·s/m] (the geometry is the table's);
* a scale on the motor-torque profile (dimensionless), for sweeps over the peak torque.

Every sample runs the loop of :func:`twin.simulate` (:mod:`twin.integrator`: Dormand–Prince
5(4) with adaptive sub-steps inside each output step, sub-steps ending at profile
breakpoints, contact onset/release located per sample, the rigid isometric hold, end stops
as events, the work limit) on the table a serial twin with that sample's models would
build: the passive channels P(θ) = Σ B_i τ_i(q_i) and D(θ) = Σ d_i B_i² + Σ d_j B_j² (URDF
joint damping) are the sample's, splined like :class:`~twin.tabulated.TabulatedDynamics`
does, and every other channel (URDF joint Coulomb friction, a periodic crank's wrap) is the
table's. Ramp–hold–release profiles and sequences run in the compiled loop
(``exo_tab_batch`` in ``twin/tabulated_rk4.cpp``, no Python per sample, the samples shared
by :func:`default_workers` threads, each running its samples on its own copy of the table,
so the result does not depend on the threads); other profiles run
:func:`~twin.integrator.integrate` per sample. A sample therefore equals the serial run of
the same inputs to round-off (tests/test_batch.py).

The peaks (|θ̇|, fingertip force) are taken over every grid point and sub-step end, as the
serial run's; the fingertip force of a locked rigid hold is its statics. A sample that
reaches an end stop is frozen at its last grid state (its ``end_stop_time`` is the event's
time), like :func:`twin.simulate` ends its run there. :class:`BatchDynamics` evaluates the
right-hand side for all samples at once (vectorised, from the table's cubics): the rest
angles and the derived outputs (joint angles, forces, cuff forces) use it.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from scipy.linalg import solve_banded

from ..contact import ContactModel
from ..exceptions import (
    Cancelled,
    SimulationDiverged,
    SpecError,
    StartsInContact,
    ToleranceNotMet,
)
from ..friction import CrankFriction
from ..integrator import (
    DEFAULT_TOLERANCE,
    MAX_EVALUATIONS,
    MAX_SUBSTEPS,
    Integration,
    integrate,
)
from ..passive import DoubleExponentialPassive, ExponentialPassive, has_builtin_law
from ..tabulated import OutOfTable, TabulatedDynamics
from ..tabulated_compiled import TabulatedRK4, multiplier_products

__all__ = [
    "BatchDynamics",
    "BatchParameters",
    "BatchTrajectory",
    "default_workers",
    "simulate_batch",
]

#: Refusal of a subclassed law: the batch evaluates the built-in laws from per-sample
#: parameters, so it cannot honour another law.
_CUSTOM = (
    "the batch integrator evaluates only the built-in {what} law, not {name}'s own: "
    "run each sample with simulate(...) on the direct or tabulated model instead"
)

#: Samples run between two ``cancelled()`` checks of :func:`simulate_batch` (≈ 0.1–0.2 s of
#: CPU for a 5 s plan: how long a stopped check keeps its core).
CANCEL_BLOCK = 64

#: States (rows × samples) evaluated per block by the vectorised rest angles and outputs:
#: small enough for the temporaries to stay in cache (16 rows of 500 samples measured
#: fastest: 11 ms for the rest angles against 18 ms row by row and 24 ms all at once).
_BLOCK_STATES = 8192

#: Fewest samples per thread of the compiled batch worth a thread of its own (a thread
#: costs ≈ 0.1 ms to start; a 5 s sample ≈ 1 ms of CPU).
_SAMPLES_PER_WORKER = 4

#: Interior points of a cell at which the interpolants are sampled to recover the cubics.
_NODES = np.array([0.125, 0.375, 0.625, 0.875])


def default_workers() -> int:
    """Threads the compiled batch uses by default: the cores this process may run on.

    ``EXOTWIN_BATCH_WORKERS`` (an integer ≥ 1) overrides it, e.g. 1 on a server whose
    other requests should keep a core.
    """
    setting = os.environ.get("EXOTWIN_BATCH_WORKERS", "").strip()
    if setting:
        try:
            return max(1, int(setting))
        except ValueError as error:
            raise SpecError(
                f"EXOTWIN_BATCH_WORKERS must be an integer ≥ 1, got {setting!r}"
            ) from error
    affinity = getattr(os, "sched_getaffinity", None)
    return max(1, len(affinity(0)) if affinity is not None else (os.cpu_count() or 1))


def _requested(workers: int | None) -> int:
    """``workers`` checked (an integer ≥ 1), or :func:`default_workers` for ``None``."""
    if workers is None:
        return default_workers()
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise SpecError(f"workers must be an integer ≥ 1, got {workers!r}")
    return workers


def _workers(workers: int | None, samples: int) -> int:
    """Threads for ``samples`` samples: ``workers`` (default :func:`default_workers`),
    at most one per :data:`_SAMPLES_PER_WORKER` samples."""
    return max(1, min(_requested(workers), samples // _SAMPLES_PER_WORKER))


def _each_block(fill: Callable[[slice], None], parts: list[slice], workers: int | None) -> None:
    """``fill(part)`` for every block, on up to ``workers`` threads (``None``:
    :func:`default_workers`); numpy's loops and the compiled calls release the GIL."""
    threads = min(len(parts), _requested(workers))
    if threads > 1:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(fill, parts))
    else:
        for part in parts:
            fill(part)


def _column(value, samples: int, name: str) -> np.ndarray:
    array = np.broadcast_to(np.asarray(value, dtype=float), (samples,)).copy()
    if not np.all(np.isfinite(array)):
        raise SpecError(f"batch parameter {name} must be finite")
    return array


@dataclass(frozen=True)
class BatchParameters:
    """Per-sample parameters of a batch run; every array has ``samples`` rows.

    Build with :meth:`nominal` (identical samples equal to the table's own models) and
    :meth:`replace`. Joint columns follow ``mechanism.human_joints``.

    Attributes:
        stiffness_scale: s_i per sample and human joint (samples, n_h), dimensionless.
        rest_shift: δ_i per sample and human joint (samples, n_h) [rad] (+ = more flexed).
        joint_damping: d_i per sample and human joint (samples, n_h) [N·m·s/rad].
        viscous: Crank viscous friction b (samples,) [N·m·s/rad].
        coulomb: Crank Coulomb friction f_c (samples,) [N·m].
        contact_stiffness: Contact k (samples,) [N/m].
        contact_damping: Contact c (samples,) [N·s/m].
        torque_scale: Multiplier on the motor-torque profile (samples,), dimensionless.
    """

    stiffness_scale: np.ndarray
    rest_shift: np.ndarray
    joint_damping: np.ndarray
    viscous: np.ndarray
    coulomb: np.ndarray
    contact_stiffness: np.ndarray
    contact_damping: np.ndarray
    torque_scale: np.ndarray

    @property
    def samples(self) -> int:
        """Number of samples."""
        return len(self.viscous)

    @classmethod
    def nominal(
        cls, table: TabulatedDynamics, samples: int, passive: Sequence | None = None
    ) -> BatchParameters:
        """``samples`` identical samples equal to the table's friction, passive and contact.

        Args:
            table: The tabulated twin.
            samples: Batch size (≥ 1).
            passive: Base passive models (default: the table's).
        """
        if not isinstance(samples, int) or samples < 1:
            raise SpecError(f"samples must be an integer ≥ 1, got {samples!r}")
        dyn = table.dynamics
        human = dyn.mechanism.human_joints
        damping = np.zeros(len(human))
        for model in dyn.passive if passive is None else passive:
            damping[human.index(model.joint)] = model.damping
        friction, contact = dyn.friction, dyn.contact
        ones = np.ones(samples)
        return cls(
            stiffness_scale=np.ones((samples, len(human))),
            rest_shift=np.zeros((samples, len(human))),
            joint_damping=np.tile(damping, (samples, 1)),
            viscous=ones * friction.viscous,
            coulomb=ones * friction.coulomb,
            contact_stiffness=ones * contact.stiffness,
            contact_damping=ones * contact.damping,
            torque_scale=ones.copy(),
        )

    def replace(self, joints: Sequence[str] | None = None, **values) -> BatchParameters:
        """A copy with some parameters replaced.

        Args:
            joints: Human joint names (column order of the per-joint arrays); needed when a
                per-joint value is given as a mapping ``{joint: (samples,) array}``.
            **values: Field name → value; scalars and (samples,) arrays broadcast, per-joint
                fields also accept (samples, n_h) arrays or ``{joint: array}`` mappings.
        """
        current = {name: getattr(self, name) for name in self.__dataclass_fields__}
        samples = self.samples
        for name, value in values.items():
            if name not in current:
                raise SpecError(f"unknown batch parameter {name!r}; known: {sorted(current)}")
            if current[name].ndim == 2:
                array = current[name].copy()
                if isinstance(value, Mapping):
                    if joints is None:
                        raise SpecError(f"{name} given per joint name needs joints=")
                    for joint, column in value.items():
                        if joint not in joints:
                            raise SpecError(f"{name}: unknown joint {joint!r}; joints: {joints}")
                        array[:, list(joints).index(joint)] = _column(column, samples, name)
                else:
                    array = np.broadcast_to(np.asarray(value, dtype=float), array.shape).copy()
                if not np.all(np.isfinite(array)):
                    raise SpecError(f"batch parameter {name} must be finite")
                current[name] = array
            else:
                current[name] = _column(value, samples, name)
        return BatchParameters(**current)

    def take(self, index) -> BatchParameters:
        """The samples at ``index`` (an index array or slice)."""
        return BatchParameters(
            **{name: getattr(self, name)[index] for name in self.__dataclass_fields__}
        )


@dataclass
class _Template:
    """Resisting elastic torque τ_i = −a e^{−β q} + c e^{γ q} + κ per joint and sample."""

    a: np.ndarray
    c: np.ndarray
    kappa: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray


class BatchDynamics:
    """The right-hand side of the reduced equation for many parameter samples at once.

    Args:
        table: The tabulated twin (its gravity, geometry and contact geometry are used).
        passive: Base passive models the per-sample scale and shift apply to (default:
            the table's; a human joint without a model has no passive torque).

    Raises:
        SpecError: A passive model names an unknown joint or has an unsupported form, or
            the passive, friction or contact model is a subclass with its own law.
    """

    def __init__(self, table: TabulatedDynamics, passive: Sequence | None = None):
        self.table = table
        dyn = table.dynamics
        mech = dyn.mechanism
        self.human_joints = list(mech.human_joints)
        self.passive = tuple(dyn.passive if passive is None else passive)
        for model in self.passive:
            if model.joint not in self.human_joints:
                raise SpecError(
                    f"passive model for {model.joint!r}: not a human joint {self.human_joints}"
                )
            if not isinstance(model, DoubleExponentialPassive | ExponentialPassive):
                raise SpecError(f"unsupported passive model {type(model).__name__}")
            if not has_builtin_law(model):
                raise SpecError(_CUSTOM.format(what="passive", name=type(model).__name__))
        if type(dyn.friction).torque is not CrankFriction.torque:
            raise SpecError(_CUSTOM.format(what="friction", name=type(dyn.friction).__name__))
        if dyn.has_contact and (
            type(dyn.contact).force_magnitude is not ContactModel.force_magnitude
            or type(dyn.contact).gap is not ContactModel.gap
        ):
            raise SpecError(_CUSTOM.format(what="contact", name=type(dyn.contact).__name__))
        self.has_contact = bool(dyn.has_contact)
        self.epsilon = float(dyn.friction.epsilon)
        grid = np.asarray(table.grid, dtype=float)
        self.low, self.high = (float(grid[0]), float(grid[-1]))
        self.cells = len(grid) - 1
        self.step = (self.high - self.low) / self.cells
        self._q_index = [
            mech.model.joints[mech.model.getJointId(name)].idx_q for name in self.human_joints
        ]
        self._v_index = list(mech.human_joint_indices)
        #: Period of a fully rotating crank's table [rad] (0: θ is clipped to the table).
        self.period = float(table._period)
        self._winding = np.asarray(table._winding)[self._q_index] if self.period else np.zeros(0)
        #: URDF joint damping d_j [N·m·s/rad] (every joint) and (joint, f_j [N·m]) pairs.
        self._joint_damping = np.asarray(mech.joint_damping, dtype=float)
        self._friction_pairs = list(dyn._friction_pairs)
        n_h = len(self.human_joints)
        after = 3 + 2 * n_h + (2 if self.has_contact else 0)
        self._basis_cache: tuple[np.ndarray, np.ndarray] | None = None  # (b, points) each
        self._slices: dict[str, Any] = {
            "inertia": 0,
            "gamma": 1,
            "gravity": 2,
            "q": slice(3, 3 + n_h),
            "B": slice(3 + n_h, 3 + 2 * n_h),
            "depth": 3 + 2 * n_h,
            "slope": 4 + 2 * n_h,
            "urdf_damping": after,
            "friction": slice(after + 1, after + 1 + len(self._friction_pairs)),
        }
        self._coefficients = self._recover(grid)
        self._column_cache: dict[tuple, list[np.ndarray]] = {}

    # ------------------------------------------------------------------ tables
    def _channels(self, theta: np.ndarray) -> np.ndarray:
        table = self.table
        rhs = table.rhs_channels(theta)
        q = table.configuration(theta)[:, self._q_index]
        direction = table.motion_direction(theta)
        B = direction[:, self._v_index]
        parts = [rhs[:, :3], q, B]
        if self.has_contact:
            parts.append(rhs[:, 5:7])
        # URDF joint damping Σ d_j B_j² (a cubic fit per cell) and the B_j of joints with
        # URDF Coulomb friction (cubic Hermite: exact)
        parts.append(((direction**2) @ self._joint_damping)[:, None])
        parts += [direction[:, [index]] for index, _ in self._friction_pairs]
        return np.concatenate(parts, axis=1)

    def wrap(self, theta) -> tuple[np.ndarray, np.ndarray]:
        """θ [rad] inside the table and the whole turns taken off (periodic tables).

        A non-periodic table clips θ to its range (zero turns).
        """
        theta = np.asarray(theta, dtype=float)
        if not self.period:
            return np.clip(theta, self.low, self.high), np.zeros(theta.shape)
        turns = np.floor((theta - self.low) / self.period)
        inside = (theta >= self.low) & (theta < self.high)
        wrapped = np.where(inside, theta, self.low + np.mod(theta - self.low, self.period))
        return wrapped, np.where(inside, 0.0, turns)

    def _recover(self, grid: np.ndarray) -> list[np.ndarray]:
        """Per-cell cubic coefficients (4 arrays (cells, K)) of the table's interpolants.

        Each interpolant is a cubic on every cell of the uniform grid, so its values at four
        interior points of a cell determine that cubic exactly (up to rounding).
        """
        h = self.step
        points = (grid[:-1, None] + _NODES[None, :] * h).ravel()
        values = self._channels(points).reshape(self.cells, 4, -1)
        vandermonde = np.vander(_NODES, 4, increasing=True)  # in u = s / h
        local = np.linalg.solve(vandermonde, values.transpose(1, 0, 2).reshape(4, -1))
        local = local.reshape(4, self.cells, -1)
        return [np.ascontiguousarray(local[m] / h**m) for m in range(4)]

    def channels(self, theta: np.ndarray, columns: slice | None = None) -> np.ndarray:
        """Interpolated channels at crank angles (n,) [rad] → (n, K) (θ clipped to the table).

        Columns: I_eff [kg·m²], Γ [kg·m²/rad], G [N·m], q_i [rad] per human joint, B_i per
        human joint, then (with contact) δ [m] and dδ/dθ [m/rad], the URDF joint damping
        Σ d_j B_j² [N·m·s/rad] and B_j of each joint with URDF Coulomb friction. A periodic
        table wraps θ into its turn (q_i are then those of the wrapped angle). ``columns``
        (a slice of them) evaluates only those, with the same operations per column.
        """
        theta = self.wrap(theta)[0]
        index = ((theta - self.low) * (1.0 / self.step)).astype(np.intp)
        np.minimum(index, self.cells - 1, out=index)
        s = (theta - (self.low + index * self.step))[:, None]
        c0, c1, c2, c3 = self._coefficients if columns is None else self._columns(columns)
        out = c3.take(index, axis=0)
        out *= s
        out += c2.take(index, axis=0)
        out *= s
        out += c1.take(index, axis=0)
        out *= s
        out += c0.take(index, axis=0)
        return out

    def _columns(self, columns: slice) -> list[np.ndarray]:
        """The per-cell cubics of a slice of the channels (C-contiguous, cached)."""
        key = (columns.start, columns.stop, columns.step)
        cached = self._column_cache.get(key)
        if cached is None:
            cached = [np.ascontiguousarray(c[:, columns]) for c in self._coefficients]
            self._column_cache[key] = cached
        return cached

    # ------------------------------------------------------------------ passive
    def template(self, params: BatchParameters) -> _Template:
        """Per-sample coefficients of the scaled, shifted passive models."""
        S, n_h = params.samples, len(self.human_joints)
        a, c, kappa = np.zeros((S, n_h)), np.zeros((S, n_h)), np.zeros((S, n_h))
        beta, gamma = np.zeros(n_h), np.zeros(n_h)
        if params.stiffness_scale.shape != (S, n_h):
            raise SpecError(f"stiffness_scale must have shape ({S}, {n_h})")
        for model in self.passive:
            j = self.human_joints.index(model.joint)
            s, shift = params.stiffness_scale[:, j], params.rest_shift[:, j]
            if isinstance(model, DoubleExponentialPassive):
                beta[j], gamma[j] = model.B, model.D
                a[:, j] = s * model.A * np.exp(model.B * (model.E + shift))
                c[:, j] = s * model.C * np.exp(-model.D * (model.F + shift))
                kappa[:, j] = s * (model.A - model.C)
            else:
                gamma[j] = model.alpha
                c[:, j] = s * model.stiffness * np.exp(-model.alpha * shift)
                kappa[:, j] = -s * model.stiffness
        return _Template(a, c, kappa, beta, gamma)

    def joint_torques(
        self, q: np.ndarray, joint_velocity: np.ndarray, params: BatchParameters, template=None
    ) -> np.ndarray:
        """Resisting passive torque per joint (S, n_h) [N·m] at q (S, n_h) [rad], q̇ [rad/s]."""
        t = template or self.template(params)
        elastic = t.c * np.exp(q * t.gamma) - t.a * np.exp(q * -t.beta) + t.kappa
        return elastic + params.joint_damping * joint_velocity

    # ------------------------------------------------------------------ right-hand side
    def make_rhs(self, params: BatchParameters) -> Callable:
        """The hot-path θ̈(θ, θ̇, τ_m) for these samples (constants bound once).

        The returned function takes (S,) arrays θ [rad], θ̇ [rad/s] and a scalar or (S,)
        motor torque [N·m] (before ``torque_scale``) and returns (θ̈ [rad/s²], contact
        force magnitude [N] or None, human joint angles (S, n_h) [rad]). It also takes
        (r, S) arrays (r states of every sample, e.g. output rows; the torque a scalar,
        (S,) or (r, 1)) and returns (r, S) and (r, S, n_h): the same element-wise
        operations, so each row equals the (S,) call of that row bit for bit.
        """
        t = self.template(params)
        # joint-major layout (n_h, S): every row operation is on a contiguous sample vector
        a, c, kappa = (np.ascontiguousarray(x.T) for x in (t.a, t.c, t.kappa))
        neg_beta, gamma = -t.beta[:, None], t.gamma[:, None]
        damping = np.ascontiguousarray(params.joint_damping.T)
        # the same constants for (r, S) states: joint-major (n_h, 1, S)
        rows_of = {
            "a": a[:, None],
            "c": c[:, None],
            "kappa": kappa[:, None],
            "neg_beta": neg_beta[:, None],
            "gamma": gamma[:, None],
            "damping": damping[:, None],
        }
        viscous, coulomb = params.viscous, params.coulomb
        inverse_epsilon = 1.0 / self.epsilon
        stiffness, contact_damping = params.contact_stiffness, params.contact_damping
        scale = params.torque_scale
        with_contact = self.has_contact
        sl = self._slices
        q_slice, b_slice = sl["q"], sl["B"]
        depth_row, slope_row = sl["depth"], sl["slope"]
        low, inverse_step, step = self.low, 1.0 / self.step, self.step
        c0, c1, c2, c3 = (np.ascontiguousarray(x.T) for x in self._coefficients)  # (K, cells)
        exp, tanh, maximum = np.exp, np.tanh, np.maximum
        urdf_row = sl["urdf_damping"]
        friction_rows = [
            (row, coulomb_j)
            for row, (_, coulomb_j) in zip(
                range(sl["friction"].start, sl["friction"].stop), self._friction_pairs, strict=True
            )
        ]
        period, wrap, winding = self.period, self.wrap, self._winding[:, None]
        flat = {"a": a, "c": c, "kappa": kappa, "neg_beta": neg_beta, "gamma": gamma}
        flat["damping"], flat["winding"] = damping, winding
        rows_of["winding"] = winding[:, None]

        def rhs(theta, theta_dot, torque):
            k = rows_of if np.ndim(theta) == 2 else flat
            a, c, kappa, damping = k["a"], k["c"], k["kappa"], k["damping"]
            neg_beta, gamma, winding = k["neg_beta"], k["gamma"], k["winding"]
            turns = None
            if period:
                theta, turns = wrap(theta)
            index = ((theta - low) * inverse_step).astype(np.intp)
            s = theta - (low + index * step)
            v = c3.take(index, axis=1, mode="clip")
            v *= s
            v += c2.take(index, axis=1, mode="clip")
            v *= s
            v += c1.take(index, axis=1, mode="clip")
            v *= s
            v += c0.take(index, axis=1, mode="clip")
            q = v[q_slice]
            B = v[b_slice]
            elastic = c * exp(q * gamma)
            elastic -= a * exp(q * neg_beta)
            elastic += kappa
            elastic += damping * B * theta_dot
            elastic *= B
            load = elastic.sum(axis=0)
            load += viscous * theta_dot
            load += coulomb * tanh(theta_dot * inverse_epsilon)
            load += v[1] * theta_dot * theta_dot
            load += v[2]
            load += v[urdf_row] * theta_dot
            for row, coulomb_j in friction_rows:
                load += v[row] * coulomb_j * tanh(v[row] * theta_dot * inverse_epsilon)
            force = None
            if with_contact:
                depth, slope = v[depth_row], v[slope_row]
                force = stiffness * depth
                force += contact_damping * slope * theta_dot
                maximum(force, 0.0, out=force)
                force *= depth > 0.0
                load += force * slope
            load -= scale * torque
            load /= v[0]
            if turns is not None:
                q = q + turns * winding
            return -load, force, np.moveaxis(q, 0, -1)

        return rhs

    def rest_angles(
        self, params: BatchParameters, points: int = 257, workers: int | None = 1
    ) -> np.ndarray:
        """Stable rest crank angle at zero motor torque per sample (S,) [rad].

        θ̈(θ, 0, 0) is evaluated on ``points`` crank angles for every sample (in blocks, on
        up to ``workers`` threads, ``None`` for :func:`default_workers`; the result does not
        depend on it); the + to − sign change nearest the straight finger is refined by
        Newton steps (the straight finger, clipped to the table, when a sample has none).
        One thread by default: see :meth:`BatchTrajectory.outputs`.
        """
        rhs = self.make_rhs(params)
        S = params.samples
        grid = np.linspace(self.low, self.high, points)
        zero = np.zeros(S)
        acc = np.empty((points, S))
        block = max(1, _BLOCK_STATES // S)

        def fill(part: slice) -> None:  # a block of grid angles × every sample
            states = np.repeat(grid[part, None], S, axis=1)
            acc[part] = rhs(states, np.zeros(states.shape), 0.0)[0]

        parts = [slice(first, min(points, first + block)) for first in range(0, points, block)]
        _each_block(fill, parts, workers)
        crossing = (acc[:-1] > 0.0) & (acc[1:] <= 0.0)
        distance = np.where(crossing, np.abs(grid[:-1])[:, None], np.inf)
        k = np.argmin(distance, axis=0)
        found = np.isfinite(distance[k, np.arange(S)])
        a0, a1 = acc[k, np.arange(S)], acc[k + 1, np.arange(S)]
        with np.errstate(invalid="ignore", divide="ignore"):
            theta = grid[k] + (grid[1] - grid[0]) * a0 / (a0 - a1)
            theta = np.where(found, theta, float(np.clip(0.0, self.low, self.high)))
            for _ in range(3):  # Newton on θ̈(θ, 0, 0) = 0, numerical slope
                h = 1e-6
                a = rhs(theta, zero, 0.0)[0]
                slope = (rhs(np.minimum(theta + h, self.high), zero, 0.0)[0] - a) / h
                step = np.where(found & (slope < 0.0), a / slope, 0.0)
                theta = np.clip(theta - step, grid[k], grid[k + 1])
        return theta

    def contact_start(self, theta) -> np.ndarray:
        """Start angles [rad] outside the contact: θ, or the contact onset below it.

        A sample whose θ [rad] is inside the contact (δ > 0: resting inside the elastic
        object or past the hold pose) is moved down to where δ turns positive (the largest
        angle below θ with δ ≤ 0, by bisection to 1e-14 rad); the others keep θ.
        """
        theta = np.array(theta, dtype=float)
        if not self.has_contact:
            return theta
        row = self._slices["depth"]
        inside = self.channels(theta)[:, row] > 0.0
        if not inside.any():
            return theta
        grid = np.asarray(self.table.grid, dtype=float)
        depth = self.channels(grid)[:, row]
        outside = np.flatnonzero(depth <= 0.0)
        if not len(outside):
            raise SpecError("the contact covers the whole crank range: no start outside it")
        high = theta[inside]
        below = np.searchsorted(grid[outside], high, side="right") - 1
        if np.any(below < 0):
            raise SpecError("no crank angle below the rest pose is outside the contact")
        low = grid[outside][below]
        for _ in range(60):  # bisection: δ(low) ≤ 0 < δ(high)
            middle = 0.5 * (low + high)
            positive = self.channels(middle)[:, row] > 0.0
            high = np.where(positive, middle, high)
            low = np.where(positive, low, middle)
            if np.all(high - low <= 1e-14):
                break
        theta[inside] = low
        return theta

    def acceleration(self, theta, theta_dot, motor_torque, params: BatchParameters) -> np.ndarray:
        """θ̈ [rad/s²] per sample at θ [rad], θ̇ [rad/s], τ_m [N·m] (arrays (S,))."""
        theta = np.asarray(theta, dtype=float)
        theta_dot = np.asarray(theta_dot, dtype=float)
        return self.make_rhs(params)(theta, theta_dot, motor_torque)[0]


@dataclass
class BatchTrajectory:
    """A batch run: the crank state of every sample at every step, plus running extremes.

    Attributes:
        time: (steps,) [s], t = 0 included.
        crank_angle: θ (steps, S) [rad] (frozen after an end stop).
        crank_velocity: θ̇ (steps, S) [rad/s] (zero after an end stop).
        motor_torque: τ_m per step before ``torque_scale`` (steps,) [N·m].
        end_stop_time: Time a sample reached an end stop (S,) [s], NaN if it did not.
        peak_speed: max |θ̇| per sample over the grid and every sub-step end (S,) [rad/s].
        peak_fingertip_force: max fingertip force per sample, likewise (S,) [N] (the statics
            force while a rigid hold is locked).
        joint_min: Smallest human joint angles per sample (S, n_h) [rad].
        joint_max: Largest human joint angles per sample (S, n_h) [rad].
        human_joints: Joint column names.
        params: The samples.
        dynamics: The batch model (for derived outputs).
        max_local_error: Largest accepted local θ-error estimate per sample (S,) [rad].
        evaluations: Right-hand-side evaluations per sample (S,).
        compiled: Whether the compiled loop ran the samples (else the Python loop).
    """

    time: np.ndarray
    crank_angle: np.ndarray
    crank_velocity: np.ndarray
    motor_torque: np.ndarray
    end_stop_time: np.ndarray
    peak_speed: np.ndarray
    peak_fingertip_force: np.ndarray
    joint_min: np.ndarray
    joint_max: np.ndarray
    human_joints: list[str]
    params: BatchParameters
    dynamics: BatchDynamics = field(repr=False)
    max_local_error: np.ndarray = field(default_factory=lambda: np.zeros(0))
    evaluations: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    compiled: bool = False

    @property
    def samples(self) -> int:
        """Number of samples."""
        return self.crank_angle.shape[1]

    def outputs(self, steps: np.ndarray, workers: int | None = 1) -> dict[str, np.ndarray]:
        """Derived outputs at the step indices ``steps`` (n,), for every sample.

        Args:
            steps: Step indices (n,).
            workers: Threads sharing the blocks of rows (``None``: :func:`default_workers`).
                Each block is computed the same way on any thread, so the result does not
                depend on it. One by default: between its numpy calls a block holds the
                GIL, so two threads gained ≈ 25 % of the outputs' wall time on two free
                cores but cost ≈ 75 % more CPU and some wall time when another process
                held a core, and they would take the GIL from a service's request threads.

        Returns:
            ``joint_angles`` (n, S, n_h) [rad], ``fingertip_force`` (n, S) [N] (the statics
            force while a rigid hold is locked), ``cuff_forces`` (n, S, n_loops) [N]
            (magnitudes of the loop multipliers, as
            :meth:`twin.TabulatedDynamics.cuff_forces`) and ``crank_acceleration`` (n, S)
            [rad/s²].
        """
        steps = np.asarray(steps, dtype=int)
        table, params = self.dynamics.table, self.params
        S, n_h, n_loops, n = (
            self.samples,
            len(self.human_joints),
            table.mechanism.n_loops,
            len(steps),
        )
        out = {
            "joint_angles": np.empty((n, S, n_h)),
            "fingertip_force": np.zeros((n, S)),
            "cuff_forces": np.empty((n, S, n_loops)),
            "crank_acceleration": np.empty((n, S)),
        }
        laws = (self.dynamics.make_rhs(params), self.dynamics.template(params))
        # blocks of output rows × every sample (element-wise: each row equals the per-row
        # evaluation), _BLOCK_STATES states at a time
        chunk = max(1, _BLOCK_STATES // max(S, 1))
        parts = [slice(first, min(n, first + chunk)) for first in range(0, n, chunk)]

        def fill(part: slice) -> None:
            self._output_rows(steps[part], laws, {name: a[part] for name, a in out.items()})

        _each_block(fill, parts, workers)
        return out

    def _output_rows(self, rows: np.ndarray, laws, into: dict[str, np.ndarray]) -> None:
        """:meth:`outputs` at the step indices ``rows`` (r,), written into ``into``'s views."""
        dyn, table, params = self.dynamics, self.dynamics.table, self.params
        rhs, template = laws
        S, n_h, n_loops = self.samples, len(self.human_joints), table.mechanism.n_loops
        contact = table.dynamics.contact if table.dynamics.has_contact else None
        dissipative = list(table._dissipative_joints)
        theta = self.crank_angle[rows]  # (r, S)
        theta_dot = self.crank_velocity[rows]
        r = theta.shape[0]
        flat = theta.ravel()
        torque = self.motor_torque[rows][:, None]  # (r, 1)
        acc, force, q = rhs(theta, theta_dot, torque)
        B = dyn.channels(flat, dyn._slices["B"]).reshape(r, S, n_h)
        if contact is not None and contact.rigid:  # locked on the hold: θ̇ = 0 exactly on
            hold_angle = float(cast(Any, contact).crank_angle)  # the stop; statics force
            held = (theta_dot == 0.0) & (theta >= hold_angle - 1e-9)
            if held.any():
                free = rhs(theta, np.zeros((r, S)), torque)[0]
                channels = dyn.channels(flat).reshape(r, S, -1)
                inertia = channels[..., 0]
                slope = channels[..., dyn._slices["slope"]]
                statics = np.where(held, inertia * free / slope, 0.0)
                force = np.where(held, statics, 0.0 if force is None else force)
                acc = np.where(held, 0.0, acc)
        into["crank_acceleration"][...], into["joint_angles"][...] = acc, q
        taus = dyn.joint_torques(q, B * theta_dot[..., None], params, template)
        friction = params.viscous * theta_dot + params.coulomb * np.tanh(theta_dot / dyn.epsilon)
        motor = params.torque_scale * torque
        loads = [acc, theta_dot**2, np.ones((r, S)), -(motor - friction)]
        loads += [taus[..., i] for i in range(n_h)]
        if dissipative:
            dissipation = table.dynamics.joint_dissipation(
                table.motion_direction(flat), theta_dot.ravel()
            ).reshape(r, S, -1)
            loads += [dissipation[..., j] for j in dissipative]
        if contact is not None:
            force = np.zeros((r, S)) if force is None else force
            into["fingertip_force"][...] = force
            _, gradient = contact.penetration(table.fingertip_position(flat))
            loads += list(np.moveaxis(force[..., None] * gradient.reshape(r, S, 3), -1, 0))
        weights = np.stack(loads, axis=-1).reshape(r * S, -1)  # (r·S, k)
        multipliers = multiplier_products(table, flat, weights)  # (r·S, m)
        # |λ| per loop: the operations of np.linalg.norm(…, axis=-1) ((x² + y²) + z², √),
        # on the three components' columns instead of a reduction over a length-3 axis
        squares = np.square(multipliers.reshape(r, S, n_loops, 3))
        length = squares[..., 0] + squares[..., 1]
        length += squares[..., 2]
        into["cuff_forces"][...] = np.sqrt(length)


def _spline_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Not-a-knot cubic-spline slopes at the nodes x (n ≥ 4) of the columns of y (n, m).

    The linear system of :class:`scipy.interpolate.CubicSpline` (``bc_type="not-a-knot"``),
    solved for many columns at once without building the per-cell polynomials.
    """
    dx = np.diff(x)
    n = len(x)
    dxr = dx[:, None]
    slope = np.diff(y, axis=0) / dxr
    A = np.zeros((3, n))
    b = np.empty_like(y)
    A[1, 1:-1] = 2 * (dx[:-1] + dx[1:])
    A[0, 2:] = dx[:-1]
    A[-1, :-2] = dx[1:]
    b[1:-1] = 3 * (dxr[1:] * slope[:-1] + dxr[:-1] * slope[1:])
    A[1, 0] = dx[1]
    A[0, 1] = x[2] - x[0]
    d = x[2] - x[0]
    b[0] = ((dxr[0] + 2 * d) * dxr[1] * slope[0] + dxr[0] ** 2 * slope[1]) / d
    A[1, -1] = dx[-2]
    A[-1, -2] = x[-1] - x[-3]
    d = x[-1] - x[-3]
    b[-1] = (dxr[-1] ** 2 * slope[-2] + (2 * d + dxr[-1]) * dxr[-2] * slope[-1]) / d
    return solve_banded((1, 1), A, b, overwrite_ab=True, overwrite_b=True, check_finite=False)


def _passive_basis(dyn: BatchDynamics) -> tuple[np.ndarray, np.ndarray]:
    """Grid values and spline slopes of the functions P(θ) and D(θ) are combinations of.

    Every sample's elastic torque at joint i is c e^{γ q_i} − a e^{−β q_i} + κ with
    per-sample a, c, κ and per-joint β, γ, so P = Σ_i (c B_i e^{γ q_i} − a B_i e^{−β q_i}
    + κ B_i) and D = Σ_i d_i B_i² + Σ_j d_j B_j² (URDF) are linear in per-sample weights
    over 3 n_h + n_h + 1 fixed functions of θ; the not-a-knot spline is linear too, so a
    sample's spline is the same combination of the functions' splines.

    Returns:
        (values, slopes), each (4 n_h + 1, grid points) C-contiguous: P's functions, then
        D's.
    """
    if dyn._basis_cache is not None:
        return dyn._basis_cache
    table = dyn.table
    grid = np.asarray(table.grid, dtype=float)
    q = table.configuration(grid)[:, dyn._q_index]  # (points, n_h)
    direction = table.motion_direction(grid)
    B = direction[:, dyn._v_index]
    t = dyn.template(BatchParameters.nominal(table, 1, dyn.passive))
    columns = []
    for j in range(len(dyn.human_joints)):
        columns += [B[:, j] * np.exp(q[:, j] * t.gamma[j]), B[:, j] * np.exp(q[:, j] * -t.beta[j])]
        columns.append(B[:, j])
    columns += [B[:, j] ** 2 for j in range(len(dyn.human_joints))]
    columns.append((direction**2) @ dyn._joint_damping)
    values = np.stack(columns, axis=1)
    slopes = _spline_slopes(grid, values)
    cache = (np.ascontiguousarray(values.T), np.ascontiguousarray(slopes.T))
    dyn._basis_cache = cache
    return cache


def _passive_channels(dyn: BatchDynamics, params: BatchParameters):
    """Per-sample P(θ) [N·m] and D(θ) [N·m·s/rad] at the table's grid, as the serial table.

    At the grid points P = Σ_i B_i τ_i(q_i) with each sample's scaled, shifted elastic law
    and D = Σ_i d_i B_i² + Σ_j d_j B_j² (URDF), with the not-a-knot spline slopes of
    :class:`~twin.tabulated.TabulatedDynamics`: a sample runs on the table a serial twin
    with that sample's models would build (equal to round-off; :func:`_passive_basis`).
    They are given as weights on the basis functions; the compiled loop forms each
    sample's combination itself (on the thread that runs it), the Python loop with
    :func:`_sample_passive`.

    Returns:
        (weights (2·S, b), basis values (b, grid points), basis slopes (b, grid points)):
        weight row 2s is sample s's P, 2s + 1 its D.
    """
    basis_values, basis_slopes = _passive_basis(dyn)
    t = dyn.template(params)
    S, n_h = params.samples, len(dyn.human_joints)
    weights = np.zeros((S, 2, basis_values.shape[0]))  # (sample, P|D, basis)
    weights[:, 0, 0 : 3 * n_h : 3] = t.c
    weights[:, 0, 1 : 3 * n_h : 3] = -t.a
    weights[:, 0, 2 : 3 * n_h : 3] = t.kappa
    weights[:, 1, 3 * n_h : 4 * n_h] = params.joint_damping
    weights[:, 1, 4 * n_h] = 1.0
    return weights.reshape(2 * S, -1), basis_values, basis_slopes


def _sample_passive(passive, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``k``'s P and D grid values and slopes, (2, grid points) each (row 0: P).

    Σ_b w_b f_b over the basis functions in ascending b, as the compiled loop forms them
    (``combine`` in twin/tabulated_rk4.cpp).
    """
    weights, basis_values, basis_slopes = passive
    values = np.zeros((2, basis_values.shape[1]))
    slopes = np.zeros((2, basis_values.shape[1]))
    for row in range(2):
        for b, weight in enumerate(weights[2 * k + row]):
            if weight != 0.0:
                values[row] += weight * basis_values[b]
                slopes[row] += weight * basis_slopes[b]
    return values, slopes


def _hermite(y: np.ndarray, m: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """Ascending power coefficients (cells, 4) of the cubic Hermite cells (scipy's operations)."""
    slope = np.diff(y) / dx
    t = (m[:-1] + m[1:] - 2 * slope) / dx
    return np.stack([y[:-1], m[:-1], (slope - m[:-1]) / dx - t, t / dx], axis=1)


def _sample_stage(table: TabulatedDynamics, passive, k: int, row: np.ndarray):
    """A shallow copy of ``table`` carrying sample ``k``'s laws (the Python loop's model)."""
    clone = copy.copy(table)
    dyn = copy.copy(table.dynamics)
    dyn.friction = dataclasses.replace(dyn.friction, viscous=float(row[0]), coulomb=float(row[1]))
    if dyn.has_contact and not dyn.contact.rigid:  # a rigid hold has no k, c to replace
        dyn.contact = dataclasses.replace(
            cast(Any, dyn.contact), stiffness=float(row[2]), damping=float(row[3])
        )
    clone.dynamics = dyn
    values, slopes = _sample_passive(passive, k)
    dx = np.diff(np.asarray(table.grid, dtype=float))
    rhs = table._rhs_coefficients.copy()  # (cells, 4, channels)
    rhs[:, :, 3] = _hermite(values[0], slopes[0], dx)
    rhs[:, :, 4] = _hermite(values[1], slopes[1], dx)
    clone._rhs_coefficients = rhs
    clone._rhs_table = [tuple(cell.T.ravel().tolist()) for cell in rhs]
    clone._stage = clone._make_stage()
    return clone


def _python_sample(clone, profile, scale, times, theta, theta_dot, limits):
    """One sample through :func:`twin.integrator.integrate` → the row of the summary."""
    dyn = clone.dynamics
    contact, rigid = dyn.has_contact, dyn.has_contact and dyn.contact.rigid
    bounds = (-math.inf, math.inf) if clone.periodic else clone.theta_range

    def torque(t: float) -> float:
        return scale * profile(t) if scale != 1.0 else profile(t)

    result: Integration[None] = integrate(
        clone._stage,
        torque,
        times,
        theta,
        theta_dot,
        bounds,
        (OutOfTable,),
        breakpoints=list(profile.breakpoints()) if hasattr(profile, "breakpoints") else [],
        gap=clone.contact_gap if contact else None,
        rigid=rigid,
        slope=clone.contact_slope if rigid else None,
        inertia=clone.effective_inertia if rigid else None,
        tolerance=limits[0],
        max_substeps=limits[1],
        max_evaluations=limits[2],
    )
    grid_theta = np.asarray(result.crank_angle, dtype=float)
    grid_v = np.asarray(result.crank_velocity, dtype=float)
    extra = np.asarray(result.samples, dtype=float).reshape(-1, 3)
    path_theta = np.concatenate([grid_theta, extra[:, 1]])
    path_v = np.concatenate([grid_v, extra[:, 2]])
    force = 0.0
    if contact:
        channels = clone.rhs_channels(path_theta)
        if not rigid:
            depth, rate = channels[:, 5], channels[:, 6] * path_v
            force = float(
                np.max(
                    np.where(
                        depth > 0.0,
                        np.maximum(dyn.contact.stiffness * depth + dyn.contact.damping * rate, 0.0),
                        0.0,
                    )
                )
            )
        locked = np.asarray(result.locked, dtype=bool)
        if locked.any():
            held = grid_theta[locked]
            motor = np.array([torque(float(t)) for t in times[: len(locked)][locked]])
            free = np.array(
                [clone._stage(th, 0.0, m, False)[0] for th, m in zip(held, motor, strict=True)]
            )
            c = clone.rhs_channels(held)
            force = max(force, float(np.max(c[:, 0] * free / c[:, 6])))
    status = 1 if result.end_stop else 0
    return (
        grid_theta,
        grid_v,
        [
            status,
            len(grid_theta) - 1,
            result.stop_time if result.end_stop else math.nan,
            result.stop_theta if result.end_stop else math.nan,
            float(np.max(np.abs(path_v))),
            force,
            float(path_theta.min()),
            float(path_theta.max()),
            result.max_local_error,
            result.evaluations,
            result.substeps,
            0,
        ],
    )


def _range_extremes(nodes: np.ndarray, first: np.ndarray, last: np.ndarray):
    """Column minima and maxima of ``nodes[first_s : last_s + 1]`` per s, (S, m) each
    (±inf for an empty range), from a sparse table of the minima and maxima over the
    power-of-two windows: two windows cover any range (min and max are exact)."""
    levels_min, levels_max = [nodes], [nodes]
    while 2 ** len(levels_min) <= len(nodes):
        half = 2 ** (len(levels_min) - 1)
        levels_min.append(np.minimum(levels_min[-1][:-half], levels_min[-1][half:]))
        levels_max.append(np.maximum(levels_max[-1][:-half], levels_max[-1][half:]))
    empty = last < first
    length = np.where(empty, 1, last - first + 1)
    level = np.frexp(length)[1] - 1  # ⌊log2 length⌋, exact for integers
    start, end = np.where(empty, 0, first), np.where(empty, 0, last - 2**level + 1)
    big = np.empty((len(first), nodes.shape[1]))
    small = np.empty_like(big)
    for k in np.unique(level):
        rows = np.flatnonzero(level == k)
        big[rows] = np.minimum(levels_min[k][start[rows]], levels_min[k][end[rows]])
        small[rows] = np.maximum(levels_max[k][start[rows]], levels_max[k][end[rows]])
    big[empty], small[empty] = np.inf, -np.inf
    return big, small


def _joint_extremes(dyn: BatchDynamics, low: np.ndarray, high: np.ndarray):
    """Human joint angle extremes (S, n_h) over each sample's visited crank interval [rad].

    The path is continuous, so it visits every θ in [θ_min, θ_max]; the extremes of q_i(θ)
    there are taken at the table's nodes inside the interval and at its ends.
    """
    table = dyn.table
    ends = np.concatenate([low, high])
    q_ends = table.configuration(ends)[:, dyn._q_index]
    S = len(low)
    q_low, q_high = q_ends[:S], q_ends[S:]
    lowest, highest = np.minimum(q_low, q_high), np.maximum(q_low, q_high)
    grid = np.asarray(table.grid, dtype=float)
    if not dyn.period:
        nodes = table.configuration(grid)[:, dyn._q_index]  # (points, n_h)
        first = np.searchsorted(grid, low, side="left")  # the nodes with low ≤ θ_k ≤ high
        last = np.searchsorted(grid, high, side="right") - 1
        big, small = _range_extremes(nodes, first, last)
        return np.minimum(lowest, big), np.maximum(highest, small)
    step = grid[1] - grid[0]
    for k in range(S):  # a rotating crank: the nodes of every turn it covers
        first = math.ceil((low[k] - grid[0]) / step)
        last = math.floor((high[k] - grid[0]) / step)
        if last >= first:
            q = table.configuration(grid[0] + np.arange(first, last + 1) * step)[:, dyn._q_index]
            lowest[k] = np.minimum(lowest[k], q.min(axis=0))
            highest[k] = np.maximum(highest[k], q.max(axis=0))
    return lowest, highest


def simulate_batch(
    table: TabulatedDynamics,
    profile: Callable[[float], float],
    duration: float,
    params: BatchParameters,
    dt: float = 1e-3,
    theta0: float | np.ndarray = 0.0,
    theta_dot0: float | np.ndarray = 0.0,
    passive: Sequence | None = None,
    dynamics: BatchDynamics | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    max_substeps: int = MAX_SUBSTEPS,
    max_evaluations: int = MAX_EVALUATIONS,
    cancelled: Callable[[], bool] | None = None,
    workers: int | None = None,
) -> BatchTrajectory:
    """Integrate every sample of ``params`` under one motor-torque profile.

    Each sample runs the error-controlled loop of :func:`twin.simulate` (Dormand–Prince 5(4),
    sub-steps at profile breakpoints, contact events, the rigid hold, end stops) on the
    table a serial twin with that sample's models would build: the compiled loop for
    ramp–hold–release profiles and sequences, the Python loop otherwise.

    Args:
        table: The tabulated twin.
        profile: Motor torque [N·m] as a function of time [s] (``sample`` used if present).
        duration: Simulated time [s].
        params: The samples.
        dt: Output step [s] (the integrator sub-steps inside it as the tolerance needs).
        theta0: Initial crank angle [rad] (scalar or (S,)).
        theta_dot0: Initial crank velocity [rad/s] (scalar or (S,)).
        passive: Base passive models (default: the table's).
        dynamics: A prebuilt :class:`BatchDynamics` of this table (skips the set-up).
        tolerance: Local error per unit step [rad/s], as :func:`twin.simulate`.
        max_substeps: Work limit per output step, as :func:`twin.simulate`.
        max_evaluations: Work limit per sample, as :func:`twin.simulate`.
        cancelled: Asked before every block of :data:`CANCEL_BLOCK` samples; when it
            answers true the run stops with :class:`~twin.exceptions.Cancelled` (a service
            stops a check nobody waits for). The samples are independent, so the blocks
            give the same result as one call.
        workers: Threads of the compiled loop sharing the samples (default
            :func:`default_workers`; at most one per 4 samples). The result does not
            depend on it (each sample runs alone on its thread's copy of the table).

    Returns:
        The batch trajectory.

    Raises:
        SpecError: Bad arguments (the initial angle outside the table included).
        StartsInContact: A sample starts past the isometric hold pose.
        ToleranceNotMet: A sample cannot meet the tolerance within the work limit (the
            message names the sample).
        SimulationDiverged: A sample's state became non-finite.
        Cancelled: ``cancelled()`` answered true.
    """
    if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
        raise SpecError(f"duration must be a finite number > 0 s, got {duration!r}")
    if not (isinstance(dt, int | float) and 0 < dt <= 0.05):
        raise SpecError(f"dt must be in (0, 0.05] s, got {dt!r}")
    if not (isinstance(tolerance, int | float) and math.isfinite(tolerance) and tolerance > 0):
        raise SpecError(f"tolerance must be a finite number > 0 rad/s, got {tolerance!r}")
    dyn = dynamics if dynamics is not None else BatchDynamics(table, passive)
    S = params.samples
    theta = _column(theta0, S, "theta0")
    theta_dot = _column(theta_dot0, S, "theta_dot0")
    if not dyn.period and (np.any(theta < dyn.low - 1e-12) or np.any(theta > dyn.high + 1e-12)):
        raise SpecError(
            f"initial crank angle outside the table [{dyn.low:.4f}, {dyn.high:.4f}] rad"
        )
    steps = max(1, round(duration / dt))
    times = np.arange(steps + 1) * dt
    if hasattr(profile, "sample"):
        tau_full = np.asarray(profile.sample(times), dtype=float)
    else:
        tau_full = np.array([profile(float(t)) for t in times])
    if not np.all(np.isfinite(tau_full)):
        raise SpecError("the torque profile returned a non-finite value")
    contact = table.dynamics.contact if table.dynamics.has_contact else None
    if contact is not None:
        depth = dyn.channels(theta)[:, dyn._slices["depth"]]
        if np.any(depth > 1e-9):  # as simulate refuses a start inside the contact
            first = int(np.flatnonzero(depth > 1e-9)[0])
            what = "isometric hold (past the hold pose)" if contact.rigid else "elastic object"
            raise StartsInContact(
                float(theta[first]),
                float(getattr(contact, "crank_angle", math.nan)),
                float(depth[first]),
                what,
            )
    passive_channels = _passive_channels(dyn, params)
    rows = np.column_stack(
        [
            params.viscous,
            params.coulomb,
            params.contact_stiffness,
            params.contact_damping,
            params.torque_scale,
            theta,
            theta_dot,
        ]
    )
    breakpoints = list(profile.breakpoints()) if hasattr(profile, "breakpoints") else []
    compiled = TabulatedRK4.for_run(table, profile, dt, breakpoints, float(times[-1]))
    limits = (float(tolerance), int(max_substeps), int(max_evaluations))
    block = S if cancelled is None else CANCEL_BLOCK
    threads = _workers(workers, min(block, S))
    if compiled is not None and block >= S:
        angles, velocities, summary = compiled.batch(
            dt, steps, passive_channels, rows, *limits, workers=threads
        )
    elif compiled is not None:  # blocks of samples, written in place, asked between blocks
        angles, velocities = np.empty((S, steps + 1)), np.empty((S, steps + 1))
        summary = np.zeros((S, 12))
        weights, basis_values, basis_slopes = passive_channels
        for first in range(0, S, block):
            if cancelled is not None and cancelled():
                raise Cancelled(first, S)
            part = slice(first, min(S, first + block))
            compiled.batch(
                dt,
                steps,
                (weights[2 * part.start : 2 * part.stop], basis_values, basis_slopes),
                rows[part],
                *limits,
                out=(angles[part], velocities[part], summary[part]),
                workers=threads,
            )
    else:
        angles, velocities = np.empty((S, steps + 1)), np.empty((S, steps + 1))
        summary = np.zeros((S, 12))
        for k in range(S):
            if cancelled is not None and k % CANCEL_BLOCK == 0 and cancelled():
                raise Cancelled(k, S)
            try:
                grid_theta, grid_v, summary[k] = _python_sample(
                    _sample_stage(table, passive_channels, k, rows[k]),
                    profile,
                    float(rows[k, 4]),
                    times,
                    float(theta[k]),
                    float(theta_dot[k]),
                    limits,
                )
            except ToleranceNotMet as error:
                raise ToleranceNotMet(
                    error.tolerance, error.time, error.theta, f"batch sample {k}: {error.reason}"
                ) from error
            except FloatingPointError as error:
                raise SimulationDiverged(math.nan, f"batch sample {k}: {error}") from error
            count = len(grid_theta)
            angles[k, :count], velocities[k, :count] = grid_theta, grid_v
            angles[k, count:], velocities[k, count:] = grid_theta[-1], 0.0
    status = summary[:, 0].astype(int)
    for k in (int(index) for index in np.flatnonzero(status >= 2)):
        if status[k] == 2:
            raise SimulationDiverged(
                math.nan, f"batch sample {k}: non-finite crank state at t = {summary[k, 2]:.6f} s"
            )
        reason = {
            1: f"more than {max_substeps} sub-steps within the output step of {dt:g} s "
            "(max_substeps)",
            2: f"more than {max_evaluations} right-hand-side evaluations",
            3: f"the sub-step fell below {1e-10 * dt:.3g} s",
            4: "the model failed outside the tabulated range",
        }.get(int(summary[k, 11]), "the work limit was hit")
        raise ToleranceNotMet(
            tolerance, float(summary[k, 2]), float(summary[k, 3]), f"batch sample {k}: {reason}"
        )
    stop_time = np.where(status == 1, summary[:, 2], np.nan)
    joint_min, joint_max = _joint_extremes(dyn, summary[:, 6], summary[:, 7])
    return BatchTrajectory(
        time=times,
        crank_angle=angles.T,
        crank_velocity=velocities.T,
        motor_torque=tau_full,
        end_stop_time=stop_time,
        peak_speed=summary[:, 4].copy(),
        peak_fingertip_force=summary[:, 5].copy(),
        joint_min=joint_min,
        joint_max=joint_max,
        human_joints=list(dyn.human_joints),
        params=params,
        dynamics=dyn,
        max_local_error=summary[:, 8].copy(),
        evaluations=summary[:, 9].astype(int),
        compiled=compiled is not None,
    )
