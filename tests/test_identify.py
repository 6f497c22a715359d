"""Identification recovers known parameters inside its intervals and refuses bad data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin import (
    CrankFriction,
    DoubleExponentialPassive,
    ElasticObject,
    ProfileSequence,
    RampHoldRelease,
    ReducedDynamics,
    simulate,
)
from twin.analysis.identify import (
    DatasetError,
    MeasuredDataset,
    NotIdentifiable,
    identify,
    synthetic_dataset,
)
from twin.analysis.inverse import rest_crank_angle

HEALTHY = {
    "mcp": (1.01, 0.05, 3.39, 0.05, 70.96, 13.68),
    "pip": (0.6992, 0.05, 2.3469, 0.05, 36.30, 23.31),
    "dip": (0.3496, 0.05, 1.17345, 0.05, 29.30, 16.31),
}
#: The truth, inside the default parameter family (MCP alone, PIP and DIP together).
TRUE_SCALE = {"mcp": 2.0, "pip": 1.5, "dip": 1.5}
TRUE_SHIFT_DEG = {"mcp": 10.0, "pip": 5.0, "dip": 5.0}
TRUE_FRICTION = (2e-3, 4e-3)
TRIALS = 24
#: Flexion, extension and a smaller flexion: both directions, several levels.
EXCITATION = ProfileSequence(
    [
        RampHoldRelease(0.08, 1.0, 1.0, 1.0, rest=1.0),
        RampHoldRelease(-0.06, 1.0, 1.0, 1.0, rest=1.0),
        RampHoldRelease(0.04, 0.5, 1.0, 0.5, rest=1.0),
    ]
)


def _models(scale=None, shift=None) -> list[DoubleExponentialPassive]:
    scale, shift = scale or {}, shift or {}
    out = []
    for joint, (A, B, C, D, E, F) in HEALTHY.items():
        s, d = scale.get(joint, 1.0), shift.get(joint, 0.0)
        model = DoubleExponentialPassive.from_published
        out.append(model(joint, A * s, B, C * s, D, E + d, F + d, 5e-3))
    return out


@pytest.fixture(scope="module")
def prior_table(nominal_mechanism):
    """The patient's prior (healthy fits) on the fitted device: what identify starts from."""
    return ReducedDynamics(
        nominal_mechanism, friction=CrankFriction(0.0, 0.0, 0.05), passive=_models()
    ).tabulate((-0.44, 1.84))


@pytest.fixture(scope="module")
def session(nominal_mechanism):
    """A session simulated by the twin with the true parameters (no noise yet)."""
    truth = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(*TRUE_FRICTION, 0.05),
        passive=_models(TRUE_SCALE, TRUE_SHIFT_DEG),
    ).tabulate((-0.44, 1.84))
    run = simulate(truth, EXCITATION, EXCITATION.duration, theta0=rest_crank_angle(truth))
    assert run.termination is None
    return run


def _truth() -> dict[str, float]:
    return {
        "viscous": TRUE_FRICTION[0],
        "coulomb": TRUE_FRICTION[1],
        "scale_mcp": TRUE_SCALE["mcp"],
        "scale_pip_dip": TRUE_SCALE["pip"],
        "shift_mcp": math.radians(TRUE_SHIFT_DEG["mcp"]),
        "shift_pip_dip": math.radians(TRUE_SHIFT_DEG["pip"]),
    }


def test_recovers_known_parameters_inside_the_reported_intervals(prior_table, session):
    truth = _truth()
    inside, inside_all, inside_shrunk, errors = [], [], [], []
    for seed in range(TRIALS):
        result = identify(prior_table, synthetic_dataset(session, seed=seed))
        assert sorted(result.names) == sorted(truth)
        per_trial = []
        for p in result.parameters:
            t = truth[p.name]
            per_trial.append(p.low <= t <= p.high)
            errors.append(abs(p.value - t) / p.standard_error)
            half = (p.high - p.low) / 6.0  # a third of the interval: must NOT cover
            inside_shrunk.append(abs(p.value - t) <= half)
        inside.extend(per_trial)
        inside_all.append(
            all(p.joint_low <= truth[p.name] <= p.joint_high for p in result.parameters)
        )
    coverage, joint_coverage = float(np.mean(inside)), float(np.mean(inside_all))
    print(f"coverage: per parameter {coverage:.3f}, whole vector {joint_coverage:.3f}")
    # the claim: the whole true vector lies inside the reported (simultaneous 95 %,
    # Bonferroni) intervals in ≥ 90 % of the seeded trials
    assert joint_coverage >= 0.90, joint_coverage
    # calibration of the per-parameter 95 % intervals over 6 × 24 correlated pairs
    # (≈ 0.93–0.95 expected; 0.85 leaves room for the sampling spread of 24 trials)
    assert coverage >= 0.85, coverage
    # the check has teeth: intervals a third as wide would cover far less
    assert float(np.mean(inside_shrunk)) < 0.6
    assert float(np.median(errors)) < 1.5  # estimates scatter like their standard errors


