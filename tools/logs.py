"""Reading tube-swarm MCAP logs: open, iterate, summarise (what `swarm info` shows), survive
truncation.

Two ways in. A log whose footer and summary check out (summary CRC verified) is read by its chunk
index: chunks without a wanted key are skipped, and when chunks follow each other in time (the
recorder's case under the wall clock) they are decoded one at a time, each sorted inside;
where they overlap in time (a sim-clock log, whose times are the stamps) a heap merges them,
holding only the chunks that overlap (`_ordered`).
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
"""

from __future__ import annotations

import fnmatch
import heapq
import io
import itertools
import math
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TypeVar

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.summary import Summary
from zstandard import ZstdError

from swarm_runtime.recording import FORMAT_METADATA_NAME, FORMAT_VERSION, PROFILE, READABLE_FORMATS

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_FOOTER_BODY = 8 + 8 + 4  # summary_start, summary_offset_start, summary_crc
_TAIL = _RECORD_HEAD.size + _FOOTER_BODY + len(MAGIC)
# Everything a damaged record can raise while being parsed or decompressed.
_PARSE_ERRORS = (
    McapError,
    CRCValidationError,
    ZstdError,
    struct.error,
    UnicodeDecodeError,
    ValueError,
    EOFError,
)

R = TypeVar("R")
_Decoded = tuple[Schema | None, Channel, Message]


class LogError(Exception):
    """A log cannot be read; the message is one line that says which file and why."""


@dataclass(frozen=True)
class LogMessage:
    key: str
    schema_name: str
    data: bytes  # exactly the bytes that were sent on the bus
    log_time_ns: int
    publish_time_ns: int
    sequence: int  # the recorder's per-key counter (1, 2, ...): a gap means a recorder-side loss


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


def _chunk_figures(chunks: Sequence[tuple[str, int, int]]) -> ChunkFigures:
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


@dataclass(frozen=True)
class _ChunkRef:
    """A chunk of a finished log, by the summary's chunk index."""

    offset: int  # of the record body
    length: int
    start_ns: int
    end_ns: int


@dataclass
class _Scan:
    """What mcap's stream reader found in a truncated log: its complete chunks (compressed) and
    metadata records, and where and why reading stopped."""

    chunks: list[Chunk] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    note: str = ""


class _Counted:
    """A file as the stream reader reads it, counting the bytes taken (where a record ends)."""

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self.pos = 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.pos += len(data)
        return data


# -- low-level record access ------------------------------------------------------------------


def _parse(reader: Callable[[ReadDataStream], R], body: bytes, what: str, where: str) -> R:
    try:
        return reader(ReadDataStream(io.BytesIO(body)))
    except _PARSE_ERRORS as exc:
        raise LogError(f"{where}: damaged {what} record ({exc or type(exc).__name__})") from exc


def _read_at(f: IO[bytes], pos: int, n: int) -> bytes:
    f.seek(pos)
    return f.read(n)


def _record_at(f: IO[bytes], pos: int, size: int) -> tuple[int, int, int] | None:
    """(opcode, body offset, body length) of the record at `pos`, None if it is not all there."""
    head = _read_at(f, pos, _RECORD_HEAD.size)
    if len(head) < _RECORD_HEAD.size:
        return None
    opcode, length = _RECORD_HEAD.unpack(head)
    if pos + _RECORD_HEAD.size + length > size:
        return None
    return opcode, pos + _RECORD_HEAD.size, length


def _summary_is_valid(f: IO[bytes], size: int, data_start: int) -> bool:
    """True if the file ends in magic + footer whose summary section passes its CRC.

    The CRC covers the summary bytes and the footer's first fields, so a file cut anywhere, or
    ending in stray bytes that happen to look like a footer, is not mistaken for a finished log.
    """
    if size < data_start + _TAIL:
        return False
    footer_pos = size - _TAIL
    tail = _read_at(f, footer_pos, _TAIL)
    if tail[-len(MAGIC) :] != MAGIC:
        return False
    opcode, length, summary_start, _, crc = struct.unpack("<BQQQI", tail[: -len(MAGIC)])
    if opcode != Opcode.FOOTER or length != _FOOTER_BODY or crc == 0:
        return False
    if not data_start <= summary_start <= footer_pos:
        return False
    f.seek(summary_start)
    remaining = footer_pos + _RECORD_HEAD.size + 16 - summary_start  # up to the CRC field
    actual = 0
    while remaining > 0:
        block = f.read(min(remaining, 1 << 20))
        if not block:
            return False
        actual = zlib.crc32(block, actual)
        remaining -= len(block)
    return actual == crc


