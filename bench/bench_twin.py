"""Benchmarks of the twin against the seed paper's pipeline, side by side in one run.

Prints (as Markdown tables):
1. the paper's Fig. 6: mean wall time per step and its per-section breakdown, for our
   direct pipeline, our tabulated pipeline and the paper's (``mode="paper"``: bounded TRF
   closure, least-squares B, finite-difference Ḃ, semi-implicit Euler), with ratios;
2. the paper's Δt sweep {0.1, 0.5, 1, 2} ms: θ error against a converged reference;
3. the tabulated twin: table build time and a 10 s plan at 1 kHz.

Run: ``.venv/bin/python bench/bench_twin.py`` (about two minutes on 2 cores). The direct
pipeline runs the compiled θ-terms stage when it is built (``exotwin native build``,
which both README commands run) and is also timed with the Python stage.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pinocchio as pin

from twin import (
    CrankFriction,
    ElasticObject,
    Mechanism,
    ProfileSequence,
    RampHoldRelease,
    ReducedDynamics,
    healthy_index_passive,
    simulate,
)
from twin.direct_compiled import needs_python_loop
from twin.tabulated_compiled import TabulatedRK4

REPO = Path(__file__).resolve().parents[1]
PROFILE = RampHoldRelease(peak_torque=0.3, ramp_up=0.5, hold=1.5, ramp_down=0.5)
DURATION = 3.0


class PythonLoopDynamics(ReducedDynamics):
    """The same model run by the Python DP5(4) loop (a subclass never takes the compiled
    direct loop, ``twin.direct_compiled.needs_python_loop``)."""


def scenario(
    native: bool | None = None, kind: type[ReducedDynamics] = ReducedDynamics
) -> ReducedDynamics:
    """The paper's excitation: ramp–hold–release into an elastic object, passive finger.

    ``native`` picks the θ-terms stage of the direct model (None: compiled if built);
    ``kind`` the class (:class:`PythonLoopDynamics`: the Python loop on the same stage).
    """
    mech = Mechanism.from_urdf(REPO / "urdf" / "exo_finger.urdf")
    return kind(
        mech,
        friction=CrankFriction(viscous=1e-3),
        passive=healthy_index_passive(damping=5e-3),
        contact=ElasticObject.touching_at(mech, 1.0, radius=0.02, stiffness=2500.0, damping=2.0),
        native=native,
    )


def per_call(function: Callable[[int], object], count: int, repeat: int = 3) -> float:
    """Best-of-``repeat`` mean wall time of ``function(i)`` over ``count`` calls [s]."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        for i in range(count):
            function(i)
        best = min(best, (time.perf_counter() - start) / count)
    return best


def wall_per_step(run: Callable[[], object], steps: int, repeat: int = 3) -> float:
    return min(_timed(run) for _ in range(repeat)) / steps


def _timed(run: Callable[[], object]) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def breakdown(dyn: ReducedDynamics) -> list[tuple[str, float, float]]:
    """Per-section mean cost per step [s] of ours (4 RK4 stages) and the paper's (1 stage)."""
    mech, model, data = dyn.mechanism, dyn.model, dyn.data
    reference = simulate(dyn.tabulate(), PROFILE, DURATION, 1e-3)
    thetas = reference.crank_angle
    configurations = reference.q
    n = len(thetas) - 1
    rows = []

    # closure: ours from the second-order predictor, the paper's TRF warm-started
    directions = [mech.motion_direction(q) for q in configurations]
    derivatives = [
        mech.motion_direction_derivative(q, B)
        for q, B in zip(configurations, directions, strict=True)
    ]

    def ours_closure(i: int) -> None:
        step = thetas[i + 1] - thetas[i]
        guess = pin.integrate(
            model, configurations[i], step * (directions[i] + 0.5 * step * derivatives[i])
        )
        mech._newton(thetas[i + 1], guess, 1e-10)

    def paper_closure(i: int) -> None:
        mech.close(thetas[i + 1], configurations[i], method="trf")

    jacobians = [mech.constraint_jacobian(q) for q in configurations]

    def ours_direction(i: int) -> None:
        mech.motion_direction(configurations[i], jacobians[i])

    def paper_direction(i: int) -> None:
        jac = mech.constraint_jacobian(configurations[i])
        np.linalg.lstsq(jac[:, mech.dependent_indices], -jac[:, mech.independent_index], rcond=None)

    def ours_derivative(i: int) -> None:
        mech.motion_direction_derivative(configurations[i], directions[i], jacobians[i])

    def paper_derivative(i: int) -> None:
        (directions[i + 1] - directions[i]) / 1e-3

    def rigid_body(i: int) -> None:
        q, B = configurations[i], directions[i]
        pin.crba(model, data, q)
        pin.rnea(model, data, q, B, derivatives[i])
        pin.computeGeneralizedGravity(model, data, q)

    sample = min(n, 1500)
    stages = 4  # classic RK4
    compiled = None
    if dyn.uses_native:
        native = dyn._native

        def compiled_stage(i: int) -> None:
            native.terms(thetas[i + 1], configurations[i], 1e-10)

        compiled = stages * per_call(compiled_stage, sample)
    for name, ours, paper in (
        ("loop closure Φ(q)=0", ours_closure, paper_closure),
        ("B(q) (least squares)", ours_direction, paper_direction),
        ("Ḃ: exact dB/dθ vs finite difference", ours_derivative, paper_derivative),
        ("CRBA + RNEA + gravity", rigid_body, rigid_body),
    ):
        rows.append(
            (
                name,
                stages * per_call(ours, sample),
                per_call(paper, min(sample, 400) if paper is paper_closure else sample),
            )
        )
    if compiled is not None:
        rows.append(("all of the above, compiled stage (one C call)", compiled, float("nan")))
    return rows


