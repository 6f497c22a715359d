"""Error-controlled integration, the rigid isometric hold and consistent end stops (issue 10).

Real Pinocchio on real URDFs throughout: the nominal device, patient-fitted devices built the
way the planning service builds them (patients.scaling via app.planning), and a hand-written
stiff crank-rocker whose effective inertia varies more than 10³× across its turn.
"""

from __future__ import annotations

import datetime
import math
from pathlib import Path

import _service_support as support
import numpy as np
import pinocchio as pin
import pytest

from app.planning import TwinInputError, rest_angle
from twin import (
    CrankFriction,
    ElasticObject,
    IsometricHold,
    Mechanism,
    ProfileSequence,
    RampHoldRelease,
    ReducedDynamics,
    SpecError,
    StartsInContact,
    ToleranceNotMet,
    TwinError,
    healthy_index_passive,
    simulate,
)
from twin.integrator import H_MAX

client, auth, settings = support.client, support.auth, support.settings

TEST_URDF = Path(__file__).resolve().parent / "urdf"
DEG = 180.0 / math.pi


# ---------------------------------------------------------------- patient-fitted devices
def _patient(hand_mm: float, mas: str):
    from patients.model import PatientCreate, PatientPublic

    data = PatientCreate(
        code="P001", side="right", finger="index", hand_length_mm=hand_mm, ashworth=mas
    )
    return PatientPublic(
        **data.model_dump(),
        id=f"p-{hand_mm}-{mas}",
        version=1,
        created_at=datetime.datetime(2026, 1, 1, tzinfo=datetime.UTC),
        changed_by="test",
        phalanx_lengths_used_mm=(40.0, 25.0, 20.0),
    )


@pytest.fixture(scope="module")
def planner(tmp_path_factory):
    from app.core.config import Settings
    from app.planning import Planner

    planner = Planner(Settings(data_dir=tmp_path_factory.mktemp("plan"), viewer_enabled=False))
    yield planner
    planner.close()


PLAN = [{"peak_torque_nm": 0.3, "ramp_up_s": 1.0, "hold_s": 2.0, "ramp_down_s": 1.0, "rest_s": 1.0}]
CONTACTS = {
    "free": {"kind": "free"},
    # above every fitted hand's rest pose (MAS 3 rests near 63°)
    "isometric": {"kind": "isometric", "crank_angle_deg": 75.0, "stiffness_n_per_mm": 20.0},
    # the stiffest object the API accepts
    "elastic": {
        "kind": "elastic",
        "contact_crank_angle_deg": 75.0,
        "stiffness_n_per_mm": 50.0,
        "damping_n_s_per_mm": 0.01,
        "size_mm": 30.0,
    },
}


@pytest.mark.parametrize("mas", ["0", "1", "2", "3"])
@pytest.mark.parametrize("hand_mm", [165, 190, 215])
def test_one_ms_agrees_with_a_fifth_of_it_for_every_contact(planner, hand_mm, mas):
    """Peak fingertip force, peak cuff force and peak speed at Δt = 1 ms within 2 % of 0.2 ms."""
    patient = _patient(hand_mm, mas)
    for kind, contact in CONTACTS.items():
        coarse, fine = (
            planner.simulate(patient, PLAN, 1, contact, dt, 200).summary for dt in (1e-3, 2e-4)
        )
        assert coarse["termination"] == fine["termination"], kind
        for key in ("peak_fingertip_force_n", "peak_cuff_force_n", "peak_crank_speed_deg_s"):
            a, b = coarse[key], fine[key]
            assert abs(a - b) <= 0.02 * max(abs(b), 1e-3), (kind, key, a, b)
        accuracy = coarse["accuracy"]
        # tolerance × largest sub-step (dense output: up to H_MAX output steps)
        assert accuracy["max_local_error_rad"] <= 1e-8 * H_MAX * 1e-3
        if accuracy["energy_balance_relative"] is not None:
            assert accuracy["energy_balance_relative"] <= 1e-6, kind
        if kind == "isometric" and coarse["peak_fingertip_force_n"] > 0.0:
            assert accuracy["impact_loss_J"] > 0.0  # the plastic impact on arrival


