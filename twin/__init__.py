"""exotwin's twin: closed-chain URDF in, constraint-consistent reduced 1-DoF dynamics out."""

from .contact import ContactModel, ElasticObject, FreeMotion, IsometricHold
from .device import DeviceGeometry, device_files, write_device
from .dynamics import ReducedDynamics, State, ThetaTerms
from .exceptions import (
    ClosureFailed,
    FrameNotFound,
    JointNotFound,
    SimulationDiverged,
    SpecError,
    StartsInContact,
    ToleranceNotMet,
    TwinError,
)
from .friction import CrankFriction
from .mechanism import CLOSURE_TOLERANCE, Kinematics, Mechanism
from .passive import (
    HEALTHY_INDEX,
    DoubleExponentialPassive,
    ExponentialPassive,
    PassiveJoint,
    healthy_index_passive,
)
from .profiles import ProfileSequence, RampHoldRelease, TorqueProfile
from .simulate import MAX_STEPS, Trajectory, simulate
from .spec import Actuator, Assembly, ClosureSpec, Loop
from .tabulated import OutOfTable, TabulatedDynamics

__all__ = [
    "CLOSURE_TOLERANCE",
    "HEALTHY_INDEX",
    "MAX_STEPS",
    "Actuator",
    "Assembly",
    "ClosureFailed",
    "ClosureSpec",
    "ContactModel",
    "CrankFriction",
    "DeviceGeometry",
    "DoubleExponentialPassive",
    "ElasticObject",
    "ExponentialPassive",
    "FrameNotFound",
    "FreeMotion",
    "IsometricHold",
    "JointNotFound",
    "Kinematics",
    "Loop",
    "Mechanism",
    "OutOfTable",
    "PassiveJoint",
    "ProfileSequence",
    "RampHoldRelease",
    "ReducedDynamics",
    "SimulationDiverged",
    "SpecError",
    "StartsInContact",
    "State",
    "TabulatedDynamics",
    "ThetaTerms",
    "ToleranceNotMet",
    "TorqueProfile",
    "Trajectory",
    "TwinError",
    "device_files",
    "healthy_index_passive",
    "simulate",
    "write_device",
]
