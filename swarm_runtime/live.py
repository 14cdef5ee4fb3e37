"""The live view: a run's channels served over the Foxglove WebSocket protocol (foxglove-sdk).

`LiveView(port)` starts a WebSocket server on loopback; `log(key, schema_name, schema, data,
log_time_ns)` sends one message on the channel of that key: the same topic (the key less
`swarm/<run>`), schema name, JSON schema (as the log embeds it, `recording.schema_bytes`) and
payload bytes as the MCAP log holds, so a Foxglove layout made on a log fits the live view and
back. A user connects Foxglove to `ws://localhost:PORT`. The recorder serves it during a launch
(`swarm launch --foxglove`), `swarm replay --foxglove` from a log.

Messages are sent only to clients subscribed at the time (a live view, not a recording); the
SDK's server runs on its own threads, so `log` never waits for a slow client.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from swarm_runtime.recording import MESSAGE_ENCODING, SCHEMA_ENCODING, relative_topic, schema_bytes

DEFAULT_PORT = 8765
LOOPBACK = "127.0.0.1"


class LiveViewError(Exception):
    """The server could not start (the port is taken, say); one line."""


class _Subscriptions:
    """The SDK's server listener: counts the clients' subscriptions (from the server's thread)."""

    def __init__(self) -> None:
        self.count = 0
        self.changed = threading.Event()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.count += 1
        self.changed.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self.count = max(0, self.count - 1)


class LiveView:
    def __init__(
        self, port: int = DEFAULT_PORT, key_prefix: str = "", host: str = LOOPBACK
    ) -> None:
        import foxglove  # here: only a live view pays for the SDK

        self._foxglove = foxglove
        self.key_prefix = key_prefix
        self.subscriptions = _Subscriptions()
        try:
            self._server = foxglove.start_server(
                name="tube-swarm", host=host, port=port, server_listener=self.subscriptions
            )
        except Exception as exc:  # the SDK raises its own error types
            raise LiveViewError(f"foxglove server on {host}:{port}: {exc}") from exc
        self.host = host
        self.port = int(self._server.port)
        self._channels: dict[str, Any] = {}

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def advertise(self, key: str, schema_name: str, schema: dict[str, Any]) -> Any:
        """The key's channel, created (and so advertised to clients) on first use."""
        channel = self._channels.get(key)
        if channel is None:
            described = self._foxglove.Schema(
                name=schema_name, encoding=SCHEMA_ENCODING, data=schema_bytes(schema)
            )
            topic = relative_topic(key, self.key_prefix)
            channel = self._foxglove.Channel(
                topic, schema=described, message_encoding=MESSAGE_ENCODING
            )
            self._channels[key] = channel
        return channel

    def log(
        self, key: str, schema_name: str, schema: dict[str, Any], data: bytes, log_time_ns: int
    ) -> None:
        self.advertise(key, schema_name, schema).log(bytes(data), log_time=log_time_ns)

    def wait_for_subscriber(self, timeout_s: float) -> bool:
        """Wait until a client subscribes to some channel (at most `timeout_s`)."""
        deadline = time.monotonic() + timeout_s
        while self.subscriptions.count == 0:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self.subscriptions.changed.wait(min(left, 0.05))
        return True

    def close(self) -> None:
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()
        self._server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
