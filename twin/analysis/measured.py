"""Measured torque–position sessions: the CSV format, the rosbag2 route, and the checks.

Data (CSV, one row per sample, header names exactly as below, SI units)::

    time_s, crank_angle_rad, motor_torque_Nm[, fingertip_force_N]

``time_s`` strictly increasing at a uniform rate of at least 50 Hz; ``crank_angle_rad`` the
crank angle θ of the twin's convention (0 = the fitted straight finger, + = flexion);
``motor_torque_Nm`` the measured motor torque; ``fingertip_force_N`` (optional) the normal
force of a fingertip load cell along the fingertip's path. A recorded rosbag2 session is
read by :meth:`MeasuredDataset.from_joint_states` from the JointState records of
``app.live.replay.read_joint_states`` (position = θ, effort = τ_m).

A dataset that cannot be used is refused on construction with a :class:`DatasetError`
whose ``reason`` and message say why; the checks that need the fitted device (crank range,
travel, two-way motion) run in :func:`twin.analysis.identify.identify`.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import TwinError

__all__ = [
    "COLUMNS",
    "MAX_FINGERTIP_FORCE_N",
    "MAX_MOTOR_TORQUE_NM",
    "MIN_DURATION_S",
    "MIN_RATE_HZ",
    "MIN_SAMPLES",
    "DatasetError",
    "MeasuredDataset",
    "synthetic_dataset",
]

#: CSV columns: required, then optional.
COLUMNS = ("time_s", "crank_angle_rad", "motor_torque_Nm", "fingertip_force_N")
MIN_SAMPLES = 500
MIN_DURATION_S = 2.0
MIN_RATE_HZ = 50.0
MAX_MOTOR_TORQUE_NM = 2.0
MAX_FINGERTIP_FORCE_N = 200.0


class DatasetError(TwinError):
    """A dataset that cannot be used for identification.

    Attributes:
        reason: Machine-readable cause (``too_short``, ``time_not_increasing``,
            ``irregular_sampling``, ``sampling_too_slow``, ``non_finite``, ``units``,
            ``no_motion``, ``one_direction``, ``missing_column``, ``not_identifiable``,
            ``outside_range``).
        column: The CSV column concerned, if any.
    """

    def __init__(self, reason: str, message: str, column: str | None = None):
        self.reason = reason
        self.column = column
        super().__init__(message)


@dataclass(frozen=True)
class MeasuredDataset:
    """A measured torque–position session (SI units).

    Attributes:
        time: Sample times (n,) [s].
        crank_angle: θ (n,) [rad].
        motor_torque: τ_m (n,) [N·m].
        fingertip_force: Normal fingertip force (n,) [N], or ``None``.
        source: Where it comes from (file name, bag path).
        sha256: Digest of the raw bytes (provenance), or of the arrays.
    """

    time: np.ndarray
    crank_angle: np.ndarray
    motor_torque: np.ndarray
    fingertip_force: np.ndarray | None = None
    source: str = "arrays"
    sha256: str = ""

    def __post_init__(self) -> None:
        arrays = {
            "time_s": self.time,
            "crank_angle_rad": self.crank_angle,
            "motor_torque_Nm": self.motor_torque,
        }
        if self.fingertip_force is not None:
            arrays["fingertip_force_N"] = self.fingertip_force
        lengths = {len(np.asarray(v)) for v in arrays.values()}
        if len(lengths) != 1:
            raise DatasetError("missing_column", "dataset columns have different lengths")
        for name, values in arrays.items():
            values = np.asarray(values, dtype=float)
            object.__setattr__(self, _ATTRIBUTE[name], values)
            bad = np.flatnonzero(~np.isfinite(values))
            if len(bad):
                raise DatasetError(
                    "non_finite",
                    f"{name} has a non-finite value at row {bad[0] + 1} ({values[bad[0]]!r})",
                    name,
                )
        if not self.sha256:
            digest = hashlib.sha256()
            for values in arrays.values():
                digest.update(np.ascontiguousarray(values, dtype=float).tobytes())
            object.__setattr__(self, "sha256", digest.hexdigest())
        self._check_time()
        self._check_units()

    def __len__(self) -> int:
        return len(self.time)

    @property
    def duration(self) -> float:
        """Recorded time span [s]."""
        return float(self.time[-1] - self.time[0]) if len(self.time) else 0.0

    @property
    def sample_interval(self) -> float:
        """Median sample interval [s]."""
        return float(np.median(np.diff(self.time)))

    def _check_time(self) -> None:
        n = len(self.time)
        if n < 8:
            raise DatasetError(
                "too_short",
                f"the dataset has {n} samples; identification needs at least {MIN_SAMPLES}",
            )
        steps = np.diff(self.time)
        bad = np.flatnonzero(steps <= 0.0)
        if len(bad):
            i = int(bad[0])
            raise DatasetError(
                "time_not_increasing",
                f"time_s must increase strictly: row {i + 2} has t = {self.time[i + 1]:g} s "
                f"after t = {self.time[i]:g} s at row {i + 1}",
                "time_s",
            )
        median = float(np.median(steps))
        if median >= 0.5:
            raise DatasetError(
                "units",
                f"time_s advances {median:g} per sample: this looks like milliseconds; give "
                "time in seconds",
                "time_s",
            )
        if median > 1.0 / MIN_RATE_HZ:
            raise DatasetError(
                "sampling_too_slow",
                f"the dataset is sampled at {1.0 / median:.1f} Hz; identification needs at "
                f"least {MIN_RATE_HZ:g} Hz",
                "time_s",
            )
        worst = float(np.max(np.abs(steps - median)))
        if worst > 0.5 * median:
            raise DatasetError(
                "irregular_sampling",
                f"time_s is not uniformly sampled: steps range {steps.min():.3g}–"
                f"{steps.max():.3g} s around a median of {median:.3g} s; resample to a uniform "
                "rate first",
                "time_s",
            )
        if n < MIN_SAMPLES:
            raise DatasetError(
                "too_short",
                f"the dataset has {n} samples; identification needs at least {MIN_SAMPLES}",
            )
        if self.duration < MIN_DURATION_S:
            raise DatasetError(
                "too_short",
                f"the dataset covers {self.duration:.2f} s; identification needs at least "
                f"{MIN_DURATION_S:g} s",
            )

    def _check_units(self) -> None:
        peak = float(np.max(np.abs(self.motor_torque)))
        if peak > MAX_MOTOR_TORQUE_NM:
            raise DatasetError(
                "units",
                f"motor_torque_Nm reaches {peak:g}, above the {MAX_MOTOR_TORQUE_NM:g} N·m a "
                "finger module's motor can give: is it in N·mm (divide by 1000)?",
                "motor_torque_Nm",
            )
        if self.fingertip_force is not None:
            force = float(np.max(np.abs(self.fingertip_force)))
            if force > MAX_FINGERTIP_FORCE_N:
                raise DatasetError(
                    "units",
                    f"fingertip_force_N reaches {force:g}, above {MAX_FINGERTIP_FORCE_N:g} N: "
                    "is it in mN or g?",
                    "fingertip_force_N",
                )
        span = float(np.max(np.abs(self.crank_angle)))
        if span > 2.0 * math.pi:
            raise DatasetError(
                "units",
                f"crank_angle_rad reaches {span:g}, more than a full turn: the values look like "
                "degrees; convert degrees to radians",
                "crank_angle_rad",
            )

    # ------------------------------------------------------------------ readers
    @classmethod
    def from_csv(cls, source: str | Path | bytes, name: str | None = None) -> MeasuredDataset:
        """Read the CSV format of this module (see the module docstring).

        Args:
            source: A path, or the file's bytes (an upload).
            name: Name kept as provenance (default: the file name).

        Raises:
            DatasetError: Unreadable, missing columns, or any check fails.
        """
        if isinstance(source, bytes):
            raw, label = source, name or "upload.csv"
        else:
            path = Path(source)
            raw, label = path.read_bytes(), name or path.name
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as error:
            raise DatasetError("missing_column", f"{label} is not UTF-8 text: {error}") from None
        rows = [row for row in csv.reader(io.StringIO(text)) if row and not row[0].startswith("#")]
        if not rows:
            raise DatasetError("too_short", f"{label} is empty")
        header = [cell.strip() for cell in rows[0]]
        missing = [c for c in COLUMNS[:3] if c not in header]
        if missing:
            raise DatasetError(
                "missing_column",
                f"{label} lacks column(s) {missing}; the header must contain "
                f"{list(COLUMNS[:3])} (optional {COLUMNS[3]!r}), got {header}",
                missing[0],
            )
        columns: dict[str, list[float]] = {c: [] for c in COLUMNS if c in header}
        positions = {c: header.index(c) for c in columns}
        for number, row in enumerate(rows[1:], start=2):
            for column, position in positions.items():
                try:
                    columns[column].append(float(row[position]))
                except (IndexError, ValueError):
                    cell = row[position] if position < len(row) else ""
                    raise DatasetError(
                        "non_finite",
                        f"{label} row {number}, column {column}: {cell!r} is not a number",
                        column,
                    ) from None
        return cls(
            time=np.array(columns["time_s"]),
            crank_angle=np.array(columns["crank_angle_rad"]),
            motor_torque=np.array(columns["motor_torque_Nm"]),
            fingertip_force=(
                np.array(columns["fingertip_force_N"]) if "fingertip_force_N" in columns else None
            ),
            source=label,
            sha256=hashlib.sha256(raw).hexdigest(),
        )

    @classmethod
    def from_joint_states(
        cls, records: Iterable[Any], joint: str = "crank", source: str = "rosbag2"
    ) -> MeasuredDataset:
        """From JointState-shaped records (``stamp`` [s], ``names``, ``positions``, ``efforts``).

        ``app.live.replay.read_joint_states(bag)[1]`` gives such records for a recorded bag.

        Args:
            records: Records in time order.
            joint: Name of the crank joint in the messages.
            source: Provenance label (e.g. the bag path and topic).

        Raises:
            DatasetError: No record carries the joint with a position and an effort.
        """
        times, angles, torques = [], [], []
        for record in records:
            if joint not in record.names:
                continue
            index = list(record.names).index(joint)
            if index >= len(record.positions) or index >= len(record.efforts):
                continue
            times.append(float(record.stamp))
            angles.append(float(record.positions[index]))
            torques.append(float(record.efforts[index]))
        if not times:
            raise DatasetError(
                "missing_column",
                f"no JointState record carries joint {joint!r} with a position and an effort",
            )
        t = np.array(times)
        return cls(t - t[0], np.array(angles), np.array(torques), None, source)

    def to_csv_text(self) -> str:
        """The dataset in this module's CSV format."""
        out = io.StringIO()
        writer = csv.writer(out)
        header = list(COLUMNS[:3]) + ([COLUMNS[3]] if self.fingertip_force is not None else [])
        writer.writerow(header)
        columns = [self.time, self.crank_angle, self.motor_torque]
        if self.fingertip_force is not None:
            columns.append(self.fingertip_force)
        for row in zip(*columns, strict=True):
            writer.writerow([f"{x:.9g}" for x in row])
        return out.getvalue()


