"""The MCAP writer core of the recorder: every message that crosses the bus lands in one file.

Pure (no Zenoh): the recorder process feeds it (key, schema name, JSON schema, payload bytes, times)
and this module knows nothing of the message structs, so the bytes recorded are the bytes sent.

Layout of a file written here:

- Header with profile `tube-swarm` and a library string naming the software and format versions.
- Right after it, the reserved metadata record `FORMAT_METADATA_NAME` (format version, software
  version, the key prefix the topics are relative to). It is written before any message so that
  even a file whose writer was killed says which format it is in: the reader refuses other
  versions from this record alone.
- The caller's metadata records (scenario, seed, fault profile, ...).
- zstd-compressed chunks. One channel per key, its topic the key less the run's prefix
  (`swarm/<run>/agent/3/state` is topic `/agent/3/state`, so a saved Foxglove layout fits every
  run; the run id is metadata) (message encoding "json"), one schema per schema
  name (encoding "jsonschema", each declaring its `$schema` dialect); both are stored inside
  the chunk that first uses them, so every complete chunk can be decoded without the summary.
- On close: the summary (schemas, channels, statistics, chunk and metadata indexes) and footer.

Crash safety: the file is written unbuffered, so each chunk reaches the OS in the write call that
completes it. A recorder killed with SIGKILL loses only the chunk in progress (bounded in time by
`max_chunk_age_s`), never a chunk already completed.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import swarm_runtime

PROFILE = "tube-swarm"
FORMAT_VERSION = "2"  # bump when the layout above changes in a way old readers cannot follow
# Format 1: topics are whole keys, log_time is always receive time. Format 2: topics are relative
# to `key_prefix` (in the format record), and a sim-clock log's times are anchored run time.
READABLE_FORMATS = ("1", "2")
FORMAT_METADATA_NAME = "tube-swarm.format"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
# The dialect every embedded schema declares: msgspec's schemas use `$defs` (2019-09 and later),
# and a validator that is not told guesses (a Draft-7 one rejects them).
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
_U32 = 0xFFFFFFFF


def schema_bytes(schema: dict[str, Any]) -> bytes:
    """A message's JSON schema as every channel embeds it (the log's and the live view's): its
    dialect declared, keys sorted, compact."""
    declared = {"$schema": JSON_SCHEMA_DIALECT, **schema}
    return json.dumps(declared, sort_keys=True, separators=(",", ":")).encode()


def relative_topic(key: str, prefix: str) -> str:
    """The topic of a key: the key less the prefix (`/agent/3/state`), whole if elsewhere."""
    if prefix and key.startswith(prefix + "/"):
        return key[len(prefix) :]
    return key


class _UnbufferedSink:
    """A write-through file for mcap's Writer: every `write` goes straight to the OS.

    mcap's Writer hands its stream one buffer per record group (a whole chunk, then its message
    indexes), so write-through costs a few syscalls per chunk and means a completed chunk is never
    left in a user-space buffer that SIGKILL would throw away. It is deliberately not a
    RawIOBase: the Writer would wrap one of those in a BufferedWriter again.
    """

    def __init__(self, path: Path) -> None:
        # "x": never clobber an earlier run's log by accident.
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        while view:  # os.write may write less than asked (signals, quotas)
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:  # nothing buffered here
        return None

    def close(self, fsync: bool = True) -> None:
        if self._fd < 0:
            return
        try:
            if fsync:
                os.fsync(self._fd)  # a cleanly closed log survives a power cut too
        finally:
            os.close(self._fd)
            self._fd = -1


class _Channel:
    """Per-key state: the MCAP channel id, the schema name it was opened with, its sequence."""

    __slots__ = ("id", "schema_name", "seq")

    def __init__(self, channel_id: int, schema_name: str) -> None:
        self.id = channel_id
        self.schema_name = schema_name
        self.seq = 0


def _check_metadata(name: str, values: dict[str, str]) -> None:
    if not isinstance(name, str) or not name:
        raise ValueError(f"metadata name must be a non-empty string, got {name!r}")
    for k, v in values.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise TypeError(f"metadata {name!r}: keys and values must be str, got {k!r}: {v!r}")


class LogWriter:
    """Writes one run's messages to an MCAP file; use as a context manager or call `close()`.

    `metadata` maps record names to string dicts (e.g. {"scenario": {...}, "run": {"seed": "7"}});
    the software and format versions are added automatically under `FORMAT_METADATA_NAME`.
    `chunk_size` is the uncompressed size at which a chunk is closed; `max_chunk_age_s` also
    closes a chunk once its first message is that old (wall time), so that at low message rates
    a crash still loses at most that much. None disables the age limit. `key_prefix`: what
    `write` strips off the front of every key to make its topic ("swarm/<run>": topic
    "/agent/3/state"); the reader puts it back.
    """

    def __init__(
        self,
        path: Path,
        metadata: dict[str, dict[str, str]],
        chunk_size: int = 256 * 1024,
        profile: str = PROFILE,
        max_chunk_age_s: float | None = 1.0,
        key_prefix: str = "",
    ) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        if FORMAT_METADATA_NAME in metadata:
            raise ValueError(f"metadata name {FORMAT_METADATA_NAME!r} is reserved")
        for name, values in metadata.items():
            _check_metadata(name, values)
        self.path = Path(path)
        self.key_prefix = key_prefix
        # here, not at the top: mcap's writer imports importlib.metadata (and with it the email
        # package), which the log tools, reading this module's format constants, do not need
        from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

        self._sink = _UnbufferedSink(self.path)
        self._writer = Writer(self._sink, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._library = LIBRARY_IDENTIFIER
        self._channels: dict[str, _Channel] = {}
        self._schemas: dict[str, tuple[int, bytes]] = {}
        self._max_age_ns = None if max_chunk_age_s is None else int(max_chunk_age_s * 1e9)
        self._chunk_opened_ns: int | None = None  # monotonic time of the chunk's first message
        self._closed = False
        self.messages_written = 0
        self.messages_flushed = 0  # messages in chunks already handed to the OS
        library = f"tube-swarm/{swarm_runtime.__version__} format/{FORMAT_VERSION} "
        self._writer.start(profile=profile, library=library + self._library)
        self._writer.add_metadata(
            FORMAT_METADATA_NAME,
            {
                "format_version": FORMAT_VERSION,
                "software_version": swarm_runtime.__version__,
                "profile": profile,
                "key_prefix": key_prefix,
            },
        )
        for name, values in metadata.items():
            self._writer.add_metadata(name, dict(values))

    # -- writing -------------------------------------------------------------------------------

    def write(
        self,
        key: str,
        schema_name: str,
        schema: dict[str, Any],
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int,
    ) -> None:
        """Append one message on channel `key`; `data` is stored byte for byte.

        Raises ValueError if the log is closed, a time is negative, or `key` was first recorded
        with another schema name (one key, one message type). The recorder shell catches it and
        counts the message as rejected rather than crash.
        """
        if self._closed:
            raise ValueError(f"log {self.path} is closed")
        if log_time_ns < 0 or publish_time_ns < 0:
            raise ValueError(f"times must be >= 0 ns, got {log_time_ns}, {publish_time_ns}")
        pos = self._sink.tell()
        chan = self._channels.get(key)
        if chan is None:
            chan = self._open_channel(key, schema_name, schema)
            if self._sink.tell() != pos:  # registering closed the chunk in progress
                self._chunk_written()
                pos = self._sink.tell()
        elif chan.schema_name != schema_name:
            raise ValueError(
                f"key {key!r} is recorded with schema {chan.schema_name!r}, got {schema_name!r}"
            )
        chan.seq = (chan.seq + 1) & _U32  # MCAP sequence is u32
        self._writer.add_message(chan.id, log_time_ns, bytes(data), publish_time_ns, chan.seq)
        self.messages_written += 1
        if self._sink.tell() != pos:  # the size limit closed a chunk that holds this message
            self._chunk_written()
        elif self._chunk_opened_ns is None:
            self._chunk_opened_ns = time.monotonic_ns()
        else:
            self.maybe_flush()

    def _open_channel(self, key: str, schema_name: str, schema: dict[str, Any]) -> _Channel:
        """One channel per key; the schema is registered once per schema name."""
        known = self._schemas.get(schema_name)
        data = schema_bytes(schema)
        if known is None:
            schema_id = self._writer.register_schema(schema_name, SCHEMA_ENCODING, data)
            self._schemas[schema_name] = (schema_id, data)
        elif known[1] != data:
            raise ValueError(f"schema {schema_name!r} registered before with another definition")
        else:
            schema_id = known[0]
        channel_id = self._writer.register_channel(self.topic(key), MESSAGE_ENCODING, schema_id)
        chan = _Channel(channel_id, schema_name)
        self._channels[key] = chan
        return chan

    def topic(self, key: str) -> str:
        return relative_topic(key, self.key_prefix)

    def _chunk_written(self) -> None:
        self.messages_flushed = self.messages_written
        self._chunk_opened_ns = None

    def maybe_flush(self) -> bool:
        """Close the chunk in progress if it is older than `max_chunk_age_s`; True if it did.

        `write` calls it; a recorder should also call it from its idle timer, so that a quiet bus
        does not leave messages in memory indefinitely.
        """
        if self._max_age_ns is None or self._chunk_opened_ns is None or self._closed:
            return False
        if time.monotonic_ns() - self._chunk_opened_ns < self._max_age_ns:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """Close the chunk in progress now (a no-op without messages in it)."""
        if self._closed:
            return
        self._writer.flush()
        self._chunk_written()

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        """Add a metadata record (written immediately, between chunks)."""
        if self._closed:
            raise ValueError(f"log {self.path} is closed")
        if name == FORMAT_METADATA_NAME:
            raise ValueError(f"metadata name {FORMAT_METADATA_NAME!r} is reserved")
        _check_metadata(name, values)
        self._writer.add_metadata(name, dict(values))

    # -- closing -------------------------------------------------------------------------------

    def close(self) -> None:
        """Write the last chunk, the summary and the footer; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self.messages_flushed = self.messages_written
        finally:
            self._sink.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()  # on an exception too: what was recorded stays readable with a summary
