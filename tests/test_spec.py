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


def test_actuator_and_assembly_round_trip():
    text = (
        SPEC
        + "actuator: {rotor_inertia_kg_m2: 5.0e-08, gear_ratio: 64.0}\n"
        + "assembly: {reference_pose: {mcp: 0.1, crank: 0.2}}\n"
    )
    spec = ClosureSpec.from_yaml(text)
    assert spec.actuator.reflected_inertia == pytest.approx(64.0**2 * 5e-8, rel=1e-15)
    assert spec.assembly.pose == {"mcp": 0.1, "crank": 0.2}
    assert ClosureSpec.from_yaml(spec.to_yaml()) == spec


@pytest.mark.parametrize(
    "extra, fragment",
    [
        ("assembly: [1, 2]", "'assembly' must be a mapping"),
        ("assembly: {reference: {mcp: 0.1}}", "unknown assembly keys \\['reference'\\]"),
        ("assembly: {reference_pose: {mcp: bent}}", "reference_pose\\['mcp'\\] must be a number"),
        ("assembly: {reference_pose: {mcp: .nan}}", "reference_pose\\['mcp'\\] must be finite"),
        ("actuator: 3", "'actuator' must be a mapping"),
        ("actuator: {rotor_inertia_kg_m2: -1.0}", "rotor_inertia_kg_m2 must be a finite number"),
    ],
)
def test_bad_actuator_or_assembly_names_the_key(extra, fragment):
    with pytest.raises(SpecError, match=fragment):
        ClosureSpec.from_yaml(SPEC + extra + "\n")


def test_a_reference_pose_naming_an_unknown_joint_lists_the_joints():
    spec = SPEC + "assembly: {reference_pose: {thumb: 0.3}}\n"
    with pytest.raises(JointNotFound, match="'thumb' not in model"):
        Mechanism.from_strings(URDF, spec)
    with pytest.raises(JointNotFound, match="'ring' not in model"):
        Mechanism.from_strings(URDF, SPEC, reference={"ring": 0.1})
