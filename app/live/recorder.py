"""A live session's own recording: the accepted device messages, written to an MCAP file.

The ROS bridge (:class:`app.live.ros_bridge.MirrorBridge`) hands the *raw* serialized
``sensor_msgs/JointState`` of every accepted device message (CDR exactly as received: stamp,
joint names, positions, velocities and efforts — the commanded motor torque — when the
device sends them) to :meth:`LiveRecorder.submit`, one call per batch the device thread took.
``submit`` never blocks: it appends the batch (a list the bridge no longer uses) to a bounded
queue (a ``deque``: no lock, no wake-up) and returns; when the queue is full the batch is
dropped and counted (``dropped``). A writer thread takes the queued batches every
``period`` (50 ms), packs the messages into MCAP chunks with preallocated ``struct`` headers (no
per-message objects beyond the header tuple) and writes one chunk at a time.

The file is a single-channel rosbag2 MCAP (profile ``ros2``, channel ``cdr``, schema
``sensor_msgs/msg/JointState`` as ``ros2msg``) with chunk and message indexes and a summary,
chunks zstd-compressed (level 1), readable by :func:`app.live.replay.read_joint_states`,
``ros2 bag play`` and the course's upload path. Its log times are the messages' header stamps [ns].

Size cap: the file (summary included) never exceeds ``max_bytes``
(``EXOTWIN_RECORDING_MAX_BYTES``): the first message that would pass it stops the recording
(``capped``; later messages are counted in ``not_recorded``), and the file ends cleanly.

While recording the file is ``<name>.part``; :meth:`LiveRecorder.close` finishes it and
renames it to ``<name>``.
"""

from __future__ import annotations

import contextlib
import os
import struct
import threading
import time
from array import array
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

try:  # Python ≥ 3.14, else the backport rosbags itself reads chunks with
    from compression import zstd as _zstd
except ImportError:  # pragma: no cover - depends on the Python version
    try:
        from backports import zstd as _zstd
    except ImportError:
        _zstd = None

__all__ = ["JOINT_STATE_SCHEMA", "LiveRecorder", "RecordingSummary", "encode_joint_state"]

#: ``ros2msg`` text of ``sensor_msgs/msg/JointState`` (with its ``std_msgs/Header``).
JOINT_STATE_SCHEMA = (
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
    "float64[] effort\n"
    "================================================================================\n"
    "MSG: std_msgs/Header\ntime stamp\nstring frame_id\n"
)
_TYPE = "sensor_msgs/msg/JointState"
_MAGIC = b"\x89MCAP0\r\n"
_CHANNEL = 1
_SCHEMA = 1
_MSG = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish time
_STAMP_LE = struct.Struct("<iI")
_STAMP_BE = struct.Struct(">iI")
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
#: A chunk record's head (compression "zstd") and its message index record's head.
_CHUNK_OVERHEAD = _CHUNK_HEAD.size + 4 + 8 + 8 + 9 + 2 + 4
_CHUNK_INDEX_BYTES = 96  # its chunk index record in the summary (an upper bound)
_SUMMARY_FIXED = 1024  # data end, schema, channel, statistics, offsets, footer (bound)


def _string(text: str) -> bytes:
    data = text.encode()
    return _U32.pack(len(data)) + data


def _record(opcode: int, body: bytes) -> bytes:
    return bytes((opcode,)) + _U64.pack(len(body)) + body


def _cdr_string(buf: bytearray, text: str) -> None:
    while len(buf) % 4:  # CDR aligns relative to the payload (after the 4-byte header)
        buf.append(0)
    data = text.encode() + b"\x00"
    buf += _U32.pack(len(data)) + data


