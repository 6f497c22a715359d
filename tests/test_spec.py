"""Closure-spec parsing and the errors for names the URDF lacks."""

from __future__ import annotations

from pathlib import Path

import pytest

from twin import ClosureSpec, FrameNotFound, JointNotFound, Mechanism, SpecError

REPO = Path(__file__).resolve().parents[1]

URDF = (REPO / "urdf" / "exo_finger.urdf").read_text()
SPEC = (REPO / "urdf" / "exo_finger.closure.yaml").read_text()


def test_round_trip_of_the_nominal_spec():
    spec = ClosureSpec.from_yaml(SPEC)
    assert spec.independent_joint == "crank"
    assert [loop.frame_b for loop in spec.loops] == ["loop1_b", "loop2_b", "loop3_b"]
    assert spec.human_joints == ("mcp", "pip", "dip")
    assert ClosureSpec.from_yaml(spec.to_yaml()) == spec


def test_unknown_joint_lists_the_valid_joints():
    with pytest.raises(JointNotFound) as error:
        Mechanism.from_strings(
            URDF, SPEC.replace("independent_joint: crank", "independent_joint: mcp2")
        )
    message = str(error.value)
    assert "'mcp2' not in model" in message
    for joint in ("crank", "mcp", "pip", "dip", "link3_joint"):
        assert repr(joint) in message


def test_unknown_human_joint_is_named():
    with pytest.raises(JointNotFound, match="'thumb'"):
        Mechanism.from_strings(URDF, SPEC.replace("[mcp, pip, dip]", "[mcp, thumb]"))


def test_unknown_frame_lists_the_valid_frames():
    with pytest.raises(FrameNotFound) as error:
        Mechanism.from_strings(URDF, SPEC.replace("frame_b: loop2_b", "frame_b: loop9_b"))
    message = str(error.value)
    assert (
        "'loop9_b' not in model" in message and "'loop2_b'" in message and "'fingertip'" in message
    )


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[1, 2]", "mapping"),
        ("loops: []\nindependent_joint: crank", "loops"),
        ("independent_joint: crank\nloops: [{frame_a: a}]", "frame_b"),
        ("independent_joint: crank\nloops: [{frame_a: a, frame_b: b}]\ncolour: red", "colour"),
        ("independent_joint: [", "YAML"),
    ],
)
def test_malformed_specs_say_what_is_wrong(text, fragment):
    with pytest.raises(SpecError, match=fragment):
        ClosureSpec.from_yaml(text)


def test_missing_spec_file_is_a_spec_error(tmp_path):
    urdf = tmp_path / "lonely.urdf"
    urdf.write_text(URDF)
    with pytest.raises(SpecError, match=r"lonely\.closure\.yaml"):
        Mechanism.from_urdf(urdf)
