"""How a process joins the bus: the configuration of its Zenoh session (`BusConfig`).

Plain data, serialisable (`to_json`/`from_json`) to hand to children, with the one translation
into a `zenoh.Config` (`zenoh_config`: every setting explicit, nothing from Zenoh's defaults).
The session itself, its publishers, subscriptions and liveliness, is swarm_runtime.bus; with this
module it is the only one of the runtime that imports zenoh. The topology (a router hub, clients)
and why: swarm_runtime.bus.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Literal

import zenoh

Mode = Literal["peer", "client", "router"]
TlsPaths = tuple[str, str, str]  # (CA, certificate, private key) PEM files
LOOPBACK_ANY = "tcp/127.0.0.1:0"


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus. Serialisable (`to_json`/`from_json`) to hand to children."""

    mode: Mode = "client"
    listen: tuple[str, ...] = ()  # e.g. ("tcp/127.0.0.1:0",); the launcher listens
    connect: tuple[str, ...] = ()  # children connect to the launcher's endpoint(s)
    lease_ms: int | None = None  # shorter link lease detects frozen processes faster
    connect_timeout_ms: int = 5000  # give up (zenoh.open raises) if no endpoint answers
    gossip: bool = True  # peers learn of each other through the hub (peer mesh only)
    # TLS (swarm_runtime.security): the run's CA and this process's certificate and key (PEM
    # paths). A router listening on tls/ with them verifies its clients (mutual TLS); a client
    # presents them to the router and verifies the router's certificate by the dialled name.
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    # Router only: zenoh's `access_control` section as JSON (rules by certificate common name).
    access_control: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"unknown zenoh mode {self.mode!r}")
        if self.mode == "client" and self.listen:
            raise ValueError("a zenoh client does not listen; use peer or router mode")
        if self.mode == "client" and not self.connect:
            raise ValueError("a zenoh client needs at least one connect endpoint")
        if self.lease_ms is not None and self.lease_ms < 100:
            raise ValueError("lease_ms below 100 ms makes links flap on a loaded machine")
        tls = (self.tls_ca, self.tls_cert, self.tls_key)
        if any(tls) and not all(tls):
            raise ValueError("TLS needs all three of the CA, the certificate and the key")
        if self.access_control is not None and self.mode != "router":
            raise ValueError("access control is enforced by the router; set it there")

    @property
    def secure(self) -> bool:
        return self.tls_ca is not None

    @classmethod
    def hub(
        cls,
        listen: Sequence[str] = (LOOPBACK_ANY,),
        lease_ms: int | None = None,
        tls: TlsPaths | None = None,
        access_control: str | None = None,
    ) -> BusConfig:
        """The launcher's session: a router listening on `listen` (default: any free loopback
        port, read it back with `Bus.locators()`); with `tls` (ca, cert, key) it verifies its
        clients' certificates, and `access_control` (JSON) says what each may do."""
        ca, cert, key = tls or (None, None, None)
        return cls(
            mode="router", listen=tuple(listen), lease_ms=lease_ms,
            tls_ca=ca, tls_cert=cert, tls_key=key, access_control=access_control,
        )  # fmt: skip

    @classmethod
    def member(
        cls,
        connect: Sequence[str],
        mode: Mode = "client",
        lease_ms: int | None = None,
        tls: TlsPaths | None = None,
    ) -> BusConfig:
        """A child's session connecting to the hub; a peer also listens on a loopback port so that
        the other peers, told of it by gossip, can connect to it directly. `tls`: (ca, cert,
        key) for a hub on tls/."""
        listen = (LOOPBACK_ANY,) if mode == "peer" else ()
        ca, cert, key = tls or (None, None, None)
        return cls(
            mode=mode, listen=listen, connect=tuple(connect), lease_ms=lease_ms,
            tls_ca=ca, tls_cert=cert, tls_key=key,
        )  # fmt: skip

    def with_connect(self, connect: Sequence[str]) -> BusConfig:
        return replace(self, connect=tuple(connect))

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> BusConfig:
        raw = json.loads(text)
        for name in ("listen", "connect"):
            raw[name] = tuple(raw.get(name, ()))
        return cls(**raw)

    def zenoh_config(self) -> zenoh.Config:
        """The zenoh.Config this describes (every setting explicit, nothing from the defaults
        that would listen on all interfaces or scout the LAN)."""
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip and self.mode != "client"))
        # Routers and peers default to listening on tcp/[::]; never listen unless asked.
        c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.connect:
            c.insert_json5("connect/timeout_ms", str(self.connect_timeout_ms))
            c.insert_json5("connect/exit_on_failure", "true")
        if self.lease_ms is not None:
            c.insert_json5("transport/link/tx/lease", str(self.lease_ms))
        # The admin space is where the bound port of a ":0" listener can be read back (by this
        # session's own queries; access control denies it to every client of a secure hub).
        c.insert_json5("adminspace/enabled", json.dumps(bool(self.listen)))
        if self.secure:
            # enable_mtls on both sides: the accepting one demands a certificate, the dialling
            # one presents its own (zenoh sends no client certificate without it).
            tls: dict[str, object] = {"root_ca_certificate": self.tls_ca, "enable_mtls": True}
            if self.listen:  # the side that accepts: present ours, demand the client's
                tls.update(listen_certificate=self.tls_cert, listen_private_key=self.tls_key)
            if self.connect:  # the side that dials: present ours, check the server's name
                tls.update(
                    connect_certificate=self.tls_cert, connect_private_key=self.tls_key,
                    verify_name_on_connect=True,
                )  # fmt: skip
            c.insert_json5("transport/link/tls", json.dumps(tls))
        if self.access_control is not None:
            c.insert_json5("access_control", self.access_control)
        return c
