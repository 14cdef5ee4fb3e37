"""Reading tube-swarm MCAP logs: open, iterate, summarise (what `swarm info` shows), survive
truncation.

Two ways in. A log whose footer and summary check out (summary CRC verified) is read by its chunk
index: chunks without a wanted key are skipped, and when chunks follow each other in time (the
recorder's case under the wall clock) they are decoded one at a time, each sorted inside;
where they overlap in time (a sim-clock log, whose times are the stamps) a heap merges them,
holding only the chunks that overlap (tools.log_order).
A log without a valid summary -- its recorder was killed -- is read from the front by mcap's
`StreamReader` with its CRC checks: every record that lies wholly inside the file is used, reading
stops at the first one that does not, and the reader says `truncated=True`. Since the writer
stores schemas and channels in the chunk that first uses them, every complete chunk decodes on
its own.

Topics of a format-2 log are relative to the run's prefix (`/agent/3/state`); the reader gives
every message its whole bus key back (`LogReader.key`), so the tools see keys whatever the
format. Anything that is not a readable tube-swarm log of a format this reader reads (1, 2)
raises `LogError` with a one-line reason (the CLI maps it to exit code 2); nothing here lets a
parse error escape raw.

This module decides what to read; the parts it reads with live beside it: tools.log_records
(records, CRCs, the scan of a truncated log, chunk contents), tools.log_order (chunks into
log-time order) and tools.log_info (the summary `swarm info` shows).
"""

from __future__ import annotations

import fnmatch
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO

import msgspec
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Chunk, Header, Metadata
from mcap.summary import Summary

from swarm_runtime.recording import FORMAT_METADATA_NAME, PROFILE, READABLE_FORMATS
from tools.log_info import ChannelInfo, ChunkFigures, LogInfo, chunk_figures
from tools.log_order import ChunkSpan, log_time_order, summary_chunks
from tools.log_records import (
    MAGIC,
    PARSE_ERRORS,
    Decoded,
    LogError,
    Scan,
    decoded_chunks,
    parse_record,
    read_at,
    record_at,
    scan_from_front,
    summary_is_valid,
)

__all__ = [
    "ChannelInfo",
    "ChunkFigures",
    "LogError",
    "LogInfo",
    "LogMessage",
    "LogReader",
    "open_log",
]


class LogMessage(msgspec.Struct, frozen=True):
    """One recorded message (a frozen msgspec struct: made for every message of a log, it is
    built several times faster than a frozen dataclass)."""

    key: str
    schema_name: str
    data: bytes  # exactly the bytes that were sent on the bus
    log_time_ns: int
    publish_time_ns: int
    sequence: int  # the recorder's per-key counter (1, 2, ...): a gap means a recorder-side loss


# -- opening ----------------------------------------------------------------------------------


def open_log(path: str | os.PathLike[str], profile: str = PROFILE) -> LogReader:
    """Open a tube-swarm log for reading; LogError if it is not one we can read."""
    p = Path(path)
    if not p.exists():
        raise LogError(f"{p}: no such log file")
    if not p.is_file():
        raise LogError(f"{p}: not a regular file")
    try:
        with p.open("rb") as f:
            return _open(f, p, os.fstat(f.fileno()).st_size, profile)
    except OSError as exc:
        raise LogError(f"{p}: cannot read ({exc.strerror or exc})") from exc


def _open(f: IO[bytes], p: Path, size: int, profile: str) -> LogReader:
    if size == 0:
        raise LogError(f"{p}: empty file")
    magic = f.read(len(MAGIC))
    if magic != MAGIC:
        if len(magic) < len(MAGIC) and MAGIC.startswith(magic):
            raise LogError(f"{p}: truncated MCAP header")
        raise LogError(f"{p}: not an MCAP file")
    rec = record_at(f, len(MAGIC), size)
    if rec is None:
        raise LogError(f"{p}: truncated MCAP header")
    opcode, body, length = rec
    if opcode != Opcode.HEADER:
        raise LogError(f"{p}: not an MCAP file (no header record)")
    header = parse_record(Header.read, read_at(f, body, length), "header", str(p))
    if header.profile != profile:
        raise LogError(f"{p}: a log of profile {header.profile!r}, not a {profile} log")
    fmt = _format_record(f, p, body + length, size)
    version = fmt.metadata.get("format_version", "")
    if version not in READABLE_FORMATS:
        software = fmt.metadata.get("software_version", "?")
        raise LogError(
            f"{p}: a log of format version {version!r} (tube-swarm {software}); "
            f"this reader reads formats {', '.join(READABLE_FORMATS)}"
        )
    data_start = f.tell()
    complete = summary_is_valid(f, size, data_start)
    return LogReader(p, header.profile, fmt, truncated=not complete)