def encode_joint_state(msg: Any) -> bytes:
    """Little-endian plain CDR of a ``JointState``-like object (``header.stamp.sec``,
    ``.nanosec``, ``header.frame_id``, ``name``, ``position``, ``velocity``, ``effort``).

    Used for a message the bridge had to deserialize (not plain little-endian CDR).
    """
    stamp = msg.header.stamp
    payload = bytearray(_STAMP_LE.pack(int(stamp.sec), int(stamp.nanosec)))
    _cdr_string(payload, str(msg.header.frame_id))
    names = list(msg.name)
    while len(payload) % 4:
        payload.append(0)
    payload += _U32.pack(len(names))
    for name in names:
        _cdr_string(payload, str(name))
    for values in (msg.position, msg.velocity, msg.effort):
        values = [float(v) for v in values]
        while len(payload) % 4:
            payload.append(0)
        payload += _U32.pack(len(values))
        if values:
            while len(payload) % 8:
                payload.append(0)
            payload += struct.pack(f"<{len(values)}d", *values)
    return b"\x00\x01\x00\x00" + bytes(payload)


@dataclass(frozen=True)
class RecordingSummary:
    """What a finished live recording holds.

    Attributes:
        path: The finished file.
        messages: Messages written.
        bytes: File size [bytes].
        dropped: Messages lost because the writer's queue was full (never blocked).
        capped: Whether the size cap stopped the recording.
        not_recorded: Messages accepted after the cap (not written).
        max_bytes: The cap [bytes].
        first_stamp_s: Header stamp of the first written message [s] (``None``: none).
        last_stamp_s: Header stamp of the last written message [s].
        first_wall_s: Wall-clock time the first message was submitted [s since the epoch].
    """

    path: Path
    messages: int
    bytes: int
    dropped: int
    capped: bool
    not_recorded: int
    max_bytes: int
    first_stamp_s: float | None
    last_stamp_s: float | None
    first_wall_s: float | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy (the file by name only)."""
        out = asdict(self)
        out["path"] = self.path.name
        return out


class LiveRecorder:
    """Writes the accepted device messages of one live session to an MCAP file.

    Args:
        path: The file to write (``<path>.part`` while recording).
        topic: The device topic (the MCAP channel).
        max_bytes: Largest file [bytes] (``EXOTWIN_RECORDING_MAX_BYTES``).
        queue_batches: Batches the queue holds before new ones are dropped.
        chunk_bytes: Chunk size before it is written [bytes].
        period: How often the writer takes the queued batches [s] (it never wakes per
            message: no lock or wake-up on the device thread's side).
        compress: Compress each chunk with zstd (level 1, in the writer thread; ≈ 3× smaller,
            so ≈ 3× longer sessions fit under the cap) when that makes it smaller.
        start: Start the writer thread now (else :meth:`start`).
    """

    def __init__(
        self,
        path: Path,
        topic: str,
        max_bytes: int,
        queue_batches: int = 4096,
        chunk_bytes: int = 1 << 19,
        period: float = 0.05,
        compress: bool = True,
        start: bool = True,
    ) -> None:
        self.path = Path(path)
        self.topic = topic
        self.max_bytes = int(max_bytes)
        self.chunk_bytes = int(chunk_bytes)
        self.period = float(period)
        self.compress = bool(compress)
        self._max_batches = int(queue_batches)
        self._pending: deque[list[Any]] = deque()  # append/popleft are atomic: no lock
        self._stop = threading.Event()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._part = self.path.with_name(self.path.name + ".part")
        self._file = open(self._part, "xb")  # noqa: SIM115 (closed by the writer)
        self.messages = 0
        self.dropped = 0
        self.not_recorded = 0
        self.capped = False
        self.error: str | None = None
        self.first_wall: float | None = None
        self._first_ns: int | None = None
        self._last_ns: int | None = None
        self._written = 0
        self._chunk_indexes: list[bytes] = []
        self._closed = False
        self._summary: RecordingSummary | None = None
        head = _MAGIC + _record(0x01, _string("ros2") + _string("exotwin-live"))
        head += self._schema_record() + self._channel_record()
        if len(head) + _SUMMARY_FIXED + len(self._schema_record()) * 2 > self.max_bytes:
            self.capped = True
        self._write(head)
        self._thread = threading.Thread(target=self._run, name="exotwin-recorder", daemon=True)
        if start:
            self._thread.start()

    # ------------------------------------------------------------------ device thread
    def submit(self, batch: list[Any]) -> None:
        """Queue one batch of accepted messages (raw CDR ``bytes``, or ``JointState``-like
        objects); never blocks — a full queue drops the batch and counts it."""
        if self.first_wall is None:
            self.first_wall = time.time()
        if len(self._pending) >= self._max_batches:
            self.dropped += len(batch)
        else:
            self._pending.append(batch)

    # ------------------------------------------------------------------ writer thread
    def start(self) -> None:
        """Start the writer thread (when constructed with ``start=False``)."""
        if not self._thread.is_alive() and not self._closed:
            self._thread.start()

    def _schema_record(self) -> bytes:
        body = _U16.pack(_SCHEMA) + _string(_TYPE) + _string("ros2msg")
        return _record(0x03, body + _string(JOINT_STATE_SCHEMA))

    def _channel_record(self) -> bytes:
        metadata = _string("offered_qos_profiles") + _string("")
        body = _U16.pack(_CHANNEL) + _U16.pack(_SCHEMA) + _string(self.topic) + _string("cdr")
        return _record(0x04, body + _U32.pack(len(metadata)) + metadata)

    def _write(self, data: bytes | bytearray) -> None:
        self._file.write(data)
        self._written += len(data)

    def _room(self) -> int:
        """Bytes a new chunk may take (chunk and its message index; the summary reserved)."""
        reserve = _SUMMARY_FIXED + len(self._schema_record()) + len(self._channel_record())
        reserve += _CHUNK_INDEX_BYTES * (len(self._chunk_indexes) + 1)
        return self.max_bytes - self._written - reserve - _CHUNK_OVERHEAD

    def _run(self) -> None:
        chunk = bytearray()
        times, offsets = array("Q"), array("Q")
        room = self._room()
        pack, msg_size = _MSG.pack, _MSG.size
        try:
            pending = self._pending
            while True:
                stopping = self._stop.wait(self.period)
                while pending:
                    batch = pending.popleft()
                    if self.capped:
                        self.not_recorded += len(batch)
                        continue
                    for k, data in enumerate(batch):
                        if type(data) is not bytes:
                            data = (
                                bytes(data)
                                if isinstance(data, bytearray | memoryview)
                                else (encode_joint_state(data))
                            )
                        stamp = _STAMP_LE if data[1] == 1 else _STAMP_BE
                        sec, nanosec = stamp.unpack_from(data, 4)
                        ns = sec * 1_000_000_000 + nanosec
                        n = len(data)
                        if len(chunk) + 16 * len(times) + n + msg_size + 16 > room:
                            if times:
                                self._flush(chunk, times, offsets)
                                chunk, times, offsets = bytearray(), array("Q"), array("Q")
                                room = self._room()
                            if n + msg_size + 16 > room:
                                self.capped = True
                                self.not_recorded += len(batch) - k
                                break
                        times.append(ns)
                        offsets.append(len(chunk))
                        chunk += pack(0x05, 22 + n, _CHANNEL, 0, ns, ns)
                        chunk += data
                        if self._first_ns is None:
                            self._first_ns = ns
                        self._last_ns = ns
                        self.messages += 1
                    if len(chunk) >= self.chunk_bytes:
                        self._flush(chunk, times, offsets)
                        chunk, times, offsets = bytearray(), array("Q"), array("Q")
                        room = self._room()
                if stopping:
                    break
            if times:
                self._flush(chunk, times, offsets)
            self._finish()
        except Exception as error:  # a full disk: the session goes on, the status says so
            self.error = f"{type(error).__name__}: {error}"
            with contextlib.suppress(Exception):
                self._file.close()

    def _flush(self, chunk: bytearray, times: array, offsets: array) -> None:
        start, end = min(times), max(times)
        chunk_start = self._written
        data, compression = bytes(chunk), ""
        if self.compress and _zstd is not None:
            packed = _zstd.compress(data, 1)
            if len(packed) < len(data):  # never larger than the room it was given
                data, compression = packed, "zstd"
        size = 8 * 3 + 4 + 4 + len(compression) + 8 + len(data)
        body = _CHUNK_HEAD.pack(0x06, size, start, end, len(chunk), 0)
        self._write(body + _string(compression) + _U64.pack(len(data)))
        self._write(data)
        chunk_length = self._written - chunk_start
        index_start = self._written
        pairs = array("Q", bytes(16 * len(times)))
        pairs[0::2], pairs[1::2] = times, offsets
        self._write(
            bytes((0x07,))
            + _U64.pack(2 + 4 + 16 * len(times))
            + _U16.pack(_CHANNEL)
            + _U32.pack(16 * len(times))
            + pairs.tobytes()
        )
        index_length = self._written - index_start
        self._chunk_indexes.append(
            _record(
                0x08,
                struct.pack("<QQQQ", start, end, chunk_start, chunk_length)
                + _U32.pack(10)
                + _U16.pack(_CHANNEL)
                + _U64.pack(index_start)
                + _U64.pack(index_length)
                + _string(compression)
                + _U64.pack(len(data))
                + _U64.pack(len(chunk)),
            )
        )

    def _finish(self) -> None:
        self._write(_record(0x0F, _U32.pack(0)))  # data end
        summary_start = self._written
        schema = self._schema_record()
        channel = self._channel_record()
        chunks = b"".join(self._chunk_indexes)
        start = self._first_ns or 0
        end = self._last_ns or 0
        stats = _record(
            0x0B,
            struct.pack(
                "<QHIIIIQQ", self.messages, 1, 1, 0, 0, len(self._chunk_indexes), start, end
            )
            + _U32.pack(10)
            + _U16.pack(_CHANNEL)
            + _U64.pack(self.messages),
        )
        sections = [(0x03, schema), (0x04, channel), (0x08, chunks), (0x0B, stats)]
        offsets = b""
        position = summary_start
        for opcode, data in sections:
            if data:
                offsets += _record(
                    0x0E, bytes((opcode,)) + _U64.pack(position) + _U64.pack(len(data))
                )
            position += len(data)
        summary = schema + channel + chunks + stats
        footer = _record(
            0x02,
            _U64.pack(summary_start) + _U64.pack(summary_start + len(summary)) + _U32.pack(0),
        )
        self._write(summary + offsets + footer + _MAGIC)
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    # ------------------------------------------------------------------ control
    def status(self) -> dict[str, Any]:
        """Counters for ``mirror_status`` and the live panel (JSON-ready)."""
        return {
            "file": self.path.name,
            "messages": self.messages,
            "bytes": self._written,
            "max_bytes": self.max_bytes,
            "dropped": self.dropped,
            "capped": self.capped,
            "not_recorded": self.not_recorded,
            "error": self.error,
            "queued_batches": len(self._pending),
        }

    def close(self, timeout: float = 30.0) -> RecordingSummary:
        """Write what is queued, finish the file and rename it (idempotent).

        Raises:
            OSError: The file could not be written (the ``.part`` file is removed).
        """
        if self._summary is not None:
            return self._summary
        self._closed = True
        if not self._thread.is_alive() and self._thread.ident is None:
            self._thread.start()
        self._stop.set()
        self._thread.join(timeout)
        if self.error is not None or self._thread.is_alive():
            with contextlib.suppress(OSError):
                self._part.unlink()
            raise OSError(f"the live recording {self.path.name} failed: {self.error or 'stuck'}")
        os.replace(self._part, self.path)
        self._summary = RecordingSummary(
            path=self.path,
            messages=self.messages,
            bytes=self._written,
            dropped=self.dropped,
            capped=self.capped,
            not_recorded=self.not_recorded,
            max_bytes=self.max_bytes,
            first_stamp_s=None if self._first_ns is None else self._first_ns * 1e-9,
            last_stamp_s=None if self._last_ns is None else self._last_ns * 1e-9,
            first_wall_s=self.first_wall,
        )
        return self._summary
