"""Who may join a run's bus and what each member may say: a per-run PKI and Zenoh access control.

A secure launch (the default; `swarm launch --insecure` opts out) creates, under
`runs/<run>/certs/`, a certificate authority of its own (`ca.pem`; its private key is never
written, so nobody can mint another member once the launch has started), one certificate and key
for the router (`router.pem`, `router.key`: server auth, with the loopback and listen addresses as
subject alternative names) and one per process (`<name>.pem`, `<name>.key`: client auth, common
name = the process name, e.g. `agent-3`). Keys are written with mode 0600.

The launcher's router listens on `tls/...` with mutual TLS (`enable_mtls`): a client without a
certificate of this run's CA cannot open a session. Zenoh's `access_control` then matches every
session by its certificate's common name (`cert_common_names`) and allows, with everything else
denied, only what that process does (`rights`): agent i puts its own `apt`, `cmd` and `diag`,
its own events and acks and liveliness token, and subscribes to what it reads; the world puts the
states, truth, obstacles, the clock and the run's events; the tube service the hulls and tube
state; the recorder only subscribes (and says on its own event key when it cannot write).
Queries on the admin space `@/**` are denied to every member
(the launcher's own session is the router, whose local queries no interceptor sees).

Zenoh applies the rules in the router, on each client's transport (ingress: what the client
sends; egress: what the router forwards to it), so one router enforces them for every member.
"""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import os
import socket
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from swarm_runtime.keys import WORLD, Keys

ROUTER = "router"
_USAGES = (
    "digital_signature", "content_commitment", "key_encipherment", "data_encipherment",
    "key_agreement", "key_cert_sign", "crl_sign", "encipher_only", "decipher_only",
)  # fmt: skip
CERT_DAYS = 30
# What the router's certificate names, whatever the listen endpoints: a client that connects to
# tls/127.0.0.1:PORT or tls/localhost:PORT verifies it (verify_name_on_connect stays on).
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


@dataclass(frozen=True)
class TlsFiles:
    """One process's credentials: the run's CA, its certificate and its private key (paths)."""

    ca: str
    cert: str
    key: str

    def argv(self) -> list[str]:
        return ["--ca", self.ca, "--cert", self.cert, "--key", self.key]


@dataclass(frozen=True)
class Rights:
    """What one process may do on the bus (key expressions)."""

    put: tuple[str, ...]
    subscribe: tuple[str, ...]


def rights(keys: Keys, name: str, *, mavlink: bool = False) -> Rights:
    """The puts and subscriptions of process `name` (what its main does, nothing more).

    An agent flying its own MAVLink vehicle (`mavlink`) also publishes its measured state."""
    k = keys
    own = (k.process_event(name), k.ack(name))
    if name.startswith("agent-"):
        i = int(name.split("-", 1)[1])
        put = (k.apt(i), k.cmd(i), k.diag(i), *own)
        if mavlink:
            put += (k.state(i),)
        return Rights(put, (k.state(i), k.hull(i), k.all_agents("apt"), k.clock()))
    if name == WORLD:
        states = (k.all_agents("state"), k.all_agents("truth"))
        return Rights(
            (*states, k.all_obstacles(), k.clock(), k.event()),
            (k.all_acks(), k.all_agents("cmd"), k.all_agents("hull"), k.all_agents("state")),
        )
    if name == "tube":
        return Rights(
            (k.all_agents("hull"), k.tube_state(), *own),
            (k.all_agents("state"), k.all_obstacles(), k.clock()),
        )
    if name == "recorder":  # it only listens; its own events say when it cannot write
        return Rights((k.process_event(name),), (k.all(),))
    raise ValueError(f"no rights defined for process {name!r}")


def access_control(
    keys: Keys,
    names: Iterable[str],
    *,
    mavlink: bool = False,
    rights_of: Callable[[str], Rights] | None = None,
) -> dict[str, object]:
    """Zenoh's `access_control` section for a run whose members are `names` (by certificate
    common name), everything not allowed denied; `rights_of` (default `rights`) says what each
    may put and subscribe to."""
    k = keys
    everyone = [
        {  # every member: its liveliness token is under alive/, and it learns of the others'
            # tokens, of subscribers (so that its publishers send) and of the scenario queryable
            "id": "members-in",
            "messages": ["declare_liveliness_subscriber", "liveliness_query"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [k.all_alive()],
        },
        {
            "id": "members-out",
            "messages": ["liveliness_token", "declare_subscriber", "declare_queryable"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [k.all()],
        },
        {  # a process started by hand asks the launcher for the run's scenario
            "id": "scenario",
            "messages": ["query", "reply"],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [k.scenario()],
        },
        {  # explicit: no member reads the routers' admin space (explicit deny beats allow)
            "id": "no-admin",
            "messages": ["query", "declare_subscriber", "liveliness_query"],
            "flows": ["ingress"],
            "permission": "deny",
            "key_exprs": ["@/**"],
        },
    ]
    rules: list[dict[str, object]] = list(everyone)
    subjects: list[dict[str, object]] = []
    policies: list[dict[str, object]] = []
    for name in sorted(set(names)):
        r = rights(keys, name, mavlink=mavlink) if rights_of is None else rights_of(name)
        own: list[str] = []
        if r.put:
            rules.append(_rule(f"{name}-put", ["put"], ["ingress"], r.put))
            own.append(f"{name}-put")
        rules.append(_rule(f"{name}-sub", ["declare_subscriber"], ["ingress"], r.subscribe))
        rules.append(_rule(f"{name}-recv", ["put"], ["egress"], r.subscribe))
        rules.append(_rule(f"{name}-alive", ["liveliness_token"], ["ingress"], [k.alive(name)]))
        own += [f"{name}-sub", f"{name}-recv", f"{name}-alive"]
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": [*own, *(r["id"] for r in everyone)],
                         "subjects": [name]})  # fmt: skip
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _rule(
    rule_id: str, messages: list[str], flows: list[str], key_exprs: Sequence[str]
) -> dict[str, object]:
    return {
        "id": rule_id,
        "messages": messages,
        "flows": flows,
        "permission": "allow",
        "key_exprs": list(key_exprs),
    }