def _static_balance(dyn: ReducedDynamics, theta: float, motor_torque: float):
    """Fingertip force and cuff forces of a finger held still at θ, from statics alone.

    F = (τ_m − τ_pass(θ, 0) − G(θ) − τ_fric(0)) / (dδ/dθ); the cuff forces are the loop
    multipliers of the KKT system at q̇ = q̈ = 0 with that force on the fingertip.
    """
    terms = dyn.theta_terms(theta)
    mech = dyn.mechanism
    joint = dyn.human_joint_torques(terms.human_angles, terms.human_directions, 0.0)
    passive = float(terms.human_directions @ joint)
    normal = np.asarray(dyn.contact.normal)
    slope = float(normal @ terms.fingertip_lever)
    force = (motor_torque - passive - terms.gravity_torque - dyn.friction.torque(0.0)) / slope
    generalized = np.zeros(dyn.model.nv)
    generalized[mech.independent_index] = motor_torque - dyn.friction.torque(0.0)
    generalized[list(mech.human_joint_indices)] -= joint
    generalized -= terms.fingertip_jacobian.T @ (force * normal)
    zero = np.zeros(dyn.model.nv)
    rhs = pin.rnea(dyn.model, dyn.data, terms.q, zero, zero) - generalized
    cuffs = -mech.loop_multipliers(terms.constraint_jacobian, rhs).reshape(-1, 3)
    return force, cuffs


