"""Database tables and API schemas of the planning service (users, plans, simulations, audit).

Layout after the full-stack FastAPI template: for each entity a ``*Base`` with the shared
fields, the ``table=True`` model, and ``*Create`` / ``*Update`` / ``*Public`` schemas.
Patients live in :mod:`patients` (their own store); tables here refer to them by id.

Units at this API: degrees, mm, N, N·m, s (converted to SI before anything enters ``twin``).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, ClassVar, Literal

import sqlalchemy as sa
from pydantic import BaseModel, ConfigDict, field_validator
from pydantic import Field as PField
from sqlalchemy import JSON, Column, Text
from sqlmodel import Field, SQLModel

__all__ = [
    "LIMITS",
    "ROLES",
    "AdminUserUpdate",
    "AuditLog",
    "AuditLogPublic",
    "AuthSession",
    "AuthSessionPublic",
    "ContactScenario",
    "ElasticContact",
    "FreeContact",
    "IsometricContact",
    "LiveOwner",
    "LoginAttempt",
    "LoginRequest",
    "Message",
    "PasswordReset",
    "Plan",
    "PlanCreate",
    "PlanPublic",
    "PlanUpdate",
    "PlansPublic",
    "Segment",
    "SessionInfo",
    "SessionStatus",
    "Simulation",
    "SimulationCreate",
    "SimulationPublic",
    "SimulationSummary",
    "SimulationsPublic",
    "Token",
    "User",
    "UserCreate",
    "UserPublic",
    "UserUpdate",
    "UsersPublic",
    "check_password_policy",
    "utcnow",
]

#: Hard bounds of the planning API (units in the key names). Exposed at
#: ``GET /api/v1/utils/limits`` and enforced with 422s naming the field.
LIMITS: dict[str, float] = {
    "peak_torque_nm_abs_max": 1.0,
    "segment_time_s_max": 30.0,
    "segments_max": 20,
    "repetitions_max": 50,
    "plan_duration_s_max": 120.0,
    "dt_s_min": 2.0e-4,
    "dt_s_max": 1.0e-2,
    "output_points_max": 4000,
    "object_size_mm_min": 5.0,
    "object_size_mm_max": 120.0,
    "stiffness_n_per_mm_min": 0.01,
    "stiffness_n_per_mm_max": 50.0,
    "crank_angle_deg_min": -30.0,
    "crank_angle_deg_max": 110.0,
    # samples × 1 ms steps of one uncertainty run (θ and θ̇ of every sample and step ≈ 100 MB):
    # a 20 s plan is checked over at most 300 samples
    "uncertainty_sample_steps_max": 6_000_000.0,
}


_TZ = sa.DateTime(timezone=True)


def utcnow() -> datetime:
    """Timezone-aware current UTC time."""
    return datetime.now(UTC)


class Message(BaseModel):
    """A plain message response."""

    message: str


# ---------------------------------------------------------------------------------------
# users and sessions


#: Roles of the role model (see README "Roles"): ``admin`` manages accounts, reads the
#: audit log and may archive/delete anything; ``therapist`` creates and changes patients,
#: plans and simulations (archives/deletes their own plans); ``readonly`` (e.g. a
#: supervisor) reads every patient, plan and simulation and changes nothing.
ROLES: tuple[str, ...] = ("admin", "therapist", "readonly")
Role = Literal["admin", "therapist", "readonly"]
#: Shortest password accepted, characters.
PASSWORD_MIN_LENGTH = 10
#: zxcvbn score (0–4) a password must reach.
PASSWORD_MIN_SCORE = 3


def check_password_policy(password: str, user_inputs: list[str] | None = None) -> str:
    """The password if it satisfies the policy, else ``ValueError`` saying what to change.

    Policy: at least :data:`PASSWORD_MIN_LENGTH` characters, not only spaces, no control
    characters, and a zxcvbn strength score ≥ :data:`PASSWORD_MIN_SCORE` (rejects common
    passwords, keyboard walks, repeats, the username).
    """
    if len(password) < PASSWORD_MIN_LENGTH:
        raise ValueError(
            f"password too short: {len(password)} characters, at least {PASSWORD_MIN_LENGTH}"
        )
    if not password.strip():
        raise ValueError("password must not be only spaces")
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in password):
        raise ValueError("password must not contain control characters")
    from zxcvbn import zxcvbn

    result = zxcvbn(password[:100], user_inputs=[u for u in (user_inputs or []) if u])
    if result["score"] < PASSWORD_MIN_SCORE:
        hint = result["feedback"].get("warning") or "too easy to guess"
        tips = " ".join(result["feedback"].get("suggestions") or [])
        raise ValueError(
            f"password too weak (strength {result['score']}/4, need {PASSWORD_MIN_SCORE}): "
            f"{hint}. {tips}".strip()
        )
    return password


class UserBase(SQLModel):
    """Fields shared by the user schemas."""

    username: str = Field(
        min_length=3,
        max_length=64,
        unique=True,
        index=True,
        schema_extra={"pattern": r"^[A-Za-z0-9_.@-]+$"},
    )
    full_name: str | None = Field(default=None, max_length=255)
    is_active: bool = True
    #: Kept for API compatibility: ``True`` exactly when ``role == "admin"``.
    is_superuser: bool = False
    role: str = Field(default="therapist", max_length=16)


class User(UserBase, table=True):
    """A clinician account (table ``app_user``)."""

    __tablename__: ClassVar[str] = "app_user"

    id: int | None = Field(default=None, primary_key=True)
    hashed_password: str
    created_at: datetime = Field(default_factory=utcnow, sa_type=_TZ)
    password_changed_at: datetime | None = Field(default=None, sa_type=_TZ)


class UserCreate(SQLModel):
    """Create a user. ``role`` defaults to ``admin`` when ``is_superuser`` else ``therapist``;
    the password must pass :func:`check_password_policy`."""

    model_config = ConfigDict(extra="forbid")  # type: ignore[assignment]

    username: str = PField(min_length=3, max_length=64, pattern=r"^[A-Za-z0-9_.@-]+$")
    full_name: str | None = PField(default=None, max_length=255)
    is_active: bool = True
    is_superuser: bool = False
    role: Role | None = None
    password: str = PField(min_length=1, max_length=128)

    @field_validator("password")
    @classmethod
    def _policy(cls, v: str) -> str:
        return check_password_policy(v)


class UserUpdate(SQLModel):
    """Partial update of your own account: full name; a new password needs the current one
    (``current_password``) and signs out every other session of the account."""

    model_config = ConfigDict(extra="forbid")  # type: ignore[assignment]

    full_name: str | None = PField(default=None, max_length=255)
    password: str | None = PField(default=None, min_length=1, max_length=128)
    current_password: str | None = PField(default=None, min_length=1, max_length=128)

    @field_validator("password")
    @classmethod
    def _policy(cls, v: str | None) -> str | None:
        return None if v is None else check_password_policy(v)


class AdminUserUpdate(BaseModel):
    """An admin's change to an account: role, active flag, full name.

    Deactivating signs the account out everywhere."""

    model_config = ConfigDict(extra="forbid", strict=True)

    role: Role | None = None
    is_active: bool | None = None
    full_name: str | None = PField(default=None, max_length=255)


class PasswordReset(BaseModel):
    """An admin sets a new password for an account (its sessions are revoked)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    new_password: str = PField(min_length=1, max_length=128)

    @field_validator("new_password")
    @classmethod
    def _policy(cls, v: str) -> str:
        return check_password_policy(v)


