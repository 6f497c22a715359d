"""MuJoCo as a peer: the same device, side by side in one run.

The MJCF is generated from the twin's own Pinocchio model of ``urdf/exo_finger.urdf``
(:func:`mjcf_from_mechanism`): every moving body with its joint placement, mass, centre of
mass and full inertia tensor, every hinge axis, the same gravity; the three opened loop
joints become ``<equality><connect site1 site2>`` constraints between the loop frames (soft
constraints, MuJoCo's only kind); the crank motor is a torque actuator. Crank viscous
friction b·θ̇ is MuJoCo's joint ``damping`` on the crank, the twin's ``CrankFriction``.

Scenario: hand hanging (gravity +x, fingers down, so the straight finger is the stable
equilibrium), ramp–hold–release 20 mN·m (0.3/0.7/0.3 s, then 0.7 s rest), b = 5 mN·m·s/rad,
2 s from the straight finger at rest: θ swings 0 → 0.96 rad and back.

The motor torque reaches MuJoCo exactly, not sample-and-hold: its actuator has integrator
dynamics (force = act, act' = ctrl) and ctrl is the profile's slope dτ/dt, constant on each
step because every kink of the profile lies on the step grid. MuJoCo's integrators then see
the same piecewise-linear τ(t) as ours at every stage.

Prints Markdown tables:
1. per-step cost at Δt = 1 ms: ``mj_step`` (default options: Euler, Newton solver, default
   solref/solimp) from a Python loop and from ``mujoco.rollout`` (C loop) vs ours
   (``simulate(..., mode="direct")`` and the tabulated step), repetitions interleaved,
   medians, with the largest loop-closure gap each leaves over the run;
2. θ accuracy and cost per simulated second against a converged reference (ours, direct, at
   Δt = 0.02 ms, cross-checked with MuJoCo at its stiffest settings at Δt = 0.02 ms):
   MuJoCo from its defaults to its stiffest settings (RK4, solref time constant Δt with
   refsafe off — 4× more accurate here than the 2·Δt floor, 7× than 0.5·Δt —, solimp
   d = 0.9999 (MuJoCo's maximum), 1000 iterations, tolerance 1e-15) vs ours at several Δt;
3. cost at equal accuracy: for each MuJoCo setting, the cheapest of ours that is at least as
   accurate (output grids 0.1–20 ms at the default tolerance, and 10/20 ms at the looser
   tolerances 1e-6 and 1e-5 rad/s), and the ratio.

Run: ``.venv/bin/python bench/bench_mujoco.py`` (about 3 min on a quiet 2-core machine;
MuJoCo comes with the ``bench`` extra: ``pip install -e '.[bench]'``). ``--quick`` runs
fewer repetitions.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import pinocchio as pin
from mujoco import rollout

from twin import CrankFriction, Mechanism, RampHoldRelease, ReducedDynamics, simulate
from twin.integrator import DEFAULT_TOLERANCE

REPO = Path(__file__).resolve().parents[1]
GRAVITY = (9.81, 0.0, 0.0)  # m/s², hand hanging, fingers pointing down
CRANK_DAMPING = 5e-3  # N·m·s/rad
PROFILE = RampHoldRelease(peak_torque=0.02, ramp_up=0.3, hold=0.7, ramp_down=0.3, rest=0.7)
DURATION = PROFILE.duration  # 2 s
REFERENCE_DT = 2e-5  # s
LOOSE_TOLERANCES = (1e-6, 1e-5)  # rad/s, besides the default 1e-8

# ---------------------------------------------------------------------------- the MJCF

_AXES = {
    "RX": (1.0, 0.0, 0.0),
    "RY": (0.0, 1.0, 0.0),
    "RZ": (0.0, 0.0, 1.0),
}


def _joint_kind(joint) -> tuple[str, tuple[float, float, float]]:
    """MuJoCo joint type and axis of a Pinocchio 1-DoF joint."""
    short = joint.shortname().removeprefix("JointModel")
    if short in _AXES or short.removeprefix("RUB") in ("X", "Y", "Z"):
        letter = short[-1]
        return "hinge", _AXES["R" + letter]
    if short in ("PX", "PY", "PZ"):
        return "slide", _AXES["R" + short[-1]]
    if short in ("RevoluteUnaligned", "RevoluteUnboundedUnaligned"):
        return "hinge", tuple(float(v) for v in joint.extract().axis)
    if short == "PrismaticUnaligned":
        return "slide", tuple(float(v) for v in joint.extract().axis)
    raise ValueError(f"no MJCF joint for Pinocchio joint {short}")


def _vec(values) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


def mjcf_from_mechanism(
    mechanism: Mechanism, gravity=GRAVITY, crank_damping: float = CRANK_DAMPING
) -> str:
    """MJCF of a twin mechanism: its Pinocchio tree, loop frames as sites, loops as connects.

    Args:
        mechanism: The twin's mechanism (a tree Pinocchio model plus its closure spec).
        gravity: Gravity in the model frame [m/s²].
        crank_damping: Viscous friction at the crank [N·m·s/rad].

    Returns:
        MJCF text whose zero pose is the URDF's zero pose (closed for the device).
    """
    model = mechanism.model
    sites: dict[int, list[str]] = {}
    for loop in mechanism.spec.loops:
        for name in (loop.frame_a, loop.frame_b):
            frame = model.frames[model.getFrameId(name)]
            sites.setdefault(frame.parentJoint, []).append(
                f'<site name="{name}" pos="{_vec(frame.placement.translation)}"/>'
            )
    children: dict[int, list[int]] = {}
    for j in range(1, model.njoints):
        children.setdefault(model.parents[j], []).append(j)

    def body(j: int, indent: str) -> list[str]:
        name = model.names[j]
        placement = model.jointPlacements[j]
        quat = pin.Quaternion(placement.rotation)  # x y z w
        inertia = model.inertias[j]
        kind, axis = _joint_kind(model.joints[j])
        i = inertia.inertia
        damping = crank_damping if name == mechanism.independent_joint else 0.0
        # reflected rotor inertia (the nominal gearmotor's N²J on the crank): MuJoCo's armature
        armature = float(model.armature[model.joints[j].idx_v])
        lines = [
            f'{indent}<body name="{name}_body" pos="{_vec(placement.translation)}" '
            f'quat="{_vec((quat.w, quat.x, quat.y, quat.z))}">',
            f'{indent}  <joint name="{name}" type="{kind}" axis="{_vec(axis)}" '
            f'damping="{damping:.17g}" armature="{armature:.17g}"/>',
            f'{indent}  <inertial pos="{_vec(inertia.lever)}" mass="{inertia.mass:.17g}" '
            f'fullinertia="{_vec((i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]))}"/>',
        ]
        lines += [f"{indent}  {site}" for site in sites.get(j, [])]
        for child in children.get(j, []):
            lines += body(child, indent + "  ")
        lines.append(f"{indent}</body>")
        return lines

    world = [f"    {site}" for site in sites.get(0, [])]
    for child in children.get(0, []):
        world += body(child, "    ")
    connects = [
        f'    <connect name="{loop.name}" site1="{loop.frame_a}" site2="{loop.frame_b}"/>'
        for loop in mechanism.spec.loops
    ]
    crank = mechanism.independent_joint
    return "\n".join(
        [
            f'<mujoco model="{mechanism.name}">',
            '  <compiler angle="radian" inertiafromgeom="false"/>',
            f'  <option gravity="{_vec(gravity)}"/>',
            "  <worldbody>",
            *world,
            "  </worldbody>",
            "  <equality>",
            *connects,
            "  </equality>",
            "  <actuator>",
            # force = act, act' = ctrl: ctrl carries dτ/dt so τ(t) is exact at every stage
            f'    <general name="motor" joint="{crank}" dyntype="integrator" gaintype="fixed" '
            'gainprm="1" biastype="none" actdim="1"/>',
            "  </actuator>",
            "</mujoco>",
        ]
    )


@dataclass(frozen=True)
class MujocoSetting:
    """One MuJoCo configuration of the sweep."""

    label: str
    dt: float  # s
    integrator: str = "Euler"
    tight: bool = False  # stiffest solref/solimp, many iterations, tiny tolerance

    def model(self, xml: str) -> mujoco.MjModel:
        m = mujoco.MjModel.from_xml_string(xml)
        m.opt.timestep = self.dt
        m.opt.integrator = {
            "Euler": mujoco.mjtIntegrator.mjINT_EULER,
            "RK4": mujoco.mjtIntegrator.mjINT_RK4,
            "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
        }[self.integrator]
        if self.tight:
            m.opt.iterations = 1000
            m.opt.ls_iterations = 100
            m.opt.tolerance = 1e-15
            m.opt.ls_tolerance = 1e-15
            # time constant Δt, below the 2·Δt floor of MuJoCo's refsafe: on this model it is
            # 4× more accurate than 2·Δt and 7× more than 0.5·Δt at the same cost
            m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_REFSAFE
            m.eq_solref[:] = (self.dt, 1.0)
            m.eq_solimp[:] = (0.9999, 0.9999, 0.001, 0.5, 2.0)
        return m


def _controls(dt: float, steps: int) -> tuple[float, np.ndarray]:
    """τ(0) and dτ/dt on each step [N·m, N·m/s] (constant per step: kinks lie on the grid)."""
    knots = PROFILE.breakpoints()
    for knot in knots:
        if abs(knot / dt - round(knot / dt)) > 1e-9:
            raise ValueError(f"profile kink at {knot} s is off the {dt} s grid")
    ends = PROFILE.sample(np.arange(steps + 1) * dt)
    slope = np.diff(ends) / dt
    return float(ends[0]), slope


@dataclass
class MujocoRun:
    theta: np.ndarray  # θ at t = dt, 2 dt, ... [rad]
    gap: np.ndarray  # largest connect-anchor distance per step [m]
    wall: float  # s


def run_mujoco(m: mujoco.MjModel, steps: int, python_loop: bool = False) -> MujocoRun:
    """Run a MuJoCo model through the profile from the zero pose at rest.

    Args:
        m: The compiled model.
        steps: Number of steps.
        python_loop: Step with ``mj_step`` from Python (else ``mujoco.rollout``'s C loop).
    """
    d = mujoco.MjData(m)
    tau0, slope = _controls(m.opt.timestep, steps)
    d.act[0] = tau0
    crank_q = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "crank")]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    if python_loop:
        theta = np.empty(steps)
        step, ctrl, qpos = mujoco.mj_step, d.ctrl, d.qpos
        start = time.perf_counter()
        for i in range(steps):
            ctrl[0] = slope[i]
            step(m, d)
            theta[i] = qpos[crank_q]
        wall = time.perf_counter() - start
        return MujocoRun(theta, np.array([_gap(m, d)]), wall)
    state0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state0, spec)
    control = slope.reshape(1, steps, 1)
    start = time.perf_counter()
    states, _ = rollout.rollout(m, d, state0, control)
    wall = time.perf_counter() - start
    states = states[0]
    theta = states[:, 1 + crank_q]
    gaps = np.empty(steps)
    for i in range(steps):
        mujoco.mj_setState(m, d, states[i], spec)
        mujoco.mj_kinematics(m, d)
        gaps[i] = _gap(m, d)
    return MujocoRun(theta, gaps, wall)


def _gap(m: mujoco.MjModel, d: mujoco.MjData) -> float:
    worst = 0.0
    for e in range(m.neq):
        a, b = m.eq_obj1id[e], m.eq_obj2id[e]
        worst = max(worst, float(np.linalg.norm(d.site_xpos[a] - d.site_xpos[b])))
    return worst


def tree_dynamics_difference(m: mujoco.MjModel, model: pin.Model, seed: int = 0) -> float:
    """Largest |M_mj − M_pin| and |bias_mj − bias_pin| relative to their size, at random (q, v).

    Checks the generated MJCF against the Pinocchio model it came from: mass matrix (CRBA)
    and bias forces (Coriolis, centrifugal and gravity; MuJoCo keeps joint damping out of
    them) of the open tree.
    """
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    pd = model.createData()
    worst = 0.0
    for _ in range(5):
        q = rng.uniform(-1.0, 1.0, model.nq)
        v = rng.uniform(-5.0, 5.0, model.nv)
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(m, d)
        mass = np.empty((m.nv, m.nv))
        for k in range(m.nv):
            unit = np.zeros(m.nv)
            unit[k] = 1.0
            column = np.zeros(m.nv)
            mujoco.mj_mulM(m, d, column, unit)
            mass[:, k] = column
        reference = pin.crba(model, pd, q)
        reference = np.triu(reference) + np.triu(reference, 1).T
        bias = pin.rnea(model, pd, q, v, np.zeros(model.nv))
        worst = max(
            worst,
            float(np.abs(mass - reference).max() / np.abs(reference).max()),
            float(np.abs(d.qfrc_bias - bias).max() / np.abs(bias).max()),
        )
    return worst


# ---------------------------------------------------------------------------- ours


class PythonLoopDynamics(ReducedDynamics):
    """The same model run by the Python DP5(4) loop (a subclass never takes the compiled
    direct loop, ``twin.direct_compiled.needs_python_loop``): the pre-compiled-loop cost."""


def our_dynamics(kind: type[ReducedDynamics] = ReducedDynamics) -> ReducedDynamics:
    mech = Mechanism.from_urdf(REPO / "urdf" / "exo_finger.urdf")
    return kind(mech, gravity=GRAVITY, friction=CrankFriction(viscous=CRANK_DAMPING))


def run_ours(dyn, dt: float, tolerance: float = DEFAULT_TOLERANCE):
    start = time.perf_counter()
    trajectory = simulate(dyn, PROFILE, DURATION, dt, tolerance=tolerance)
    wall = time.perf_counter() - start
    if trajectory.termination is not None:
        raise RuntimeError(trajectory.termination)
    return trajectory, wall


# ---------------------------------------------------------------------------- report


def _us(seconds: float) -> str:
    return f"{seconds * 1e6:.1f} µs"


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:.1f} ms" if seconds < 10 else f"{seconds:.2f} s"


def _err(value: float) -> str:
    return f"{value:.1e} rad"


def theta_error(times: np.ndarray, theta: np.ndarray, reference) -> float:
    """max |θ − θ_ref| over ``times`` [rad] (reference on a finer grid, read at the times)."""
    ref_theta = np.interp(times, reference.time, reference.crank_angle)
    return float(np.max(np.abs(theta - ref_theta)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = parser.parse_args()
    repeats = 3 if args.quick else 7
    load_start = os.getloadavg()[0]

    dyn = our_dynamics()
    xml = mjcf_from_mechanism(dyn.mechanism)
    table_start = time.perf_counter()
    table = dyn.tabulate()
    table_build = time.perf_counter() - table_start

    # ---- 1. per-step cost at 1 ms, interleaved
    dt = 1e-3
    steps = round(DURATION / dt)
    default = MujocoSetting("MuJoCo defaults (Euler)", dt)
    m_default = default.model(xml)
    m_rk4 = MujocoSetting("MuJoCo RK4", dt, "RK4").model(xml)
    python_dyn = our_dynamics(PythonLoopDynamics)
    keys = ("rollout", "loop", "rk4", "direct", "direct_py", "tab")
    samples: dict[str, list[float]] = {k: [] for k in keys}
    gaps: dict[str, float] = {}
    for _ in range(repeats):
        run = run_mujoco(m_default, steps)
        samples["rollout"].append(run.wall / steps)
        gaps["rollout"] = float(run.gap.max())
        samples["loop"].append(run_mujoco(m_default, steps, python_loop=True).wall / steps)
        run = run_mujoco(m_rk4, steps)
        samples["rk4"].append(run.wall / steps)
        gaps["rk4"] = float(run.gap.max())
        trajectory, wall = run_ours(dyn, dt)
        samples["direct"].append(wall / steps)
        gaps["direct"] = float(trajectory.closure_residual.max())
        evaluations = trajectory.evaluations / steps
        trajectory, wall = run_ours(python_dyn, dt)
        samples["direct_py"].append(wall / steps)
        gaps["direct_py"] = float(trajectory.closure_residual.max())
        trajectory, wall = run_ours(table, dt)
        samples["tab"].append(wall / steps)
        gaps["tab"] = float(trajectory.closure_residual.max())
    med = {k: statistics.median(v) for k, v in samples.items()}

    print(
        f"# exotwin vs MuJoCo {mujoco.__version__}: {platform.machine()}, "
        f"{os.cpu_count()} cores, Python {platform.python_version()}, "
        f"Pinocchio {pin.__version__}, load average {load_start:.1f} at start\n"
    )
    gravity_model = pin.Model(dyn.mechanism.model)
    gravity_model.gravity.linear = np.array(GRAVITY)
    difference = tree_dynamics_difference(m_default, gravity_model)
    print(
        "MJCF check: mass matrix and bias forces of the open tree equal Pinocchio's to "
        f"{difference:.1e} (relative, 5 random states).\n"
    )
    print(f"## Per step at Δt = 1 ms ({steps} steps, median of {repeats} interleaved runs)\n")
    print("| pipeline | per step | vs `mj_step` (rollout) | largest loop gap over the run |")
    print("|---|---:|---:|---:|")
    rows = [
        ("MuJoCo `mj_step`, defaults, `mujoco.rollout` (C loop)", "rollout"),
        ("MuJoCo `mj_step`, defaults, Python loop", "loop"),
        ("MuJoCo `mj_step`, RK4 (4 stages like ours), rollout", "rk4"),
        (
            f'ours, `simulate(..., mode="direct")`, compiled loop ({evaluations:.1f} stages/step)',
            "direct",
        ),
        ("ours, direct, Python DP5(4) loop (custom-law path)", "direct_py"),
        ("ours, tabulated (table built once: " + _ms(table_build) + ")", "tab"),
    ]
    for label, key in rows:
        gap = gaps.get(key, gaps["rollout"])
        print(f"| {label} | {_us(med[key])} | {med[key] / med['rollout']:.2f}× | {gap:.1e} m |")
    print()

    # ---- 2. accuracy and cost per simulated second
    reference, reference_wall = run_ours(dyn, REFERENCE_DT)
    ref_steps = round(DURATION / REFERENCE_DT)
    mj_ref = run_mujoco(MujocoSetting("ref", REFERENCE_DT, "RK4", tight=True).model(xml), ref_steps)
    grid = np.arange(1, ref_steps + 1) * REFERENCE_DT
    cross = theta_error(grid, mj_ref.theta, reference)
    settings = [
        MujocoSetting("defaults (Euler), 1 ms", 1e-3),
        MujocoSetting("RK4, default solref/solimp, 1 ms", 1e-3, "RK4"),
        MujocoSetting("RK4, stiffest, 2 ms", 2e-3, "RK4", tight=True),
        MujocoSetting("RK4, stiffest, 1 ms", 1e-3, "RK4", tight=True),
        MujocoSetting("RK4, stiffest, 0.5 ms", 5e-4, "RK4", tight=True),
        MujocoSetting("RK4, stiffest, 0.2 ms", 2e-4, "RK4", tight=True),
        MujocoSetting("RK4, stiffest, 0.1 ms", 1e-4, "RK4", tight=True),
        MujocoSetting("RK4, stiffest, 0.05 ms", 5e-5, "RK4", tight=True),
    ]
    ours_dts = [2e-2, 1e-2, 5e-3, 4e-3, 2.5e-3, 2e-3, 1e-3, 5e-4, 1e-4]
    # every configuration once per repetition, repetitions interleaved
    jobs: list[tuple[str, object]] = [("mujoco", setting) for setting in settings]
    jobs += [(mode, step) for mode in ("direct", "tabulated") for step in ours_dts]
    # looser tolerances on coarse grids: ours at MuJoCo's accuracies rather than far beyond
    jobs += [
        (mode, (step, tolerance))
        for mode in ("direct", "tabulated")
        for step in (2e-2, 1e-2)
        for tolerance in LOOSE_TOLERANCES
    ]
    models = {setting: setting.model(xml) for setting in settings}
    walls: dict[tuple[str, object], list[float]] = {job: [] for job in jobs}
    last: dict[tuple[str, object], object] = {}
    for _ in range(max(3, repeats // 2)):
        for job in jobs:
            kind, what = job
            if kind == "mujoco":
                run = run_mujoco(models[what], round(DURATION / what.dt))
                walls[job].append(run.wall)
                last[job] = run
            else:
                step, tolerance = what if isinstance(what, tuple) else (what, DEFAULT_TOLERANCE)
                trajectory, wall = run_ours(dyn if kind == "direct" else table, step, tolerance)
                walls[job].append(wall)
                last[job] = trajectory
    mj_rows, our_rows = [], []
    for job in jobs:
        kind, what = job
        cost = statistics.median(walls[job]) / DURATION
        if kind == "mujoco":
            run = last[job]
            grid = np.arange(1, len(run.theta) + 1) * what.dt
            error = theta_error(grid, run.theta, reference)
            mj_rows.append((what.label, error, cost, float(run.gap.max())))
        else:
            trajectory = last[job]
            error = theta_error(trajectory.time[1:], trajectory.crank_angle[1:], reference)
            step, tolerance = what if isinstance(what, tuple) else (what, DEFAULT_TOLERANCE)
            label = f"ours, {kind}, {step * 1e3:g} ms"
            if tolerance != DEFAULT_TOLERANCE:
                label += f", tolerance {tolerance:g}"
            our_rows.append((label, error, cost, float(trajectory.closure_residual.max())))
    # physics agreement at the step the service uses: MuJoCo stiffest vs ours, both at 1 ms
    stiffest_1ms = next(s for s in settings if s.tight and s.dt == 1e-3)
    mj_1ms = last[("mujoco", stiffest_1ms)]
    ours_1ms = last[("direct", 1e-3)]
    agreement = float(np.max(np.abs(mj_1ms.theta - ours_1ms.crank_angle[1:])))
    print(
        "## θ accuracy and cost per simulated second\n\n"
        f"Reference: ours, direct, Δt = {REFERENCE_DT * 1e3:g} ms ({_ms(reference_wall)}); "
        f"MuJoCo RK4 at its stiffest settings at the same Δt differs from it by "
        f"max |Δθ| = {cross:.1e} rad (largest gap {mj_ref.gap.max():.1e} m); at Δt = 1 ms, "
        f"MuJoCo stiffest vs ours direct: max |Δθ| = {agreement:.1e} rad. Costs: median of "
        f"{max(3, repeats // 2)} interleaved runs.\n"
    )
    print("| setting | max \\|θ − θ_ref\\| | cost per simulated s | largest loop gap |")
    print("|---|---:|---:|---:|")
    for label, error, cost, gap in [(f"MuJoCo {r[0]}", *r[1:]) for r in mj_rows] + our_rows:
        print(f"| {label} | {_err(error)} | {_ms(cost)} | {gap:.1e} m |")
    print()

    print("## Cost at equal θ accuracy\n")
    print(
        "| MuJoCo setting (θ error, cost per simulated s) | cheapest direct run of ours at "
        "least as accurate | ratio | cheapest tabulated run | ratio |"
    )
    print("|---|---|---:|---|---:|")
    for label, error, cost, _ in mj_rows:
        cells = []
        for mode in ("direct", "tabulated"):
            good = [r for r in our_rows if f", {mode}," in r[0] and r[1] <= error]
            if not good:
                cells += ["none", "—"]
                continue
            best = min(good, key=lambda r: r[2])
            cells += [
                f"{best[0].split(f', {mode}, ')[-1]} ({_err(best[1])}, {_ms(best[2])})",
                f"{best[2] / cost:.2f}×",
            ]
        print(f"| {label} ({_err(error)}, {_ms(cost)}) | " + " | ".join(cells) + " |")
    print()
    print(f"Load average at the end: {os.getloadavg()[0]:.1f}.")


if __name__ == "__main__":
    main()