@pytest.mark.parametrize("mas", ["0", "3"])
def test_isometric_forces_are_the_static_torque_balance(planner, mas):
    fitted = planner.fitted(_patient(190, mas))
    table, _ = planner.tabulated(fitted, CONTACTS["isometric"])
    dyn = table.dynamics
    profile = ProfileSequence([RampHoldRelease(**_segment(PLAN[0]))])
    rest = rest_angle(table)  # the service's start pose
    for model in (table, dyn):
        run = simulate(model, profile, profile.duration, 1e-3, theta0=rest)
        held = np.flatnonzero(run.locked)
        assert len(held) > 1000, model  # locked through the hold
        assert np.all(run.crank_velocity[held] == 0.0)
        assert np.all(run.crank_acceleration[held] == 0.0)
        hold_angle = CONTACTS["isometric"]["crank_angle_deg"] / DEG
        assert np.abs(run.crank_angle[held] - hold_angle).max() <= 1e-9
        assert run.crank_angle.max() <= hold_angle + 1e-9  # rigid: never past the pose
        for i in held[:: max(1, len(held) // 15)]:
            force, cuffs = _static_balance(dyn, float(run.crank_angle[i]), run.motor_torque[i])
            assert abs(run.fingertip_force_norm[i] - force) <= 0.01 * abs(force) + 1e-9
            np.testing.assert_allclose(
                np.linalg.norm(run.cuff_forces[i], axis=1),
                np.linalg.norm(cuffs, axis=1),
                rtol=0.01,
                atol=1e-6,
            )
        # the lock releases when the statics force would turn negative
        release = held[-1] + 1
        if release < len(run):
            force, _ = _static_balance(dyn, hold_angle, run.motor_torque[release])
            assert force < 0.0 or run.crank_velocity[release] != 0.0


def _segment(segment: dict) -> dict:
    return {
        "peak_torque": segment["peak_torque_nm"],
        "ramp_up": segment["ramp_up_s"],
        "hold": segment["hold_s"],
        "ramp_down": segment["ramp_down_s"],
        "rest": segment["rest_s"],
    }


# ---------------------------------------------------------------- starting inside a contact
def test_a_start_past_the_hold_pose_is_refused(nominal_mechanism):
    dyn = ReducedDynamics(nominal_mechanism, contact=IsometricHold(20.0 / DEG))
    profile = RampHoldRelease(0.1, 0.2, 0.2, 0.2)
    for model in (dyn.tabulate(), dyn):
        with pytest.raises(StartsInContact, match=r"start crank angle 0\.3665 rad") as caught:
            simulate(model, profile, 0.8, theta0=21.0 / DEG)
        assert "0.3491 rad" in str(caught.value) and "theta0" in str(caught.value)
        assert isinstance(caught.value, SpecError)
    obj = ElasticObject.touching_at(nominal_mechanism, 0.5, radius=0.02, stiffness=5000.0)
    dyn = ReducedDynamics(nominal_mechanism, contact=obj)
    with pytest.raises(StartsInContact, match="inside the elastic object"):
        simulate(dyn.tabulate(), profile, 0.8, theta0=0.6)


def test_the_service_refuses_the_old_833_newton_case_in_the_therapists_words(planner):
    patient = _patient(190, "2")
    contact = {"kind": "isometric", "crank_angle_deg": 20.0, "stiffness_n_per_mm": 20.0}
    for dt in (1e-3, 2e-4):  # the same answer at both steps: no silently wrong number
        with pytest.raises(TwinInputError) as caught:
            planner.simulate(patient, PLAN, 1, contact, dt, 200)
        message = str(caught.value)
        assert caught.value.field == "contact.crank_angle_deg"
        assert "already past the hold pose at 20.0°" in message
        assert (
            "the finger rests at crank angle" in message and "choose a hold angle above" in message
        )
    # with the hold above the rest pose the same plan agrees at 1 ms and 0.2 ms
    contact = {**contact, "crank_angle_deg": 70.0}
    coarse, fine = (
        planner.simulate(patient, PLAN, 1, contact, dt, 200).summary for dt in (1e-3, 2e-4)
    )
    assert coarse["peak_fingertip_force_n"] == pytest.approx(fine["peak_fingertip_force_n"], 0.02)
    assert coarse["peak_cuff_force_n"] == pytest.approx(fine["peak_cuff_force_n"], rel=0.02)
    assert coarse["peak_fingertip_force_n"] < 50.0  # no penalty-wall blow-up


def test_the_api_answers_422_for_a_start_inside_the_hold(client, auth):
    api = "/api/v1"
    patient = client.post(
        f"{api}/patients/",
        json={"code": "P833", "side": "right", "hand_length_mm": 190, "ashworth": "2"},
        headers=auth,
    ).json()
    plan = {
        "name": "old 833 N case",
        "segments": [{**PLAN[0]}],
        "repetitions": 1,
        "contact": {"kind": "isometric", "crank_angle_deg": 20.0, "stiffness_n_per_mm": 20.0},
    }
    plan = client.post(f"{api}/plans/", json=plan, headers=auth).json()
    r = client.post(
        f"{api}/simulations/",
        json={"patient_id": patient["id"], "plan_id": plan["id"], "dt_s": 0.001},
        headers=auth,
    )
    assert r.status_code == 422, r.text
    detail = r.json()["detail"][0]
    assert detail["loc"][-1] == "crank_angle_deg" or "crank_angle_deg" in str(detail["loc"])
    assert "past the hold pose" in detail["msg"]


# ---------------------------------------------------------------- end stops in every mode
def test_direct_and_tabulated_stop_at_the_same_end_stop(nominal_mechanism):
    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(1e-3, 3e-3, 0.05),
        passive=healthy_index_passive(damping=5e-3),
    )
    table = dyn.tabulate()
    for torque in (3.0, -1.0):  # flexion and extension stops
        profile = RampHoldRelease(torque, 0.2, 1.0, 0.2)
        direct, tabulated = simulate(dyn, profile, 1.4), simulate(table, profile, 1.4)
        assert direct.termination == tabulated.termination
        assert "end stop" in direct.termination
        assert direct.end_stop_time == pytest.approx(tabulated.end_stop_time, abs=1e-5)
        boundary = table.theta_range[1] if torque > 0 else table.theta_range[0]
        assert abs(tabulated.end_stop_angle - boundary) <= 1e-8  # at the boundary
        assert abs(direct.end_stop_angle - boundary) <= 1e-5
        assert len(direct) == len(tabulated)


def test_starting_at_the_table_edge_never_leaks_out_of_table(nominal_mechanism):
    dyn = ReducedDynamics(nominal_mechanism, contact=IsometricHold(1.0))
    table = dyn.tabulate()
    low = table.theta_range[0]
    run = simulate(table, RampHoldRelease(-0.3, 0.1, 0.5, 0.1), 0.7, theta0=low + 1e-3)
    assert run.termination is not None and "extension end stop" in run.termination
    assert abs(run.end_stop_angle - low) <= 1e-8


# ---------------------------------------------------------------- stiff passages
@pytest.fixture(scope="module")
def stiff():
    mechanism = Mechanism.from_urdf(TEST_URDF / "stiff_fourbar.urdf")
    dyn = ReducedDynamics(mechanism, gravity=(0.0, -9.81, 0.0))
    return dyn, dyn.tabulate(points=4097)


def test_the_stiff_linkage_varies_its_inertia_a_thousandfold(stiff):
    _, table = stiff
    inertia = table.rhs_channels(table.grid)[:, 0]
    assert inertia.max() / inertia.min() >= 1e3


def test_stiff_passages_meet_the_tolerance_or_say_so(stiff):
    _, table = stiff
    profile = RampHoldRelease(0.02, 0.2, 1.0, 0.2)
    # the crank turns freely and speeds up each turn: by 0.5 s it passes the inertia dip
    # (I_eff 4e-8 kg·m²) at hundreds of rad/s; later the passage needs more sub-steps than
    # the work limit allows and the run is refused (checked below)
    run = simulate(table, profile, 0.5, 1e-3)
    reference = simulate(table, profile, 0.5, 1e-3, tolerance=1e-9)
    # never a mid-range "end stop": the run ends on the range boundary or not at all
    if run.termination is not None:
        assert min(abs(run.end_stop_angle - b) for b in table.theta_range) <= 1e-8
        assert run.end_stop_time == pytest.approx(reference.end_stop_time, abs=1e-6)
    assert len(run) == len(reference)
    assert np.abs(run.crank_angle - reference.crank_angle).max() <= 1e-6
    assert run.energy_balance_residual <= 1e-6 * run.peak_kinetic_energy
    # a tolerance below round-off cannot be met: a typed error that names it
    with pytest.raises(ToleranceNotMet, match=r"tolerance=1e-13 rad per second") as caught:
        simulate(table, profile, 1.4, 1e-3, tolerance=1e-13)
    assert "not an end stop" in str(caught.value) and isinstance(caught.value, TwinError)
    assert 0.0 <= caught.value.time < 1.4
    # the work limit is honoured and reported the same way
    with pytest.raises(ToleranceNotMet, match="max_substeps"):
        simulate(table, profile, 1.4, 1e-3, max_substeps=3)
    # a run-away crank (no friction, 20 mN·m for 1.2 s) is refused in words, in both modes,
    # at the same place — never a mid-range end stop
    with pytest.raises(ToleranceNotMet, match="not an end stop") as tabulated_error:
        simulate(table, profile, 1.4, 1e-3)
    assert 0.5 < tabulated_error.value.time < 1.4


def test_stiff_passage_in_direct_mode(stiff):
    dyn, table = stiff
    profile = RampHoldRelease(0.02, 0.01, 0.2, 0.01)
    # start just before a dead point: I_eff falls ~10³× within the first 0.1 rad
    direct = simulate(dyn, profile, 0.06, 1e-3, theta0=2.1)
    tabulated = simulate(table, profile, 0.06, 1e-3, theta0=2.1)
    assert direct.termination is None and tabulated.termination is None
    assert np.abs(direct.crank_angle - tabulated.crank_angle).max() <= 1e-5  # table accuracy
    assert direct.energy_balance_residual <= 1e-6 * direct.peak_kinetic_energy
    assert direct.max_local_error <= 1e-8 * 1e-3


# ---------------------------------------------------------------- accuracy evidence
def test_the_energy_balance_closes_and_is_reported(nominal_mechanism):
    obj = ElasticObject.touching_at(nominal_mechanism, 0.9, radius=0.02, stiffness=2500.0)
    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(1e-3, 2e-3),
        passive=healthy_index_passive(damping=5e-3),
        contact=obj,
    )
    profile = RampHoldRelease(0.3, 0.3, 0.5, 0.2)
    for model in (dyn.tabulate(), dyn):
        run = simulate(model, profile, 1.2, 1e-3)
        assert run.peak_kinetic_energy > 1e-4
        assert run.energy_balance_residual <= 1e-8 * run.peak_kinetic_energy
        assert run.work < 0.0  # friction, damping and the object dissipate
        payload = run.to_dict()["accuracy"]
        assert payload["energy_balance_residual_J"] == run.energy_balance_residual
        assert payload["max_local_error_rad"] == run.max_local_error > 0.0
    # a broken integrator would show: the balance is not an identity
    broken = simulate(dyn.tabulate(), profile, 1.2, 1e-3, tolerance=1e-2)
    assert broken.energy_balance_residual > 10 * run.energy_balance_residual


