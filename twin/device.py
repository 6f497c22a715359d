"""Parametric finger-exoskeleton module → URDF + closure spec (the product's CAD-to-URDF step).

The mechanism is planar in the finger's sagittal plane (docs/model/closure-spec.md): x
distal along the straight finger, z dorsal, every joint axis +y, positive angle = flexion.
The binary links (coupler1, link2, link3) get the lengths that close the chain exactly in
the straight-finger
pose q = 0, the pose in which the device is fitted to the patient.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from .exceptions import SpecError
from .spec import Actuator, ClosureSpec, Loop

__all__ = ["DeviceGeometry", "device_files", "write_device"]

_MM = 1e-3


@dataclass(frozen=True)
class DeviceGeometry:
    """Geometry and masses of one finger module, in metres and kilograms.

    Planar coordinates are ``(x, z)`` pairs in the frame named in each field. Defaults are
    the nominal device of docs/model/closure-spec.md (an index finger of a ≈170 mm hand).

    Attributes:
        proximal_length: L1, MCP to PIP [m].
        middle_length: L2, PIP to DIP [m].
        distal_length: L3, DIP to fingertip [m].
        crank_pivot: Crank axis on the base, MCP at the origin [m].
        crank_length: Crank radius [m].
        crank_reference_angle: Crank pitch about +y at θ = 0 [rad].
        cuff_pin: loop1_b on the proximal phalanx (a1, h1) [m].
        link2_pivot: link2 pivot in the coupler1 frame (origin at the crank tip, x toward the
            cuff pin) [m].
        post2: loop2_b on the middle phalanx, behind the PIP (a2, h2) [m].
        link3_pivot: link3 pivot in the link2 frame (origin at its pivot, x toward post2) [m].
        post3: loop3_b on the distal phalanx, behind the DIP (a3, h3) [m].
        base_mass: Base (hand dorsum / metacarpal) mass [kg].
        proximal_mass: Proximal phalanx mass [kg].
        middle_mass: Middle phalanx mass [kg].
        distal_mass: Distal phalanx mass [kg].
        crank_mass: Crank mass [kg].
        coupler1_mass: Coupler 1 mass [kg].
        link2_mass: Link 2 mass [kg].
        link3_mass: Link 3 mass [kg].
        finger_radius: Radius used for the phalanx inertias and visuals [m].
        link_radius: Radius used for the linkage inertias and visuals [m].
        crank_travel: Mechanical stops of the crank (URDF limits of θ) [rad]; the nominal
            travel is where the transmission stays well conditioned (cond(A_red) < 150).
        rotor_inertia: J_rotor of the crank motor, rotor plus gearhead input stage [kg·m²].
        gear_ratio: N, motor turns per crank turn [-]. The reflected inertia N²·J_rotor is
            added at the crank (closure spec ``actuator``).

    The nominal actuator is *nominal*, not a part number: the class of drive used on
    finger exoskeletons, a 13–16 mm coreless brushed DC motor (datasheet rotor inertias
    of about 0.1–1 g·cm²) with a 16 mm planetary gearhead (catalogue ratios about 19:1 to
    150:1). Chosen values: J_rotor = 0.5 g·cm² = 5.0e-8 kg·m², N = 64, so
    N²·J_rotor = 2.048e-4 kg·m² at the crank — about as large as the linkage and finger
    inertia at full extension and six times it at full flexion, as on real devices.
    Replace them with the datasheet values of the motor you fit.
    """

    proximal_length: float = 45.0 * _MM
    middle_length: float = 25.0 * _MM
    distal_length: float = 20.0 * _MM
    crank_pivot: tuple[float, float] = (-16.8 * _MM, 35.0 * _MM)
    crank_length: float = 23.5 * _MM
    crank_reference_angle: float = -1.264
    cuff_pin: tuple[float, float] = (10.0 * _MM, 25.0 * _MM)
    link2_pivot: tuple[float, float] = (47.9 * _MM, -11.7 * _MM)
    post2: tuple[float, float] = (-5.8 * _MM, 10.0 * _MM)
    link3_pivot: tuple[float, float] = (24.1 * _MM, -8.9 * _MM)
    post3: tuple[float, float] = (-10.0 * _MM, 9.5 * _MM)
    base_mass: float = 0.100
    proximal_mass: float = 0.025
    middle_mass: float = 0.012
    distal_mass: float = 0.008
    crank_mass: float = 0.010
    coupler1_mass: float = 0.015
    link2_mass: float = 0.008
    link3_mass: float = 0.006
    finger_radius: float = 8.0 * _MM
    link_radius: float = 2.5 * _MM
    crank_travel: tuple[float, float] = (-0.45, 1.85)
    rotor_inertia: float = 5.0e-8
    gear_ratio: float = 64.0

    @classmethod
    def nominal(cls) -> DeviceGeometry:
        """The nominal device of docs/model/closure-spec.md."""
        return cls()

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            values = value if isinstance(value, tuple) else (value,)
            if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
                raise SpecError(f"device geometry field {name!r} must be finite, got {value!r}")
        for name in ("proximal_length", "middle_length", "distal_length", "crank_length"):
            if not 0.0 < getattr(self, name) < 0.5:
                raise SpecError(f"{name} must be in (0, 0.5) m, got {getattr(self, name)!r}")
        if not 0.0 <= self.rotor_inertia < 1e-3:
            raise SpecError(f"rotor_inertia must be in [0, 1e-3) kg·m², got {self.rotor_inertia!r}")
        if not 0.0 < self.gear_ratio <= 1e4:
            raise SpecError(f"gear_ratio must be in (0, 1e4], got {self.gear_ratio!r}")

    def fitted(
        self, proximal_length: float, middle_length: float, distal_length: float
    ) -> DeviceGeometry:
        """This device fitted to another finger.

        Each pin offset scales with the phalanx it sits on; the crank pivot, crank length and
        the link2 pivot (the proximal adjustment of the device) scale with L1, the link3
        pivot with L2. Phalanx masses scale with length.

        Args:
            proximal_length: Patient's L1 [m].
            middle_length: Patient's L2 [m].
            distal_length: Patient's L3 [m].
        """
        s1 = proximal_length / self.proximal_length
        s2 = middle_length / self.middle_length
        s3 = distal_length / self.distal_length

        def scaled(pair: tuple[float, float], factor: float) -> tuple[float, float]:
            return (pair[0] * factor, pair[1] * factor)

        return replace(
            self,
            proximal_length=proximal_length,
            middle_length=middle_length,
            distal_length=distal_length,
            crank_pivot=scaled(self.crank_pivot, s1),
            crank_length=self.crank_length * s1,
            cuff_pin=scaled(self.cuff_pin, s1),
            link2_pivot=scaled(self.link2_pivot, s1),
            post2=scaled(self.post2, s2),
            link3_pivot=scaled(self.link3_pivot, s2),
            post3=scaled(self.post3, s3),
            proximal_mass=self.proximal_mass * s1,
            middle_mass=self.middle_mass * s2,
            distal_mass=self.distal_mass * s3,
        )

    def binary_links(self) -> dict[str, tuple[float, float]]:
        """Derived (length [m], absolute pitch at q = 0 [rad]) of crank, coupler1, link2, link3."""
        px, pz = self.crank_pivot
        ref = self.crank_reference_angle
        tip = (px + self.crank_length * math.cos(ref), pz - self.crank_length * math.sin(ref))

        def towards(origin: tuple[float, float], target: tuple[float, float]):
            dx, dz = target[0] - origin[0], target[1] - origin[1]
            return math.hypot(dx, dz), math.atan2(-dz, dx)

        def local_to_world(origin, pitch, offset):
            c, s = math.cos(pitch), math.sin(pitch)
            return (
                origin[0] + offset[0] * c + offset[1] * s,
                origin[1] - offset[0] * s + offset[1] * c,
            )

        l1, l2 = self.proximal_length, self.middle_length
        c1_len, c1_pitch = towards(tip, self.cuff_pin)
        pivot2 = local_to_world(tip, c1_pitch, self.link2_pivot)
        post2_world = (l1 + self.post2[0], self.post2[1])
        c2_len, c2_pitch = towards(pivot2, post2_world)
        pivot3 = local_to_world(pivot2, c2_pitch, self.link3_pivot)
        post3_world = (l1 + l2 + self.post3[0], self.post3[1])
        c3_len, c3_pitch = towards(pivot3, post3_world)
        for name, length in (("coupler1", c1_len), ("link2", c2_len), ("link3", c3_len)):
            if length < 1e-3:
                raise SpecError(f"derived {name} length {length * 1e3:.3f} mm is degenerate")
        return {
            "crank": (self.crank_length, ref),
            "coupler1": (c1_len, c1_pitch),
            "link2": (c2_len, c2_pitch),
            "link3": (c3_len, c3_pitch),
        }


#: Anatomical bounds of the human joints used by the closure solver [rad] (hyperextension to
#: flexion, wider than any patient's ROM: the patient's measured ROM bounds the plans).
_HUMAN_LIMITS = {"mcp": (-0.6, 1.75), "pip": (-0.7, 2.0), "dip": (-0.6, 1.7)}


def _fmt(value: float) -> str:
    text = f"{value:.15g}"
    return "0" if text == "-0" else text


def _xyz(x: float, z: float) -> str:
    return f"{_fmt(x)} 0 {_fmt(z)}"


def _rod_link(name: str, length: float, mass: float, radius: float, rgba: str) -> str:
    """A link shaped as a rod along its +x axis from 0 to ``length``."""
    ixx = 0.5 * mass * radius**2
    iyy = mass * (3.0 * radius**2 + length**2) / 12.0
    return (
        f'  <link name="{name}">\n'
        f'    <inertial><origin xyz="{_xyz(length / 2, 0)}" rpy="0 0 0"/>'
        f'<mass value="{_fmt(mass)}"/>'
        f'<inertia ixx="{_fmt(ixx)}" ixy="0" ixz="0" iyy="{_fmt(iyy)}" iyz="0" izz="{_fmt(iyy)}"/>'
        "</inertial>\n"
        f'    <visual><origin xyz="{_xyz(length / 2, 0)}" rpy="0 0 0"/>'
        f'<geometry><box size="{_fmt(length)} {_fmt(2 * radius)} {_fmt(2 * radius)}"/></geometry>'
        f'<material name="{name}_material"><color rgba="{rgba}"/></material></visual>\n'
        "  </link>\n"
    )


def _revolute(
    name: str, parent: str, child: str, x: float, z: float, pitch: float, lower: float, upper: float
) -> str:
    return (
        f'  <joint name="{name}" type="revolute">\n'
        f'    <parent link="{parent}"/><child link="{child}"/>\n'
        f'    <origin xyz="{_xyz(x, z)}" rpy="0 {_fmt(pitch)} 0"/><axis xyz="0 1 0"/>\n'
        f'    <limit lower="{_fmt(lower)}" upper="{_fmt(upper)}" effort="5" velocity="20"/>\n'
        "  </joint>\n"
    )


def _aux_frame(name: str, parent: str, x: float, z: float) -> str:
    """A massless auxiliary frame on a fixed joint (becomes a Pinocchio frame)."""
    return (
        f'  <link name="{name}"/>\n'
        f'  <joint name="{name}_joint" type="fixed">\n'
        f'    <parent link="{parent}"/><child link="{name}"/>\n'
        f'    <origin xyz="{_xyz(x, z)}" rpy="0 0 0"/>\n'
        "  </joint>\n"
    )


def device_files(geometry: DeviceGeometry, name: str = "exo_finger") -> tuple[str, str]:
    """Generate the URDF and its closure spec for a device.

    Args:
        geometry: The device (metres, kilograms).
        name: Robot name written into the URDF.

    Returns:
        ``(urdf_xml, closure_yaml)`` texts. Deterministic: the same geometry gives
        byte-identical files.
    """
    g = geometry
    links = g.binary_links()
    crank_len, crank_pitch = links["crank"]
    c1_len, c1_pitch = links["coupler1"]
    c2_len, c2_pitch = links["link2"]
    c3_len, c3_pitch = links["link3"]
    finger, link = g.finger_radius, g.link_radius
    skin, metal = "0.93 0.76 0.65 1", "0.35 0.45 0.60 1"
    parts = [
        '<?xml version="1.0"?>\n',
        "<!-- generated by twin.device_files: do not edit, regenerate -->\n",
        f'<robot name="{name}">\n',
        '  <link name="base">\n'
        f'    <inertial><origin xyz="{_xyz(-0.03, 0.01)}" rpy="0 0 0"/>'
        f'<mass value="{_fmt(g.base_mass)}"/>'
        '<inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>\n'
        f'    <visual><origin xyz="{_xyz(-0.03, 0.0)}" rpy="0 0 0"/>'
        '<geometry><box size="0.06 0.02 0.016"/></geometry>'
        f'<material name="base_material"><color rgba="{skin}"/></material></visual>\n'
        "  </link>\n",
        _rod_link("proximal", g.proximal_length, g.proximal_mass, finger, skin),
        _rod_link("middle", g.middle_length, g.middle_mass, finger * 0.9, skin),
        _rod_link("distal", g.distal_length, g.distal_mass, finger * 0.8, skin),
        _rod_link("crank", crank_len, g.crank_mass, link, metal),
        _rod_link("coupler1", c1_len, g.coupler1_mass, link, metal),
        _rod_link("link2", c2_len, g.link2_mass, link, metal),
        _rod_link("link3", c3_len, g.link3_mass, link, metal),
        _revolute("mcp", "base", "proximal", 0.0, 0.0, 0.0, *_HUMAN_LIMITS["mcp"]),
        _revolute("pip", "proximal", "middle", g.proximal_length, 0.0, 0.0, *_HUMAN_LIMITS["pip"]),
        _revolute("dip", "middle", "distal", g.middle_length, 0.0, 0.0, *_HUMAN_LIMITS["dip"]),
        _revolute("crank", "base", "crank", *g.crank_pivot, crank_pitch, *g.crank_travel),
        _revolute(
            "coupler1_joint",
            "crank",
            "coupler1",
            crank_len,
            0.0,
            c1_pitch - crank_pitch,
            -math.pi,
            math.pi,
        ),
        _revolute(
            "link2_joint",
            "coupler1",
            "link2",
            *g.link2_pivot,
            c2_pitch - c1_pitch,
            -math.pi,
            math.pi,
        ),
        _revolute(
            "link3_joint",
            "link2",
            "link3",
            *g.link3_pivot,
            c3_pitch - c2_pitch,
            -math.pi,
            math.pi,
        ),
        _aux_frame("loop1_b", "proximal", *g.cuff_pin),
        _aux_frame("loop2_b", "middle", *g.post2),
        _aux_frame("loop3_b", "distal", *g.post3),
        _aux_frame("fingertip", "distal", g.distal_length, 0.0),
        _aux_frame("loop1_a", "coupler1", c1_len, 0.0),
        _aux_frame("loop2_a", "link2", c2_len, 0.0),
        _aux_frame("loop3_a", "link3", c3_len, 0.0),
        "</robot>\n",
    ]
    spec = ClosureSpec(
        independent_joint="crank",
        loops=tuple(Loop(f"loop{i}", f"loop{i}_a", f"loop{i}_b") for i in (1, 2, 3)),
        contact_frame="fingertip",
        human_joints=("mcp", "pip", "dip"),
        actuator=Actuator(rotor_inertia_kg_m2=g.rotor_inertia, gear_ratio=g.gear_ratio)
        if g.rotor_inertia > 0
        else None,
    )
    return "".join(parts), spec.to_yaml()


def write_device(geometry: DeviceGeometry, directory: str | Path, name: str = "exo_finger") -> Path:
    """Write ``NAME.urdf`` and ``NAME.closure.yaml`` into ``directory``.

    Args:
        geometry: The device (metres, kilograms).
        directory: Output folder (created if missing).
        name: File stem and robot name.

    Returns:
        Path of the URDF written.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    urdf_xml, closure_yaml = device_files(geometry, name)
    urdf_path = directory / f"{name}.urdf"
    urdf_path.write_text(urdf_xml)
    (directory / f"{name}.closure.yaml").write_text(closure_yaml)
    return urdf_path