class UserPublic(UserBase):
    """A user as returned by the API (never the hash)."""

    id: int
    created_at: datetime
    password_changed_at: datetime | None = None


class UsersPublic(SQLModel):
    """A list of users."""

    data: list[UserPublic]
    count: int


class AuthSession(SQLModel, table=True):
    """A server-side sign-in session; only the SHA-256 of its token is stored."""

    __tablename__: ClassVar[str] = "auth_session"

    id: int | None = Field(default=None, primary_key=True)
    token_hash: str = Field(index=True, unique=True, max_length=64)
    csrf_token: str = Field(max_length=64)
    user_id: int = Field(foreign_key="app_user.id", index=True)
    created_at: datetime = Field(default_factory=utcnow, sa_type=_TZ)
    expires_at: datetime = Field(sa_type=_TZ)
    client_ip: str | None = Field(default=None, max_length=64)


class AuthSessionPublic(BaseModel):
    """A sign-in session of an account (never its token)."""

    id: int
    user_id: int
    created_at: datetime
    expires_at: datetime
    client_ip: str | None
    current: bool = False


class LoginAttempt(SQLModel, table=True):
    """One failed (or in-flight) sign-in, for the rate limit shared by every worker."""

    __tablename__: ClassVar[str] = "login_attempt"

    id: int | None = Field(default=None, primary_key=True)
    key: str = Field(max_length=200, index=True)
    at: datetime = Field(default_factory=utcnow, sa_type=_TZ, index=True)


