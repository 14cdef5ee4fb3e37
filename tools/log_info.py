"""What `swarm info` reports of a log: its span, counts and rates per key, chunks, metadata."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from swarm_runtime.recording import FORMAT_VERSION


@dataclass(frozen=True)
class ChannelInfo:
    key: str
    schema: str
    count: int
    rate_hz: float  # count over the whole log's duration


@dataclass(frozen=True)
class ChunkFigures:
    """The log's chunks, as `mcap info` counts them: how many, how, and how well compressed."""

    count: int = 0
    compression: str = ""  # the compressions used, comma-separated ("zstd")
    compressed_bytes: int = 0
    uncompressed_bytes: int = 0

    @property
    def ratio(self) -> float:
        return self.uncompressed_bytes / self.compressed_bytes if self.compressed_bytes else 0.0


def chunk_figures(chunks: Sequence[tuple[str, int, int]]) -> ChunkFigures:
    """From (compression, compressed size, uncompressed size) per chunk."""
    kinds = sorted({c or "none" for c, _, _ in chunks})
    return ChunkFigures(
        count=len(chunks),
        compression=", ".join(kinds),
        compressed_bytes=sum(n for _, n, _ in chunks),
        uncompressed_bytes=sum(n for _, _, n in chunks),
    )


@dataclass(frozen=True)
class LogInfo:
    path: Path
    duration_s: float
    start_ns: int
    end_ns: int
    message_count: int
    channels: list[ChannelInfo]
    metadata: dict[str, dict[str, str]]
    truncated: bool
    profile: str
    format_version: str = FORMAT_VERSION
    software_version: str = ""
    note: str = ""  # for a truncated log: where and why reading stopped
    chunks: ChunkFigures = field(default_factory=ChunkFigures)
    file_bytes: int = 0
