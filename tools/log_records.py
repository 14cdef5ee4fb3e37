"""An MCAP log at the record level: framing, CRC checks, the front-to-back scan of a truncated
log, and the records inside a chunk.

The reader (tools.logs) decides which records to read; this module reads them, with mcap's record
types and its `StreamReader` (CRC checks on), and turns every parse error into `LogError` with a
one-line reason, so nothing raw escapes to the CLI.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import IO, TypeVar

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from zstandard import ZstdError

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
FOOTER_BODY = 8 + 8 + 4  # summary_start, summary_offset_start, summary_crc
TAIL = RECORD_HEAD.size + FOOTER_BODY + len(MAGIC)
# Everything a damaged record can raise while being parsed or decompressed.
PARSE_ERRORS = (
    McapError,
    CRCValidationError,
    ZstdError,
    struct.error,
    UnicodeDecodeError,
    ValueError,
    EOFError,
)

R = TypeVar("R")
Decoded = tuple[Schema | None, Channel, Message]


class LogError(Exception):
    """A log cannot be read; the message is one line that says which file and why."""


@dataclass
class Scan:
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


def parse_record(reader: Callable[[ReadDataStream], R], body: bytes, what: str, where: str) -> R:
    try:
        return reader(ReadDataStream(io.BytesIO(body)))
    except PARSE_ERRORS as exc:
        raise LogError(f"{where}: damaged {what} record ({exc or type(exc).__name__})") from exc


def read_at(f: IO[bytes], pos: int, n: int) -> bytes:
    f.seek(pos)
    return f.read(n)


def record_at(f: IO[bytes], pos: int, size: int) -> tuple[int, int, int] | None:
    """(opcode, body offset, body length) of the record at `pos`, None if it is not all there."""
    head = read_at(f, pos, RECORD_HEAD.size)
    if len(head) < RECORD_HEAD.size:
        return None
    opcode, length = RECORD_HEAD.unpack(head)
    if pos + RECORD_HEAD.size + length > size:
        return None
    return opcode, pos + RECORD_HEAD.size, length


def summary_is_valid(f: IO[bytes], size: int, data_start: int) -> bool:
    """True if the file ends in magic + footer whose summary section passes its CRC.

    The CRC covers the summary bytes and the footer's first fields, so a file cut anywhere, or
    ending in stray bytes that happen to look like a footer, is not mistaken for a finished log.
    """
    if size < data_start + TAIL:
        return False
    footer_pos = size - TAIL
    tail = read_at(f, footer_pos, TAIL)
    if tail[-len(MAGIC) :] != MAGIC:
        return False
    opcode, length, summary_start, _, crc = struct.unpack("<BQQQI", tail[: -len(MAGIC)])
    if opcode != Opcode.FOOTER or length != FOOTER_BODY or crc == 0:
        return False
    if not data_start <= summary_start <= footer_pos:
        return False
    f.seek(summary_start)
    remaining = footer_pos + RECORD_HEAD.size + 16 - summary_start  # up to the CRC field
    actual = 0
    while remaining > 0:
        block = f.read(min(remaining, 1 << 20))
        if not block:
            return False
        actual = zlib.crc32(block, actual)
        remaining -= len(block)
    return actual == crc


def scan_from_front(f: IO[bytes], size: int) -> Scan:
    """Read complete records from the front with mcap's StreamReader (chunk and data-section
    CRCs checked); stop at the first record the file does not hold whole, or at DataEnd."""
    found = Scan()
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
    except PARSE_ERRORS as exc:
        if counted.pos < size:  # a bad record inside the file, not one cut by its end
            found.note = f"damaged record after byte {end} ({exc or type(exc).__name__})"
            return found
    found.note = f"file ends inside a record after byte {end} ({size - end} bytes lost)"
    if end >= size:
        found.note = f"file ends after byte {end} with no summary"
    return found


def decoded_chunks(
    chunks: Iterable[tuple[Chunk, str]],
    schemas: dict[int, Schema],
    channels: dict[int, Channel],
) -> Iterator[list[Decoded]]:
    """Each chunk's messages in file order; schemas and channels carry over between chunks."""
    schemas, channels = dict(schemas), dict(channels)
    for chunk, where in chunks:
        try:
            records = breakup_chunk(chunk, validate_crc=True)
        except PARSE_ERRORS as exc:
            raise LogError(f"{where}: damaged chunk ({exc or type(exc).__name__})") from exc
        out: list[Decoded] = []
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
