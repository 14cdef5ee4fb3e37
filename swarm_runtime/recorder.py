"""The recorder process: every message of the run, as sent, into one MCAP file.

    python -m swarm_runtime.recorder --run RUN --connect ENDPOINT --scenario FILE --out run.mcap

One channel per key (its topic the key less `swarm/<run>`), the message's JSON schema embedded.
Times: under the sim clock log_time = publish_time = the message's run-clock stamp anchored at
the recorder's wall-clock start (metadata run/time_anchor_ns), so the log's axis is run time with
a date; under the wall clock log_time = receive time (ns since the epoch), publish_time = stamp.
Payloads are validated before they are written: what fails validation is counted per key (and
written to the metadata at the end), not recorded, because a channel holds one schema. The
resolved scenario, seed, fault profile, software version and command line are MCAP metadata.
"""

from __future__ import annotations

import errno
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import swarm_runtime
from swarm_runtime.bus import Shutdown
from swarm_runtime.keys import Keys
from swarm_runtime.live import LiveView, LiveViewError
from swarm_runtime.messages import DecodeError, Message, SafetyFigures, decode, encode, json_schema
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
from swarm_runtime.nodes import KIND_TYPES, RECORDER
from swarm_runtime.recording import LogWriter
from swarm_runtime.safety_figures import SAFETY_KIND, SafetyMonitor
from swarm_runtime.scene_builder import SCENE_SCHEMA_NAME, SceneBuilder, SceneClock, scene_schema
from swarm_runtime.validate import Guard

NAME = "recorder"
DISK_FULL = "disk_full"  # the event the recorder publishes when its file system is full
# When stopped: how long the bus must have been quiet before the log is closed, and the most
# the recorder waits for that (well inside the launcher's grace before it kills).
QUIET_S = 0.3
DRAIN_MAX_S = 2.0


class DiskFull(Exception):
    """The log's file system is full (ENOSPC): the log ends here, incomplete."""


def message_type(keys: Keys, key: str) -> type[Message] | None:
    """The message type a key carries (declared in swarm_runtime.nodes), or None for a key that
    is not the run's."""
    try:
        return KIND_TYPES.get(keys.parse(key).kind)
    except ValueError:
        return None


def run_metadata(args: NodeArgs) -> dict[str, dict[str, str]]:
    s = args.scenario
    return {
        "scenario": {
            "name": s.name,
            "toml": args.scenario_text,
        },
        "run": {
            "run_id": args.run,
            "seed": str(s.run.seed),
            "clock": args.clock,
            "software_version": swarm_runtime.__version__,
            "command_line": args.extra.command_line or " ".join(sys.argv),
            # "tls": mutual TLS with the run's certificates and access control by certificate
            # (swarm_runtime.security); "insecure": `swarm launch --insecure`, plain tcp.
            "transport": "tls" if args.tls else "insecure",
        },
        "faults": {"profile": args.extra.faults or "none"},
    }