_ATTRIBUTE = {
    "time_s": "time",
    "crank_angle_rad": "crank_angle",
    "motor_torque_Nm": "motor_torque",
    "fingertip_force_N": "fingertip_force",
}


def synthetic_dataset(
    trajectory: Any,
    torque_noise: float = 2e-3,
    angle_noise: float = 1e-4,
    seed: int = 0,
    with_force: bool = False,
) -> MeasuredDataset:
    """A measured-like dataset from a simulated :class:`twin.Trajectory` plus white noise.

    Args:
        trajectory: The simulated run (``time``, ``crank_angle``, ``motor_torque``).
        torque_noise: Standard deviation of the torque noise [N·m].
        angle_noise: Standard deviation of the encoder noise [rad].
        seed: Seed of the noise.
        with_force: Include the fingertip force column (noise 1 % of its peak).
    """
    rng = np.random.default_rng(seed)
    n = len(trajectory.time)
    force = None
    if with_force:
        clean = np.asarray(trajectory.fingertip_force_norm)
        force = clean + rng.normal(0.0, 0.01 * max(float(clean.max()), 1e-3), n)
    return MeasuredDataset(
        time=np.asarray(trajectory.time, dtype=float).copy(),
        crank_angle=np.asarray(trajectory.crank_angle) + rng.normal(0.0, angle_noise, n),
        motor_torque=np.asarray(trajectory.motor_torque) + rng.normal(0.0, torque_noise, n),
        fingertip_force=force,
        source=f"synthetic (seed {seed})",
    )
