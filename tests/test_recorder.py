"""The live recorder (app/live/recorder.py): raw CDR in, a readable MCAP out, bounded.

No ROS here: the messages are serialized with rosbags (the same plain CDR a Fast DDS device
sends); the bridge's hand-over is exercised with real rclpy in tests/test_live_recording.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.live.recorder import LiveRecorder, encode_joint_state
from app.live.replay import _TYPESTORE, JOINT_STATE_TYPE, read_joint_states

START_NS = 1_700_000_000 * 10**9
JointState = _TYPESTORE.types[JOINT_STATE_TYPE]
Header = _TYPESTORE.types["std_msgs/msg/Header"]
Time = _TYPESTORE.types["builtin_interfaces/msg/Time"]


def message(k: int, effort: bool = True):
    t = START_NS + k * 1_000_000
    return JointState(
        header=Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id=""),
        name=["crank"],
        position=np.array([0.1 + 1e-4 * k]),
        velocity=np.array([0.1]),
        effort=np.array([0.02 + 1e-5 * k]) if effort else np.array([], dtype=np.float64),
    )


def raw(k: int, effort: bool = True) -> bytes:
    return bytes(_TYPESTORE.serialize_cdr(message(k, effort), JOINT_STATE_TYPE))


def test_raw_batches_replay_exactly(tmp_path: Path):
    messages = [raw(k) for k in range(2500)]
    recorder = LiveRecorder(tmp_path / "s.mcap", "/device/joint_states", 20_000_000, 1 << 15)
    for i in range(0, len(messages), 7):  # batches as the device thread takes them
        recorder.submit(messages[i : i + 7])
    summary = recorder.close()
    assert summary.messages == 2500 and summary.dropped == 0 and not summary.capped
    assert summary.bytes == (tmp_path / "s.mcap").stat().st_size
    assert not (tmp_path / "s.mcap.part").exists()
    topic, records = read_joint_states(tmp_path / "s.mcap")
    assert topic == "/device/joint_states" and len(records) == 2500
    for k in (0, 1, 1234, 2499):
        rec = records[k]
        assert rec.stamp_sec * 10**9 + rec.stamp_nanosec == START_NS + k * 1_000_000
        assert rec.log_time == START_NS + k * 1_000_000
        assert rec.positions == (0.1 + 1e-4 * k,) and rec.efforts == (0.02 + 1e-5 * k,)
    assert summary.first_stamp_s == pytest.approx(START_NS * 1e-9)


def test_size_cap_ends_the_file_cleanly_and_says_so(tmp_path: Path):
    cap = 60_000
    recorder = LiveRecorder(tmp_path / "c.mcap", "/d", cap, chunk_bytes=1 << 13)
    for i in range(0, 3000, 10):
        recorder.submit([raw(k) for k in range(i, i + 10)])
    assert recorder.status()["max_bytes"] == cap
    summary = recorder.close()
    size = (tmp_path / "c.mcap").stat().st_size
    assert summary.capped and size <= cap and size > cap * 0.8
    assert summary.messages + summary.not_recorded == 3000 and summary.not_recorded > 0
    _, records = read_joint_states(tmp_path / "c.mcap")
    assert len(records) == summary.messages
    assert [r.positions[0] for r in records] == [0.1 + 1e-4 * k for k in range(len(records))]


def test_a_full_queue_drops_and_counts_never_blocks(tmp_path: Path):
    recorder = LiveRecorder(tmp_path / "q.mcap", "/d", 20_000_000, queue_batches=3, start=False)
    for i in range(10):  # the writer is not running: 3 batches fit, 7 are dropped
        recorder.submit([raw(2 * i), raw(2 * i + 1)])
    assert recorder.status()["dropped"] == 14
    summary = recorder.close()
    assert summary.messages == 6 and summary.dropped == 14
    assert len(read_joint_states(tmp_path / "q.mcap")[1]) == 6


def test_deserialized_messages_are_encoded_as_plain_cdr(tmp_path: Path):
    assert encode_joint_state(message(5)) == raw(5)
    assert encode_joint_state(message(6, effort=False)) == raw(6, effort=False)
    recorder = LiveRecorder(tmp_path / "o.mcap", "/d", 20_000_000)
    recorder.submit([message(0), raw(1), memoryview(raw(2))])
    assert recorder.close().messages == 3
    _, records = read_joint_states(tmp_path / "o.mcap")
    assert [r.positions[0] for r in records] == [0.1 + 1e-4 * k for k in range(3)]
