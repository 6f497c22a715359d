"""Vectorised RK4 over a batch of parameter samples on top of one tabulated twin.

Every θ-only term (I_eff, Γ, G, the human joint angles q_i(θ) and their motion directions
B_i(θ), the contact depth δ(θ) and dδ/dθ) is read from the table's own interpolants once,
re-expressed as per-cell cubic coefficients, and evaluated for all samples at once. The
per-sample parameters are the ones a patient and a session are uncertain about:

* per human joint: a stiffness scale s_i (dimensionless) and a rest-angle shift δ_i [rad]
  applied to the base passive model, τ_i = s_i τ_i⁰(q_i − δ_i) + d_i q̇_i, and the damping
  d_i [N·m·s/rad]; the passive torque is recomputed per sample from q_i(θ) and B_i(θ)
  (the table's baked P(θ) channel holds the nominal patient only);
* crank friction b [N·m·s/rad] and f_c [N·m] (the tanh scale ε is the table's);
* contact stiffness k [N/m] and damping c [N·s/m] (the geometry is the table's);
* a scale on the motor-torque profile (dimensionless), for sweeps over the peak torque.

The integrator is the classic RK4 of :func:`twin.simulate`, with steps split exactly at the
profile's breakpoints (common to all samples). Contact engagement is not split per sample
(the serial integrator locates each event by regula falsi): across an engagement step the
local error is O(Δt²) instead of O(Δt⁵). A sample that leaves the table (an end stop) is
frozen at its last state, like :func:`twin.simulate` ends its run there.

Unlike :func:`twin.simulate` this loop is not error controlled (issue 10 item 6 is open):
at Δt = 1 ms it agrees with the converged serial run to ~1e-9 rad in free motion and
~5e-5 rad through contact (tests/test_batch.py). The rigid isometric hold is modelled per
sample at the grid points: a sample that reaches the hold angle within a step locks there
(θ = θ_hold, θ̇ = 0), its force is the statics at the hold pose, and it releases at the
first grid point where that force would turn negative (lock and release to within one
step).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..contact import ContactModel
from ..exceptions import SpecError, StartsInContact
from ..friction import CrankFriction
from ..integrator import split_steps
from ..passive import DoubleExponentialPassive, ExponentialPassive, has_builtin_law
from ..tabulated import TabulatedDynamics

__all__ = ["BatchDynamics", "BatchParameters", "BatchTrajectory", "simulate_batch"]

#: Refusal of a subclassed law: the batch evaluates the built-in laws from per-sample
#: parameters, so it cannot honour another law.
_CUSTOM = (
    "the batch integrator evaluates only the built-in {what} law, not {name}'s own: "
    "run each sample with simulate(...) on the direct or tabulated model instead"
)

#: Interior points of a cell at which the interpolants are sampled to recover the cubics.
_NODES = np.array([0.125, 0.375, 0.625, 0.875])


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
        self._coefficients = self._recover(grid)
        n_h = len(self.human_joints)
        self._slices = {
            "inertia": 0,
            "gamma": 1,
            "gravity": 2,
            "q": slice(3, 3 + n_h),
            "B": slice(3 + n_h, 3 + 2 * n_h),
            "depth": 3 + 2 * n_h,
            "slope": 4 + 2 * n_h,
        }

    # ------------------------------------------------------------------ tables
    def _channels(self, theta: np.ndarray) -> np.ndarray:
        table = self.table
        rhs = table.rhs_channels(theta)
        q = table.configuration(theta)[:, self._q_index]
        B = table.motion_direction(theta)[:, self._v_index]
        parts = [rhs[:, :3], q, B]
        if self.has_contact:
            parts.append(rhs[:, 5:7])
        return np.concatenate(parts, axis=1)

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

    def channels(self, theta: np.ndarray) -> np.ndarray:
        """Interpolated channels at crank angles (n,) [rad] → (n, K) (θ clipped to the table).

        Columns: I_eff [kg·m²], Γ [kg·m²/rad], G [N·m], q_i [rad] per human joint, B_i per
        human joint, then (with contact) δ [m] and dδ/dθ [m/rad].
        """
        theta = np.clip(np.asarray(theta, dtype=float), self.low, self.high)
        index = ((theta - self.low) * (1.0 / self.step)).astype(np.intp)
        np.minimum(index, self.cells - 1, out=index)
        s = (theta - (self.low + index * self.step))[:, None]
        c0, c1, c2, c3 = self._coefficients
        out = c3.take(index, axis=0)
        out *= s
        out += c2.take(index, axis=0)
        out *= s
        out += c1.take(index, axis=0)
        out *= s
        out += c0.take(index, axis=0)
        return out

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
        force magnitude [N] or None, human joint angles (S, n_h) [rad]).
        """
        t = self.template(params)
        # joint-major layout (n_h, S): every row operation is on a contiguous sample vector
        a, c, kappa = (np.ascontiguousarray(x.T) for x in (t.a, t.c, t.kappa))
        neg_beta, gamma = -t.beta[:, None], t.gamma[:, None]
        damping = np.ascontiguousarray(params.joint_damping.T)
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

        def rhs(theta, theta_dot, torque):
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
            return -load, force, q.T

        return rhs

    def rest_angles(self, params: BatchParameters, points: int = 257) -> np.ndarray:
        """Stable rest crank angle at zero motor torque per sample (S,) [rad].

        θ̈(θ, 0, 0) is evaluated on ``points`` crank angles for every sample; the + to −
        sign change nearest the straight finger is refined by Newton steps (the straight finger,
        clipped to the table, when a sample has none).
        """
        rhs = self.make_rhs(params)
        S = params.samples
        grid = np.linspace(self.low, self.high, points)
        zero = np.zeros(S)
        acc = np.array([rhs(np.full(S, theta), zero, 0.0)[0] for theta in grid])  # (points, S)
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
        peak_speed: max |θ̇| over the run per sample (S,) [rad/s].
        peak_fingertip_force: max fingertip force per sample (S,) [N].
        joint_min: Smallest human joint angles per sample (S, n_h) [rad].
        joint_max: Largest human joint angles per sample (S, n_h) [rad].
        human_joints: Joint column names.
        params: The samples.
        dynamics: The batch model (for derived outputs).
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

    @property
    def samples(self) -> int:
        """Number of samples."""
        return self.crank_angle.shape[1]

    def outputs(self, steps: np.ndarray) -> dict[str, np.ndarray]:
        """Derived outputs at the step indices ``steps`` (n,), for every sample.

        Returns:
            ``joint_angles`` (n, S, n_h) [rad], ``fingertip_force`` (n, S) [N],
            ``cuff_forces`` (n, S, n_loops) [N] (magnitudes of the loop multipliers, as
            :meth:`twin.TabulatedDynamics.cuff_forces`) and ``crank_acceleration`` (n, S)
            [rad/s²].
        """
        steps = np.asarray(steps, dtype=int)
        dyn, table, params = self.dynamics, self.dynamics.table, self.params
        S, n_h, n_loops = self.samples, len(self.human_joints), table.mechanism.n_loops
        rhs = dyn.make_rhs(params)
        template = dyn.template(params)
        joints = np.empty((len(steps), S, n_h))
        tip = np.zeros((len(steps), S))
        cuffs = np.empty((len(steps), S, n_loops))
        accel = np.empty((len(steps), S))
        ones = np.ones(S)
        for row, n in enumerate(steps):
            theta = np.clip(self.crank_angle[n], dyn.low, dyn.high)
            theta_dot = self.crank_velocity[n]
            acc, force, q = rhs(theta, theta_dot, self.motor_torque[n])
            accel[row], joints[row] = acc, q
            B = table.motion_direction(theta)[:, dyn._v_index]
            taus = dyn.joint_torques(q, B * theta_dot[:, None], params, template)
            friction = params.viscous * theta_dot + params.coulomb * np.tanh(
                theta_dot / dyn.epsilon
            )
            motor = params.torque_scale * self.motor_torque[n]
            loads = [acc, theta_dot**2, ones, -(motor - friction)]
            loads += [taus[:, i] for i in range(n_h)]
            if force is not None:
                tip[row] = force
                _, gradient = table.dynamics.contact.penetration(table.fingertip_position(theta))
                loads += list((force[:, None] * gradient).T)
            weights = np.stack(loads, axis=-1)
            multipliers = np.einsum("smk,sk->sm", table.multiplier_operators(theta), weights)
            cuffs[row] = np.linalg.norm(multipliers.reshape(S, n_loops, 3), axis=-1)
        return {
            "joint_angles": joints,
            "fingertip_force": tip,
            "cuff_forces": cuffs,
            "crank_acceleration": accel,
        }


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
) -> BatchTrajectory:
    """Integrate every sample of ``params`` under one motor-torque profile.

    Args:
        table: The tabulated twin.
        profile: Motor torque [N·m] as a function of time [s] (``sample`` used if present).
        duration: Simulated time [s].
        params: The samples.
        dt: Step [s].
        theta0: Initial crank angle [rad] (scalar or (S,)).
        theta_dot0: Initial crank velocity [rad/s] (scalar or (S,)).
        passive: Base passive models (default: the table's).
        dynamics: A prebuilt :class:`BatchDynamics` of this table (skips the set-up).

    Returns:
        The batch trajectory.

    Raises:
        SpecError: Bad arguments (the initial angle outside the table included).
    """
    if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
        raise SpecError(f"duration must be a finite number > 0 s, got {duration!r}")
    if not (isinstance(dt, int | float) and 0 < dt <= 0.05):
        raise SpecError(f"dt must be in (0, 0.05] s, got {dt!r}")
    dyn = dynamics if dynamics is not None else BatchDynamics(table, passive)
    S = params.samples
    theta = _column(theta0, S, "theta0")
    theta_dot = _column(theta_dot0, S, "theta_dot0")
    if np.any(theta < dyn.low - 1e-12) or np.any(theta > dyn.high + 1e-12):
        raise SpecError(
            f"initial crank angle outside the table [{dyn.low:.4f}, {dyn.high:.4f}] rad"
        )
    steps = max(1, round(duration / dt))
    times = np.arange(steps + 1) * dt
    if hasattr(profile, "sample"):
        tau_full, tau_half = profile.sample(times), profile.sample(times[:-1] + 0.5 * dt)
    else:
        tau_full = np.array([profile(float(t)) for t in times])
        tau_half = np.array([profile(float(t) + 0.5 * dt) for t in times[:-1]])
    if not (np.all(np.isfinite(tau_full)) and np.all(np.isfinite(tau_half))):
        raise SpecError("the torque profile returned a non-finite value")
    splits = split_steps(
        profile.breakpoints() if hasattr(profile, "breakpoints") else [], dt, times[-1]
    )
    rhs = dyn.make_rhs(params)
    low, high = dyn.low - 1e-12, dyn.high + 1e-12
    contact = table.dynamics.contact  # FreeMotion (not rigid) without a contact
    rigid = table.dynamics.has_contact and contact.rigid
    hold = float(contact.crank_angle) if rigid else math.inf
    locked = np.zeros(S, dtype=bool)
    if rigid:
        if np.any(theta > hold + 1e-12):
            first = float(theta[theta > hold + 1e-12][0])
            raise StartsInContact(
                first,
                hold,
                float(contact.crank_depth(first)),
                "isometric hold (past the hold pose)",
            )
        hold_inertia, hold_slope = table.effective_inertia(hold), table.contact_slope(hold)

    angles = np.empty((steps + 1, S))
    velocities = np.empty((steps + 1, S))
    alive = np.ones(S, dtype=bool)
    stop_time = np.full(S, np.nan)
    a1, force, q = rhs(theta, theta_dot, tau_full[0])
    peak_speed = np.abs(theta_dot)
    peak_force = force.copy() if force is not None else np.zeros(S)

    def lock_and_release(theta, theta_dot, a_grid, motor_index):
        """The rigid hold at a grid point: lock arrivals, release pulls, statics force."""
        arrive = alive & ~locked & (theta >= hold)
        locked[arrive] = True
        theta = np.where(arrive, hold, theta)
        theta_dot = np.where(locked, 0.0, theta_dot)
        a_free = rhs(theta, np.zeros(S), tau_full[motor_index])[0]
        release = locked & ~arrive & (a_free < 0.0)
        locked[release] = False
        held = np.where(locked, hold_inertia * a_free / hold_slope, 0.0)
        np.maximum(peak_force, held, out=peak_force)
        return theta, theta_dot, np.where(locked, 0.0, np.where(release, a_free, a_grid))

    if rigid:
        theta, theta_dot, a1 = lock_and_release(theta, theta_dot, a1, 0)
    joint_min, joint_max = q.copy(), q.copy()
    angles[0], velocities[0] = theta, theta_dot
    half = 0.5 * dt

    def rk4(t, th, thd, h, a_start):
        tm = profile(t + 0.5 * h)
        v2 = thd + 0.5 * h * a_start
        t2 = th + 0.5 * h * thd
        a2 = rhs(t2, v2, tm)[0]
        v3 = thd + 0.5 * h * a2
        t3 = th + 0.5 * h * v2
        a3 = rhs(t3, v3, tm)[0]
        v4 = thd + h * a3
        t4 = th + h * v3
        a4 = rhs(t4, v4, profile(t + h))[0]
        out = (t2 < low) | (t2 > high) | (t3 < low) | (t3 > high) | (t4 < low) | (t4 > high)
        return (
            th + h * (thd + 2.0 * v2 + 2.0 * v3 + v4) / 6.0,
            thd + h * (a_start + 2.0 * a2 + 2.0 * a3 + a4) / 6.0,
            out,
        )

    for n in range(steps):
        if n in splits:
            th, thd, out = theta, theta_dot, np.zeros(S, dtype=bool)
            start, a_start = 0.0, a1
            for end in [*splits[n], dt]:
                h = end - start
                if h > 1e-15:
                    if start > 0.0:
                        a_start = rhs(th, thd, profile(n * dt + start))[0]
                    th, thd, bad = rk4(n * dt + start, th, thd, h, a_start)
                    out |= bad
                start = end
            theta_next, theta_dot_next = th, thd
        else:
            tau_mid = tau_half[n]
            v2 = theta_dot + half * a1
            t2 = theta + half * theta_dot
            a2 = rhs(t2, v2, tau_mid)[0]
            v3 = theta_dot + half * a2
            t3 = theta + half * v2
            a3 = rhs(t3, v3, tau_mid)[0]
            v4 = theta_dot + dt * a3
            t4 = theta + dt * v3
            a4 = rhs(t4, v4, tau_full[n + 1])[0]
            theta_next = theta + dt * (theta_dot + 2.0 * v2 + 2.0 * v3 + v4) / 6.0
            theta_dot_next = theta_dot + dt * (a1 + 2.0 * a2 + 2.0 * a3 + a4) / 6.0
            out = (t2 < low) | (t2 > high) | (t3 < low) | (t3 > high) | (t4 < low) | (t4 > high)
        out |= (theta_next < low) | (theta_next > high) | ~np.isfinite(theta_next)
        stopped = out & alive
        if stopped.any():
            alive &= ~stopped
            stop_time[stopped] = times[n]
        frozen = ~alive | locked
        if frozen.any():
            theta_next[frozen] = theta[frozen]
            theta_dot_next[frozen] = 0.0
        theta, theta_dot = theta_next, theta_dot_next
        a1, force, q = rhs(theta, theta_dot, tau_full[n + 1])
        if rigid:
            theta, theta_dot, a1 = lock_and_release(theta, theta_dot, a1, n + 1)
        angles[n + 1], velocities[n + 1] = theta, theta_dot
        np.maximum(peak_speed, np.abs(theta_dot), out=peak_speed)
        if force is not None:
            np.maximum(peak_force, force, out=peak_force)
        np.minimum(joint_min, q, out=joint_min)
        np.maximum(joint_max, q, out=joint_max)

    return BatchTrajectory(
        time=times,
        crank_angle=angles,
        crank_velocity=velocities,
        motor_torque=tau_full,
        end_stop_time=stop_time,
        peak_speed=peak_speed,
        peak_fingertip_force=peak_force,
        joint_min=joint_min,
        joint_max=joint_max,
        human_joints=list(dyn.human_joints),
        params=params,
        dynamics=dyn,
    )
