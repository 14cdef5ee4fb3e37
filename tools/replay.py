"""`swarm replay`: put a recorded run back on Zenoh, byte for byte, with its recorded timing.

The timing is the recorder's: message i is sent (log_time_i - log_time_0) / rate after the first
one (rate 0: as fast as possible), so a subscriber sees what the recorder saw, in its order. With
`--run NEW` every key `swarm/<old>/...` becomes `swarm/<new>/...`, so a replay can run beside a
live run, or feed a fresh recorder or analyzer, without the two mixing.

The schedule (`schedule`) and the sending loop (`replay`, which takes any `publish(key, data)`)
are plain Python and tested without a bus; `replay_on_bus` adds the Zenoh session. Publishers
block rather than drop when a link is congested: a replay that loses messages would not be one.

Delivery: what replay counts (and `swarm replay` prints) is what it put on the bus. Puts block
only on a congested link, not on a slow subscriber: every subscriber of this runtime files
samples into a ring from Zenoh's callback, and a subscriber that takes longer per message than
the replay spends loses the oldest of what exceeds its ring. At recorded speed (or any rate the
subscriber keeps up with) nothing is lost; at `--rate 0` against a slow subscriber the tail can
be (1 to 6,810 of 29,302 messages in 4 of 7 tries on a loaded 2-core machine). Zenoh gives a
publisher no acknowledgement per sample, so replay cannot count deliveries; it says so instead.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TextIO

from swarm_runtime.bus import Bus, Publisher
from swarm_runtime.bus_config import BusConfig
from swarm_runtime.keys import ROOT, Keys, validate_run_id
from swarm_runtime.messages import AgentState, DecodeError, TubeState, decode, encode
from swarm_runtime.safety_figures import SAFETY_KIND, SafetyMonitor
from tools.logs import LogMessage, LogReader


@dataclass(frozen=True)
class ReplayOptions:
    rate: float = 1.0  # 1 = recorded speed, 2 = twice as fast, 0 = as fast as possible
    loop: bool = False
    start_offset_s: float = 0.0  # skip the first S seconds of log time
    topics: Sequence[str] | None = None  # glob patterns on the recorded keys; None = all
    run: str | None = None  # rewrite keys to this run id

    def __post_init__(self) -> None:
        if not self.rate >= 0:  # also refuses NaN
            raise ValueError(f"--rate must be >= 0, got {self.rate}")
        if not self.start_offset_s >= 0:
            raise ValueError(f"--start-offset must be >= 0, got {self.start_offset_s}")
        if self.run is not None:
            validate_run_id(self.run)


@dataclass
class ReplayStats:
    sent: int = 0
    loops: int = 0
    keys: int = 0
    wall_s: float = 0.0
    max_lag_ms: float = 0.0  # how late the worst message went out against its schedule


def rewrite_key(key: str, run: str | None) -> str:
    """`swarm/<old>/rest` -> `swarm/<run>/rest` (unchanged without a run or for foreign keys)."""
    if run is None:
        return key
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT:
        return key
    return f"{ROOT}/{run}/{parts[2]}"


def schedule(
    messages: Iterable[LogMessage], rate: float, start_offset_s: float = 0.0
) -> Iterator[tuple[float, LogMessage]]:
    """(seconds after the replay's start at which to send, message), skipping the first
    `start_offset_s` seconds of log time. Times are from log_time deltas divided by `rate`."""
    first: int | None = None
    skip_until: int | None = None
    for m in messages:
        if skip_until is None:
            skip_until = m.log_time_ns + round(start_offset_s * 1e9)
        if m.log_time_ns < skip_until:
            continue
        if first is None:
            first = m.log_time_ns
        yield (0.0 if rate == 0 else (m.log_time_ns - first) * 1e-9 / rate), m


def replay(
    reader: LogReader,
    publish: Callable[[str, bytes], None],
    options: ReplayOptions,
    *,
    before_first: Callable[[str], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    max_loops: int | None = None,
) -> ReplayStats:
    """Send the log's messages through `publish(key, data)` on schedule; loop if asked (until
    interrupted, or `max_loops` passes for tests). `before_first(key)` runs once before the first
    message is sent (to wait for a subscriber); the schedule starts after it returns."""
    stats = ReplayStats()
    keys: set[str] = set()
    started = clock()
    while True:
        t0 = clock()
        for at, m in schedule(
            reader.messages(options.topics), options.rate, options.start_offset_s
        ):
            key = rewrite_key(m.key, options.run)
            if before_first is not None:
                before_first(key)
                before_first = None
                t0 = clock() - at
            wait = t0 + at - clock()
            if wait > 0:
                sleep(wait)
            else:
                stats.max_lag_ms = max(stats.max_lag_ms, -wait * 1e3)
            publish(key, m.data)
            keys.add(key)
            stats.sent += 1
        stats.loops += 1
        if not options.loop or (max_loops is not None and stats.loops >= max_loops):
            break
        if stats.sent == 0:  # nothing matches: looping would spin
            break
    stats.keys = len(keys)
    stats.wall_s = clock() - started
    return stats


def bus_config(connect: Sequence[str], listen: Sequence[str]) -> BusConfig:
    """A client of `connect` if given, else a hub listening on `listen` (default: any free
    loopback port)."""
    if connect and listen:
        raise ValueError("give either --connect or --listen, not both")
    if connect:
        return BusConfig.member(connect)
    return BusConfig.hub(listen or ("tcp/127.0.0.1:0",))


OTHER_KEYS_WAIT_S = 1.0  # after the first key has a subscriber, how long the others may take
CLOSE_LINGER_S = 0.3  # after the last put, before the session closes


def _has_subscriber(pub: Publisher) -> bool:
    """Whether Zenoh knows a subscriber matching this publisher (bus.Publisher does not expose
    the matching status yet, hence the private attribute)."""
    try:
        return bool(pub._pub.matching_status.matching)
    except Exception:  # an older zenoh without matching status: do not wait
        return True


def wait_for_subscriber(pub: Publisher, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not _has_subscriber(pub):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def replay_on_bus(
    reader: LogReader,
    options: ReplayOptions,
    config: BusConfig,
    *,
    wait_s: float = 5.0,
    out: TextIO = sys.stdout,
    err: TextIO = sys.stderr,
) -> ReplayStats:
    """Open a Bus, print its endpoint when it listens, wait up to `wait_s` for a subscriber of
    the first key, then replay."""
    with Bus(config, "replay") as bus:
        if config.listen:
            for endpoint in bus.locators():
                print(endpoint, file=out, flush=True)
        pubs: dict[str, Publisher] = {}

        def publisher(key: str) -> Publisher:
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = bus.publisher(key, block=True)
            return pub

        def wait(key: str) -> None:
            # Every key's publisher now, not at its first message: a publisher declared just
            # before a put may not know its subscribers yet, and Zenoh then sends nothing (seen:
            # 77 of 119 messages arrived in a loaded test run).
            keys = [rewrite_key(c.key, options.run) for c in reader.info().channels]
            for k in keys:
                publisher(k)
            if wait_s <= 0:
                return
            if not wait_for_subscriber(publisher(key), wait_s):
                print(f"replay: no subscriber after {wait_s:g} s; sending anyway", file=err)
                return
            deadline = time.monotonic() + min(wait_s, OTHER_KEYS_WAIT_S)
            for k in keys:  # those the same subscriber wants learn of it in a moment
                wait_for_subscriber(publisher(k), max(0.0, deadline - time.monotonic()))

        def publish(key: str, data: bytes) -> None:
            publisher(key).put(data)

        stats = replay(reader, publish, options, before_first=wait)
        # At --rate 0 the whole log is put in milliseconds; the session is not promised to send
        # what is still queued when it closes (a clean-clone CI run received 96 of 119), so it
        # lingers a moment first, as a socket's SO_LINGER would.
        time.sleep(CLOSE_LINGER_S)
        return stats


def log_schemas() -> dict[str, dict[str, Any]]:
    """The JSON schema of every schema name a log holds, as the recorder embeds them."""
    from swarm_runtime.messages import MESSAGE_TYPES, json_schema
    from swarm_runtime.scene_builder import SCENE_SCHEMA_NAME, scene_schema

    out = {name: json_schema(cls) for name, cls in MESSAGE_TYPES.items()}
    out[SCENE_SCHEMA_NAME] = scene_schema()
    return out


def replay_on_foxglove(
    reader: LogReader,
    options: ReplayOptions,
    port: int,
    *,
    wait_s: float = 5.0,
    out: TextIO = sys.stdout,
    err: TextIO = sys.stderr,
) -> ReplayStats:
    """Serve the log over the Foxglove WebSocket protocol (swarm_runtime.live) with its recorded
    timing, on the log's channels: print the server's URL, advertise every channel, wait up to
    `wait_s` for a client's subscription, then replay."""
    from swarm_runtime.live import LiveView

    info = reader.info()
    schemas = log_schemas()
    # topics relative to the run the keys are put under (the log's, or --run's)
    run = options.run or info.metadata.get("run", {}).get("run_id")
    prefix = _run_prefix(run) if options.run else reader.key_prefix or _run_prefix(run)
    derived = _derived_safety(reader, run, options) if run else None
    with LiveView(port, prefix) as live:
        names = {}
        for c in info.channels:
            key = rewrite_key(c.key, options.run)
            names[key] = c.schema
            live.advertise(key, c.schema, schemas.get(c.schema, {}))
        if derived is not None:
            names[derived.key] = SAFETY_SCHEMA
            live.advertise(derived.key, SAFETY_SCHEMA, schemas[SAFETY_SCHEMA])
        print(live.url, file=out, flush=True)

        def wait(_: str) -> None:
            if wait_s > 0 and not live.wait_for_subscriber(wait_s):
                print(f"replay: no Foxglove client after {wait_s:g} s; sending anyway", file=err)

        def publish(key: str, data: bytes) -> None:
            name, now = names.get(key, ""), time.time_ns()
            live.log(key, name, schemas.get(name, {}), data, now)
            for figures in derived(key, data) if derived is not None else ():
                live.log(derived.key, SAFETY_SCHEMA, schemas[SAFETY_SCHEMA], figures, now)

        stats = replay(reader, publish, options, before_first=wait)
        for figures in derived.close() if derived is not None else ():  # the last tick's
            live.log(derived.key, SAFETY_SCHEMA, schemas[SAFETY_SCHEMA], figures, time.time_ns())
        time.sleep(CLOSE_LINGER_S)  # let the server's threads send what is queued
        return stats


