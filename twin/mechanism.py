"""A closed-chain mechanism: a tree URDF plus its closure spec, and its loop closure.

The loops are opened in the URDF; each opened joint is a pair of auxiliary frames whose
origins must coincide, Φ(q) = 0 (docs/model/closure-spec.md). :class:`Mechanism` solves
Φ(q) = 0 for the dependent joints at a given independent coordinate θ by Gauss-Newton with
the analytic
constraint Jacobian A(q) = J_a − J_b (Pinocchio, LOCAL_WORLD_ALIGNED, translational rows),
and gives the admissible motion direction B(q) (A B = 0, B_θ = 1) and its exact derivative
dB/dθ from A (dB/dθ) = −Ȧ(q, B) B.

At load the chain is assembled from the URDF zero pose, or from an assembly guess
(``assembly: {reference_pose: …}`` in the closure spec, or ``Mechanism(..., reference=…)``):
when the guess is not closed, multi-start Gauss-Newton over crank angles and dependent-joint
starts inside the joint limits finds a closed, well-conditioned pose, the one nearest the
guess (which picks the assembly branch). Its mobility is checked there (one degree of
freedom). Revolute angles are wrapped modulo 2π before the joint-limit check. A crank that
turns fully round on a branch that repeats after one turn is periodic: the reachable range
is (−inf, inf) and the closure at any θ costs the same as within the first turn.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

from .exceptions import AssemblyFailed, ClosureFailed, FrameNotFound, JointNotFound, SpecError
from .spec import ClosureSpec
from .urdf_check import UrdfFacts, check_urdf

__all__ = ["CLOSURE_TOLERANCE", "MAX_CONDITION", "Kinematics", "Mechanism"]

#: A revolute joint whose URDF limits span at least this much [rad] turns freely (2π − 1e-4).
FULL_TURN_LIMIT = 2.0 * math.pi - 1e-4

#: Acceptance threshold on the largest loop gap ‖p_a − p_b‖ [m].
CLOSURE_TOLERANCE = 1e-10
#: Largest cond(A_red) inside the reachable range: beyond it the chain is close to a dead
#: point (B and the transmitted forces blow up), so the range ends there.
MAX_CONDITION = 500.0

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_SWEEP_STEP = 0.02  # rad, continuation step of the reachable-range sweep
_LIMIT_SLACK = 1e-9  # rad, tolerance on joint limits
_TWO_PI = 2.0 * math.pi
#: Crank offsets [rad] from the reference angle tried by the assembly, nearest first.
_ASSEMBLY_OFFSETS = (0.0, 0.05, -0.05, 0.15, -0.15, 0.4, -0.4, 0.8, -0.8, 1.6, -1.6, 3.0, -3.0)
_ASSEMBLY_STARTS = 24  # random dependent-joint starts per crank angle
#: Relative singular-value floor below which A(q) has lost rank (a structural extra DoF).
_RANK_TOLERANCE = 1e-9

Reference = Mapping[str, float] | np.ndarray | None


def _is_revolute(shortname: str) -> bool:
    """Whether a Pinocchio joint type is a rotation (its angle is periodic)."""
    return "Revolute" in shortname or shortname in (
        "JointModelRX",
        "JointModelRY",
        "JointModelRZ",
    )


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
        reference: Assembly guess: joint angles by name [rad, m for prismatic joints] (on top
            of the spec's ``assembly.reference_pose`` and the URDF zero pose) or a full
            configuration (nq,). The reference branch is the assembly nearest to it.
        facts: The checked URDF (:func:`~twin.urdf_check.check_urdf`); joints it reports
            unbounded get the range (−inf, inf). Checked from ``urdf_xml`` when omitted.

    Raises:
        AssemblyFailed: No closed pose within the limits was found (names each loop's gap).
        SpecError: The chain does not have exactly one degree of freedom at the reference
            pose (names the joints that move without the crank).
    """

    def __init__(
        self,
        model: pin.Model,
        spec: ClosureSpec,
        urdf_xml: str = "",
        name: str = "mechanism",
        reference: Reference = None,
        facts: UrdfFacts | None = None,
    ):
        model = pin.Model(model)  # limits and armature are set on our own copy
        if facts is None and urdf_xml:
            facts = check_urdf(urdf_xml)
        if facts is not None:
            for joint in model.joints[1:]:
                fact = facts.joints.get(model.names[joint.id])
                if fact is not None and not fact.bounded and fact.kind in ("revolute", "prismatic"):
                    model.lowerPositionLimit[joint.idx_q] = -np.inf
                    model.upperPositionLimit[joint.idx_q] = np.inf
        else:  # a model built elsewhere: urdfdom's [0, 0] for absent lower/upper
            for joint in model.joints[1:]:
                if joint.nq == 1 and (
                    model.lowerPositionLimit[joint.idx_q]
                    == model.upperPositionLimit[joint.idx_q]
                    == 0.0
                ):
                    model.lowerPositionLimit[joint.idx_q] = -np.inf
                    model.upperPositionLimit[joint.idx_q] = np.inf
        for joint in model.joints[1:]:
            # a revolute limit spanning a whole turn (published models write ±3.14159 for
            # "turns freely") does not bound the angle modulo 2π: with angles wrapped it would
            # only leave a sliver around ±π that a sweep cannot see, so it means unbounded
            kind = joint.shortname()
            prismatic = kind.startswith("JointModelP")
            if joint.nq == 1 and not prismatic:
                span = model.upperPositionLimit[joint.idx_q] - model.lowerPositionLimit[joint.idx_q]
                if np.isfinite(span) and span >= FULL_TURN_LIMIT:
                    model.lowerPositionLimit[joint.idx_q] = -np.inf
                    model.upperPositionLimit[joint.idx_q] = np.inf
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
        self.actuator = spec.actuator
        if spec.actuator is not None:
            model.armature[self._theta_v] += spec.actuator.reflected_inertia
        #: Joint viscous damping d_j [N·m·s/rad] from URDF ``<dynamics damping>`` (nv,).
        self.joint_damping = np.array(model.damping, dtype=float)
        #: Joint Coulomb friction f_j [N·m] from URDF ``<dynamics friction>`` (nv,).
        self.joint_friction = np.array(model.friction, dtype=float)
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
        revolute_q = {
            j.idx_q for j in model.joints[1:] if j.nq == 1 and _is_revolute(j.shortname())
        }
        #: Whether each bounded joint is revolute (its angle is wrapped modulo 2π).
        self._bounded_periodic = [index in revolute_q for _, index, _, _ in self._bounded]
        self._revolute_q = np.array(sorted(revolute_q), dtype=int)
        self.n_loops = len(self._pairs)
        self._zero_velocity = np.zeros(model.nv)
        self._sweep: tuple[np.ndarray, np.ndarray] | None = None
        self._reachable: tuple[float, float] | None = None
        #: Period of q(θ) [rad] for a fully rotating crank, else ``None``.
        self.period: float | None = None
        self._winding = np.zeros(model.nq)  # q(θ + 2π) − q(θ) on a periodic branch
        self._reference_guess = self._reference_configuration(reference)
        self._reference_q = self._assemble(self._reference_guess)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(
        cls, path: str | Path, closure: str | Path | None = None, reference: Reference = None
    ) -> Mechanism:
        """Load ``NAME.urdf`` and the ``NAME.closure.yaml`` beside it (or ``closure``).

        Args:
            path: The URDF file.
            closure: The closure spec file (default: beside the URDF).
            reference: Assembly guess (see :class:`Mechanism`).

        Raises:
            SpecError: A file is missing or malformed (names the link/joint and field).
            FrameNotFound, JointNotFound: The spec names something the URDF lacks.
            AssemblyFailed: The chain could not be assembled.
        """
        path = Path(path)
        if not path.is_file():
            raise SpecError(f"URDF {path} not found")
        closure_path = Path(closure) if closure else path.with_suffix(".closure.yaml")
        return cls.from_strings(
            path.read_text(),
            ClosureSpec.from_file(closure_path),
            name=path.stem,
            reference=reference,
        )

    @classmethod
    def from_strings(
        cls,
        urdf_xml: str,
        closure: str | ClosureSpec,
        name: str = "mechanism",
        reference: Reference = None,
    ) -> Mechanism:
        """Build from URDF text and closure-spec YAML text (or a :class:`ClosureSpec`).

        The URDF's numbers are checked first (:func:`~twin.urdf_check.check_urdf`): a value
        urdfdom would drop silently is a :class:`SpecError` naming the link and field.
        """
        spec = closure if isinstance(closure, ClosureSpec) else ClosureSpec.from_yaml(closure)
        facts = check_urdf(urdf_xml)
        try:
            model = pin.buildModelFromXML(urdf_xml)
        except (RuntimeError, ValueError) as error:
            raise SpecError(f"URDF could not be parsed: {error}") from error
        return cls(model, spec, urdf_xml=urdf_xml, name=name, reference=reference, facts=facts)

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

    def crank_angle(self, q: np.ndarray, near: float | None = None) -> float:
        """Independent coordinate θ of a configuration [rad].

        For a continuous crank (cos/sin coordinates) the angle is in (−π, π], or the
        representative nearest ``near`` [rad] when given.
        """
        if self._theta_continuous:
            angle = math.atan2(q[self._theta_q + 1], q[self._theta_q])
            if near is not None:
                angle += _TWO_PI * round((near - angle) / _TWO_PI)
            return angle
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
        """The URDF's zero configuration."""
        return pin.neutral(self.model)

    def reference(self) -> np.ndarray:
        """The assembled reference pose (closed, within limits), the start of every branch."""
        return self._reference_q.copy()

    @property
    def reference_angle(self) -> float:
        """Crank angle of the reference pose [rad]."""
        return self.crank_angle(self._reference_q)

    @property
    def fully_rotating(self) -> bool:
        """Whether the crank turns without end (periodic branch, range (−inf, inf))."""
        self.reachable_range()
        return self.period is not None

    # ------------------------------------------------------------------ assembly
    def _set_joint(self, q: np.ndarray, joint: str, value: float) -> None:
        j = self.model.joints[self._joint(joint)]
        if j.nq == 2:
            q[j.idx_q : j.idx_q + 2] = (math.cos(value), math.sin(value))
        else:
            q[j.idx_q] = value

    def _reference_configuration(self, reference: Reference) -> np.ndarray:
        q = self.neutral()
        if self.spec.assembly is not None:
            for joint, value in self.spec.assembly.reference_pose:
                self._set_joint(q, joint, value)
        if reference is None:
            return q
        if isinstance(reference, Mapping):
            for joint, value in reference.items():
                if not math.isfinite(float(value)):
                    raise SpecError(f"reference[{joint!r}] must be finite, got {value!r}")
                self._set_joint(q, joint, float(value))
            return q
        array = np.asarray(reference, dtype=float)
        if array.shape != (self.model.nq,) or not np.all(np.isfinite(array)):
            raise SpecError(
                f"reference must be a mapping joint → angle [rad] or {self.model.nq} finite "
                f"numbers (nq), got shape {array.shape}"
            )
        return array.copy()

    def _loop_gaps(self, q: np.ndarray) -> dict[str, float]:
        pin.framesForwardKinematics(self.model, self.data, q)
        gaps = np.sqrt((self._gaps() ** 2).sum(axis=1))
        return {name: float(gap) for name, gap in zip(self.loop_names, gaps, strict=True)}

    def _random_start(self, guess: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        q = guess.copy()
        for j in self.model.joints[1:]:
            if j.idx_v == self._theta_v:
                continue
            lower = self.model.lowerPositionLimit[j.idx_q] if j.nq == 1 else -math.pi
            upper = self.model.upperPositionLimit[j.idx_q] if j.nq == 1 else math.pi
            revolute = j.nq == 2 or _is_revolute(j.shortname())
            span = math.pi if revolute else 0.1
            low = lower if math.isfinite(lower) else (q[j.idx_q] if j.nq == 1 else 0) - span
            high = upper if math.isfinite(upper) else (q[j.idx_q] if j.nq == 1 else 0) + span
            value = rng.uniform(low, high)
            if j.nq == 2:
                q[j.idx_q : j.idx_q + 2] = (math.cos(value), math.sin(value))
            else:
                q[j.idx_q] = value
        return q

    def _assembly_angles(self, theta_ref: float) -> list[float]:
        j = self.model.joints[self._theta_joint]
        lower = self.model.lowerPositionLimit[j.idx_q] if j.nq == 1 else -np.inf
        upper = self.model.upperPositionLimit[j.idx_q] if j.nq == 1 else np.inf
        angles = []
        for offset in _ASSEMBLY_OFFSETS:
            theta = theta_ref + offset
            if lower - _LIMIT_SLACK <= theta <= upper + _LIMIT_SLACK:
                angles.append(theta)
        if math.isfinite(lower) and math.isfinite(upper):
            angles += [float(t) for t in np.linspace(lower, upper, 9)[1:-1]]
        return angles

    def _assemble(self, guess: np.ndarray) -> np.ndarray:
        """A closed, in-limit, well-conditioned pose: the guess itself if it closes, else the
        nearest one found by multi-start Gauss-Newton (see the module docstring)."""
        theta_ref = self.crank_angle(guess)
        rng = np.random.default_rng(20260)
        best_q, best_residual = guess, self.closure_residual(guess)
        reasons: set[str] = set()
        checked_mobility = False
        anchor = guess  # becomes the guess's own closed pose if only its conditioning fails
        for theta in self._assembly_angles(theta_ref):
            starts = [anchor] + [self._random_start(guess, rng) for _ in range(_ASSEMBLY_STARTS)]
            accepted = []
            for start in starts:
                q, residual, jac = self._gauss_newton(theta, start, CLOSURE_TOLERANCE, 60)
                if residual < best_residual:
                    best_q, best_residual = q, residual
                if residual > CLOSURE_TOLERANCE:
                    continue
                violation = self._limit_violation(q)
                if violation is not None:
                    reasons.add(violation)
                    continue
                if not checked_mobility:
                    self._check_mobility(theta, q, jac)
                    checked_mobility = True
                condition = np.linalg.cond(jac[:, self.dependent_indices])
                if not condition <= MAX_CONDITION:
                    reasons.add(f"near a singular configuration (cond(A_red) = {condition:.3g})")
                    if start is anchor:
                        anchor = q  # keep the guess's branch: step the crank off the dead point
                    continue
                accepted.append(q)
                if start is anchor:
                    return q  # the guess (or its branch) closes on its own: keep that branch
            if accepted:
                distances = [np.abs(pin.difference(self.model, guess, q)).max() for q in accepted]
                return accepted[int(np.argmin(distances))]
        gaps = self._loop_gaps(best_q)
        start_gaps = self._loop_gaps(guess)
        worst = max(gaps, key=gaps.__getitem__)
        loop = self.spec.loops[self.loop_names.index(worst)]
        text = ", ".join(f"{name!r} {gap:.3g} m" for name, gap in start_gaps.items())
        message = (
            f"could not assemble {self.name!r}: no closed pose within the joint limits was "
            f"found near the reference pose (loop gaps there: {text}). "
        )
        if best_residual > CLOSURE_TOLERANCE:
            message += (
                f"Best found: loop {worst!r} ({loop.frame_a} ↔ {loop.frame_b}) still open by "
                f"{gaps[worst]:.3g} m with joints "
                + ", ".join(f"{k} = {v:.3f}" for k, v in self._display_angles(best_q).items())
                + ". "
            )
        if reasons:
            message += "Closed poses were rejected: " + "; ".join(sorted(reasons)[:4]) + ". "
        message += (
            "Check the loop frames and link lengths, or give an approximate assembled pose "
            "in the closure spec (assembly: {reference_pose: {joint: angle_rad, ...}}) or as "
            "Mechanism(..., reference={joint: angle_rad})."
        )
        raise AssemblyFailed(message, gaps)

    def _display_angles(self, q: np.ndarray) -> dict[str, float]:
        """Joint angles for messages: revolute angles in (−π, π]."""
        angles = self.joint_angles(q)
        for j in self.model.joints[1:]:
            if j.nq == 2 or _is_revolute(j.shortname()):
                name = self.model.names[j.id]
                angles[name] = math.remainder(angles[name], _TWO_PI)
        return angles

    def _check_mobility(self, theta: float, q: np.ndarray, jac: np.ndarray) -> None:
        """SpecError unless A(q) leaves exactly one degree of freedom (checked at two poses:
        an isolated singular pose loses rank too, a structural extra freedom keeps it lost)."""
        dof, free = self._mobility(jac)
        if dof == 1:
            return
        for offset in (0.03, -0.03):
            try:
                _, residual, jac2 = self._gauss_newton(theta + offset, q, CLOSURE_TOLERANCE, 30)
            except (ClosureFailed, np.linalg.LinAlgError):
                continue
            if residual <= CLOSURE_TOLERANCE and self._mobility(jac2)[0] == 1:
                return  # an isolated singular pose, handled by the conditioning test
        if dof > 1:
            raise SpecError(
                f"this chain has {dof} degrees of freedom at the reference pose; exotwin "
                f"reduces to one (the crank {self.independent_joint!r}): joints "
                f"{free} move without the crank. Add the loop that constrains them to the "
                "closure spec, make them fixed joints, or put the loop frame off their axis."
            )
        raise SpecError(
            "this chain has 0 degrees of freedom at the reference pose: the loops lock the "
            f"crank {self.independent_joint!r} (check the loop frames and the joint axes)"
        )

    def _mobility(self, jac: np.ndarray) -> tuple[int, list[str]]:
        """(nv − rank A, names of the joints in the null space of A_dep)."""
        values = np.linalg.svd(jac, compute_uv=False)
        scale = max(float(values.max(initial=0.0)), 1e-300)
        rank = int((values > _RANK_TOLERANCE * scale).sum())
        jac_dep = jac[:, self.dependent_indices]
        _, dep_values, vt = np.linalg.svd(jac_dep)
        dep_rank = int((dep_values > _RANK_TOLERANCE * scale).sum())
        null = vt[dep_rank:]
        moving = np.abs(null).max(axis=0) > 1e-6 if len(null) else np.zeros(0, dtype=bool)
        names_by_v = {v: n for n, v in self._joint_velocity_index.items()}
        free = [names_by_v[int(self.dependent_indices[i])] for i in np.flatnonzero(moving)]
        return self.model.nv - rank, free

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
        q, residual, jac = self._gauss_newton(theta, q, tolerance, max_iterations)
        if residual <= tolerance:
            return q, residual, jac
        raise ClosureFailed(theta, residual, self._reachable, "Gauss-Newton did not converge")

    def _gauss_newton(
        self, theta: float, q: np.ndarray, tolerance: float, max_iterations: int
    ) -> tuple[np.ndarray, float, np.ndarray]:
        """:meth:`_newton` without the verdict: the best (q, residual, A) it reached."""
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
        return q, residual, jac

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

    def _wrap_into_limits(self, q: np.ndarray) -> int | None:
        """Wrap each bounded revolute angle modulo 2π into its limits (in place); the slot
        of the first joint that no representative brings inside, else ``None``."""
        for slot, (_, index, lower, upper) in enumerate(self._bounded):
            value = q[index]
            if lower - _LIMIT_SLACK <= value <= upper + _LIMIT_SLACK:
                continue
            if self._bounded_periodic[slot]:
                shifted = value - _TWO_PI * math.floor((value - lower) / _TWO_PI)
                if shifted > upper + _LIMIT_SLACK and shifted - _TWO_PI >= lower - _LIMIT_SLACK:
                    shifted -= _TWO_PI
                if lower - _LIMIT_SLACK <= shifted <= upper + _LIMIT_SLACK:
                    q[index] = shifted
                    continue
            return slot
        return None

    def _limit_violation(self, q: np.ndarray) -> str | None:
        slot = self._wrap_into_limits(q)
        if slot is None:
            return None
        name, _, lower, upper = self._bounded[slot]
        return f"joint {name!r} outside its limits [{lower:.4f}, {upper:.4f}]"

    def _check_limits(self, theta: float, q: np.ndarray, residual: float) -> None:
        """Wrap revolute angles into their limits (in place), or :class:`ClosureFailed`."""
        slot = self._wrap_into_limits(q)
        if slot is not None:
            raise self._limit_failure(theta, residual, slot, float(q[self._bounded[slot][1]]))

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
        start = self.crank_angle(q_guess, near=theta)
        span = theta - start
        if self.period is not None and abs(span) > math.pi:
            # on a periodic branch the guess's pose whole turns later is the same pose
            turns = round(span / self.period)
            q_guess = self.wind(q_guess, turns)
            start = self.crank_angle(q_guess, near=theta)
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
        thetas: list[float] = []
        configurations: list[np.ndarray] = []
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
        q0 = self._reference_q
        theta0 = self.crank_angle(q0)
        j = self.model.joints[self._theta_joint]
        lower = self.model.lowerPositionLimit[j.idx_q] if j.nq == 1 else -np.inf
        upper = self.model.upperPositionLimit[j.idx_q] if j.nq == 1 else np.inf
        span = _TWO_PI
        if not np.isfinite(lower) and not np.isfinite(upper):
            # an unbounded crank: one turn up; a branch that closes on itself is periodic
            t_up, q_up, theta_max = self._sweep_direction(q0, theta0, 1.0, span - 1e-9)
            if theta_max >= theta0 + span - 1e-6 and self._close_period(q0, theta0, q_up[-1]):
                self._sweep = (np.array([theta0, *t_up]), np.array([q0, *q_up]))
                self._reachable = (-math.inf, math.inf)
                return
        down_limit = min(span, theta0 - lower) if np.isfinite(lower) else span
        up_limit = min(span, upper - theta0) if np.isfinite(upper) else span
        t_down, q_down, theta_min = self._sweep_direction(q0, theta0, -1.0, down_limit)
        t_up, q_up, theta_max = self._sweep_direction(q0, theta0, 1.0, up_limit)
        thetas = np.array([*t_down[::-1], theta0, *t_up])
        configurations = np.array([*q_down[::-1], q0, *q_up])
        self._sweep = (thetas, configurations)
        self._reachable = (float(theta_min), float(theta_max))

    def _close_period(self, q0: np.ndarray, theta0: float, q_near: np.ndarray) -> bool:
        """Whether q(θ0 + 2π) on the swept branch is q0 (each revolute angle up to whole
        turns); if so record the period and each joint's turns per crank turn."""
        try:
            q_end, _, _ = self._newton(theta0 + _TWO_PI, q_near, CLOSURE_TOLERANCE)
        except ClosureFailed:
            return False
        difference = q_end - q0
        turns = np.zeros(self.model.nq)
        revolute = self._revolute_q
        turns[revolute] = np.round(difference[revolute] / _TWO_PI)
        if np.abs(difference - _TWO_PI * turns).max() > 1e-6:
            return False
        self.period = _TWO_PI
        self._winding = _TWO_PI * turns
        return True

    def _periodic_shift(self, theta: float) -> tuple[float, int]:
        """(θ reduced into the first turn [θ0, θ0 + 2π), number of whole turns)."""
        theta0 = self.reference_angle
        turns = math.floor((theta - theta0) / _TWO_PI)
        return theta - turns * _TWO_PI, turns

    def wind(self, q: np.ndarray, turns: int) -> np.ndarray:
        """The same pose ``turns`` crank turns later on a periodic branch (angles unwrapped)."""
        return q + turns * self._winding if turns else q

    def reachable_range(self) -> tuple[float, float]:
        """Crank interval [rad] reachable on the reference pose's assembly branch.

        Found by continuation from the reference pose in both directions until closure fails,
        a joint reaches its URDF limit or the chain nears a singularity (cond(A_red) above
        :data:`MAX_CONDITION`); boundaries bisected to 1e-6 rad; at most one crank turn each
        way. A crank without limits whose branch comes back to the reference pose after one
        turn turns fully round: the range is ``(-inf, inf)`` (:attr:`fully_rotating`,
        :attr:`period` = 2π).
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
        turns = 0
        if self.period is not None:
            theta, turns = self._periodic_shift(theta)
        index = min(
            max(round((theta - thetas[0]) / _SWEEP_STEP), 0), len(thetas) - 1
        )  # the sweep grid is uniform from its first angle
        if abs(thetas[index] - theta) > _SWEEP_STEP:
            index = int(np.argmin(np.abs(thetas - theta)))
        return self.wind(configurations[index], turns)

    def sample(self, thetas: Sequence[float]) -> np.ndarray:
        """Closed configurations on the reference branch at the given crank angles, (len, nq)."""
        return np.array([self.close(theta) for theta in thetas])
