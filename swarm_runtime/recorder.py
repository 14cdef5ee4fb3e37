"""The recorder process: every message of the run, as sent, into one MCAP file.

    python -m swarm_runtime.recorder --run RUN --connect ENDPOINT --scenario FILE --out run.mcap

One channel per key, the message's JSON schema embedded, log_time = receive time (wall clock,
ns since the epoch), publish_time = the message's run-clock stamp. Payloads are validated before
they are written: what fails validation is counted per key (and written to the metadata at the
end), not recorded, because a channel holds one schema. The resolved scenario, seed, fault
profile, software version and command line are MCAP metadata.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path

import swarm_runtime
from swarm_runtime.keys import Keys
from swarm_runtime.messages import (
    Ack,
    AgentState,
    AptMsg,
    ClockTick,
    Command,
    DecodeError,
    Diag,
    Event,
    HullMsg,
    Message,
    ObstacleMsg,
    TubeState,
    decode,
    json_schema,
)
from swarm_runtime.node import (
    EXIT_FAULT,
    EXIT_OK,
    Node,
    NodeArgs,
    base_parser,
    declare_alive,
    parse_node_args,
    run_node,
)
from swarm_runtime.recording import LogWriter

NAME = "recorder"

KIND_TYPES: dict[str, type[Message]] = {
    "state": AgentState,
    "truth": AgentState,
    "cmd": Command,
    "apt": AptMsg,
    "hull": HullMsg,
    "diag": Diag,
    "tube_state": TubeState,
    "obstacle": ObstacleMsg,
    "clock": ClockTick,
    "ack": Ack,
    "event": Event,
}


def message_type(keys: Keys, key: str) -> type[Message] | None:
    """The message type a key carries, or None for a key that is not the run's."""
    try:
        return KIND_TYPES.get(keys.parse(key).kind)
    except ValueError:
        return None


def run_metadata(args: NodeArgs) -> dict[str, dict[str, str]]:
    s = args.scenario
    return {
        "scenario": {
            "name": s.name,
            "toml": args.scenario_path.read_text(),
        },
        "run": {
            "run_id": args.run,
            "seed": str(s.run.seed),
            "clock": args.clock,
            "software_version": swarm_runtime.__version__,
            "command_line": args.extra.command_line or " ".join(sys.argv),
        },
        "faults": {"profile": args.extra.faults or "none"},
    }


class Recording:
    """Validates and writes samples; counts what it refuses."""

    def __init__(self, writer: LogWriter, keys: Keys) -> None:
        self.writer = writer
        self.keys = keys
        self.rejected: dict[str, int] = {}
        self._schemas = {cls: json_schema(cls) for cls in set(KIND_TYPES.values())}

    def add(self, key: str, data: bytes, received_ns: int) -> None:
        kind = message_type(self.keys, key)
        try:
            if kind is None:
                raise DecodeError("schema", f"no message type for key {key}")
            msg = decode(kind, data)
            self.writer.write(
                key, kind.__name__, self._schemas[kind], data, received_ns, msg.stamp_ns
            )
        except (DecodeError, ValueError):
            self.rejected[key] = self.rejected.get(key, 0) + 1

    def close(self) -> None:
        if self.rejected:
            self.writer.add_metadata(
                "rejected", {k: str(v) for k, v in sorted(self.rejected.items())}
            )
        self.writer.close()


def body(node: Node, args: NodeArgs) -> int:
    out = Path(args.extra.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        writer = LogWriter(out, run_metadata(args))
    except (OSError, ValueError) as exc:
        print(f"{NAME}: cannot write {out}: {exc}", file=sys.stderr)
        return EXIT_FAULT
    recording = Recording(writer, node.keys)
    sub = node.bus.subscribe(node.keys.all(), capacity=1 << 16, fifo=True)
    declare_alive(node)
    try:
        while True:
            batch = sub.drain()
            now = time.time_ns()
            for key, data in batch:
                recording.add(key, data, now)
            if not batch:
                writer.maybe_flush()
                time.sleep(0.002)
    finally:
        # Stopped (SIGTERM) or failed: write what is still waiting, then the summary.
        for key, data in sub.drain():
            recording.add(key, data, time.time_ns())
        recording.close()
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser("python -m swarm_runtime.recorder", "Record a run to MCAP.")
    parser.add_argument("--out", required=True, help="MCAP file to write")
    parser.add_argument("--command-line", default="", help="the launch command, for metadata")
    parser.add_argument("--faults", default="", help="fault profile (JSON), for metadata")
    args = parse_node_args(parser, argv)
    return run_node(NAME, args, body)


if __name__ == "__main__":
    sys.exit(main())