class Recording:
    """Validates and writes samples; counts what it refuses. With a `scene` builder it also
    writes the Foxglove scene on `swarm/<run>/scene` every SCENE_PERIOD_NS of run time (by the
    messages' stamps), drawn from the messages recorded so far; with a `safety` monitor, the
    safety figures of every tick on `swarm/<run>/safety` (what Foxglove's plots show)."""

    def __init__(
        self,
        writer: LogWriter,
        keys: Keys,
        scene: SceneBuilder | None = None,
        guard: Guard | None = None,
        anchor_ns: int | None = None,
        live: LiveView | None = None,
        safety: SafetyMonitor | None = None,
    ) -> None:
        self.writer = writer
        self.keys = keys
        self.guard = guard  # semantic checks (swarm_runtime.validate): refused, not recorded
        self.rejected: dict[str, int] = {}
        self.reasons: dict[str, int] = {}  # "<key> <reason>" -> count
        self._schemas = {cls: json_schema(cls) for cls in set(KIND_TYPES.values())}
        self.scene = scene
        self.scene_key = f"{keys.prefix}/scene"
        self._scene_clock = SceneClock()
        self._scene_schema = scene_schema()
        self._last_stamp: int | None = None
        self._last_received = 0
        self.scene_errors = 0  # scenes or safety figures not made (a bug: printed once)
        self.anchor_ns = anchor_ns  # sim clock: log time = anchor + stamp; None: receive time
        self.live = live  # `swarm launch --foxglove`: what is written is also served live
        self.safety = safety
        self.safety_key = f"{keys.prefix}/{SAFETY_KIND}"
        self._safety_schema = json_schema(SafetyFigures)

    def _times(self, stamp_ns: int, received_ns: int) -> tuple[int, int]:
        """(log_time, publish_time) of a message stamped `stamp_ns`, received `received_ns`."""
        if self.anchor_ns is None:
            return received_ns, stamp_ns
        return self.anchor_ns + stamp_ns, self.anchor_ns + stamp_ns

    def add(self, key: str, data: bytes, received_ns: int) -> None:
        kind = message_type(self.keys, key)
        try:
            if kind is None:
                raise DecodeError("schema", f"no message type for key {key}")
            msg = decode(kind, data)
            reason = self.guard.admit(key, msg) if self.guard is not None else None
            if reason is not None:
                self._refuse(key, reason.partition(":")[0])
                return
            log_ns, publish_ns = self._times(msg.stamp_ns, received_ns)
            self._write(key, kind.__name__, self._schemas[kind], data, log_ns, publish_ns)
            self._last_received = received_ns
        except DecodeError as exc:
            self._refuse(key, exc.kind)
            return
        except ValueError:
            self._refuse(key, "schema")
            return
        self._derive(key, msg, received_ns)

    def _derive(self, key: str, msg: Message | None, received_ns: int) -> None:
        """The scene and the safety figures that a recorded message (None: the end) makes."""
        try:
            if msg is None:
                if self.safety is not None:  # the last ticks: no later state closed them
                    self._write_safety(self.safety.close(), received_ns)
                return
            kind = self.keys.parse(key).kind  # once: both take the key's kind
            if self.scene is not None:
                self._scene_step(kind, msg, received_ns)
            if self.safety is not None:
                self._write_safety(self.safety.feed(kind, msg), received_ns)
        except DiskFull:
            raise
        except Exception as exc:  # a drawing or measuring bug must never cost the recording
            self.scene_errors += 1
            if self.scene_errors == 1:
                print(f"{NAME}: scene or safety figures not made: {exc!r}", file=sys.stderr)

    def _refuse(self, key: str, reason: str) -> None:
        self.rejected[key] = self.rejected.get(key, 0) + 1
        tag = f"{key} {reason}"
        self.reasons[tag] = self.reasons.get(tag, 0) + 1

    def _write(
        self, key: str, name: str, schema: dict, data: bytes, log_ns: int, publish_ns: int
    ) -> None:
        """writer.write, with a full file system named (DiskFull) instead of a bare OSError;
        then the live view's copy."""
        try:
            self.writer.write(key, name, schema, data, log_ns, publish_ns)
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                raise DiskFull(str(exc)) from exc
            raise
        if self.live is not None:
            self.live.log(key, name, schema, data, log_ns)

    def _scene_step(self, kind: str, msg: Message, received_ns: int) -> None:
        assert self.scene is not None
        # The scene at T is drawn before the first message stamped after T is taken in.
        due = self._scene_clock.due(msg.stamp_ns)
        if due is not None:
            self._write_scene(due, received_ns)
        self.scene.feed(kind, msg)
        self._last_stamp = max(msg.stamp_ns, self._last_stamp or 0)

    def _write_scene(self, t_ns: int, received_ns: int) -> None:
        assert self.scene is not None
        log_ns, publish_ns = self._times(t_ns, received_ns)
        data = self.scene.encode(t_ns, shown_ns=log_ns)
        self._write(self.scene_key, SCENE_SCHEMA_NAME, self._scene_schema, data, log_ns, publish_ns)

    def _write_safety(self, figures: list[SafetyFigures], received_ns: int) -> None:
        for f in figures:
            log_ns, publish_ns = self._times(f.stamp_ns, received_ns)
            data = encode(f)
            self._write(self.safety_key, "SafetyFigures", self._safety_schema, data, log_ns,
                        publish_ns)  # fmt: skip

    def close(self) -> None:
        self._derive("", None, self._last_received)
        if self.scene is not None and self._last_stamp is not None:
            last = self._scene_clock.last_ns
            if last is None or last < self._last_stamp:  # the final picture of the run
                self._write_scene(self._last_stamp, self._last_received)
        if self.rejected:
            self.writer.add_metadata(
                "rejected", {k: str(v) for k, v in sorted(self.rejected.items())}
            )
            self.writer.add_metadata(
                "rejected_reasons", {k: str(v) for k, v in sorted(self.reasons.items())}
            )
        self.writer.close()


