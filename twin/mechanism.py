"""A closed-chain mechanism: a tree URDF plus its closure spec, and its loop closure.

The loops are opened in the URDF; each opened joint is a pair of auxiliary frames whose
origins must coincide, Φ(q) = 0 (design.md §2). :class:`Mechanism` solves Φ(q) = 0 for the
dependent joints at a given independent coordinate θ by Gauss-Newton with the analytic
constraint Jacobian A(q) = J_a − J_b (Pinocchio, LOCAL_WORLD_ALIGNED, translational rows),
and gives the admissible motion direction B(q) (A B = 0, B_θ = 1) and its exact derivative
dB/dθ from A (dB/dθ) = −Ȧ(q, B) B.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

from .exceptions import ClosureFailed, FrameNotFound, JointNotFound, SpecError
from .spec import ClosureSpec

__all__ = ["CLOSURE_TOLERANCE", "MAX_CONDITION", "Kinematics", "Mechanism"]

#: Acceptance threshold on the largest loop gap ‖p_a − p_b‖ [m].
CLOSURE_TOLERANCE = 1e-10
#: Largest cond(A_red) inside the reachable range: beyond it the chain is close to a dead
#: point (B and the transmitted forces blow up), so the range ends there.
MAX_CONDITION = 500.0

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_SWEEP_STEP = 0.02  # rad, continuation step of the reachable-range sweep
_LIMIT_SLACK = 1e-9  # rad, tolerance on joint limits


@dataclass(frozen=True)
class Kinematics:
    """Closed-chain first- and second-order kinematics at one crank angle.

    Attributes:
        theta: Crank angle [rad].
        q: Closed configuration (nq,).
        closure_residual: Largest loop gap [m].
        constraint_jacobian: A(q), stacked translational J_a − J_b, (3·n_loops, nv) [m/rad].
        motion_direction: B = dq/dθ, (nv,), with B[independent] = 1.
        motion_direction_derivative: dB/dθ, (nv,) [1/rad].
    """

    theta: float
    q: np.ndarray
    closure_residual: float
    constraint_jacobian: np.ndarray
    motion_direction: np.ndarray
    motion_direction_derivative: np.ndarray


class Mechanism:
    """A one-degree-of-freedom closed-chain mechanism built from a URDF and a closure spec.

    Args:
        model: Pinocchio model of the opened (tree) mechanism.
        spec: Which frames close which loops, and the independent joint.
        urdf_xml: The URDF text the model was built from (kept for viewers and ROS).
        name: A label for messages.
    """

    def __init__(
        self, model: pin.Model, spec: ClosureSpec, urdf_xml: str = "", name: str = "mechanism"
    ):
        self.model = model
        self.data = model.createData()
        self.spec = spec
        self.urdf_xml = urdf_xml
        self.name = name
        self.joint_names: list[str] = list(model.names)[1:]
        for joint in model.joints[1:]:
            if joint.nv != 1:
                raise SpecError(
                    f"joint {model.names[joint.id]!r} has {joint.nv} degrees of freedom; "
                    "only 1-DoF joints (revolute, continuous, prismatic) are supported"
                )
        self.independent_joint = spec.independent_joint
        self._theta_joint = self._joint(spec.independent_joint)
        self._theta_q = model.joints[self._theta_joint].idx_q
        self._theta_v = model.joints[self._theta_joint].idx_v
        self._theta_continuous = model.joints[self._theta_joint].nq == 2
        self.independent_index = self._theta_v
        self.dependent_indices = np.array([i for i in range(model.nv) if i != self._theta_v])
        self.loop_names = [loop.name for loop in spec.loops]
        self._pairs = [
            (self._frame(loop.frame_a), self._frame(loop.frame_b)) for loop in spec.loops
        ]
        self.contact_frame = spec.contact_frame
        self._contact_id = self._frame(spec.contact_frame) if spec.contact_frame else None
        self.human_joints = list(spec.human_joints)
        self.human_joint_indices = [
            model.joints[self._joint(name)].idx_v for name in spec.human_joints
        ]
        self._joint_velocity_index = {
            name: model.joints[self._joint(name)].idx_v for name in self.joint_names
        }
        self._bounded = [
            (
                model.names[j.id],
                j.idx_q,
                model.lowerPositionLimit[j.idx_q],
                model.upperPositionLimit[j.idx_q],
            )
            for j in model.joints[1:]
            if j.nq == 1
            and np.isfinite(model.lowerPositionLimit[j.idx_q])
            and np.isfinite(model.upperPositionLimit[j.idx_q])
            and model.upperPositionLimit[j.idx_q] > model.lowerPositionLimit[j.idx_q]
        ]
        self.n_loops = len(self._pairs)
        self._zero_velocity = np.zeros(model.nv)
        self._sweep: tuple[np.ndarray, np.ndarray] | None = None
        self._reachable: tuple[float, float] | None = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(cls, path: str | Path, closure: str | Path | None = None) -> Mechanism:
        """Load ``NAME.urdf`` and the ``NAME.closure.yaml`` beside it (or ``closure``).

        Raises:
            SpecError: A file is missing or malformed.
            FrameNotFound, JointNotFound: The spec names something the URDF lacks.
        """
        path = Path(path)
        if not path.is_file():
            raise SpecError(f"URDF {path} not found")
        closure_path = Path(closure) if closure else path.with_suffix(".closure.yaml")
        return cls.from_strings(
            path.read_text(), ClosureSpec.from_file(closure_path), name=path.stem
        )

    @classmethod
    def from_strings(
        cls, urdf_xml: str, closure: str | ClosureSpec, name: str = "mechanism"
    ) -> Mechanism:
        """Build from URDF text and closure-spec YAML text (or a :class:`ClosureSpec`)."""
        spec = closure if isinstance(closure, ClosureSpec) else ClosureSpec.from_yaml(closure)
        try:
            model = pin.buildModelFromXML(urdf_xml)
        except (RuntimeError, ValueError) as error:
            raise SpecError(f"URDF could not be parsed: {error}") from error
        return cls(model, spec, urdf_xml=urdf_xml, name=name)

    @classmethod
    def from_device(cls, geometry, name: str = "exo_finger") -> Mechanism:
        """Build the mechanism of a :class:`~twin.device.DeviceGeometry` (no files written)."""
        from .device import device_files

        urdf_xml, closure_yaml = device_files(geometry, name)
        return cls.from_strings(urdf_xml, closure_yaml, name=name)

    def _joint(self, name: str) -> int:
        if name not in self.joint_names:
            raise JointNotFound(name, self.joint_names)
        return self.model.getJointId(name)

    def _frame(self, name: str) -> int:
        names = [frame.name for frame in self.model.frames]
        if name not in names:
            raise FrameNotFound(name, dict.fromkeys(names))
        if self.model.existFrame(name, pin.FrameType.BODY):
            return self.model.getFrameId(name, pin.FrameType.BODY)
        return self.model.getFrameId(name)

    # ------------------------------------------------------------------ coordinates
    @property
    def nq(self) -> int:
        """Size of the configuration vector."""
        return self.model.nq

    @property
    def nv(self) -> int:
        """Size of the velocity vector (number of 1-DoF joints)."""
        return self.model.nv

    def velocity_index(self, joint: str) -> int:
        """Index of ``joint`` in velocity-sized vectors such as B."""
        if joint not in self._joint_velocity_index:
            raise JointNotFound(joint, self.joint_names)
        return self._joint_velocity_index[joint]

    def crank_angle(self, q: np.ndarray) -> float:
        """Independent coordinate θ of a configuration [rad]."""
        if self._theta_continuous:
            return math.atan2(q[self._theta_q + 1], q[self._theta_q])
        return float(q[self._theta_q])

    def _with_theta(self, q: np.ndarray, theta: float) -> np.ndarray:
        q = np.array(q, dtype=float)
        if self._theta_continuous:
            q[self._theta_q : self._theta_q + 2] = (math.cos(theta), math.sin(theta))
        else:
            q[self._theta_q] = theta
        return q

    def joint_angle(self, q: np.ndarray, joint: str) -> float:
        """Angle of a 1-DoF joint [rad] (or displacement [m] for a prismatic joint)."""
        j = self.model.joints[self._joint(joint)]
        if j.nq == 2:
            return math.atan2(q[j.idx_q + 1], q[j.idx_q])
        return float(q[j.idx_q])

    def joint_angles(self, q: np.ndarray) -> dict[str, float]:
        """Every joint's angle [rad], in :attr:`joint_names` order."""
        return {name: self.joint_angle(q, name) for name in self.joint_names}

    def neutral(self) -> np.ndarray:
        """The URDF's zero configuration (the reference pose)."""
        return pin.neutral(self.model)

    # ------------------------------------------------------------------ constraint
    def _gaps(self) -> np.ndarray:
        oMf = self.data.oMf
        return np.array([oMf[a].translation - oMf[b].translation for a, b in self._pairs])

    def constraint(self, q: np.ndarray) -> np.ndarray:
        """Φ(q): stacked loop gaps p_a − p_b in the world frame, (3·n_loops,) [m]."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return self._gaps().ravel()

    def closure_residual(self, q: np.ndarray) -> float:
        """Largest loop gap ‖p_a − p_b‖ over the loops [m]."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return float(np.sqrt((self._gaps() ** 2).sum(axis=1)).max())

    def _constraint_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        jac = np.empty((3 * self.n_loops, model.nv))
        for i, (a, b) in enumerate(self._pairs):
            jac[3 * i : 3 * i + 3] = (
                pin.getFrameJacobian(model, data, a, _LWA)[:3]
                - pin.getFrameJacobian(model, data, b, _LWA)[:3]
            )
        return self._gaps().ravel(), jac

    def constraint_jacobian(self, q: np.ndarray) -> np.ndarray:
        """A(q) = ∂Φ/∂q as stacked translational J_a − J_b, (3·n_loops, nv) [m/rad]."""
        return self._constraint_and_jacobian(q)[1]

    def constraint_jacobian_time_variation(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Ȧ(q, v): time derivative of A along the joint velocity v, (3·n_loops, nv)."""
        model, data = self.model, self.data
        pin.computeJointJacobiansTimeVariation(model, data, q, v)
        pin.updateFramePlacements(model, data)
        jac_dot = np.empty((3 * self.n_loops, model.nv))
        for i, (a, b) in enumerate(self._pairs):
            jac_dot[3 * i : 3 * i + 3] = (
                pin.getFrameJacobianTimeVariation(model, data, a, _LWA)[:3]
                - pin.getFrameJacobianTimeVariation(model, data, b, _LWA)[:3]
            )
        return jac_dot

    # ------------------------------------------------------------------ closure
    def _solve_dependent(self, jac: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Least-squares x with A[:, dep] x = rhs (redundant rows are expected).

        ``rhs`` may hold several right-hand sides as columns. Normal equations with a
        Cholesky factorisation (A_red has full column rank away from singularities; its
        condition number stays below ~150 over the nominal travel), SVD otherwise.
        """
        jac_dep = jac[:, self.dependent_indices]
        factor, info = lapack.dpotrf(jac_dep.T @ jac_dep)
        if info == 0:
            solution, info = lapack.dpotrs(factor, jac_dep.T @ rhs)
            if info == 0:
                return solution
        return np.linalg.lstsq(jac_dep, rhs, rcond=None)[0]

    def _newton(
        self, theta: float, q: np.ndarray, tolerance: float, max_iterations: int = 30
    ) -> tuple[np.ndarray, float, np.ndarray]:
        """Gauss-Newton on the dependent joints with backtracking; returns (q, residual, A).

        Iterates down to ``tolerance / 100`` (one cheap extra quadratic step) and accepts
        at ``tolerance`` if progress stalls before that.
        """
        q = self._with_theta(q, theta)
        phi, jac = self._constraint_and_jacobian(q)
        residual = float(np.sqrt((phi.reshape(-1, 3) ** 2).sum(axis=1)).max())
        step_v = np.zeros(self.model.nv)
        target = tolerance * 1e-2
        for _ in range(max_iterations):
            if residual <= target:
                return q, residual, jac
            step_v[self.dependent_indices] = self._solve_dependent(jac, -phi)
            scale = 1.0
            while True:
                q_try = pin.integrate(self.model, q, scale * step_v)
                phi_try, jac_try = self._constraint_and_jacobian(q_try)
                residual_try = float(np.sqrt((phi_try.reshape(-1, 3) ** 2).sum(axis=1)).max())
                if residual_try < residual or scale < 1e-3:
                    break
                scale *= 0.5
            if not residual_try < residual:
                break
            q, phi, jac, residual = q_try, phi_try, jac_try, residual_try
        if residual <= tolerance:
            return q, residual, jac
        raise ClosureFailed(theta, residual, self._reachable, "Gauss-Newton did not converge")

    def _trf(self, theta: float, q: np.ndarray) -> tuple[np.ndarray, float]:
        """The paper's closure: bounded trust-region-reflective least squares (scipy)."""
        from scipy.optimize import least_squares

        if self.model.nq != self.model.nv:
            raise SpecError("method='trf' supports only revolute/prismatic joints (nq == nv)")
        q = self._with_theta(q, theta)
        dep = self.dependent_indices
        lower = np.where(
            np.isfinite(self.model.lowerPositionLimit), self.model.lowerPositionLimit, -np.inf
        )[dep]
        upper = np.where(
            np.isfinite(self.model.upperPositionLimit), self.model.upperPositionLimit, np.inf
        )[dep]
        x0 = np.clip(q[dep], lower + 1e-12, upper - 1e-12)

        def residuals(x: np.ndarray) -> np.ndarray:
            q[dep] = x
            return self.constraint(q)

        result = least_squares(residuals, x0, bounds=(lower, upper), method="trf")
        q[dep] = result.x
        return q, self.closure_residual(q)

    def _check_limits(self, theta: float, q: np.ndarray, residual: float) -> None:
        for slot, (_, index, lower, upper) in enumerate(self._bounded):
            if not lower - _LIMIT_SLACK <= q[index] <= upper + _LIMIT_SLACK:
                raise self._limit_failure(theta, residual, slot, float(q[index]))

    def _limit_failure(
        self, theta: float, residual: float, slot: int, value: float
    ) -> ClosureFailed:
        """The error for bounded joint number ``slot`` at ``value`` [rad] outside its limits."""
        name, _, lower, upper = self._bounded[slot]
        return ClosureFailed(
            theta,
            residual,
            self._reachable,
            f"joint {name!r} would be at {value:.4f} rad, outside its limits "
            f"[{lower:.4f}, {upper:.4f}] rad",
        )

    def close(
        self,
        theta: float,
        q_guess: np.ndarray | None = None,
        method: str = "newton",
        tolerance: float = CLOSURE_TOLERANCE,
    ) -> np.ndarray:
        """Closed configuration q(θ) with Φ(q) = 0.

        Args:
            theta: Crank angle [rad].
            q_guess: Warm start (a nearby closed configuration). Without one, the solver
                starts from the assembly branch of the reference pose (continuation table).
            method: ``"newton"`` (ours) or ``"trf"`` (the paper's bounded scipy solver).
            tolerance: Acceptance threshold on the largest loop gap [m]; ``"trf"`` is accepted
                at ``max(tolerance, 1e-5)`` m, its practical floor.

        Returns:
            q (nq,) with :meth:`closure_residual` ≤ tolerance and every joint in its limits.

        Raises:
            ClosureFailed: No accepted solution (names θ, the residual and the reachable range).
        """
        theta = float(theta)
        if not math.isfinite(theta):
            raise ClosureFailed(theta, math.inf, self._reachable, "crank angle is not finite")
        if q_guess is None:
            q_guess = self._branch_guess(theta)
        if method == "newton":
            q, residual = self._continue_from(theta, np.asarray(q_guess, dtype=float), tolerance)
        elif method == "trf":
            q, residual = self._trf(theta, q_guess)
            if residual > max(tolerance, 1e-5):
                raise ClosureFailed(theta, residual, self._reachable, "TRF residual too large")
        else:
            raise ValueError(f"unknown closure method {method!r}; methods: ['newton', 'trf']")
        self._check_limits(theta, q, residual)
        return q

    def _continue_from(
        self, theta: float, q_guess: np.ndarray, tolerance: float
    ) -> tuple[np.ndarray, float]:
        """Newton from a guess, by continuation along B when the guess is far in θ.

        A plain Newton solve from a configuration several hundredths of a radian away can
        converge to another assembly branch; stepping at most one sweep step at a time with
        the tangent predictor q + B Δθ keeps the guess's branch.
        """
        start = self.crank_angle(q_guess)
        span = theta - start
        steps = max(1, math.ceil(abs(span) / _SWEEP_STEP - 1e-9))
        q = q_guess
        residual = math.inf
        for k in range(1, steps + 1):
            target = start + span * k / steps
            if steps > 1 or abs(span) > 1e-12:
                tangent = self.motion_direction(q) * (span / steps)
                q = pin.integrate(self.model, q, tangent)
            q, residual, _ = self._newton(target, q, tolerance)
        return q, residual

    def motion_direction(self, q: np.ndarray, jacobian: np.ndarray | None = None) -> np.ndarray:
        """B(q) = dq/dθ: the admissible velocity direction with A B = 0 and B_θ = 1, (nv,)."""
        jac = self.constraint_jacobian(q) if jacobian is None else jacobian
        direction = np.zeros(self.model.nv)
        direction[self._theta_v] = 1.0
        direction[self.dependent_indices] = self._solve_dependent(jac, -jac[:, self._theta_v])
        return direction

    def constraint_drift(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Ȧ(q, v) v: the loop gaps' second time derivative at zero joint acceleration.

        Computed as the difference of the frames' classical accelerations with q̈ = 0, which
        is exactly J̇ v per frame (cheaper than forming Ȧ), (3·n_loops,) [m/s²].
        """
        model, data = self.model, self.data
        pin.forwardKinematics(model, data, q, v, self._zero_velocity)
        drift = np.empty(3 * self.n_loops)
        for i, (a, b) in enumerate(self._pairs):
            drift[3 * i : 3 * i + 3] = (
                pin.getFrameClassicalAcceleration(model, data, a, _LWA).linear
                - pin.getFrameClassicalAcceleration(model, data, b, _LWA).linear
            )
        return drift

    def motion_direction_derivative(
        self, q: np.ndarray, direction: np.ndarray, jacobian: np.ndarray | None = None
    ) -> np.ndarray:
        """dB/dθ from A (dB/dθ) = −Ȧ(q, B) B (exact; no finite difference), (nv,) [1/rad]."""
        jac = self.constraint_jacobian(q) if jacobian is None else jacobian
        derivative = np.zeros(self.model.nv)
        derivative[self.dependent_indices] = self._solve_dependent(
            jac, -self.constraint_drift(q, direction)
        )
        return derivative

    def loop_multipliers(self, jacobian: np.ndarray, generalized_force: np.ndarray) -> np.ndarray:
        """Minimum-norm λ with Aᵀ λ = f, for f in the range of Aᵀ (i.e. Bᵀ f = 0).

        Only the dependent rows are solved, A_depᵀ λ = f_dep, as λ = A_dep N⁻¹ f_dep with
        the same normal matrix N = A_depᵀ A_dep as the closure; the crank row then holds
        because Bᵀ f = 0. (3·n_loops,).
        """
        jac_dep = jacobian[:, self.dependent_indices]
        factor, info = lapack.dpotrf(jac_dep.T @ jac_dep)
        if info == 0:
            solution, info = lapack.dpotrs(factor, generalized_force[self.dependent_indices])
            if info == 0:
                return jac_dep @ solution
        return np.linalg.lstsq(jacobian.T, generalized_force, rcond=None)[0]

    def kinematics(self, theta: float, q_guess: np.ndarray | None = None) -> Kinematics:
        """Close the chain at θ and return q, A, B and dB/dθ together (one closure)."""
        if q_guess is None:
            q_guess = self._branch_guess(theta)
        q, residual, jac = self._newton(float(theta), q_guess, CLOSURE_TOLERANCE)
        self._check_limits(theta, q, residual)
        direction = self.motion_direction(q, jac)
        derivative = self.motion_direction_derivative(q, direction, jac)
        return Kinematics(float(theta), q, residual, jac, direction, derivative)

    # ------------------------------------------------------------------ frames
    def frame_position(self, q: np.ndarray, frame: str) -> np.ndarray:
        """World position of a frame's origin [m]."""
        fid = self._frame(frame)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[fid].translation.copy()

    def frame_jacobian(self, q: np.ndarray, frame: str) -> np.ndarray:
        """Translational LOCAL_WORLD_ALIGNED Jacobian of a frame origin, (3, nv) [m/rad]."""
        fid = self._frame(frame)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        return pin.getFrameJacobian(self.model, self.data, fid, _LWA)[:3].copy()

    @property
    def contact_frame_id(self) -> int | None:
        """Pinocchio id of the contact frame, if the spec names one."""
        return self._contact_id

    @property
    def loop_frame_ids(self) -> list[tuple[int, int]]:
        """Pinocchio ids of every loop's (frame_a, frame_b)."""
        return list(self._pairs)

    # ------------------------------------------------------------------ reachable range
    def _admissible(self, theta: float, guess: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closed, within limits and well conditioned at θ, or :class:`ClosureFailed`."""
        q, residual, jac = self._newton(theta, guess, CLOSURE_TOLERANCE, 20)
        self._check_limits(theta, q, residual)
        condition = np.linalg.cond(jac[:, self.dependent_indices])
        if not condition <= MAX_CONDITION:
            raise ClosureFailed(
                theta,
                residual,
                None,
                f"near a singular configuration (cond(A_red) = {condition:.3g})",
            )
        return q, jac

    def _sweep_direction(self, q0: np.ndarray, theta0: float, sign: float, limit: float):
        thetas, configurations = [], []
        theta, q = theta0, q0
        direction = self.motion_direction(q0)
        while abs(theta - theta0) < limit:
            target = theta + sign * _SWEEP_STEP
            try:
                guess = pin.integrate(self.model, q, sign * _SWEEP_STEP * direction)
                q_next, jac = self._admissible(target, guess)
            except ClosureFailed:
                # bisect the boundary between theta (good) and target (bad)
                good, bad = theta, target
                while abs(bad - good) > 1e-6:
                    middle = 0.5 * (good + bad)
                    try:
                        q, _ = self._admissible(middle, q)
                        good = middle
                    except ClosureFailed:
                        bad = middle
                return thetas, configurations, good
            thetas.append(target)
            configurations.append(q_next)
            theta, q, direction = target, q_next, self.motion_direction(q_next, jac)
        return thetas, configurations, theta

    def _build_sweep(self) -> None:
        reference = self.neutral()
        theta0 = self.crank_angle(reference)
        q0, residual, _ = self._newton(theta0, reference, CLOSURE_TOLERANCE)
        self._check_limits(theta0, q0, residual)
        j = self.model.joints[self._theta_joint]
        lower = self.model.lowerPositionLimit[j.idx_q] if j.nq == 1 else -np.inf
        upper = self.model.upperPositionLimit[j.idx_q] if j.nq == 1 else np.inf
        span = 2.0 * math.pi
        down_limit = min(span, theta0 - lower) if np.isfinite(lower) else span
        up_limit = min(span, upper - theta0) if np.isfinite(upper) else span
        t_down, q_down, theta_min = self._sweep_direction(q0, theta0, -1.0, down_limit)
        t_up, q_up, theta_max = self._sweep_direction(q0, theta0, 1.0, up_limit)
        thetas = np.array([*t_down[::-1], theta0, *t_up])
        configurations = np.array([*q_down[::-1], q0, *q_up])
        self._sweep = (thetas, configurations)
        self._reachable = (float(theta_min), float(theta_max))

    def reachable_range(self) -> tuple[float, float]:
        """Crank interval [rad] reachable on the reference pose's assembly branch.

        Found by continuation from the reference pose in both directions until closure fails,
        a joint reaches its URDF limit or the chain nears a singularity (cond(A_red) above
        :data:`MAX_CONDITION`); boundaries bisected to 1e-6 rad; at most one crank turn each
        way.
        """
        if self._reachable is None:
            self._build_sweep()
        assert self._reachable is not None
        return self._reachable

    def _branch_guess(self, theta: float) -> np.ndarray:
        if self._sweep is None:
            self._build_sweep()
        assert self._sweep is not None and self._reachable is not None
        thetas, configurations = self._sweep
        low, high = self._reachable
        if not low - 1e-9 <= theta <= high + 1e-9:
            raise ClosureFailed(theta, math.nan, self._reachable, "outside the reachable range")
        index = int(np.argmin(np.abs(thetas - theta)))
        return configurations[index]

    def sample(self, thetas: Sequence[float]) -> np.ndarray:
        """Closed configurations on the reference branch at the given crank angles, (len, nq)."""
        return np.array([self.close(theta) for theta in thetas])