def endpoint_host(endpoint: str) -> str:
    """The host of `proto/host:port` (brackets of an IPv6 address removed)."""
    address = endpoint.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
    host = address.rsplit(":", 1)[0]
    return host[1:-1] if host.startswith("[") else host


def secure_endpoint(endpoint: str) -> str:
    """`tcp/host:port` as `tls/host:port` (a secure launch listens on TLS only)."""
    return "tls/" + endpoint.split("/", 1)[1] if endpoint.startswith("tcp/") else endpoint


def router_names(listen: Sequence[str]) -> list[str]:
    """The names a client may dial the router by: loopback, the listen hosts and, when a listen
    address is a wildcard, this host's name and addresses."""
    names = list(LOOPBACK_NAMES)
    for endpoint in listen:
        host = endpoint_host(endpoint)
        if host in ("0.0.0.0", "::", ""):
            names.append(socket.gethostname())
            with contextlib.suppress(OSError):
                names += socket.gethostbyname_ex(socket.gethostname())[2]
        else:
            names.append(host)
    return list(dict.fromkeys(names))


class RunPki:
    """A run's CA and the certificates it issues, written under `folder` (runs/<run>/certs)."""

    def __init__(self, folder: Path) -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        os.chmod(folder, 0o700)
        self._key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name(
            [x509.NameAttribute(NameOID.COMMON_NAME, f"swarm run CA {folder.parent.name}")]
        )
        now = datetime.datetime.now(datetime.timezone.utc)
        self._name = name
        self._cert = (
            x509.CertificateBuilder()
            .subject_name(name)
            .issuer_name(name)
            .public_key(self._key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    **{**dict.fromkeys(_USAGES, False), "key_cert_sign": True, "crl_sign": True}
                ),
                critical=True,
            )
            .sign(self._key, _sha256())
        )
        self.ca = folder / "ca.pem"
        self.ca.write_bytes(_pem(self._cert))

    def issue(self, name: str, *, server_names: Sequence[str] = ()) -> TlsFiles:
        """`<name>.pem` and `<name>.key` (0600): common name `name`; a server certificate (for
        the router) when `server_names` are given, else a client certificate."""
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.timezone.utc)
        usage = ExtendedKeyUsageOID.SERVER_AUTH if server_names else ExtendedKeyUsageOID.CLIENT_AUTH
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(self._name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        )
        if server_names:
            builder = builder.add_extension(
                x509.SubjectAlternativeName([_general_name(n) for n in server_names]),
                critical=False,
            )
        cert = builder.sign(self._key, _sha256())
        cert_path, key_path = self.folder / f"{name}.pem", self.folder / f"{name}.key"
        cert_path.write_bytes(_pem(cert))
        pem_key = key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(pem_key)
        os.chmod(key_path, 0o600)  # also when the file existed with wider permissions
        return TlsFiles(str(self.ca), str(cert_path), str(key_path))


def _sha256() -> object:
    from cryptography.hazmat.primitives import hashes

    return hashes.SHA256()


def _pem(cert: object) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)  # type: ignore[attr-defined]


def _general_name(name: str) -> object:
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def credentials_in(folder: Path, name: str) -> TlsFiles | str:
    """Process `name`'s credentials in a launch's certificate folder (runs/<run>/certs, or a
    copy of its `ca.pem`, `<name>.pem` and `<name>.key` on another host); what is missing, in
    one line, if they are not all there."""
    files = TlsFiles(
        str(folder / "ca.pem"), str(folder / f"{name}.pem"), str(folder / f"{name}.key")
    )
    missing = [Path(f).name for f in (files.ca, files.cert, files.key) if not Path(f).is_file()]
    if missing:
        return f"{folder}: no {', '.join(missing)} (the launch writes them in runs/<run>/certs)"
    return files


def run_credentials(
    folder: Path, names: Sequence[str], listen: Sequence[str]
) -> tuple[TlsFiles, dict[str, TlsFiles]]:
    """Create a run's PKI in `folder`: the router's credentials and each process's."""
    pki = RunPki(folder)
    router = pki.issue(ROUTER, server_names=router_names(listen))
    return router, {name: pki.issue(name) for name in names}
