"""``exotwin mirror`` (live ROS 2 bridge) and ``exotwin replay BAG`` (recorded sessions).

Registered through ``app.cli._COMMAND_MODULES``. ``replay`` needs no ROS (rosbags reads the
bag); ``mirror`` needs the ``ros`` extra and says so when it is missing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_URDF", "build_mirror", "build_patient_mirror", "register"]

DEFAULT_URDF = Path(__file__).resolve().parents[1] / "urdf" / "exo_finger.urdf"
"""The nominal device committed with the repository."""

_ROS_MISSING = (
    "exotwin mirror needs the ROS 2 extra (rclpy and the message wheels), which is not "
    "installed in this Python:\n"
    "    pip install -e '.[ros]'      # ros-jazzy-rclpy[fastrtps], ros-jazzy-sensor-msgs, ...\n"
    "then run it from that environment (export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST to keep "
    "discovery on this machine). Import error: {error}"
)


def build_mirror(urdf: str | Path, **config: Any):
    """Load the mechanism and its reduced dynamics and wrap them in a mirror.

    Args:
        urdf: URDF path (``NAME.closure.yaml`` beside it).
        **config: :class:`app.live.mirror.MirrorConfig` fields.

    Returns:
        An :class:`app.live.mirror.Mirror`.
    """
    from app.live.mirror import Mirror, MirrorConfig
    from twin import Mechanism, ReducedDynamics

    mech = Mechanism.from_urdf(urdf)
    return Mirror(mech, ReducedDynamics(mech), MirrorConfig(**config))


def build_patient_mirror(key: str, database_url: str | None = None, **config: Any):
    """A mirror of the device fitted to a stored patient (geometry and passive finger).

    The fit is a private, uncached copy (:func:`patients.scaling.fit_patient` with
    ``cache=False``): the mirror's Pinocchio data are then used by its thread only.

    Args:
        key: Patient clinic code or id.
        database_url: SQLAlchemy URL (default: ``EXOTWIN_DATABASE_URL``, else the SQLite
            default); migrated first, as every ``exotwin patients`` command does.
        **config: :class:`app.live.mirror.MirrorConfig` fields.

    Returns:
        An :class:`app.live.mirror.Mirror`.

    Raises:
        patients.errors.PatientError: Unknown patient, or the device cannot be fitted.
    """
    from app.core.config import Settings
    from app.core.db import make_engine, run_migrations
    from app.live.mirror import Mirror, MirrorConfig
    from patients import store
    from patients.scaling import fit_patient
    from twin import ReducedDynamics

    url = database_url or Settings().resolved_database_url()
    run_migrations(url)
    engine = make_engine(url)
    try:
        profile = store.get_patient(engine, store.resolve_patient_id(engine, key))
    finally:
        engine.dispose()
    fitted = fit_patient(profile, cache=False)
    mech = fitted.mechanism
    return Mirror(mech, ReducedDynamics(mech, passive=fitted.passive), MirrorConfig(**config))


def _mirror_from_args(args: argparse.Namespace):
    limits = {"max_torque": args.max_torque, "max_velocity": args.max_velocity}
    if args.patient:
        return build_patient_mirror(args.patient, args.database_url, **limits)
    return build_mirror(args.urdf, **limits)


def _add_mirror_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--urdf",
        type=Path,
        default=DEFAULT_URDF,
        help="device URDF, closure spec beside it (default: the nominal device)",
    )
    parser.add_argument(
        "--patient",
        default=None,
        metavar="CODE",
        help="use the device fitted to this stored patient (code or id) and their passive "
        "finger model instead of --urdf",
    )
    parser.add_argument(
        "--database-url",
        default=None,
        help="patient database (default: EXOTWIN_DATABASE_URL, else SQLite var/exotwin.db)",
    )
    parser.add_argument(
        "--joint",
        default=None,
        help="crank joint name in the device's JointState (default: the spec's independent joint)",
    )
    parser.add_argument(
        "--max-torque",
        type=float,
        default=10.0,
        help="reject samples with |motor torque| above this [N·m] (default 10)",
    )
    parser.add_argument(
        "--max-velocity",
        type=float,
        default=50.0,
        help="reject samples with |crank velocity| above this [rad/s] (default 50)",
    )


def _run_mirror(args: argparse.Namespace) -> int:
    try:
        from app.live.ros_bridge import BridgeConfig, run_bridge
    except ImportError as error:
        print(_ROS_MISSING.format(error=error), file=sys.stderr)
        return 2
    from patients.errors import PatientError
    from twin import TwinError

    try:
        mirror = _mirror_from_args(args)
    except (TwinError, PatientError) as error:
        print(f"exotwin mirror: {error}", file=sys.stderr)
        return 2
    config = BridgeConfig(
        device_topic=args.device_topic,
        crank_joint=args.joint,
        device_reliability=args.reliability,
        device_depth=args.depth,
        output_rate=args.output_rate,
        namespace=args.namespace,
        frame_prefix=args.frame_prefix,
    )
    ros_args = ["--ros-args", *args.ros_args] if args.ros_args else []
    return run_bridge(mirror, config, ros_args)


def _run_replay(args: argparse.Namespace) -> int:
    from app.live.replay import BagError, format_report, replay_bag
    from patients.errors import PatientError
    from twin import TwinError

    try:
        mirror = _mirror_from_args(args)
        result = replay_bag(
            args.bag,
            mirror,
            topic=args.topic,
            crank_joint=args.joint,
            dt=args.dt,
            horizon=args.horizon,
        )
    except (BagError, TwinError, PatientError) as error:
        print(f"exotwin replay: {error}", file=sys.stderr)
        return 2
    except Exception as error:  # anything a damaged file can still raise: one line, no trace
        print(
            f"exotwin replay: cannot replay {args.bag} ({type(error).__name__}: {error}); "
            "if the bag is damaged try `mcap recover` on its .mcap or `ros2 bag reindex`",
            file=sys.stderr,
        )
        return 2
    if args.json:
        print(json.dumps(result.report.to_dict(), indent=2))
    else:
        print(format_report(result.report))
    return 0


def register(subparsers: Any) -> None:
    """Add ``mirror`` and ``replay`` to the ``exotwin`` command line.

    Args:
        subparsers: The top-level ``add_subparsers()`` object.
    """
    mirror = subparsers.add_parser(
        "mirror",
        help="run the live ROS 2 mirror of the device (needs the ros extra)",
        description=(
            "Subscribe to the device's sensor_msgs/JointState, run the twin at the device rate "
            "and publish the full closed-chain JointState, fingertip and cuff wrenches, closure "
            "residual, torque error and robot_description under the namespace. Arguments after "
            "--ros-args go to rclpy (remapping, parameters)."
        ),
    )
    _add_mirror_options(mirror)
    mirror.add_argument(
        "--device-topic",
        default="/device/joint_states",
        help="the device's JointState topic (default /device/joint_states)",
    )
    mirror.add_argument(
        "--namespace", default="/exotwin", help="namespace of the outputs (default /exotwin)"
    )
    mirror.add_argument(
        "--reliability",
        choices=["best_effort", "reliable"],
        default="best_effort",
        help="device subscription reliability (default best_effort, sensor-data QoS: matches "
        "reliable and best-effort devices)",
    )
    mirror.add_argument(
        "--depth", type=int, default=1000, help="device subscription queue depth (default 1000)"
    )
    mirror.add_argument(
        "--output-rate",
        type=float,
        default=100.0,
        help="rate of the outputs [Hz]: the newest accepted sample is evaluated and published "
        "(default 100; 0 = every accepted sample, at the device rate)",
    )
    mirror.add_argument(
        "--frame-prefix",
        default="",
        help="prefix of the wrench frame ids (as robot_state_publisher)",
    )
    mirror.add_argument(
        "--ros-args",
        dest="ros_args",
        nargs=argparse.REMAINDER,
        default=None,
        help="everything after it goes to rclpy (remapping, -p parameters, --log-level)",
    )
    mirror.set_defaults(func=_run_mirror)

    replay = subparsers.add_parser(
        "replay",
        help="replay a recorded rosbag2 (MCAP) session through the mirror; compare with the twin",
        description=(
            "Read the device's JointState messages from a rosbag2 bag (no ROS needed), feed them "
            "through the live mirror's path and compare measured with predicted: the twin "
            "simulated forward from the first sample under the recorded motor torques."
        ),
    )
    replay.add_argument("bag", type=Path, help="rosbag2 directory (or the .mcap inside it)")
    _add_mirror_options(replay)
    replay.add_argument("--topic", default=None, help="device topic (default: the only JointState)")
    replay.add_argument(
        "--dt",
        type=float,
        default=1e-3,
        help="integration step of the prediction [s] (default 1e-3)",
    )
    replay.add_argument(
        "--horizon",
        type=float,
        default=0.5,
        help="re-anchor the prediction on the measured state this often [s] (default 0.5)",
    )
    replay.add_argument("--json", action="store_true", help="print the report as JSON (SI units)")
    replay.set_defaults(func=_run_replay)
