"""High finding: a 14 KB zstd MCAP took the server from 472 MB to 2.7 GB (the 32 MB cap
counted compressed bytes). Chunks are now bounded before and while they are decompressed,
the total per read too, and every message's size."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import _service_support as support
import numpy as np
import pytest
from _service_support import PATIENT
from rosbags.rosbag2 import Writer, storage_mcap
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin

from app.core.archive_limits import (
    MAX_BAG_CHUNK_BYTES,
    MAX_MESSAGE_BYTES,
    ArchiveTooLarge,
    bag_budget,
    install_bounded_decompressors,
)
from app.live import replay

client, auth, settings = support.client, support.auth, support.settings
API = "/api/v1"
BOMB_BYTES = 400_000_000


def _zstd_bomb(size: int = BOMB_BYTES) -> bytes:
    try:
        from compression import zstd  # type: ignore[import-not-found]
    except ImportError:
        from backports import zstd  # type: ignore[no-redef]
    compressor = zstd.ZstdCompressor()
    block = bytes(4_000_000)
    out = [compressor.compress(block) for _ in range(size // len(block))]
    out.append(compressor.flush())
    return b"".join(out)


@pytest.fixture(scope="module")
def bomb() -> bytes:
    data = _zstd_bomb()
    assert len(data) < 100_000  # ~13 KB that would expand to 400 MB
    return data


def test_declared_400_mb_chunk_is_refused_before_decompressing(bomb):
    tracemalloc.start()
    try:
        with bag_budget(), pytest.raises(ArchiveTooLarge, match=str(MAX_BAG_CHUNK_BYTES)):
            storage_mcap.decompress(bomb, "zstd", BOMB_BYTES, 0)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 100_000_000


def test_a_lying_chunk_header_gains_nothing(bomb):
    install_bounded_decompressors()
    tracemalloc.start()
    try:
        with bag_budget(), pytest.raises(Exception, match="size mismatch"):
            storage_mcap.decompress(bomb, "zstd", 1_000_000, 0)  # declares 1 MB, holds 400 MB
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 100_000_000


def test_total_decompressed_per_read_is_bounded():
    small = _zstd_bomb(8_000_000)
    with bag_budget(total_bytes=20_000_000):
        storage_mcap.decompress(small, "zstd", 8_000_000, 0)
        storage_mcap.decompress(small, "zstd", 8_000_000, 0)
        with pytest.raises(ArchiveTooLarge, match="20 MB"):
            storage_mcap.decompress(small, "zstd", 8_000_000, 0)


def _bag_with_huge_messages(folder: Path, count: int = 12) -> Path:
    store = replay._TYPESTORE
    JointState = store.types[replay.JOINT_STATE_TYPE]
    Header = store.types["std_msgs/msg/Header"]
    Time = store.types["builtin_interfaces/msg/Time"]
    path = folder / "bomb"
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        conn = writer.add_connection(
            "/device/joint_states", replay.JOINT_STATE_TYPE, typestore=store
        )
        for i in range(count):
            msg = JointState(
                header=Header(stamp=Time(sec=i, nanosec=0), frame_id="x" * (2 * MAX_MESSAGE_BYTES)),
                name=["crank"],
                position=np.zeros(1),
                velocity=np.zeros(1),
                effort=np.zeros(1),
            )
            writer.write(conn, i * 1_000_000_000, store.serialize_cdr(msg, replay.JOINT_STATE_TYPE))
    return next(path.glob("*.mcap"))


def test_oversized_messages_in_an_uploaded_bag_are_422(client, auth, tmp_path):
    mcap = _bag_with_huge_messages(tmp_path)
    assert mcap.stat().st_size < 2_000_000  # small upload, 24 MB of messages inside
    with pytest.raises(replay.BagTooLarge, match="allowed ≤"):
        replay.read_joint_states(mcap)
    patient = client.post(f"{API}/patients/", json=PATIENT, headers=auth).json()
    r = client.post(
        f"{API}/mirror/replay",
        data={"patient_id": patient["id"]},
        files={"file": ("bomb.mcap", mcap.read_bytes(), "application/octet-stream")},
        headers=auth,
    )
    assert r.status_code in (413, 422), r.text
    assert str(MAX_MESSAGE_BYTES) in r.text and str(tmp_path) not in r.text