def test_bad_tolerances_are_refused(nominal_mechanism):
    dyn = ReducedDynamics(nominal_mechanism)
    for bad in (0.0, -1e-8, float("nan")):
        with pytest.raises(SpecError, match="tolerance"):
            simulate(dyn, RampHoldRelease(0.1, 0.1, 0.1, 0.1), 0.1, tolerance=bad)
    with pytest.raises(SpecError, match="max_substeps"):
        simulate(dyn, RampHoldRelease(0.1, 0.1, 0.1, 0.1), 0.1, max_substeps=0)


def test_the_batch_holds_the_rigid_hold_like_simulate(nominal_mechanism):
    from twin.analysis.batch import BatchParameters, simulate_batch

    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(1e-3, 2e-3),
        passive=healthy_index_passive(damping=5e-3),
        contact=IsometricHold(0.7),
    )
    table = dyn.tabulate()
    profile = ProfileSequence(
        [RampHoldRelease(0.25, 0.3, 0.5, 0.3, rest=0.2), RampHoldRelease(-0.08, 0.2, 0.2, 0.2)]
    )
    serial = simulate(table, profile, profile.duration)
    params = BatchParameters.nominal(table, 2).replace(torque_scale=[1.0, 0.5])
    run = simulate_batch(table, profile, profile.duration, params)
    assert serial.locked.any()
    steps = len(serial.time)  # the serial run may end at an end stop; compare up to there
    # the same loop (lock located as an event, release on τ_m(t)): the serial states
    np.testing.assert_allclose(run.crank_angle[:steps, 0], serial.crank_angle, atol=1e-11)
    np.testing.assert_allclose(run.crank_velocity[:steps, 0], serial.crank_velocity, atol=1e-9)
    held = (run.crank_velocity[:steps, 0] == 0.0) & (run.crank_angle[:steps, 0] >= 0.7 - 1e-9)
    assert np.array_equal(held, serial.locked)
    if serial.termination is not None:  # and the batch stops at the same end stop
        assert run.end_stop_time[0] == pytest.approx(serial.end_stop_time, abs=1e-12)
    # the held force is statics at the hold pose: the same peak, and half the torque less
    assert run.peak_fingertip_force[0] == pytest.approx(serial.peak_fingertip_force, rel=1e-9)
    assert run.peak_fingertip_force[1] < run.peak_fingertip_force[0]
    tip = run.outputs(np.arange(steps))["fingertip_force"][:, 0]
    np.testing.assert_allclose(tip, serial.fingertip_force_norm, rtol=1e-7, atol=1e-9)
    assert run.crank_angle.max() <= 0.7 + 1e-9  # never through the hold