class LoginRequest(BaseModel):
    """JSON sign-in body."""

    username: str = PField(min_length=1, max_length=64)
    password: str = PField(min_length=1, max_length=128)


class Token(BaseModel):
    """Result of a sign-in: bearer token (also set as HttpOnly cookie) and CSRF token."""

    access_token: str
    token_type: str = "bearer"
    expires_at: datetime
    csrf_token: str


class SessionInfo(BaseModel):
    """The current session: user, CSRF token to send on writes, expiry."""

    user: UserPublic
    csrf_token: str
    expires_at: datetime


class SessionStatus(BaseModel):
    """Whether the caller is signed in, and the session if so."""

    signed_in: bool
    session: SessionInfo | None = None


# ---------------------------------------------------------------------------------------
# plans

_T_MAX = LIMITS["segment_time_s_max"]


class Segment(BaseModel):
    """One ramp–hold–release segment of crank motor torque.

    Torque rises linearly from 0 to ``peak_torque_nm`` in ``ramp_up_s``, holds for
    ``hold_s``, returns to 0 in ``ramp_down_s`` and stays at 0 for ``rest_s``.
    Positive torque flexes the finger.
    """

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    peak_torque_nm: float = PField(
        ge=-LIMITS["peak_torque_nm_abs_max"],
        le=LIMITS["peak_torque_nm_abs_max"],
        description="Peak crank torque, N·m (positive flexes).",
    )
    ramp_up_s: float = PField(ge=0.0, le=_T_MAX, description="Ramp-up time, s.")
    hold_s: float = PField(ge=0.0, le=_T_MAX, description="Hold time, s.")
    ramp_down_s: float = PField(ge=0.0, le=_T_MAX, description="Ramp-down time, s.")
    rest_s: float = PField(default=0.0, ge=0.0, le=_T_MAX, description="Rest time, s.")

    @property
    def duration_s(self) -> float:
        """Segment length, s."""
        return self.ramp_up_s + self.hold_s + self.ramp_down_s + self.rest_s


