"""Bounds on what an uploaded archive or bag may expand to (decompression bombs).

A 14 KB zstd MCAP chunk can declare — and expand to — gigabytes. :func:`bag_budget`
installs bounded decompressors into the rosbags MCAP reader for the duration of one read:
each chunk may expand to at most ``chunk_bytes`` (checked against the size the chunk
declares *before* decompressing, and enforced while decompressing, so a lying header gains
nothing), all chunks of the read together to ``total_bytes``; past either bound the read
stops with :class:`ArchiveTooLarge`. Message sizes are bounded by the caller
(:data:`MAX_MESSAGE_BYTES`).
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Iterator
from typing import Any

__all__ = [
    "MAX_BAG_CHUNK_BYTES",
    "MAX_BAG_DECOMPRESSED_BYTES",
    "MAX_MESSAGE_BYTES",
    "ArchiveTooLarge",
    "bag_budget",
    "install_bounded_decompressors",
]

#: Largest decompressed MCAP chunk, bytes (rosbag2 writes 768 KiB – 4 MiB chunks).
MAX_BAG_CHUNK_BYTES = 16_000_000
#: Largest total of decompressed chunks in one bag read, bytes.
MAX_BAG_DECOMPRESSED_BYTES = 256_000_000
#: Largest single message, bytes (a JointState of a few joints is ~100 bytes).
MAX_MESSAGE_BYTES = 1_000_000


class ArchiveTooLarge(ValueError):
    """The archive or bag expands past a bound; the message names the bound."""


class _Budget:
    def __init__(self, total_bytes: int, chunk_bytes: int) -> None:
        self.total_bytes = total_bytes
        self.chunk_bytes = chunk_bytes
        self.used = 0

    def take(self, size: int) -> None:
        if size > self.chunk_bytes:
            raise ArchiveTooLarge(
                f"a chunk of the bag expands to {size} bytes; allowed ≤ {self.chunk_bytes}"
            )
        self.used += size
        if self.used > self.total_bytes:
            raise ArchiveTooLarge(
                f"the bag expands to more than {self.total_bytes} bytes (allowed ≤ "
                f"{self.total_bytes // 1_000_000} MB decompressed)"
            )


_BUDGET: contextvars.ContextVar[_Budget | None] = contextvars.ContextVar(
    "exotwin_bag_budget", default=None
)


def _zstd(data: bytes, size: int) -> bytes:
    try:
        from compression import zstd
    except ImportError:
        from backports import zstd
    return zstd.ZstdDecompressor().decompress(data, max_length=size + 1)


def _lz4(data: bytes, size: int) -> bytes:
    import lz4.frame

    return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)


def _bounded(inner: Any) -> Any:
    def decompress(data: bytes, size: int) -> bytes:
        budget = _BUDGET.get()
        if budget is not None:
            budget.take(int(size))
        return inner(data, int(size))  # at most size + 1 bytes: rosbags rejects a mismatch

    return decompress


def install_bounded_decompressors() -> None:
    """Replace the rosbags MCAP decompressors by bounded ones (idempotent)."""
    from rosbags.rosbag2 import storage_mcap

    table = storage_mcap.DECOMPRESSORS
    if getattr(table.get("zstd"), "_exotwin_bounded", False):
        return
    for name, inner in (("zstd", _zstd), ("lz4", _lz4)):
        fn = _bounded(inner)
        fn._exotwin_bounded = True
        table[name] = fn


@contextlib.contextmanager
def bag_budget(
    total_bytes: int = MAX_BAG_DECOMPRESSED_BYTES, chunk_bytes: int = MAX_BAG_CHUNK_BYTES
) -> Iterator[None]:
    """Bound the decompression of every bag read inside the block (this thread/context)."""
    install_bounded_decompressors()
    token = _BUDGET.set(_Budget(int(total_bytes), int(chunk_bytes)))
    try:
        yield
    finally:
        _BUDGET.reset(token)
