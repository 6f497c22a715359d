"""Compiled stages of the twin: the direct θ-terms stage and the tabulated RK4 loop.

``twin/closed_chain.cpp`` performs the same sequence of Pinocchio algorithms as
:meth:`ReducedDynamics.theta_terms <twin.dynamics.ReducedDynamics.theta_terms>` in Python —
Gauss-Newton closure with backtracking, joint-limit check, B, exact dB/dθ, CRBA, RNEA,
generalized gravity, fingertip position and lever — against Pinocchio's C++ API (the headers
and ``libpinocchio_default`` that the ``pin`` wheel ships; Eigen from ``cmeel-eigen``). The
model is rebuilt in C++ from the numbers of the Python ``pin.Model``, so both sides compute
on the same model; ``tests/test_native.py`` checks every output against the Python path.

``twin/tabulated_rk4.cpp`` is the RK4 loop of :mod:`twin.integrator` (profile-breakpoint
splits, contact events by Illinois regula falsi, each side in its own regime) on the
right-hand side of :class:`~twin.tabulated.TabulatedDynamics` (piecewise cubics in θ);
:class:`twin.tabulated_compiled.TabulatedRK4` runs it for ramp–hold–release profiles and
sequences.

The library is compiled once per source/Pinocchio version (about a minute with g++) by
``exotwin native build`` — both README commands run it — and cached under
``$EXOTWIN_NATIVE_DIR`` (default ``<venv>/var/exotwin-native``). Without it (no compiler,
an unsupported joint type) the twin runs its pure-Python path and says so in
:func:`status`.
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import itertools
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from .exceptions import TwinError

__all__ = [
    "JOINT_TYPES",
    "NativeChain",
    "NativeUnavailable",
    "build",
    "declare_signatures",
    "library_path",
    "load",
    "status",
]

SOURCE = Path(__file__).with_name("closed_chain.cpp")
SOURCES = (
    SOURCE,
    Path(__file__).with_name("tabulated_rk4.cpp"),
    Path(__file__).with_name("direct_dp5.cpp"),
)
#: Headers the sources include (part of the build key, so editing one rebuilds).
HEADERS = (
    Path(__file__).with_name("dp5_core.hpp"),
    Path(__file__).with_name("fast_tanh.hpp"),
)

#: Pinocchio joint short names the compiled stage rebuilds, with their type codes
#: (the same table as ``exo_chain_create`` in closed_chain.cpp).
JOINT_TYPES = {
    "JointModelRX": 0,
    "JointModelRY": 1,
    "JointModelRZ": 2,
    "JointModelRevoluteUnaligned": 3,
    "JointModelRUBX": 4,
    "JointModelRUBY": 5,
    "JointModelRUBZ": 6,
    "JointModelRevoluteUnboundedUnaligned": 7,
    "JointModelPX": 8,
    "JointModelPY": 9,
    "JointModelPZ": 10,
    "JointModelPrismaticUnaligned": 11,
}

# Status codes of exo_chain_terms.
OK, NOT_CONVERGED, SINGULAR, LIMIT, PREDICTOR_REJECTED = 0, 1, 2, 3, 4

# The compile definitions libpinocchio's CMake config exports (lib/cmake/pinocchio).
_DEFINES = (
    "-DPINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION",
    "-DBOOST_MPL_LIMIT_LIST_SIZE=30",
    "-DBOOST_MPL_LIMIT_VECTOR_SIZE=30",
    "-DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
)
_FLAGS = ("-O2", "-std=c++17", "-shared", "-fPIC", "-pthread", "-DNDEBUG")


class NativeUnavailable(TwinError):
    """The compiled stage cannot be built or loaded (the reason says why)."""


def _prefix() -> Path:
    """The cmeel prefix of the installed ``pin`` wheel (headers and libraries)."""
    for entry in sys.path:
        candidate = Path(entry) / "cmeel.prefix"
        if (candidate / "include" / "pinocchio").is_dir():
            return candidate
    raise NativeUnavailable(
        "Pinocchio's C++ headers were not found (no cmeel.prefix/include/pinocchio on "
        "sys.path); install the 'pin' wheel"
    )


def _compiler() -> list[str]:
    return shlex.split(os.environ.get("CXX", "g++"))


def _key() -> str:
    digest = hashlib.sha256(b"".join(path.read_bytes() for path in (*SOURCES, *HEADERS)))
    digest.update(pin.__version__.encode())
    digest.update(" ".join([*_compiler(), *_FLAGS, *_DEFINES]).encode())
    return digest.hexdigest()[:16]


def library_path() -> Path:
    """Where the compiled library for this source and Pinocchio version lives."""
    root = os.environ.get("EXOTWIN_NATIVE_DIR")
    directory = Path(root) if root else Path(sys.prefix) / "var" / "exotwin-native"
    return directory / f"closed_chain-{_key()}.so"


def build(force: bool = False, verbose: bool = False) -> Path:
    """Compile closed_chain.cpp and tabulated_rk4.cpp (once; a file lock serialises builds).

    Returns:
        The library path.

    Raises:
        NativeUnavailable: No compiler, no headers, or the compiler failed (its last lines).
    """
    target = library_path()
    if target.is_file() and not force:
        return target
    prefix = _prefix()
    eigen = prefix / "include" / "eigen3"
    if not (eigen / "Eigen").is_dir():
        raise NativeUnavailable(f"Eigen headers not found in {eigen}; install 'cmeel-eigen'")
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target.parent / ".build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if target.is_file() and not force:
            return target
        partial = target.with_suffix(f".{os.getpid()}.tmp")
        lib = (prefix / "lib").resolve()
        command = [
            *_compiler(),
            *_FLAGS,
            *_DEFINES,
            f"-I{prefix / 'include'}",
            f"-I{eigen}",
            *[str(source) for source in SOURCES],
            "-o",
            str(partial),
            f"-L{lib}",
            "-lpinocchio_default",
            f"-Wl,-rpath,{lib}",
        ]
        if verbose:
            print("exotwin: compiling the native θ-terms stage (about a minute) ...", flush=True)
        start = time.perf_counter()
        try:
            result = subprocess.run(command, capture_output=True, text=True, check=False)
        except FileNotFoundError as error:
            raise NativeUnavailable(f"no C++ compiler: {error}") from error
        if result.returncode != 0:
            partial.unlink(missing_ok=True)
            tail = "\n".join(result.stderr.strip().splitlines()[-15:])
            *first, last = (source.name for source in SOURCES)
            names = f"{', '.join(first)} and {last}"
            raise NativeUnavailable(f"compiling {names} failed:\n{tail}")
        partial.replace(target)
        if verbose:
            print(f"exotwin: built {target} in {time.perf_counter() - start:.0f} s", flush=True)
    return target


_library: ctypes.CDLL | None = None
_reason = "not loaded yet"


def load(build_if_missing: bool = False) -> ctypes.CDLL | None:
    """The loaded library, or ``None`` (then :func:`status` says why)."""
    global _library, _reason
    if _library is not None:
        return _library
    if os.environ.get("EXOTWIN_NATIVE", "1") == "0":
        _reason = "disabled by EXOTWIN_NATIVE=0"
        return None
    try:
        path = build() if build_if_missing else library_path()
        if not path.is_file():
            _reason = f"not built ({path} missing; run 'exotwin native build')"
            return None
        library = ctypes.CDLL(str(path))
    except (NativeUnavailable, OSError) as error:
        _reason = str(error)
        return None
    declare_signatures(library)
    _library = library
    _reason = f"loaded {path}"
    return library


def declare_signatures(library: ctypes.CDLL) -> None:
    """Set the ctypes argument and result types of every exported function of the compiled
    library (``exo_tab_probe``, the tests' entry point, included)."""
    double_p, int_p = ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_int)
    library.exo_chain_create.restype = ctypes.c_void_p
    library.exo_chain_create.argtypes = [
        ctypes.c_int,
        int_p,
        int_p,
        double_p,
        double_p,
        double_p,
        double_p,
        ctypes.c_int,
        ctypes.c_int,
        int_p,
        double_p,
        ctypes.c_int,
        ctypes.c_int,
        ctypes.c_int,
        int_p,
        double_p,
        double_p,
        ctypes.c_double,
        int_p,
        double_p,
    ]
    library.exo_chain_destroy.argtypes = [ctypes.c_void_p]
    library.exo_chain_forget.argtypes = [ctypes.c_void_p]
    library.exo_chain_profile.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p]
    library.exo_chain_multipliers.restype = None
    library.exo_chain_multipliers.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    library.exo_least_norm_multipliers.restype = ctypes.c_long
    library.exo_least_norm_multipliers.argtypes = [
        ctypes.c_long,
        ctypes.c_int,
        ctypes.c_int,
        ctypes.c_int,
        *[ctypes.c_void_p] * 4,
    ]
    library.exo_chain_terms.restype = ctypes.c_int
    library.exo_chain_terms.argtypes = [
        ctypes.c_void_p,
        ctypes.c_double,
        ctypes.c_void_p,
        ctypes.c_double,
        ctypes.c_int,
        ctypes.c_void_p,
    ]
    long_p = ctypes.POINTER(ctypes.c_long)
    library.exo_tab_create.restype = ctypes.c_void_p
    library.exo_tab_create.argtypes = [
        ctypes.c_void_p,
        ctypes.c_long,
        ctypes.c_int,
        *[ctypes.c_double] * 8,
        ctypes.c_void_p,
        ctypes.c_void_p,
        ctypes.c_long,
        ctypes.c_void_p,
        ctypes.c_long,
        ctypes.c_void_p,
        ctypes.c_long,
    ]
    library.exo_tab_destroy.argtypes = [ctypes.c_void_p]
    library.exo_tab_run.restype = ctypes.c_int
    library.exo_tab_run.argtypes = [
        ctypes.c_void_p,
        ctypes.c_double,
        ctypes.c_long,
        ctypes.c_long,
        *[ctypes.c_void_p] * 5,
        long_p,
        long_p,
        double_p,
    ]
    library.exo_tab_probe.restype = ctypes.c_int
    library.exo_tab_probe.argtypes = [
        ctypes.c_void_p,
        *[ctypes.c_double] * 3,
        ctypes.c_int,
        ctypes.c_double,
        double_p,
    ]


