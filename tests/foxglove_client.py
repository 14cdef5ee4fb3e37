"""A minimal Foxglove WebSocket client for the tests (no client library is a dependency): the
RFC 6455 handshake with the SDK's subprotocol, masked text frames out, unmasked frames in."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
from typing import Any

SUBPROTOCOL = "foxglove.sdk.v1"
TEXT, BINARY, CLOSE = 1, 2, 8
MESSAGE_DATA = 1  # binary opcode of the server's Message Data


class FoxgloveClient:
    def __init__(self, port: int, timeout_s: float = 10.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
        self.buf = b""
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
            ).encode()
        )
        while b"\r\n\r\n" not in self.buf:
            self._fill()
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        status = head.split(b"\r\n", 1)[0]
        if b" 101 " not in status:
            raise ConnectionError(f"handshake refused: {status!r}")

    def _fill(self) -> None:
        data = self.sock.recv(1 << 16)
        if not data:
            raise ConnectionError("server closed the connection")
        self.buf += data

    def _take(self, n: int) -> bytes:
        while len(self.buf) < n:
            self._fill()
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next whole message (fragments joined)."""
        payload, opcode = b"", None
        while True:
            b1, b2 = self._take(2)
            n = b2 & 0x7F
            if n == 126:
                (n,) = struct.unpack(">H", self._take(2))
            elif n == 127:
                (n,) = struct.unpack(">Q", self._take(8))
            mask = self._take(4) if b2 & 0x80 else None
            data = self._take(n)
            if mask:
                data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
            opcode = opcode or b1 & 0x0F
            payload += data
            if b1 & 0x80:
                return opcode, payload

    def send_json(self, message: dict[str, Any]) -> None:
        data = json.dumps(message).encode()
        mask = os.urandom(4)
        head = bytes([0x80 | TEXT])
        if len(data) < 126:
            head += bytes([0x80 | len(data)])
        else:
            head += bytes([0x80 | 126]) + struct.pack(">H", len(data))
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))

    def next_json(self, op: str) -> dict[str, Any]:
        """The next text message whose op is `op` (others are skipped)."""
        while True:
            kind, data = self.recv()
            if kind == TEXT and (msg := json.loads(data)).get("op") == op:
                return msg

    def next_message(self, subscription: int) -> tuple[int, bytes]:
        """(log time ns, payload) of the next Message Data on `subscription`."""
        while True:
            kind, data = self.recv()
            if kind == BINARY and data[0] == MESSAGE_DATA:
                sub, t = struct.unpack_from("<IQ", data, 1)
                if sub == subscription:
                    return t, data[13:]

    def close(self) -> None:
        self.sock.close()