class FreeContact(BaseModel):
    """No contact: the finger moves freely."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    kind: Literal["free"] = "free"


class ElasticContact(BaseModel):
    """An elastic object in the fingertip's path (e.g. a soft ball being grasped).

    The object is placed so that its surface touches the fingertip at
    ``contact_crank_angle_deg``, on the side the fingertip moves toward.
    """

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    kind: Literal["elastic"] = "elastic"
    size_mm: float = PField(
        ge=LIMITS["object_size_mm_min"],
        le=LIMITS["object_size_mm_max"],
        description="Object diameter, mm.",
    )
    stiffness_n_per_mm: float = PField(
        ge=LIMITS["stiffness_n_per_mm_min"],
        le=LIMITS["stiffness_n_per_mm_max"],
        description="Contact stiffness, N/mm.",
    )
    damping_n_s_per_mm: float = PField(
        default=0.01, ge=0.0, le=1.0, description="Contact damping, N·s/mm."
    )
    contact_crank_angle_deg: float = PField(
        default=30.0,
        ge=LIMITS["crank_angle_deg_min"],
        le=LIMITS["crank_angle_deg_max"],
        description="Crank angle at which the fingertip first touches the object, deg.",
    )


class IsometricContact(BaseModel):
    """Isometric hold: a rigid stop keeps the fingertip where it is at a crank angle.

    The hold is a rigid unilateral constraint (the crank locks on reaching the pose; forces
    from statics). ``stiffness_n_per_mm`` and ``damping_n_s_per_mm`` are kept so that plans
    stored with them still load; they are accepted and ignored.
    """

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
    kind: Literal["isometric"] = "isometric"
    crank_angle_deg: float = PField(
        default=20.0,
        ge=LIMITS["crank_angle_deg_min"],
        le=LIMITS["crank_angle_deg_max"],
        description="Crank angle of the held pose, deg.",
    )
    stiffness_n_per_mm: float = PField(
        default=20.0,
        ge=LIMITS["stiffness_n_per_mm_min"],
        le=LIMITS["stiffness_n_per_mm_max"],
        description="Accepted and ignored (kept so stored plans load): the hold is rigid, "
        "a locked crank with forces from statics, not a compliant wall. N/mm.",
    )
    damping_n_s_per_mm: float = PField(
        default=0.05,
        ge=0.0,
        le=1.0,
        description="Accepted and ignored (kept so stored plans load): the hold is rigid. N·s/mm.",
    )


ContactScenario = Annotated[
    FreeContact | ElasticContact | IsometricContact, PField(discriminator="kind")
]


def _check_segments(segments: list[Segment]) -> list[Segment]:
    if not any(s.duration_s > 0 for s in segments):
        raise ValueError("at least one segment must last longer than 0 s")
    return segments


class PlanBase(BaseModel):
    """Fields shared by the plan schemas."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    name: str = PField(min_length=1, max_length=120)
    segments: list[Segment] = PField(
        min_length=1, max_length=int(LIMITS["segments_max"]), description="Ordered segments."
    )
    repetitions: int = PField(
        default=1, ge=1, le=int(LIMITS["repetitions_max"]), description="Repeats of the list."
    )
    contact: ContactScenario = PField(default_factory=FreeContact)
    notes: str | None = PField(default=None, max_length=2000)

    @field_validator("segments")
    @classmethod
    def _segments(cls, v: list[Segment]) -> list[Segment]:
        return _check_segments(v)


class PlanCreate(PlanBase):
    """Create a plan (the total duration is checked against the plan-duration limit)."""