def _scan(f: IO[bytes], size: int) -> _Scan:
    """Read complete records from the front with mcap's StreamReader (chunk and data-section
    CRCs checked); stop at the first record the file does not hold whole, or at DataEnd."""
    found = _Scan()
    counted = _Counted(f)
    end = 0  # where the last complete record ends
    records = StreamReader(counted, emit_chunks=True, validate_crcs=True).records
    try:
        for rec in records:
            if isinstance(rec, Chunk):
                found.chunks.append(rec)
            elif isinstance(rec, Metadata):
                found.metadata.append(rec)
            elif isinstance(rec, (DataEnd, Footer)):
                found.note = f"data section complete, summary missing or damaged (byte {end})"
                return found
            end = counted.pos
    except _PARSE_ERRORS as exc:
        if counted.pos < size:  # a bad record inside the file, not one cut by its end
            found.note = f"damaged record after byte {end} ({exc or type(exc).__name__})"
            return found
    found.note = f"file ends inside a record after byte {end} ({size - end} bytes lost)"
    if end >= size:
        found.note = f"file ends after byte {end} with no summary"
    return found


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
    rec = _record_at(f, len(MAGIC), size)
    if rec is None:
        raise LogError(f"{p}: truncated MCAP header")
    opcode, body, length = rec
    if opcode != Opcode.HEADER:
        raise LogError(f"{p}: not an MCAP file (no header record)")
    header = _parse(Header.read, _read_at(f, body, length), "header", str(p))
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
    complete = _summary_is_valid(f, size, data_start)
    return LogReader(p, header.profile, fmt, truncated=not complete)