def test_fit_report_and_provenance(prior_table, session):
    dataset = synthetic_dataset(session, seed=99)
    result = identify(prior_table, dataset)
    assert result.r_squared > 0.99 and result.residual_rms < 3e-3
    assert abs(result.lag1_autocorrelation) < 0.2  # white residuals, as the covariance assumes
    # against the truth, each inside its simultaneous interval (and within a few %)
    truth = _truth()
    for p in result.parameters:
        assert p.joint_low <= truth[p.name] <= p.joint_high, (p.name, p.value, truth[p.name])
    assert result.joint_scale == {
        "mcp": pytest.approx(TRUE_SCALE["mcp"], rel=0.03),
        "pip": pytest.approx(TRUE_SCALE["pip"], rel=0.06),
        "dip": pytest.approx(TRUE_SCALE["dip"], rel=0.06),
    }
    assert result.friction.viscous == pytest.approx(TRUE_FRICTION[0], rel=0.2)
    assert result.friction.coulomb == pytest.approx(TRUE_FRICTION[1], rel=0.05)
    assert result.dataset["sha256"] == dataset.sha256 and result.dataset["samples"] == len(dataset)
    png = result.report_png()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    summary = result.to_dict()
    assert {"parameters", "correlation", "series", "dataset"} <= set(summary)
    fitted = {m.joint: m for m in result.passive}
    assert pytest.approx(result.joint_scale["mcp"]) == fitted["mcp"].A / _models()[0].A


def test_measured_fingertip_force_enters_the_fit(nominal_mechanism, prior_table):
    """Pressing an object: with the load-cell column the fit still finds the finger."""
    obstacle = ElasticObject.touching_at(nominal_mechanism, 1.2, 0.02, 2500.0, 2.0)
    truth = ReducedDynamics(
        nominal_mechanism,
        friction=CrankFriction(*TRUE_FRICTION, 0.05),
        passive=_models(TRUE_SCALE, TRUE_SHIFT_DEG),
        contact=obstacle,
    ).tabulate((-0.44, 1.84))
    press = ProfileSequence([*EXCITATION.segments, RampHoldRelease(0.2, 1.0, 1.0, 1.0, rest=1.0)])
    run = simulate(truth, press, press.duration, theta0=rest_crank_angle(truth))
    assert run.termination is None and run.fingertip_force_norm.max() > 1.0
    dataset = synthetic_dataset(run, seed=7, with_force=True)
    with_force = identify(prior_table, dataset)  # the prior table has no contact model
    scale = with_force.parameter("scale_mcp")
    assert scale.joint_low <= TRUE_SCALE["mcp"] <= scale.joint_high
    assert with_force.residual_rms < 4e-3  # torque noise 2 mN·m + load-cell noise 1 % of peak
    # the same data without the force column: the contact load is then unexplained and the
    # finger's joints cannot be told apart (seeded data: this outcome is deterministic)
    with pytest.raises(NotIdentifiable, match="scale_mcp and scale_pip_dip cannot be told apart"):
        identify(prior_table, _variant(dataset))


def test_csv_round_trip_and_rosbag_records(prior_table, session, tmp_path):
    dataset = synthetic_dataset(session, seed=5)
    text = dataset.to_csv_text()
    back = MeasuredDataset.from_csv(text.encode(), "session.csv")
    np.testing.assert_allclose(back.crank_angle, dataset.crank_angle, rtol=1e-8)
    assert back.source == "session.csv" and len(back.sha256) == 64
    path = tmp_path / "s.csv"
    path.write_text(text)
    assert MeasuredDataset.from_csv(path).source == "s.csv"
    from app.live.replay import read_joint_states, session_from_trajectory, write_joint_states

    noisy = type("Noisy", (), {})()
    noisy.time, noisy.crank_angle = dataset.time, dataset.crank_angle
    noisy.crank_velocity = session.crank_velocity
    noisy.motor_torque = dataset.motor_torque
    bag = write_joint_states(tmp_path / "bag", session_from_trajectory(noisy, 100.0))
    topic, records = read_joint_states(bag)
    from_bag = MeasuredDataset.from_joint_states(records, source=f"{bag}:{topic}")
    assert len(from_bag) == len(dataset) and from_bag.source.endswith(topic)
    via_bag, via_csv = identify(prior_table, from_bag), identify(prior_table, back)
    np.testing.assert_allclose(via_bag.values, via_csv.values, rtol=1e-5)