def compiled_breakdown(dyn: ReducedDynamics, steps: int) -> tuple[list[tuple[str, float]], float]:
    """Per-section cost per step of the compiled direct pipeline, timed inside a real run.

    Returns the C++ sections [s per step] and the run's wall time per step [s]; the rest is
    the Python around the compiled stage (RK4 arithmetic, loads, contact-event check).
    """
    native = dyn._native
    native.profile(True)
    native.read_profile()  # reset
    start = time.perf_counter()
    simulate(dyn, PROFILE, DURATION, 1e-3, mode="direct")
    wall = (time.perf_counter() - start) / steps
    sections, calls = native.read_profile()
    native.profile(False)
    rows = [(name, seconds / steps) for name, seconds in sections.items()]
    rows.append((f"(compiled evaluations per step: {calls / steps:.2f})", float("nan")))
    return rows, wall


def tabulated_loops(table, steps: int) -> tuple[float | None, float]:
    """Per-step cost [s] of the tabulated integration loop alone: compiled (None if not
    built), Python — the same error-controlled Dormand–Prince loop with events."""
    from twin.integrator import integrate
    from twin.tabulated import OutOfTable
    from twin.tabulated_compiled import TabulatedRK4

    times = np.arange(steps + 1) * 1e-3
    breakpoints = list(PROFILE.breakpoints())

    def python_loop() -> None:
        integrate(
            table._stage,
            PROFILE,
            times,
            0.0,
            0.0,
            table.theta_range,
            (OutOfTable,),
            breakpoints=breakpoints,
            gap=table.contact_gap,
        )

    compiled = TabulatedRK4.for_run(table, PROFILE, 1e-3, breakpoints, float(times[-1]))
    compiled_step = None
    if compiled is not None:
        compiled_step = wall_per_step(lambda: compiled.integrate(times, 0.0, 0.0), steps, repeat=7)
    return compiled_step, wall_per_step(python_loop, steps, repeat=3)


def tolerance_sweep(table, reference) -> list[tuple[float, float, float, float, float]]:
    """(tolerance, max |θ − θ_ref| [rad], evaluations per output step, energy residual
    relative to peak KE, wall time [s]) of the tabulated 3 s run at Δt = 1 ms."""
    rows = []
    for tolerance in (1e-4, 1e-6, 1e-8, 1e-10):
        start = time.perf_counter()
        run = simulate(table, PROFILE, DURATION, 1e-3, tolerance=tolerance)
        wall = time.perf_counter() - start
        error = float(np.abs(run.crank_angle - reference.crank_angle[::100][: len(run)]).max())
        rows.append(
            (tolerance, error, run.evaluations / (len(run) - 1), run.energy_balance_relative, wall)
        )
    return rows


