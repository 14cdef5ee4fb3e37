"""The messages of a log's chunks in log-time order (ties in file order), holding no more in
memory than the chunks that overlap in time."""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from mcap.summary import Summary

from tools.log_records import RECORD_HEAD, Decoded


@dataclass(frozen=True)
class ChunkSpan:
    """A chunk of a finished log, by the summary's chunk index."""

    offset: int  # of the record body
    length: int
    start_ns: int
    end_ns: int


def summary_chunks(summary: Summary, wanted: set[int] | None) -> list[ChunkSpan]:
    """The summary's chunks in file order, without those that hold none of the `wanted`
    channels (by their message indexes)."""
    refs = []
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        offsets = ci.message_index_offsets
        if wanted is not None and offsets and wanted.isdisjoint(offsets):
            continue
        body = ci.chunk_start_offset + RECORD_HEAD.size
        length = ci.chunk_length - RECORD_HEAD.size
        refs.append(ChunkSpan(body, length, ci.message_start_time, ci.message_end_time))
    return refs


def in_time_order(refs: Sequence[ChunkSpan]) -> bool:
    """True if no chunk starts before an earlier one ends: then log-time order is chunk by
    chunk, each sorted inside, and nothing has to be held in memory beyond one chunk."""
    return all(b.start_ns >= a.end_ns for a, b in itertools.pairwise(refs))


def log_time_order(
    batches: Iterator[list[Decoded]], refs: Sequence[ChunkSpan]
) -> Iterator[Decoded]:
    """The chunks' messages (in file order, `refs` their spans) in log-time order, ties in file
    order, holding no more than the chunks that overlap in time.

    Chunks that follow each other in time are sorted one by one. Where they overlap (a sim-clock
    log's time is the messages' stamps, and a chunk may close in the middle of a tick), a
    message is let out once no later chunk can start before it."""
    if in_time_order(refs):  # the usual case: chunk by chunk, fast, lazy
        for batch in batches:
            batch.sort(key=lambda t: t[2].log_time)  # stable: ties stay in file order
            yield from batch
        return
    later = [math.inf] * (len(refs) + 1)  # the earliest start of the chunks after each one
    for i in range(len(refs) - 1, -1, -1):
        later[i] = min(later[i + 1], refs[i].start_ns)
    pending: list[tuple[int, int, Decoded]] = []
    n = 0
    for i, batch in enumerate(batches):
        for d in batch:
            heapq.heappush(pending, (d[2].log_time, n, d))
            n += 1
        while pending and pending[0][0] < later[i + 1]:
            yield heapq.heappop(pending)[2]
    while pending:
        yield heapq.heappop(pending)[2]
