"""The per-run PKI, the bus's TLS configuration and the keys access control relies on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from swarm_runtime.bus import Bus
from swarm_runtime.bus_config import BusConfig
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


def test_an_agent_joining_by_hand_finds_its_credentials_in_the_launchs_folder(
    tmp_path: Path,
) -> None:
    """`swarm agent --certs DIR` (or runs/<run>/certs by default) takes ca.pem and its own
    agent-<id>.pem/.key from there; a folder without them is one line and exit 2."""
    import subprocess
    import sys

    from swarm_runtime.security import credentials_in

    _router, creds = run_credentials(tmp_path / "runs" / "r1" / "certs", ["agent-2"], [])
    found = credentials_in(tmp_path / "runs" / "r1" / "certs", "agent-2")
    assert found == creds["agent-2"]
    missing = credentials_in(tmp_path / "runs" / "r1" / "certs", "agent-3")
    assert isinstance(missing, str) and "agent-3.pem, agent-3.key" in missing
    cmd = [sys.executable, "-m", "tools.cli", "agent", "--run", "r1", "--id", "3",
           "--connect", "tls/127.0.0.1:9"]  # fmt: skip
    out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr
    assert "agent-3.pem" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