def _format_record(f: IO[bytes], p: Path, pos: int, size: int) -> Metadata:
    """The writer's format record, which must follow the header."""
    rec = record_at(f, pos, size)
    if rec is None:
        raise LogError(f"{p}: truncated before its format record (no messages)")
    opcode, body, length = rec
    meta = None
    if opcode == Opcode.METADATA:
        meta = parse_record(Metadata.read, read_at(f, body, length), "metadata", str(p))
    if meta is None or meta.name != FORMAT_METADATA_NAME:
        raise LogError(f"{p}: no {FORMAT_METADATA_NAME!r} record: not written by tube-swarm")
    f.seek(body + length)
    return meta


# -- reading ----------------------------------------------------------------------------------


def _matcher(topics: Sequence[str] | None) -> Callable[[str], bool] | None:
    """A key predicate for glob patterns (fnmatch: `*` also crosses `/`); None means all keys."""
    if topics is None:
        return None
    patterns = [topics] if isinstance(topics, str) else list(topics)
    cache: dict[str, bool] = {}

    def match(key: str) -> bool:
        hit = cache.get(key)
        if hit is None:
            hit = cache[key] = any(fnmatch.fnmatchcase(key, pat) for pat in patterns)
        return hit

    return match


class LogReader:
    """A tube-swarm log opened by `open_log`. Each `messages()` call opens its own file handle,
    so iterations can overlap (and `info()` can run during one)."""

    def __init__(
        self,
        path: Path,
        profile: str,
        format_record: Metadata,
        truncated: bool,
    ) -> None:
        self.path = path
        self.profile = profile
        self._format_record = format_record
        self.format_version = format_record.metadata.get("format_version", "")
        self.software_version = format_record.metadata.get("software_version", "")
        self.truncated = truncated
        # format 2: topics are relative to this prefix (`/agent/3/state`); keys are whole again
        self.key_prefix = format_record.metadata.get("key_prefix", "")
        self._keys: dict[str, str] = {}
        self._info: LogInfo | None = None
        self._scan_result: Scan | None = None
        # the summary section as `info()` read it: `messages()` takes its chunk index from
        # there instead of parsing it again (a chunk index per chunk, an offset per channel)
        self._summary: Summary | None = None

    def key(self, topic: str) -> str:
        """The bus key of a recorded topic (the topic itself in a format-1 log)."""
        key = self._keys.get(topic)
        if key is None:
            prefixed = self.key_prefix and topic.startswith("/")
            key = self._keys[topic] = self.key_prefix + topic if prefixed else topic
        return key

    @property
    def note(self) -> str:
        """For a truncated log, where and why the scan stopped; empty otherwise."""
        return self._scanned().note if self.truncated else ""

    def messages(self, topics: Sequence[str] | None = None) -> Iterator[LogMessage]:
        """Messages whose key matches one of the glob `topics` (all if None), in log-time order
        (ties in file order)."""
        match = _matcher(topics)
        if self.truncated:
            yield from self._scanned_messages(match)
        else:
            yield from self._indexed_messages(match)

    def info(self) -> LogInfo:
        """Duration, counts and rates per key, metadata; cached."""
        if self._info is None:
            self._info = self._indexed_info() if not self.truncated else self._scanned_info()
        return self._info

    # -- a finished log: by its chunk index ----------------------------------------------------

    def _indexed_messages(self, match: Callable[[str], bool] | None) -> Iterator[LogMessage]:
        with self.path.open("rb") as f:
            try:
                summary = self._summary or SeekingReader(f, validate_crcs=True).get_summary()
                if summary is None:  # summary_is_valid rules this out; be safe anyway
                    raise LogError(f"{self.path}: no summary")
                wanted = None
                if match is not None:
                    wanted = {
                        cid for cid, c in summary.channels.items() if match(self.key(c.topic))
                    }
                    if not wanted:
                        return
                refs = summary_chunks(summary, wanted)
                chunks = self._read_chunks(f, refs)
                batches = decoded_chunks(chunks, summary.schemas, summary.channels)
                yield from _emit(log_time_order(batches, refs), match, self.key)
            except PARSE_ERRORS as exc:
                raise LogError(f"{self.path}: damaged log ({exc or type(exc).__name__})") from exc

    def _indexed_info(self) -> LogInfo:
        with self.path.open("rb") as f:
            try:
                reader = SeekingReader(f, validate_crcs=True)
                summary = reader.get_summary()
                metadata = list(reader.iter_metadata())
            except PARSE_ERRORS as exc:
                raise LogError(
                    f"{self.path}: damaged summary ({exc or type(exc).__name__})"
                ) from exc
        self._summary = summary
        if summary is None or summary.statistics is None:  # not from our writer; count by reading
            return self._counted_info(metadata)
        stats = summary.statistics
        names = {sid: s.name for sid, s in summary.schemas.items()}
        counts = [
            (
                self.key(c.topic),
                names.get(c.schema_id, ""),
                stats.channel_message_counts.get(cid, 0),
            )
            for cid, c in summary.channels.items()
        ]
        figures = chunk_figures(
            [(c.compression, c.compressed_size, c.uncompressed_size) for c in summary.chunk_indexes]
        )
        return self._make_info(
            stats.message_start_time, stats.message_end_time, counts, metadata, "", figures
        )

    def _counted_info(self, metadata: list[Metadata]) -> LogInfo:
        counts: dict[tuple[str, str], int] = {}
        start = end = None
        for m in self.messages():
            counts[(m.key, m.schema_name)] = counts.get((m.key, m.schema_name), 0) + 1
            start = m.log_time_ns if start is None else min(start, m.log_time_ns)
            end = m.log_time_ns if end is None else max(end, m.log_time_ns)
        rows = [(k, s, n) for (k, s), n in counts.items()]
        return self._make_info(start or 0, end or 0, rows, metadata, note=self.note)

    # -- a truncated log: front-to-back scan ----------------------------------------------------

    def _scanned(self) -> Scan:
        if self._scan_result is None:
            with self.path.open("rb") as f:
                self._scan_result = scan_from_front(f, os.fstat(f.fileno()).st_size)
        return self._scan_result

    def _read_chunks(self, f: IO[bytes], refs: Sequence[ChunkSpan]) -> Iterator[tuple[Chunk, str]]:
        for ref in refs:
            where = f"{self.path} byte {ref.offset}"
            yield (
                parse_record(Chunk.read, read_at(f, ref.offset, ref.length), "chunk", where),
                where,
            )

    def _scanned_chunks(self) -> Iterator[tuple[Chunk, str]]:
        for i, chunk in enumerate(self._scanned().chunks):
            yield chunk, f"{self.path} chunk {i + 1}"

    def _scanned_messages(self, match: Callable[[str], bool] | None) -> Iterator[LogMessage]:
        spans = [
            ChunkSpan(0, 0, c.message_start_time, c.message_end_time)
            for c in self._scanned().chunks
        ]
        batches = decoded_chunks(self._scanned_chunks(), {}, {})
        yield from _emit(log_time_order(batches, spans), match, self.key)

    def _scanned_info(self) -> LogInfo:
        counts: dict[int, list] = {}
        start = end = None
        for batch in decoded_chunks(self._scanned_chunks(), {}, {}):
            for schema, channel, msg in batch:
                row = counts.setdefault(
                    channel.id, [self.key(channel.topic), schema.name if schema else "", 0]
                )
                row[2] += 1
                t = msg.log_time
                start = t if start is None else min(start, t)
                end = t if end is None else max(end, t)
        rows = [tuple(r) for r in counts.values()]
        scan = self._scanned()
        figures = chunk_figures(
            [(c.compression, len(c.data), c.uncompressed_size) for c in scan.chunks]
        )
        return self._make_info(
            start or 0, end or 0, rows, scan.metadata, note=scan.note, chunks=figures
        )

    def _make_info(
        self,
        start: int,
        end: int,
        rows: Sequence[tuple[str, str, int]],
        metadata: list[Metadata],
        note: str,
        chunks: ChunkFigures | None = None,
    ) -> LogInfo:
        duration = max(end - start, 0) / 1e9
        channels = [
            ChannelInfo(key, schema, count, count / duration if duration > 0 else 0.0)
            for key, schema, count in sorted(rows)
        ]
        merged: dict[str, dict[str, str]] = {}
        for m in metadata:  # repeated names merge, later values win
            merged.setdefault(m.name, {}).update(m.metadata)
        return LogInfo(
            path=self.path,
            duration_s=duration,
            start_ns=start,
            end_ns=end,
            message_count=sum(c.count for c in channels),
            channels=channels,
            metadata=merged,
            truncated=self.truncated,
            profile=self.profile,
            format_version=self.format_version,
            software_version=self.software_version,
            note=note,
            chunks=chunks or ChunkFigures(),
            file_bytes=self.path.stat().st_size,
        )


def _emit(
    decoded: Iterator[Decoded],
    match: Callable[[str], bool] | None,
    key_of: Callable[[str], str],
) -> Iterator[LogMessage]:
    for schema, channel, msg in decoded:
        key = key_of(channel.topic)
        if match is None or match(key):
            name = schema.name if schema is not None else ""
            yield LogMessage(key, name, msg.data, msg.log_time, msg.publish_time, msg.sequence)
