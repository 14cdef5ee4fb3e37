"""Loopback ports for the processes a launcher or a test starts."""

from __future__ import annotations

import socket


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port the kernel just handed out (free a moment ago), for one vehicle's link."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """`tcp/<host>:<port>` for a port that was free a moment ago (prefer listening on :0 and
    reading `Bus.locators()`, which has no race)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"