SAFETY_SCHEMA = "SafetyFigures"


class _DerivedSafety:
    """The safety figures of a log recorded without them (before the recorder wrote them),
    made from the replayed messages as the recorder makes them (SafetyMonitor), so that the
    layout's plots show every run served live."""

    def __init__(self, keys: Keys, theta_z: float) -> None:
        self.keys, self.theta_z = keys, theta_z
        self.key = f"{keys.prefix}/{SAFETY_KIND}"
        self.monitor = SafetyMonitor(theta_z)
        self._last_truth = -1

    def __call__(self, key: str, data: bytes) -> list[bytes]:
        """The encoded figures the message closes (none for all but true states and tubes)."""
        try:
            kind = self.keys.parse(key).kind
            cls = {"truth": AgentState, "tube_state": TubeState}.get(kind)
            msg = decode(cls, data) if cls is not None else None
        except (ValueError, DecodeError):
            return []
        if msg is None:
            return []
        ended: list[bytes] = []
        if kind == "truth":
            if msg.stamp_ns < self._last_truth:  # --loop: the log starts again
                ended = self.close()
            self._last_truth = msg.stamp_ns
        return ended + [encode(f) for f in self.monitor.feed(kind, msg)]

    def close(self) -> list[bytes]:
        """The figures of the ticks still open (the end of the log); the monitor starts anew."""
        figures = [encode(f) for f in self.monitor.close()]
        self.monitor = SafetyMonitor(self.theta_z)
        return figures


def _derived_safety(reader: LogReader, run: str, options: ReplayOptions) -> _DerivedSafety | None:
    """The safety figures to make for a log that has none (all topics replayed, its scenario in
    the metadata); None when the log has its own or they cannot be made."""
    from tools.logs import LogError
    from tools.run_context import run_context

    has_own = any(c.schema == SAFETY_SCHEMA for c in reader.info().channels)
    if has_own or options.topics is not None:
        return None
    try:
        theta_z = run_context(reader).scenario.planner.theta_z
        keys = Keys(run)
    except (LogError, ValueError):
        return None
    return _DerivedSafety(keys, theta_z)


def _run_prefix(run_id: str | None) -> str:
    return f"{ROOT}/{run_id}" if run_id else ""
