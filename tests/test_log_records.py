"""The record level of the log reader (tools.log_records): a chunk's records as mcap reads them,
and a damaged chunk named, not raised raw."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk

from tools.bench.analyze import write_synthetic_log
from tools.log_records import LogError, chunk_records, decoded_chunks


def _chunks(path: Path) -> list[Chunk]:
    with path.open("rb") as f:
        return [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]


def test_chunk_records_are_mcaps_own(tmp_path: Path) -> None:
    log = write_synthetic_log(tmp_path / "run.mcap", agents=3, duration_s=1.0)
    chunks = _chunks(log.path)
    assert chunks
    for chunk in chunks:
        assert chunk_records(chunk) == breakup_chunk(chunk, validate_crc=True)
    with log.path.open("rb") as f:
        assert sum(len(chunk_records(c)) for c in chunks) >= len(
            list(make_reader(f).iter_messages())
        )


def _raw_chunk(records: bytes) -> Chunk:
    return Chunk(message_start_time=0, message_end_time=0, uncompressed_size=len(records),
                 uncompressed_crc=0, compression="", data=records)  # fmt: skip


@pytest.mark.parametrize(
    "records",
    [
        struct.pack("<BQ", Opcode.MESSAGE, 40) + bytes(22),  # says 40 bytes, holds 22
        struct.pack("<BQ", Opcode.MESSAGE, 10) + bytes(10),  # shorter than a message's head
        struct.pack("<BQ", Opcode.MESSAGE, 22)[:5],  # cut inside the record head
    ],
    ids=["past-the-end", "short-message", "cut-head"],
)
def test_a_damaged_chunk_is_one_log_error(records: bytes) -> None:
    with pytest.raises(LogError, match="damaged chunk"):
        list(decoded_chunks([(_raw_chunk(records), "log.mcap chunk 1")], {}, {}))
