"""Child process for tests/test_bus.py: a minimal process main on the Bus.

    python tests/bus_peer.py --config JSON --run RUN --name NAME [--exit-after S] [--no-with]

It declares the liveliness token alive/<name>, announces itself with an Event("hello") every
50 ms on the event key until it is pinged, and answers every Command on agent/0/cmd with an
AgentState on agent/0/state carrying the same seq. It stops on SIGTERM (exit code 143) or after
`--exit-after` seconds (exit code 0); either way it prints "closed" once its Bus is closed.
With `--no-with` it never closes the Bus itself and relies on the atexit hook.
"""

from __future__ import annotations

import argparse
import sys
import time

from swarm_runtime.bus import Bus, exit_on_signals, poll
from swarm_runtime.bus_config import BusConfig
from swarm_runtime.keys import Keys
from swarm_runtime.messages import AgentState, Command, Event, Rejections, encode


def serve(bus: Bus, keys: Keys, name: str, exit_after: float | None) -> None:
    bus.liveliness_token(keys.alive(name))
    cmds = bus.subscribe(keys.cmd(0))
    events = bus.publisher(keys.event())
    replies = bus.publisher(keys.state(0))
    rej = Rejections()
    start = time.monotonic()
    pinged = False
    hello_seq = 0
    while exit_after is None or time.monotonic() - start < exit_after:
        if not pinged:
            hello_seq += 1
            hello = Event(stamp_ns=time.time_ns(), seq=hello_seq, source=name, kind="hello")
            events.put(encode(hello))
        got = poll([cmds], timeout=0.05)
        if got is None:
            continue
        cmd = rej.decode(got[1][0], Command, got[1][1])
        if cmd is None:
            continue
        pinged = True
        reply = AgentState(
            stamp_ns=time.time_ns(), seq=cmd.seq, agent_id=0, p=cmd.u, vel=(0.0, 0.0, 0.0)
        )
        replies.put(encode(reply))


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--config", required=True)
    p.add_argument("--run", required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--exit-after", type=float, default=None)
    p.add_argument("--no-with", action="store_true")
    a = p.parse_args(argv)
    exit_on_signals()
    keys = Keys(a.run)
    config = BusConfig.from_json(a.config)
    if a.no_with:
        bus = Bus(config, a.name)  # closed by the atexit hook of swarm_runtime.bus
        serve(bus, keys, a.name, a.exit_after)
        return 0
    bus: Bus | None = None
    try:
        with Bus(config, a.name) as bus:
            serve(bus, keys, a.name, a.exit_after)
    finally:
        print("closed" if bus is not None and bus.closed else "NOT CLOSED", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