def rms_relative(run, reference, stride: int) -> float:
    ref = reference.crank_angle[::stride][: len(run.crank_angle)]
    return float(np.sqrt(np.mean((run.crank_angle - ref) ** 2)) / np.sqrt(np.mean(ref**2)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="skip the slow Δt = 0.1 ms direct/paper runs"
    )
    args = parser.parse_args()
    dyn = scenario()
    python_dyn = scenario(native=False)
    table = dyn.tabulate()
    steps = int(DURATION / 1e-3)
    print(
        f"# exotwin twin benchmark — {platform.processor() or platform.machine()}, Python {platform.python_version()}, Pinocchio {pin.__version__}"
    )
    print(
        f"scenario: ramp–hold–release {PROFILE.peak_torque} N·m ({PROFILE.ramp_up}/{PROFILE.hold}/{PROFILE.ramp_down} s) into an elastic object (2.5 N/mm), healthy passive MCP/PIP, {DURATION} s at Δt = 1 ms\n"
    )

    # 1. per-step cost (Fig. 6)
    paper_step = wall_per_step(
        lambda: simulate(dyn, PROFILE, DURATION, 1e-3, mode="paper"), steps, repeat=1
    )
    direct_step = wall_per_step(
        lambda: simulate(dyn, PROFILE, DURATION, 1e-3, mode="direct"), steps, repeat=3
    )
    python_step = wall_per_step(
        lambda: simulate(python_dyn, PROFILE, DURATION, 1e-3, mode="direct"), steps, repeat=2
    )
    loop_dyn = scenario(kind=PythonLoopDynamics)
    python_loop_step = wall_per_step(
        lambda: simulate(loop_dyn, PROFILE, DURATION, 1e-3, mode="direct"), steps, repeat=2
    )
    tabulated_step = wall_per_step(
        lambda: simulate(table, PROFILE, DURATION, 1e-3), steps, repeat=5
    )
    paper_run = simulate(dyn, PROFILE, DURATION, 1e-3, mode="paper")
    direct_run = simulate(dyn, PROFILE, DURATION, 1e-3, mode="direct")
    print("## Mean wall time per step (paper Fig. 6), Δt = 1 ms\n")
    print("| pipeline | per step | vs paper | max closure residual |")
    print("|---|---:|---:|---:|")
    print(
        f"| paper (TRF closure, FD Ḃ, semi-implicit Euler) | {paper_step * 1e6:8.1f} µs | 1.0× | {paper_run.closure_residual.max():.1e} m |"
    )
    stage = "compiled θ-terms stage" if dyn.uses_native else "Python stage: compiled one NOT built"
    print(
        f"| ours, direct (Gauss-Newton, exact Ḃ, DP5(4) error control: {direct_run.evaluations / steps:.1f} closures/step; {stage}; whole loop compiled: {needs_python_loop(dyn, PROFILE) or 'yes'}) | {direct_step * 1e6:8.1f} µs | {paper_step / direct_step:.1f}× | {direct_run.closure_residual.max():.1e} m |"
    )
    print(
        f"| ours, direct, Python DP5(4) loop on the compiled θ-terms stage (custom-law path) | {python_loop_step * 1e6:8.1f} µs | {paper_step / python_loop_step:.1f}× | |"
    )
    python_run = simulate(python_dyn, PROFILE, DURATION, 1e-3, mode="direct")
    print(
        f"| ours, direct, Python θ-terms stage (native=False) | {python_step * 1e6:8.1f} µs | {paper_step / python_step:.1f}× | {python_run.closure_residual.max():.1e} m |"
    )
    tab_residual = max(
        dyn.mechanism.closure_residual(q) for q in simulate(table, PROFILE, DURATION, 1e-3).q
    )
    print(
        f"| ours, tabulated (DP5(4) on interpolated θ-terms; whole run with every output) | {tabulated_step * 1e6:8.1f} µs | {paper_step / tabulated_step:.0f}× | {tab_residual:.1e} m |"
    )
    compiled_loop, python_loop = tabulated_loops(table, steps)
    if compiled_loop is not None:
        print(
            f"| … of which the RK4 loop, compiled (twin/tabulated_rk4.cpp) | {compiled_loop * 1e6:8.2f} µs | {paper_step / compiled_loop:.0f}× | |"
        )
    print(
        f"| … the same RK4 loop in Python (twin/integrator.py), for comparison | {python_loop * 1e6:8.2f} µs | {paper_step / python_loop:.0f}× | |"
    )
    print()
    print("### Per-section breakdown (mean per step)\n")
    print("| section | ours direct, Python stage (×4 stages) | paper (×1) |")
    print("|---|---:|---:|")
    for name, ours, paper in breakdown(dyn):
        paper_cell = "—" if paper != paper else f"{paper * 1e6:8.1f} µs"
        print(f"| {name} | {ours * 1e6:8.1f} µs | {paper_cell} |")
    print()
    if dyn.uses_native:
        rows, wall = compiled_breakdown(dyn, steps)
        print("### Compiled direct pipeline, timed inside a run (mean per step)\n")
        print("| section | per step |")
        print("|---|---:|")
        compiled_total = 0.0
        for name, per_step in rows:
            if per_step == per_step:
                compiled_total += per_step
                print(f"| {name} | {per_step * 1e6:6.2f} µs |")
            else:
                print(f"| {name} | |")
        print(
            f"| the rest (the loop around the stages, loads, events, outputs; Python only where the run falls back) | {(wall - compiled_total) * 1e6:6.2f} µs |"
        )
        print(f"| whole step (this run, timing on) | {wall * 1e6:6.2f} µs |")
        print()

    # 2. Δt sweep
    reference = simulate(table, PROFILE, DURATION, 1e-5, tolerance=1e-11)
    dts = [1e-4, 5e-4, 1e-3, 2e-3]
    print(
        "## Δt sweep: relative RMS error of θ against a converged reference (tabulated, Δt = 0.01 ms, tolerance 1e-11)\n"
    )
    print("| Δt | ours, tabulated | ours, direct | paper pipeline | paper vs its own 0.1 ms |")
    print("|---:|---:|---:|---:|---:|")
    paper_runs = {}
    for dt in dts:
        stride = round(dt / 1e-5)
        tab_error = rms_relative(simulate(table, PROFILE, DURATION, dt), reference, stride)
        if args.quick and dt < 5e-4:
            direct_error, paper_runs[dt] = float("nan"), None
        else:
            direct_error = rms_relative(simulate(dyn, PROFILE, DURATION, dt), reference, stride)
            paper_runs[dt] = simulate(dyn, PROFILE, DURATION, dt, mode="paper")
        paper_error = (
            rms_relative(paper_runs[dt], reference, stride)
            if paper_runs[dt] is not None
            else float("nan")
        )
        own = paper_runs.get(1e-4)
        own_error = (
            rms_relative(paper_runs[dt], own, round(dt / 1e-4))
            if own is not None and paper_runs[dt] is not None and dt > 1e-4
            else float("nan")
        )
        print(
            f"| {dt * 1e3:.1f} ms | {tab_error * 100:.2e} % | {direct_error * 100:.2e} % | {paper_error * 100:.2e} % | {own_error * 100:.2e} % |"
        )
    print()

    # 2b. cost of error control
    print("## Cost of error control: tabulated 3 s run at Δt = 1 ms against the same reference\n")
    print(
        "| tolerance [rad/s] | max θ error | RHS evaluations per output step | energy residual / peak KE | wall |"
    )
    print("|---:|---:|---:|---:|---:|")
    for tolerance, error, per_step, energy, wall in tolerance_sweep(table, reference):
        print(
            f"| {tolerance:.0e} | {error:.1e} rad | {per_step:.1f} | {energy:.1e} | {wall * 1e3:.1f} ms |"
        )
    print()

    # 3. tabulated planning speed
    build = min(_timed(lambda: dyn.tabulate()) for _ in range(2))
    plan = ProfileSequence([RampHoldRelease(0.3, 0.5, 1.5, 0.5, rest=0.5)], repetitions=4)
    times = [_timed(lambda: simulate(table, plan, 10.0, 1e-3)) for _ in range(7)]
    cpu = []
    for _ in range(7):
        start = time.process_time()
        run = simulate(table, plan, 10.0, 1e-3)
        cpu.append(time.process_time() - start)
    compiled = TabulatedRK4.for_run(table, plan, 1e-3, list(plan.breakpoints()), 10.0)
    grid = np.arange(10001) * 1e-3
    loop = []
    for _ in range(7):
        start = time.process_time()
        compiled.integrate(grid, 0.0, 0.0)
        loop.append(time.process_time() - start)
    print("## Tabulated twin (docs/model/reduced-dynamics.md)\n")
    print("| what | wall time |")
    print("|---|---:|")
    print(f"| build the table (1025 crank angles) | {build * 1e3:.0f} ms |")
    print(
        f"| 10 s plan at 1 kHz (10 001 steps, all outputs) | median {statistics.median(times) * 1e3:.0f} ms, best {min(times) * 1e3:.0f} ms |"
    )
    print(
        f"| the same, process CPU time | median {statistics.median(cpu) * 1e3:.1f} ms, best {min(cpu) * 1e3:.1f} ms |"
    )
    print(
        f"| of which the compiled loop, process CPU time | median {statistics.median(loop) * 1e3:.1f} ms ({run.substeps} sub-steps, {run.substeps - 10000} sub-step samples for the peaks) |"
    )
    print(f"\n(target ≤ 20 ms; load average now {os.getloadavg()[0]:.1f})")


if __name__ == "__main__":
    main()