def _variant(dataset: MeasuredDataset, **changes) -> MeasuredDataset:
    values = {
        "time": dataset.time,
        "crank_angle": dataset.crank_angle,
        "motor_torque": dataset.motor_torque,
    }
    values.update(changes)
    return MeasuredDataset(**values)


@pytest.mark.parametrize(
    ("change", "reason", "phrase"),
    [
        (lambda d: {k: v[:300] for k, v in _arrays(d).items()}, "too_short", "at least 500"),
        (lambda d: _arrays(d, time=_swap(d.time)), "time_not_increasing", "increase strictly"),
        (lambda d: _arrays(d, time=d.time * 1000.0), "units", "milliseconds"),
        (lambda d: _arrays(d, motor_torque=d.motor_torque * 1000.0), "units", "N·mm"),
        (lambda d: {k: v[::40] for k, v in _arrays(d).items()}, "sampling_too_slow", "25.0 Hz"),
        (lambda d: _arrays(d, time=_jitter(d.time)), "irregular_sampling", "uniformly"),
        (lambda d: _arrays(d, motor_torque=_nan(d.motor_torque)), "non_finite", "row 11"),
    ],
)
def test_refuses_datasets_that_cannot_be_used(session, change, reason, phrase):
    dataset = synthetic_dataset(session, seed=1)
    with pytest.raises(DatasetError) as info:
        MeasuredDataset(**change(dataset))
    assert info.value.reason == reason
    assert phrase in str(info.value)


def test_refuses_degrees_no_motion_and_one_way_motion(prior_table, session):
    dataset = synthetic_dataset(session, seed=2)
    with pytest.raises(DatasetError, match="convert degrees to radians") as info:
        _variant(dataset, crank_angle=np.degrees(dataset.crank_angle))
    assert info.value.reason == "units" and info.value.column == "crank_angle_rad"
    still = _variant(dataset, crank_angle=np.full(len(dataset), 0.8) + dataset.crank_angle * 1e-3)
    with pytest.raises(DatasetError, match="moved only") as info:
        identify(prior_table, still)
    assert info.value.reason == "no_motion"
    flexion_only = _variant(dataset, crank_angle=np.maximum.accumulate(dataset.crank_angle))
    with pytest.raises(DatasetError, match="extension") as info:
        identify(prior_table, flexion_only)
    assert info.value.reason == "one_direction"
    shifted = _variant(dataset, crank_angle=dataset.crank_angle + 1.5)
    with pytest.raises(DatasetError, match="outside the fitted device") as info:
        identify(prior_table, shifted)


def test_refuses_parameters_the_data_cannot_separate(prior_table, session):
    dataset = synthetic_dataset(session, seed=3)
    with pytest.raises(NotIdentifiable, match="cannot be told apart") as info:
        identify(prior_table, dataset, groups={"mcp": "mcp", "pip": "pip", "dip": "dip"})
    assert info.value.reason == "not_identifiable" and len(info.value.parameters) == 2


def test_refuses_a_csv_without_the_columns():
    with pytest.raises(DatasetError, match="lacks column") as info:
        MeasuredDataset.from_csv(b"time,angle,torque\n0,0,0\n", "bad.csv")
    assert info.value.reason == "missing_column"
    with pytest.raises(DatasetError, match="not a number"):
        MeasuredDataset.from_csv(b"time_s,crank_angle_rad,motor_torque_Nm\n0,x,0\n", "bad.csv")


def _arrays(d: MeasuredDataset, **changes) -> dict:
    values = {"time": d.time, "crank_angle": d.crank_angle, "motor_torque": d.motor_torque}
    values.update(changes)
    return values


def _swap(t: np.ndarray) -> np.ndarray:
    t = t.copy()
    t[100], t[101] = t[101], t[100]
    return t


def _jitter(t: np.ndarray) -> np.ndarray:
    t = t.copy()
    t[50:] += 0.003
    return t


def _nan(x: np.ndarray) -> np.ndarray:
    x = x.copy()
    x[10] = np.nan
    return x