def body(node: Node, args: NodeArgs) -> int:
    out = Path(args.extra.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    metadata = run_metadata(args)
    anchor = time.time_ns() if args.clock == "sim" else None  # run time 0 on the log's axis
    if anchor is not None:
        metadata["run"]["time_anchor_ns"] = str(anchor)
    try:
        writer = LogWriter(out, metadata, key_prefix=node.keys.prefix)
    except (OSError, ValueError) as exc:
        print(f"{NAME}: cannot write {out}: {exc}", file=sys.stderr)
        return EXIT_FAULT
    planner = args.scenario.planner
    guard = Guard.for_scenario(args.scenario, args.clock, node.keys)
    scene = SceneBuilder(planner.r_safe, planner.theta_z)
    live = _live_view(args.extra.foxglove, node.keys.prefix)
    safety = SafetyMonitor(planner.theta_z)
    recording = Recording(
        writer, node.keys, scene, guard, anchor_ns=anchor, live=live, safety=safety
    )
    (everything,) = RECORDER.inputs  # raw: written as sent, decoded by the key's declared type
    sub = node.bus.subscribe(everything.key(node.keys), capacity=1 << 16, fifo=True)
    declare_alive(node)
    try:
        record(node, sub, recording)
    except DiskFull as exc:
        return disk_full(node, out, exc, guard.now_ns or 0)
    finally:
        if live is not None:
            live.close()
    return EXIT_OK


def _live_view(port: int | None, key_prefix: str) -> LiveView | None:
    """The Foxglove WebSocket server of `--foxglove PORT`; a port it cannot take is said on
    stderr and the run goes on recorded, unwatched."""
    if port is None:
        return None
    try:
        live = LiveView(port, key_prefix)
    except LiveViewError as exc:
        print(f"{NAME}: no live view: {exc}", file=sys.stderr)
        return None
    print(f"{NAME}: live view for Foxglove at {live.url}", file=sys.stderr, flush=True)
    return live


def record(node: Node, sub: object, recording: Recording) -> None:
    """Write every sample until stopped; then what is still waiting, and the summary."""
    writer = recording.writer
    try:
        while True:
            batch = sub.drain()  # type: ignore[attr-defined]
            now = time.time_ns()
            for key, data in batch:
                recording.add(key, data, now)
            if not batch:
                node.check_launcher()
                _flush(writer)
                time.sleep(0.002)
    except Shutdown:
        # Stopped: the launcher stops the recorder after every other process has ended, but
        # their last messages may still be on the way through the router (a log made on a busy
        # machine missed a world's last two events): take them until the bus is quiet.
        _drain_until_quiet(sub, recording)
        raise
    finally:
        # Stopped (SIGTERM) or failed: write what is still waiting, then the summary.
        try:
            for key, data in sub.drain():  # type: ignore[attr-defined]
                recording.add(key, data, time.time_ns())
            recording.close()
        except DiskFull:
            raise
        except OSError as exc:
            if exc.errno == errno.ENOSPC:
                raise DiskFull(str(exc)) from exc
            raise


def _drain_until_quiet(sub: object, recording: Recording) -> None:
    """Record samples until none came for QUIET_S, for at most DRAIN_MAX_S."""
    start = last = time.monotonic()
    while (now := time.monotonic()) - last < QUIET_S and now - start < DRAIN_MAX_S:
        batch = sub.drain()  # type: ignore[attr-defined]
        for key, data in batch:
            recording.add(key, data, time.time_ns())
        if batch:
            last = time.monotonic()
        else:
            time.sleep(0.005)


def _flush(writer: LogWriter) -> None:
    try:
        writer.maybe_flush()
    except OSError as exc:
        if exc.errno == errno.ENOSPC:
            raise DiskFull(str(exc)) from exc
        raise


def disk_full(node: Node, out: Path, exc: DiskFull, stamp_ns: int = 0) -> int:
    """Say so (one line, and an event the launcher reports), and end: the log is incomplete."""
    print(f"{NAME}: disk full writing {out}: the log is incomplete ({exc})", file=sys.stderr)
    node.event(stamp_ns, DISK_FULL, path=str(out)[:200])
    time.sleep(0.2)  # let the event leave before the process ends
    return EXIT_FAULT


def main(argv: Sequence[str] | None = None) -> int:
    parser = base_parser("python -m swarm_runtime.recorder", "Record a run to MCAP.")
    parser.add_argument("--out", required=True, help="MCAP file to write")
    parser.add_argument("--command-line", default="", help="the launch command, for metadata")
    parser.add_argument("--faults", default="", help="fault profile (JSON), for metadata")
    parser.add_argument(
        "--foxglove", type=int, default=None, metavar="PORT", help="also serve it live (Foxglove)"
    )
    args = parse_node_args(parser, argv)
    return run_node(NAME, args, body)


if __name__ == "__main__":
    sys.exit(main())
