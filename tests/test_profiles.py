"""Ramp–hold–release torque profiles and sequences."""

from __future__ import annotations

import numpy as np
import pytest

from twin import ProfileSequence, RampHoldRelease, SpecError


def test_ramp_hold_release_shape():
    profile = RampHoldRelease(
        peak_torque=0.3, ramp_up=0.5, hold=1.5, ramp_down=0.5, rest=0.2, start=0.1
    )
    assert profile.duration == pytest.approx(2.8)
    assert profile(0.0) == 0.0 and profile(0.1) == 0.0
    assert profile(0.35) == pytest.approx(0.15)
    assert profile(1.0) == 0.3
    assert profile(2.35) == pytest.approx(0.15)
    assert profile(2.7) == 0.0
    times = np.linspace(-1, 4, 5001)
    assert np.allclose(profile.sample(times), [profile(t) for t in times], atol=1e-15)


def test_sequence_plays_segments_in_order_and_repeats():
    first = RampHoldRelease(0.2, 0.1, 0.2, 0.1, rest=0.1)
    second = RampHoldRelease(-0.1, 0.1, 0.1, 0.1)
    sequence = ProfileSequence([first, second], repetitions=3)
    assert sequence.duration == pytest.approx(3 * (0.5 + 0.3))
    assert sequence(0.2) == pytest.approx(0.2)
    assert sequence(0.5 + 0.15) == pytest.approx(-0.1)
    assert sequence(0.8 + 0.2) == pytest.approx(0.2)  # second repetition
    times = np.linspace(0, sequence.duration + 0.5, 3001)
    assert np.allclose(sequence.sample(times), [sequence(t) for t in times], atol=1e-15)
    assert len(sequence.breakpoints()) == 6 * 4


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"peak_torque": float("nan")}, "peak_torque"),
        ({"peak_torque": 0.1, "hold": -1.0}, "hold"),
        ({"peak_torque": 0.1, "ramp_up": float("inf")}, "ramp_up"),
    ],
)
def test_bad_segments_are_refused(kwargs, fragment):
    with pytest.raises(SpecError, match=fragment):
        RampHoldRelease(**kwargs)


def test_bad_sequences_are_refused():
    with pytest.raises(SpecError, match="segment"):
        ProfileSequence([])
    with pytest.raises(SpecError, match="repetitions"):
        ProfileSequence([RampHoldRelease(0.1)], repetitions=0)