def least_norm_multipliers(
    jacobian: np.ndarray, generalized_force: np.ndarray, dependent: np.ndarray
) -> np.ndarray | None:
    """Loop multipliers λ = A_dep (A_depᵀ A_dep)⁻¹ f_dep of n states, compiled.

    The batched form of :meth:`~twin.mechanism.Mechanism.loop_multipliers` that
    :meth:`~twin.dynamics.ReducedDynamics.loads_and_cuff_forces_stacked` uses for a run's
    cuff forces (one C call instead of numpy's per-matrix solves).

    Args:
        jacobian: Constraint Jacobians A (n, 3·n_loops, nv).
        generalized_force: f (n, nv) [N·m].
        dependent: Velocity indices of the dependent joints (n_dep,).

    Returns:
        λ (n, 3·n_loops) [N], or ``None`` when the library is not loaded or a normal matrix
        is not positive definite (the caller's numpy path then decides).
    """
    library = load()
    if library is None or not hasattr(library, "exo_least_norm_multipliers"):
        return None
    jacobian = np.ascontiguousarray(jacobian, dtype=float)
    force = np.ascontiguousarray(generalized_force, dtype=float)
    n, rows, nv = jacobian.shape
    index = np.ascontiguousarray(dependent, dtype=np.intc)
    out = np.empty((n, rows))
    failed = library.exo_least_norm_multipliers(
        n,
        rows,
        nv,
        len(index),
        index.ctypes.data,
        jacobian.ctypes.data,
        force.ctypes.data,
        out.ctypes.data,
    )
    return None if failed else out


