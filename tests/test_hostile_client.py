"""A hostile client against a secure launch, in its own process
(tests/hostile_client.py): without a certificate of the run's CA it cannot connect; with agent
3's certificate it cannot put on any other agent's keys, the world's, the tube's, the clock or
the run's events, cannot read what agent 3 does not read nor the router's admin space; and while
it tries, a sim-clock run flies exactly as it does without it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from launching import launched

from swarm_runtime.keys import Keys
from swarm_runtime.messages import Event, decode
from swarm_runtime.nodes import KIND_TYPES
from swarm_runtime.safety_figures import SAFETY_KIND
from swarm_runtime.security import access_control, rights
from tools.logs import open_log

pytestmark = [pytest.mark.slow]  # two launches

HOSTILE = [sys.executable, str(Path(__file__).with_name("hostile_client.py"))]
SCENARIO = "square-swap-4"  # agents 0-3: agent 3 attacks agents 0-2 (and 4, who is not there)
FORGED_SEQ = 1_000_000_000
COMPARED = ("arrived", "t_finish_s", "t_end_s", "d_min_m", "d_min_planned_m", "collisions",
            "tube_violations", "min_boundary_clearance_m", "solves", "fallbacks")  # fmt: skip


def _arrivals(log: Path, keys: Keys) -> dict[int, float]:
    out = {}
    for m in open_log(log).messages([keys.event()]):
        ev = decode(Event, m.data)
        if ev.kind == "arrived":
            out[int(ev.detail["agent"])] = float(ev.detail["t"])
    return out


def _launch(cwd: Path, run: str, log: Path) -> tuple[dict, dict[int, float]]:
    with launched(cwd, run, SCENARIO, "--out", str(log)) as launch:
        code, summary = launch.finish(180)
    assert code == 0, summary
    return summary, _arrivals(log, Keys(run))


def test_rights_give_each_process_only_its_own_keys() -> None:
    k = Keys("r1")
    agent = rights(k, "agent-3")
    assert set(agent.put) == {k.apt(3), k.cmd(3), k.diag(3), k.process_event("agent-3"),
                              k.ack("agent-3")}  # fmt: skip
    assert k.state(3) not in agent.put and k.event() not in agent.put
    assert k.state(3) in rights(k, "agent-3", mavlink=True).put  # it measures its own state
    assert k.event() in rights(k, "world").put and k.clock() in rights(k, "world").put
    assert rights(k, "recorder").put == (k.process_event("recorder"),)  # disk full, say
    acl = access_control(k, ["agent-3", "world", "recorder"])
    assert acl["default_permission"] == "deny"
    deny = [r for r in acl["rules"] if r["permission"] == "deny"]  # type: ignore[index]
    assert any("@/**" in r["key_exprs"] and "query" in r["messages"] for r in deny)


def test_a_hostile_client_changes_nothing(tmp_path: Path) -> None:
    base_summary, base_arrivals = _launch(tmp_path, "calm", tmp_path / "calm.mcap")

    run, log = "hostile", tmp_path / "hostile.mcap"
    keys = Keys(run)
    with launched(tmp_path, run, SCENARIO, "--out", str(log)) as launch:
        endpoint = launch.info["endpoints"][0]
        certs = tmp_path / "runs" / run / "certs"
        assert endpoint.startswith("tls/127.0.0.1:") and launch.info["secure"]
        assert (certs / "agent-3.key").stat().st_mode & 0o777 == 0o600
        common = ["--endpoint", endpoint, "--certs", str(certs)]
        hostile = subprocess.Popen(
            [*HOSTILE, "agent", *common, "--run", run, "--as", "agent-3"],
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            assert hostile.stdout is not None and hostile.stdout.readline().strip() == "started"
            no_cert = subprocess.run(
                [*HOSTILE, "no-cert", *common], capture_output=True, text=True, timeout=60
            )
            code, summary = launch.finish(180)
        finally:
            hostile.terminate()
            out, _ = hostile.communicate(timeout=20)
    attempts = json.loads(no_cert.stdout)
    assert attempts == dict.fromkeys(attempts, False) and len(attempts) == 3, attempts
    report = json.loads(out.strip().splitlines()[-1])
    assert report["sent"] > 100, report  # it did try, many times, during the run

    # It flew exactly as without the hostile client.
    assert code == 0, summary
    assert {k: summary[k] for k in COMPARED} == {k: base_summary[k] for k in COMPARED}
    assert _arrivals(log, keys) == base_arrivals and len(base_arrivals) == 4

    # The recorder (subscribed to everything) never got a forged message: none recorded, none
    # refused; only the probe on agent 3's own event key reached it (the control: the hostile
    # client was connected and heard all along).
    forged = set()
    for m in open_log(log).messages():
        if m.key in (f"{keys.prefix}/scene", f"{keys.prefix}/{SAFETY_KIND}"):
            continue  # the recorder's own drawing and figures, never on the bus
        kind = keys.parse(m.key).kind
        if kind in KIND_TYPES and decode(KIND_TYPES[kind], m.data).seq >= FORGED_SEQ:
            forged.add(m.key)
    # What reached the recorder at all: recorded, or refused by its checks (counted per key).
    refused = set(open_log(log).info().metadata.get("rejected", {}))
    assert forged | refused == {keys.process_event("agent-3")}, (forged, refused)
    assert open_log(log).info().metadata["run"]["transport"] == "tls"

    # It heard only what agent 3 reads (the clock), not everything nor others' states or truth.
    assert set(report["heard"]) == {keys.clock()}, report["heard"]
    # The admin space: only its own session answered, never the router.
    own = f"@/{report['own_zid']}/"
    assert all(key.startswith(own) for key in report["admin"]), report["admin"]
