"""Simulation of planned actuation sequences: accuracy, closure, outputs and errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from twin import (
    ClosureFailed,
    CrankFriction,
    ElasticObject,
    ProfileSequence,
    RampHoldRelease,
    ReducedDynamics,
    SpecError,
    healthy_index_passive,
    simulate,
)

PROFILE = RampHoldRelease(peak_torque=0.3, ramp_up=0.5, hold=1.5, ramp_down=0.5)


@pytest.fixture(scope="module")
def dynamics(nominal_mechanism):
    return ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(1e-3, 3e-3, 0.05),
        passive=healthy_index_passive(damping=5e-3),
        contact=ElasticObject.touching_at(nominal_mechanism, 1.0, 0.02, 2500.0, 2.0),
    )


@pytest.fixture(scope="module")
def table(dynamics):
    return dynamics.tabulate()


def test_ramp_hold_release_run_is_closed_at_every_step(dynamics, nominal_mechanism):
    run = simulate(dynamics, PROFILE, duration=3.0, dt=1e-3)
    assert len(run) == 3001 and run.time[0] == 0.0 and run.time[-1] == pytest.approx(3.0)
    assert run.termination is None
    assert run.closure_residual.max() <= 1e-10
    for q in run.q[::50]:  # independent check of the reported residual
        assert nominal_mechanism.closure_residual(q) <= 1e-10
    assert run.q.shape == (3001, nominal_mechanism.nq)
    assert run.fingertip_force_norm.max() > 0.5  # pressed into the object
    assert run.cuff_force_norms.shape == (3001, 3) and np.isfinite(run.cuff_forces).all()
    assert run.motor_torque.max() == pytest.approx(0.3)


def test_tabulated_run_matches_the_direct_run(dynamics, table, nominal_mechanism):
    direct = simulate(dynamics, PROFILE, duration=3.0, dt=1e-3)
    tabulated = simulate(table, PROFILE, duration=3.0, dt=1e-3)
    assert np.abs(direct.crank_angle - tabulated.crank_angle).max() < 1e-7
    assert np.abs(direct.fingertip_force_norm - tabulated.fingertip_force_norm).max() < 1e-4
    assert np.abs(direct.cuff_force_norms - tabulated.cuff_force_norms).max() < 1e-4
    residuals = [nominal_mechanism.closure_residual(q) for q in tabulated.q]
    assert max(residuals) <= 1e-10


def test_rk4_converges_far_beyond_the_papers_first_order_scheme(nominal_mechanism):
    # the paper's excitation: ramp–hold–release into an elastic object, passive finger,
    # viscous crank friction (Coulomb friction's tanh is stiff near θ̇ = 0: see bench/)
    dynamics = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(viscous=1e-3),
        passive=healthy_index_passive(damping=5e-3),
        contact=ElasticObject.touching_at(nominal_mechanism, 1.0, 0.02, 2500.0, 2.0),
    )
    table = dynamics.tabulate()
    reference = simulate(table, PROFILE, duration=3.0, dt=1e-4)
    nominal = simulate(table, PROFILE, duration=3.0, dt=1e-3)
    paper = simulate(dynamics, PROFILE, duration=3.0, dt=1e-3, mode="paper")
    ref = reference.crank_angle[::10]

    def relative_error(run):
        return np.sqrt(np.mean((run.crank_angle - ref) ** 2)) / np.sqrt(np.mean(ref**2))

    assert relative_error(nominal) <= 1e-6  # 1e-4 %
    assert relative_error(paper) > 100 * relative_error(nominal)
    assert paper.closure_residual.max() <= 1e-5


def test_end_stop_ends_the_run_with_a_reason(table, dynamics):
    too_strong = RampHoldRelease(peak_torque=3.0, ramp_up=0.2, hold=1.0, ramp_down=0.2)
    for model in (table, dynamics):
        run = simulate(model, too_strong, duration=1.4)
        assert run.termination is not None and "end stop" in run.termination
        assert run.time[-1] < 1.4
        assert run.crank_angle.max() <= 1.85 + 1e-12


def test_sequences_and_progress_reporting(table):
    calls = []
    sequence = ProfileSequence([RampHoldRelease(0.2, 0.2, 0.3, 0.2, rest=0.3)], repetitions=3)
    run = simulate(
        table, sequence, duration=sequence.duration, progress=lambda d, t: calls.append((d, t))
    )
    assert calls[-1] == (len(run) - 1, len(run) - 1)
    assert len(calls) >= 100
    peaks = run.crank_angle[[int(t / run.dt) for t in (0.6, 1.6, 2.6)]]
    assert np.ptp(peaks) < 1e-3  # three repetitions from rest reach the same flexion


def test_outputs_round_trip_through_csv_and_json(table, tmp_path):
    run = simulate(table, PROFILE, duration=0.5)
    path = run.to_csv(tmp_path / "run.csv")
    header = path.read_text().splitlines()[0].split(",")
    assert header[:3] == ["time_s", "crank_angle_rad", "crank_velocity_rad_s"]
    assert "mcp_angle_rad" in header and "loop2_cuff_force_N" in header
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    assert data.shape == (len(run), len(header))
    assert np.allclose(data[:, 1], run.crank_angle)
    payload = json.loads(run.to_json())
    assert payload["mode"] == "tabulated"
    assert payload["columns"]["fingertip_force_N"] == pytest.approx(list(run.fingertip_force_norm))


@pytest.mark.parametrize(
    "kwargs, error, fragment",
    [
        ({"duration": 0.0}, SpecError, "duration"),
        ({"duration": 1.0, "dt": -1e-3}, SpecError, "dt"),
        ({"duration": float("nan")}, SpecError, "duration"),
        ({"duration": 1e4, "dt": 1e-4}, SpecError, "steps"),
        ({"duration": 1.0, "theta0": 2.5}, ClosureFailed, "reachable"),
        ({"duration": 1.0, "mode": "euler"}, SpecError, "modes"),
    ],
)
def test_bad_arguments_are_refused(dynamics, kwargs, error, fragment):
    with pytest.raises(error, match=fragment):
        simulate(dynamics, PROFILE, **kwargs)