def status() -> str:
    """Whether the compiled stage is in use, and why not if it is not."""
    return _reason if _library is None else f"in use ({_reason.removeprefix('loaded ')})"


def _placement(se3: pin.SE3) -> list[float]:
    return [*se3.rotation.ravel(), *se3.translation]


def _ints(values) -> ctypes.Array:
    return (ctypes.c_int * max(1, len(values)))(*[int(v) for v in values])


def _doubles(values) -> ctypes.Array:
    values = [float(v) for v in values]
    return (ctypes.c_double * max(1, len(values)))(*values)


@dataclass(frozen=True)
class _Layout:
    """The output buffer of ``exo_chain_terms`` (the order its comment in closed_chain.cpp
    gives): q, B, dB/dθ, A, M, 4 scalars, fingertip position, lever, g(q), velocity bias,
    J_ce, status payload."""

    nq: int
    nv: int
    rows: int

    @property
    def slices(self) -> list[slice]:
        """One slice per block, in buffer order (the payload last)."""
        nq, nv, rows = self.nq, self.nv, self.rows
        sizes = [nq, nv, nv, rows * nv, nv * nv, 4, 3, 3, nv, nv, 3 * nv, 3]
        edges = np.cumsum([0, *sizes]).tolist()
        return [slice(start, end) for start, end in itertools.pairwise(edges)]

    @property
    def size(self) -> int:
        return self.slices[-1].stop