# ---------------------------------------------------------------- release on the stop
#: Sample 253 of ``prior_samples(table, 300, seed=1)`` around bench/bench_analysis.py's
#: healthy passive models (stiffness scales per joint, a common rest shift, friction): with
#: ``IsometricHold(0.9)`` and the bench's 5 s plan it failed with "more than 20000 sub-steps"
#: at t = 3.36 s — the lock released on τ_m(t) with the crank on the stop, its tabulated gap
#: +2.7e-20 m of rounding, and the lock test re-locked it where it stood, again and again.
_SAMPLE_253 = {
    "scale": (1.0663315, 0.82194236, 0.85906358),
    "shift_deg": math.degrees(-0.22381661),
    "friction": (0.00115206, 0.00322578),
}
_BENCH_PASSIVE = {
    "mcp": (1.01, 0.05, 3.39, 0.05, 70.96, 13.68),
    "pip": (0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31),
    "dip": (0.3496, 0.05, 1.17345, 0.05, 29.30, 16.31),
}


class _PlainProfile:
    """A plan as a plain callable with breakpoints: the batch runs it in the Python loop."""

    def __init__(self, profile):
        self.profile = profile
        self.duration = profile.duration

    def __call__(self, time: float) -> float:
        return self.profile(time)

    def breakpoints(self):
        return self.profile.breakpoints()