class PlanUpdate(BaseModel):
    """Update a plan; ``version`` must equal the stored one (else 409)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    version: int = PField(ge=1, le=2**31)
    name: str | None = PField(default=None, min_length=1, max_length=120)
    segments: list[Segment] | None = PField(
        default=None, min_length=1, max_length=int(LIMITS["segments_max"])
    )
    repetitions: int | None = PField(default=None, ge=1, le=int(LIMITS["repetitions_max"]))
    contact: ContactScenario | None = None
    notes: str | None = PField(default=None, max_length=2000)

    @field_validator("segments")
    @classmethod
    def _segments(cls, v: list[Segment] | None) -> list[Segment] | None:
        return None if v is None else _check_segments(v)


class Plan(SQLModel, table=True):
    """A stored plan (segments and contact as JSON, API units)."""

    __tablename__: ClassVar[str] = "plan"

    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(max_length=120)
    segments: list[dict[str, Any]] = Field(sa_column=Column(JSON, nullable=False))
    repetitions: int = 1
    contact: dict[str, Any] = Field(sa_column=Column(JSON, nullable=False))
    notes: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    version: int = 1
    owner_id: int = Field(foreign_key="app_user.id", index=True)
    created_at: datetime = Field(default_factory=utcnow, sa_type=_TZ)
    updated_at: datetime = Field(default_factory=utcnow, sa_type=_TZ)
    #: Set when archived (hidden from lists unless asked; restorable; deletable by its
    #: owner or an admin only once archived).
    archived_at: datetime | None = Field(default=None, sa_type=_TZ)


class PlanPublic(PlanBase):
    """A plan as returned by the API."""

    model_config = ConfigDict(extra="ignore", from_attributes=True)

    id: int
    version: int
    owner_id: int
    duration_s: float = PField(description="Total plan duration, s.")
    created_at: datetime
    updated_at: datetime
    archived_at: datetime | None = None


class PlansPublic(BaseModel):
    """A list of plans."""

    data: list[PlanPublic]
    count: int


# ---------------------------------------------------------------------------------------
# simulations


class SimulationCreate(BaseModel):
    """Simulate a stored plan for a patient (the patient's current version)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    patient_id: str = PField(min_length=1, max_length=64, description="Patient id.")
    plan_id: int = PField(ge=1, le=2**62)
    dt_s: float = PField(
        default=1.0e-3,
        ge=LIMITS["dt_s_min"],
        le=LIMITS["dt_s_max"],
        description="Integrator step, s.",
    )
    output_points: int = PField(
        default=1000,
        ge=10,
        le=int(LIMITS["output_points_max"]),
        description="Samples returned in the time series (decimated from the steps).",
    )
    initial_crank_angle_deg: float | None = PField(
        default=None,
        ge=LIMITS["crank_angle_deg_min"],
        le=LIMITS["crank_angle_deg_max"],
        description=(
            "Crank angle at t = 0, deg (0 = straight finger); null = the rest pose "
            "(where passive finger torques, gravity and contact balance at zero motor torque)."
        ),
    )


class Simulation(SQLModel, table=True):
    """A stored simulation result (the decimated series as JSON)."""

    __tablename__: ClassVar[str] = "simulation"

    id: int | None = Field(default=None, primary_key=True)
    patient_id: str = Field(index=True, max_length=64)
    patient_version: int
    plan_id: int = Field(foreign_key="plan.id", index=True)
    plan_version: int
    user_id: int = Field(foreign_key="app_user.id")
    dt_s: float
    duration_s: float
    compute_ms: float
    created_at: datetime = Field(default_factory=utcnow, sa_type=_TZ)
    summary: dict[str, Any] = Field(sa_column=Column(JSON, nullable=False))
    warnings: list[dict[str, Any]] = Field(sa_column=Column(JSON, nullable=False))
    result: dict[str, Any] = Field(sa_column=Column(JSON, nullable=False))


class SimulationSummary(BaseModel):
    """A simulation without its time series (for lists)."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    patient_id: str
    patient_version: int
    plan_id: int
    plan_version: int
    user_id: int
    dt_s: float
    duration_s: float
    compute_ms: float
    created_at: datetime
    summary: dict[str, Any]
    warnings: list[dict[str, Any]]


class SimulationPublic(SimulationSummary):
    """A simulation with its results.

    ``result`` holds: ``series`` (time_s, motor_torque_nm, crank_angle_deg,
    crank_velocity_deg_s, fingertip_force_n, cuff_force_n per cuff, joint angles in deg),
    ``force_angle_map`` (crank_angle_deg, fingertip_force_n, cuff_force_n,
    crank_velocity_deg_s), ``joint_ranges_deg`` (predicted min/max per human joint) and
    ``patient_rom_deg`` (the patient's allowed range per joint).
    """

    result: dict[str, Any]


class SimulationsPublic(BaseModel):
    """A list of simulations (no time series)."""

    data: list[SimulationSummary]
    count: int


# ---------------------------------------------------------------------------------------
# audit log


class AuditLog(SQLModel, table=True):
    """Who read or changed which patient (or plan/simulation of a patient) and when."""

    __tablename__: ClassVar[str] = "audit_log"

    id: int | None = Field(default=None, primary_key=True)
    at: datetime = Field(default_factory=utcnow, index=True, sa_type=_TZ)
    user_id: int | None = Field(default=None, index=True)
    username: str = Field(max_length=64)
    action: str = Field(max_length=32)
    patient_id: str | None = Field(default=None, index=True, max_length=64)
    detail: str | None = Field(default=None, max_length=500)
    client_ip: str | None = Field(default=None, max_length=64)


class AuditLogPublic(BaseModel):
    """An audit-log entry as returned to superusers."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    at: datetime
    user_id: int | None
    username: str
    action: str
    patient_id: str | None
    detail: str | None
    client_ip: str | None


class LiveOwner(SQLModel, table=True):
    """The server's one live-session slot, shared by every worker (table ``live_owner``,
    one row, ``slot = 1``): which worker runs the session (``owner``), its id, the patient,
    the owner's heartbeat, and the session's info + overlay (JSON) for the other workers'
    feeds. An owner whose heartbeat is older than ``app.live.feed.STALE_S`` has died."""

    __tablename__: ClassVar[str] = "live_owner"

    slot: int = Field(primary_key=True)
    owner: str | None = Field(default=None, max_length=200)
    session_id: int | None = None
    patient_id: str | None = Field(default=None, max_length=64)
    heartbeat_at: datetime | None = Field(default=None, sa_type=_TZ)
    session_json: str | None = Field(default=None, sa_column=Column(Text, nullable=True))
    next_id: int = 1