def _format_record(f: IO[bytes], p: Path, pos: int, size: int) -> Metadata:
    """The writer's format record, which must follow the header."""
    rec = _record_at(f, pos, size)
    if rec is None:
        raise LogError(f"{p}: truncated before its format record (no messages)")
    opcode, body, length = rec
    meta = None
    if opcode == Opcode.METADATA:
        meta = _parse(Metadata.read, _read_at(f, body, length), "metadata", str(p))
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
        self._scan_result: _Scan | None = None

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
                reader = SeekingReader(f, validate_crcs=True)
                summary = reader.get_summary()
                if summary is None:  # _summary_is_valid rules this out; be safe anyway
                    raise LogError(f"{self.path}: no summary")
                wanted = None
                if match is not None:
                    wanted = {
                        cid for cid, c in summary.channels.items() if match(self.key(c.topic))
                    }
                    if not wanted:
                        return
                refs = _summary_chunks(summary, wanted)
                chunks = self._read_chunks(f, refs)
                batches = self._decoded_chunks(chunks, summary.schemas, summary.channels)
                yield from _emit(_ordered(batches, refs), match, self.key)
            except _PARSE_ERRORS as exc:
                raise LogError(f"{self.path}: damaged log ({exc or type(exc).__name__})") from exc

    def _indexed_info(self) -> LogInfo:
        with self.path.open("rb") as f:
            try:
                reader = SeekingReader(f, validate_crcs=True)
                summary = reader.get_summary()
                metadata = list(reader.iter_metadata())
            except _PARSE_ERRORS as exc:
                raise LogError(
                    f"{self.path}: damaged summary ({exc or type(exc).__name__})"
                ) from exc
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
        figures = _chunk_figures(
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

    def _scanned(self) -> _Scan:
        if self._scan_result is None:
            with self.path.open("rb") as f:
                self._scan_result = _scan(f, os.fstat(f.fileno()).st_size)
        return self._scan_result

    def _read_chunks(self, f: IO[bytes], refs: Sequence[_ChunkRef]) -> Iterator[tuple[Chunk, str]]:
        for ref in refs:
            where = f"{self.path} byte {ref.offset}"
            yield _parse(Chunk.read, _read_at(f, ref.offset, ref.length), "chunk", where), where

    def _decoded_chunks(
        self,
        chunks: Iterable[tuple[Chunk, str]],
        schemas: dict[int, Schema],
        channels: dict[int, Channel],
    ) -> Iterator[list[_Decoded]]:
        """Each chunk's messages in file order; schemas and channels carry over between chunks."""
        schemas, channels = dict(schemas), dict(channels)
        for chunk, where in chunks:
            try:
                records = breakup_chunk(chunk, validate_crc=True)
            except _PARSE_ERRORS as exc:
                raise LogError(f"{where}: damaged chunk ({exc or type(exc).__name__})") from exc
            out: list[_Decoded] = []
            for rec in records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    channel = channels.get(rec.channel_id)
                    if channel is None:
                        raise LogError(f"{where}: message on unknown channel {rec.channel_id}")
                    out.append((schemas.get(channel.schema_id), channel, rec))
            yield out

    def _scanned_chunks(self) -> Iterator[tuple[Chunk, str]]:
        for i, chunk in enumerate(self._scanned().chunks):
            yield chunk, f"{self.path} chunk {i + 1}"

    def _scanned_messages(self, match: Callable[[str], bool] | None) -> Iterator[LogMessage]:
        spans = [
            _ChunkRef(0, 0, c.message_start_time, c.message_end_time)
            for c in self._scanned().chunks
        ]
        batches = self._decoded_chunks(self._scanned_chunks(), {}, {})
        yield from _emit(_ordered(batches, spans), match, self.key)

    def _scanned_info(self) -> LogInfo:
        counts: dict[int, list] = {}
        start = end = None
        for batch in self._decoded_chunks(self._scanned_chunks(), {}, {}):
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
        figures = _chunk_figures(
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


def _summary_chunks(summary: Summary, wanted: set[int] | None) -> list[_ChunkRef]:
    """The summary's chunks in file order, without those that hold none of the `wanted`
    channels (by their message indexes)."""
    refs = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        offsets = ci.message_index_offsets
        if wanted is not None and offsets and wanted.isdisjoint(offsets):
            continue
        body = ci.chunk_start_offset + _RECORD_HEAD.size
        length = ci.chunk_length - _RECORD_HEAD.size
        refs.append(_ChunkRef(body, length, ci.message_start_time, ci.message_end_time))
    return refs


def _in_time_order(refs: Sequence[_ChunkRef]) -> bool:
    """True if no chunk starts before an earlier one ends: then log-time order is chunk by
    chunk, each sorted inside, and nothing has to be held in memory beyond one chunk."""
    return all(b.start_ns >= a.end_ns for a, b in itertools.pairwise(refs))


def _ordered(batches: Iterator[list[_Decoded]], refs: Sequence[_ChunkRef]) -> Iterator[_Decoded]:
    """The chunks' messages (in file order, `refs` their spans) in log-time order, ties in file
    order, holding no more than the chunks that overlap in time.

    Chunks that follow each other in time are sorted one by one. Where they overlap (a sim-clock
    log's time is the messages' stamps, and a chunk may close in the middle of a tick), a
    message is let out once no later chunk can start before it."""
    if _in_time_order(refs):  # the usual case: chunk by chunk, fast, lazy
        for batch in batches:
            batch.sort(key=lambda t: t[2].log_time)  # stable: ties stay in file order
            yield from batch
        return
    later = [math.inf] * (len(refs) + 1)  # the earliest start of the chunks after each one
    for i in range(len(refs) - 1, -1, -1):
        later[i] = min(later[i + 1], refs[i].start_ns)
    pending: list[tuple[int, int, _Decoded]] = []
    n = 0
    for i, batch in enumerate(batches):
        for d in batch:
            heapq.heappush(pending, (d[2].log_time, n, d))
            n += 1
        while pending and pending[0][0] < later[i + 1]:
            yield heapq.heappop(pending)[2]
    while pending:
        yield heapq.heappop(pending)[2]


def _emit(
    decoded: Iterator[_Decoded],
    match: Callable[[str], bool] | None,
    key_of: Callable[[str], str],
) -> Iterator[LogMessage]:
    for schema, channel, msg in decoded:
        key = key_of(channel.topic)
        if match is None or match(key):
            yield _log_message(key, schema, msg)


def _log_message(key: str, schema: Schema | None, msg: Message) -> LogMessage:
    return LogMessage(
        key=key,
        schema_name=schema.name if schema is not None else "",
        data=msg.data,
        log_time_ns=msg.log_time,
        publish_time_ns=msg.publish_time,
        sequence=msg.sequence,
    )