def test_a_hold_released_on_the_stop_runs_on_and_its_forces_are_statics(nominal_mechanism):
    from twin import DoubleExponentialPassive
    from twin.analysis.batch import BatchParameters, simulate_batch
    from twin.analysis.inverse import rest_crank_angle

    hold = 0.9
    shift = _SAMPLE_253["shift_deg"]
    passive = [
        DoubleExponentialPassive.from_published(j, A * s, B, C * s, D, E + shift, F + shift, 5e-3)
        for (j, (A, B, C, D, E, F)), s in zip(
            _BENCH_PASSIVE.items(), _SAMPLE_253["scale"], strict=True
        )
    ]
    dyn = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(*_SAMPLE_253["friction"], 0.05),
        passive=passive,
        contact=IsometricHold(hold),
    )
    table = dyn.tabulate((-0.44, 1.84))
    plan = RampHoldRelease(0.06, 1.0, 2.0, 1.0, rest=1.0)
    rest = rest_crank_angle(table)
    assert rest < hold - 0.2  # the rest pose is well outside the hold: a plain situation
    # statics at the hold: F(t) = (τ_m(t) − τ_pass − G − τ_fric(0)) / (dδ/dθ); τ_m falls
    # linearly from 0.06 N·m at 3 s to 0 at 4 s, so the lock releases where it reaches
    # τ_pass + G (by hand: t_r = 4 s − (τ_pass + G) / 0.06 N·m/s)
    terms = dyn.theta_terms(hold)
    joint = dyn.human_joint_torques(terms.human_angles, terms.human_directions, 0.0)
    balance = float(terms.human_directions @ joint) + terms.gravity_torque
    assert dyn.friction.torque(0.0) == 0.0
    release = 4.0 - balance / 0.06
    assert 3.3 < release < 3.4  # the failing sample released at ≈ 3.36 s
    serial = {}
    for name, model in (("tabulated", table), ("direct", dyn)):
        run = simulate(model, plan, plan.duration, theta0=rest)
        assert run.termination is None, name
        held = np.flatnonzero(run.locked)
        assert len(held) > 1500, name  # locked from the arrival through the hold
        assert np.abs(run.crank_angle[held] - hold).max() <= 1e-9, name
        assert np.all(run.crank_velocity[held] == 0.0), name
        # released once, at the statics root, and gone: the crank leaves the stop
        assert np.all(np.diff(held) == 1), name
        assert run.time[held[-1]] <= release < run.time[held[-1] + 1], name
        assert run.crank_angle[-1] < hold - 0.05, name
        assert run.crank_angle.max() <= hold + 1e-9, name
        for i in held[::100]:
            force = (run.motor_torque[i] - balance) / float(
                np.asarray(dyn.contact.normal) @ dyn.theta_terms(hold).fingertip_lever
            )
            assert abs(run.fingertip_force_norm[i] - force) <= 0.01 * abs(force) + 1e-9, name
        serial[name] = run
    assert np.abs(serial["direct"].crank_angle - serial["tabulated"].crank_angle).max() < 1e-4
    # in a batch: the compiled loop and the Python loop run it, as the serial twin does
    params = BatchParameters.nominal(table, 1)
    for profile in (plan, _PlainProfile(plan)):
        batch = simulate_batch(table, profile, plan.duration, params, theta0=rest)
        assert batch.compiled == (profile is plan)
        np.testing.assert_allclose(
            batch.crank_angle[:, 0], serial["tabulated"].crank_angle, atol=1e-10
        )
        assert batch.peak_fingertip_force[0] == pytest.approx(
            serial["tabulated"].peak_fingertip_force, rel=1e-6
        )
