"""Measured sessions from an upload: a CSV, or a zipped rosbag2 directory (bounded).

Shared by the identification route and the session records (issue 15).
"""

from __future__ import annotations

from typing import Any

__all__ = ["MAX_ZIP_EXPANDED_BYTES", "MAX_ZIP_MEMBERS", "dataset_from_upload"]

#: The first bytes of an MCAP file.
_MCAP_MAGIC = b"\x89MCAP0\r\n"

#: Largest total a dataset ``.zip`` may expand to (declared member sizes), bytes.
MAX_ZIP_EXPANDED_BYTES = 80_000_000
#: Most members a dataset ``.zip`` may hold.
MAX_ZIP_MEMBERS = 100


def dataset_from_upload(raw: bytes, filename: str) -> Any:
    """A :class:`twin.analysis.identify.MeasuredDataset` from an uploaded CSV or zipped rosbag2 bag.

    A ``.zip`` holds one rosbag2 directory (``metadata.yaml`` + the MCAP/SQLite3 file, as
    ``ros2 bag record`` writes it); its only JointState topic is read with
    :func:`app.live.replay.read_joint_states` (position = crank angle, effort = motor torque).
    """
    from twin.analysis.identify import DatasetError, MeasuredDataset

    if filename.lower().endswith(".mcap"):
        return _from_mcap(raw, filename)
    if not filename.lower().endswith(".zip"):
        return MeasuredDataset.from_csv(raw, filename)
    import hashlib
    import io
    import tempfile
    import zipfile
    import zlib
    from pathlib import Path as FilePath

    from app.live.replay import BagError, read_joint_states

    try:
        archive = zipfile.ZipFile(io.BytesIO(raw))
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError) as exc:
        raise DatasetError("missing_column", f"{filename} is not a zip archive: {exc}") from None
    with archive, tempfile.TemporaryDirectory(prefix="exotwin-bag-") as tmp:
        root = FilePath(tmp).resolve()

        def clean(error: object) -> str:  # never a server path in an answer
            return str(error).replace(str(root), filename).replace(tmp, filename)

        total = 0
        infos = archive.infolist()
        if len(infos) > MAX_ZIP_MEMBERS:
            raise DatasetError(
                "missing_column", f"{filename}: {len(infos)} members; allowed ≤ {MAX_ZIP_MEMBERS}"
            )
        for info in infos:
            target = (root / info.filename).resolve()
            total += info.file_size  # the declared size: zipfile never extracts more
            if not target.is_relative_to(root) or total > MAX_ZIP_EXPANDED_BYTES:
                raise DatasetError(
                    "missing_column",
                    f"{filename}: unsafe or oversized archive (members must stay inside it and "
                    f"expand to ≤ {MAX_ZIP_EXPANDED_BYTES // 1_000_000} MB in total)",
                )
        try:
            archive.extractall(root)
        except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, OSError) as exc:
            raise DatasetError(
                "missing_column", f"{filename} is a damaged zip archive: {clean(exc)}"
            ) from None
        metadata = sorted(root.rglob("metadata.yaml"))
        if len(metadata) != 1:
            raise DatasetError(
                "missing_column",
                f"{filename} must hold exactly one rosbag2 directory (metadata.yaml), found "
                f"{len(metadata)}",
            )
        try:
            topic, records = read_joint_states(metadata[0].parent)
        except BagError as exc:
            raise DatasetError("missing_column", f"{filename}: {clean(exc)}") from None
        except Exception as exc:  # a corrupt MCAP/SQLite file: the reader's own errors
            raise DatasetError(
                "missing_column", f"{filename}: cannot read the bag: {clean(exc)}"
            ) from None
    dataset = MeasuredDataset.from_joint_states(records, source=f"{filename}:{topic}")
    return MeasuredDataset(
        dataset.time,
        dataset.crank_angle,
        dataset.motor_torque,
        None,
        dataset.source,
        hashlib.sha256(raw).hexdigest(),
    )


def _from_mcap(raw: bytes, filename: str) -> Any:
    """A dataset from the ``.mcap`` file of a rosbag2 session (what a replay plays)."""
    import hashlib
    import tempfile
    from pathlib import Path as FilePath

    from app.live.replay import BagError, read_joint_states
    from twin.analysis.identify import DatasetError, MeasuredDataset

    if not raw.startswith(_MCAP_MAGIC):
        raise DatasetError("missing_column", f"{filename} is not an MCAP file")
    with tempfile.TemporaryDirectory(prefix="exotwin-bag-") as tmp:
        path = FilePath(tmp) / "session.mcap"
        path.write_bytes(raw)
        try:
            topic, records = read_joint_states(path)
        except BagError as exc:
            raise DatasetError(
                "missing_column", f"{filename}: {str(exc).replace(str(path), filename)}"
            ) from None
        except Exception as exc:  # a corrupt MCAP: the reader's own errors
            raise DatasetError(
                "missing_column",
                f"{filename}: cannot read the bag: {str(exc).replace(str(path), filename)}",
            ) from None
    dataset = MeasuredDataset.from_joint_states(records, source=f"{filename}:{topic}")
    return MeasuredDataset(
        dataset.time,
        dataset.crank_angle,
        dataset.motor_torque,
        None,
        dataset.source,
        hashlib.sha256(raw).hexdigest(),
    )
