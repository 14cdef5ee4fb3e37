"""The per-run PKI, the bus's TLS configuration and the keys access control relies on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swarm_runtime.bus import Bus, BusConfig
from swarm_runtime.keys import Keys
from swarm_runtime.node import tls_problems
from swarm_runtime.security import access_control, run_credentials, secure_endpoint


def test_every_process_has_its_own_event_key() -> None:
    k = Keys("r1")
    assert k.process_event("agent-3") == "swarm/r1/event/agent-3"
    assert k.parse(k.process_event("tube")) == ("event", "tube")
    assert k.build("event", "tube") == k.process_event("tube")
    assert k.parse(k.event()) == ("event", None)  # the world's, the run's


def test_credentials_are_private_and_the_config_is_complete(tmp_path: Path) -> None:
    router, creds = run_credentials(tmp_path / "certs", ["agent-0", "world"], ["tls/0.0.0.0:0"])
    assert (tmp_path / "certs").stat().st_mode & 0o777 == 0o700
    for files in (router, *creds.values()):
        assert Path(files.key).stat().st_mode & 0o777 == 0o600
    assert not list((tmp_path / "certs").glob("ca*.key"))  # the CA's key is never written
    hub = BusConfig.hub(["tls/127.0.0.1:0"], tls=(router.ca, router.cert, router.key),
                        access_control=json.dumps(access_control(Keys("r1"), creds)))  # fmt: skip
    assert BusConfig.from_json(hub.to_json()) == hub
    with pytest.raises(ValueError, match="all three"):
        BusConfig.member(["tls/127.0.0.1:1"], tls=(router.ca, "", ""))
    with pytest.raises(ValueError, match="router"):
        BusConfig(mode="client", connect=("tls/127.0.0.1:1",), access_control="{}")
    with Bus(hub, "launcher") as bus:  # zenoh takes the TLS and access-control sections
        (endpoint,) = bus.locators()
        assert endpoint.startswith("tls/127.0.0.1:")
        files = creds["agent-0"]
        with Bus(BusConfig.member([endpoint], tls=(files.ca, files.cert, files.key)), "a0"):
            pass


def test_tls_arguments_are_checked(tmp_path: Path) -> None:
    assert tls_problems(["tcp/127.0.0.1:1"], None, None, None) == []
    assert "needs --cert" in tls_problems(["tls/127.0.0.1:1"], None, None, None)[0]
    assert "--key" in tls_problems(["tls/127.0.0.1:1"], "ca", "cert", None)[0]
    assert "cannot read" in tls_problems(["tls/h:1"], *(str(tmp_path / n) for n in "abc"))[0]
    assert secure_endpoint("tcp/0.0.0.0:7447") == "tls/0.0.0.0:7447"