class NativeChain:
    """The compiled stage for one model (with its gravity) and closure spec.

    Args:
        model: The Pinocchio model the dynamics uses (gravity included).
        mechanism: Its :class:`~twin.mechanism.Mechanism` (loops, crank, contact frame).
        predictor_reach: Largest crank step / joint change of the predictor [rad].

    Raises:
        NativeUnavailable: The library is not available or the model has a joint type the
            compiled stage does not rebuild.
    """

    def __init__(self, model: pin.Model, mechanism, predictor_reach: float):
        library = load()
        if library is None:
            raise NativeUnavailable(_reason)
        joints = model.joints[1:]
        types = []
        for joint in joints:
            name = joint.shortname()
            if name not in JOINT_TYPES:
                raise NativeUnavailable(
                    f"joint type {name} is not rebuilt by the compiled stage; "
                    f"types: {sorted(JOINT_TYPES)}"
                )
            types.append(JOINT_TYPES[name])
        axes: list[float] = []
        for joint in joints:
            axis = getattr(joint.extract(), "axis", None)
            axes.extend(np.asarray(axis, dtype=float) if axis is not None else (0.0, 0.0, 0.0))
        placements, inertias = [], []
        for joint in joints:
            placements.extend(_placement(model.jointPlacements[joint.id]))
            inertia = model.inertias[joint.id]
            inertias.extend([inertia.mass, *inertia.lever, *inertia.inertia.ravel()])
        points = [frame for pair in mechanism.loop_frame_ids for frame in pair]
        contact = mechanism.contact_frame_id
        if contact is not None:
            points.append(contact)
        point_joints = [model.frames[f].parentJoint for f in points]
        point_placements = [v for f in points for v in _placement(model.frames[f].placement)]
        bounded = mechanism._bounded
        self._library = library
        handle = library.exo_chain_create(
            len(joints),
            _ints(types),
            _ints([model.parents[joint.id] for joint in joints]),
            _doubles(placements),
            _doubles(axes),
            _doubles(inertias),
            _doubles(model.gravity.linear),
            int(model.getJointId(mechanism.independent_joint)),
            len(points),
            _ints(point_joints),
            _doubles(point_placements),
            mechanism.n_loops,
            int(contact is not None),
            len(bounded),
            _ints([index for _, index, _, _ in bounded]),
            _doubles([lower for _, _, lower, _ in bounded]),
            _doubles([upper for _, _, _, upper in bounded]),
            float(predictor_reach),
            _ints([int(flag) for flag in mechanism._bounded_periodic]),
            _doubles(model.armature),
        )
        if not handle:
            raise NativeUnavailable("exo_chain_create rejected the model")
        self._handle = ctypes.c_void_p(handle)
        self.layout = _Layout(model.nq, model.nv, 3 * mechanism.n_loops)
        self._buffer = np.zeros(self.layout.size)
        self._buffer_address = self._buffer.ctypes.data
        self._terms = library.exo_chain_terms
        self._multipliers = library.exo_chain_multipliers
        n_rotations = mechanism.n_loops + int(contact is not None)
        self._multipliers_out = np.zeros(3 * mechanism.n_loops + 9 * n_rotations)

    def __del__(self):
        handle = getattr(self, "_handle", None)
        if handle is not None and handle.value:
            self._library.exo_chain_destroy(handle)
            self._handle = ctypes.c_void_p()  # NULL: destroyed once

    def terms(
        self, theta: float, guess: np.ndarray | None, tolerance: float, max_iterations: int = 30
    ) -> tuple[int, np.ndarray]:
        """(status code, a fresh copy of the output buffer) for one evaluation at θ [rad].

        ``guess=None`` starts from the second-order predictor of the last accepted solution.
        """
        address = None
        if guess is not None:
            guess = np.ascontiguousarray(guess, dtype=float)
            address = guess.ctypes.data
        code = self._terms(
            self._handle, theta, address, tolerance, max_iterations, self._buffer_address
        )
        return code, self._buffer.copy()

    def multipliers(self, generalized_force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Loop multipliers and point rotations at the pose of the last successful
        :meth:`terms` call (``exo_chain_multipliers``; only valid right after one).

        Args:
            generalized_force: f (nv,) [N·m], in the range of Aᵀ.

        Returns:
            (λ (3·n_loops,) [N], world rotations (n_loops [+ 1], 3, 3) of each loop's
            ``frame_b`` and then of the contact frame), fresh arrays.
        """
        force = np.ascontiguousarray(generalized_force, dtype=float)
        out = self._multipliers_out
        self._multipliers(self._handle, force.ctypes.data, out.ctypes.data)
        rows = self.layout.rows
        return out[:rows].copy(), out[rows:].reshape(-1, 3, 3).copy()

    def forget(self) -> None:
        """Drop the predictor's last solution."""
        self._library.exo_chain_forget(self._handle)

    #: Sections of one compiled evaluation, in :meth:`read_profile` order.
    SECTIONS = (
        "loop closure Φ(q)=0",
        "B(q)",
        "fingertip position and lever",
        "Ḃ: exact dB/dθ",
        "CRBA + RNEA + gravity",
        "output copy",
    )

    def profile(self, enable: bool) -> None:
        """Switch per-section wall-time accounting on or off (benchmarks only)."""
        self._profiling = bool(enable)
        self._library.exo_chain_profile(self._handle, int(enable), None)

    def read_profile(self) -> tuple[dict[str, float], int]:
        """({section: accumulated wall time [s]}, number of timed calls); resets them."""
        out = np.zeros(7)
        enabled = int(getattr(self, "_profiling", False))
        self._library.exo_chain_profile(self._handle, enabled, out.ctypes.data)
        seconds = {name: float(ns) * 1e-9 for name, ns in zip(self.SECTIONS, out[:6], strict=True)}
        return seconds, int(out[6])


def main(argv: list[str] | None = None) -> int:
    """``exotwin native build|status`` (also ``python -m twin.native``)."""
    args = sys.argv[1:] if argv is None else argv
    command = args[0] if args else "status"
    if command == "build":
        try:
            path = build(force="--force" in args, verbose=True)
        except NativeUnavailable as error:
            print(f"exotwin: native stage unavailable, the twin uses its Python path: {error}")
            return 1
        print(f"exotwin: native stage ready: {path}")
        return 0
    if command == "status":
        load()
        print(status())
        return 0
    print("usage: python -m twin.native [build [--force] | status]", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
