"""The Zenoh bus: the session, with swarm_runtime.bus_config (how a process joins: `BusConfig`)
the only modules of the runtime that import zenoh.

A process main opens one `Bus`, declares publishers, channel-backed subscriptions and a liveliness
token, and closes it on every exit path (context manager, `atexit`, and SIGTERM/SIGINT turned into
`SystemExit` by `exit_on_signals`): a session left open with declared subscribers can hang a
Python interpreter at exit.

Topology, chosen by measurement (`python -m tools.bench bus`): the launcher opens a `router`-mode
session listening on a loopback port (`BusConfig.hub`) and every other process is a `client` of it
(`BusConfig.member`). With 30 processes at 5 Hz on the 2-core dev machine this took 8 threads per
process against 27 for a gossip peer mesh (which grows with N: one link per pair), 1.0 core
against 1.3, and a p50/p99 latency of 2.8/9 ms against 7.6/49 ms; a SIGKILLed process was seen
gone in under 10 ms either way. A peer mesh stays available (`BusConfig.member(..., mode="peer")`).
Multicast scouting is always off and only explicit endpoints are used, so the same configuration
works with remote endpoints.

Subscriptions keep the newest `capacity` samples in a ring (a slow consumer never blocks Zenoh's
network threads) filled by a callback that only files the payload's bytes and rings the bus's
`Doorbell`, so a waiting process wakes the moment a sample arrives (decoding stays in the main
loop). A channel polled with a back-off instead adds up to its pause (2 ms) per hop to every
state-to-command round trip and costs each idle process about 1-2 % of a core. A FifoChannel that
never drops (and makes Zenoh wait when full) stays available for the recorder, which polls.
Every wait has a timeout, so a waiting process stays responsive to signals and to its deadlines.
"""

from __future__ import annotations

import atexit
import json
import logging
import signal
import threading
import time
import weakref
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from types import FrameType, TracebackType
from typing import Literal

import zenoh

from swarm_runtime.bus_config import BusConfig

log = logging.getLogger(__name__)

_POLL_MIN_S = 1e-4
POLL_MAX_S = 2e-3


class Publisher:
    """A declared publisher on one concrete key; counts what it sent."""

    def __init__(self, pub: zenoh.Publisher, key: str) -> None:
        self._pub = pub
        self.key = key
        self.sent = 0

    def put(self, data: bytes) -> None:
        self._pub.put(data)
        self.sent += 1

    def close(self) -> None:
        _quiet(self._pub.undeclare)


class Doorbell:
    """Rung by a bus's subscriptions when a sample arrives; a waiting consumer wakes at once."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def ring(self) -> None:
        self._event.set()

    def wait(self, timeout: float | None) -> bool:
        """Until rung or `timeout` (True if rung). Re-arms the bell: drain after waiting, so a
        sample arriving while draining rings it again and the next wait returns at once."""
        rung = self._event.wait(timeout)
        self._event.clear()
        return rung


class Subscription:
    """A subscriber whose samples wait in a ring (rung on a doorbell) or a zenoh FIFO channel;
    yields (key, payload bytes)."""

    def __init__(
        self,
        sub: zenoh.Subscriber,
        key_expr: str,
        ring: deque[tuple[str, bytes]] | None = None,
        bell: Doorbell | None = None,
    ) -> None:
        self._sub = sub
        self.key_expr = key_expr
        self.received = 0
        self._closed = False
        self._ring = ring
        self.bell = bell  # None: a channel, to be polled
        self.overflowed = 0  # ring only: samples pushed out unread by newer ones

    def try_recv(self) -> tuple[str, bytes] | None:
        """The oldest waiting sample, or None at once if there is none."""
        if self._closed:
            return None
        if self._ring is not None:
            try:
                item = self._ring.popleft()
            except IndexError:
                return None
            self.received += 1
            return item
        sample = self._sub.try_recv()
        if sample is None:
            return None
        self.received += 1
        return str(sample.key_expr), sample.payload.to_bytes()

    def recv(
        self, timeout: float | None = None, max_pause: float = POLL_MAX_S
    ) -> tuple[str, bytes] | None:
        """The next sample, waiting up to `timeout` seconds (forever if None); None on timeout."""
        got = poll([self], timeout, max_pause)
        return got[1] if got is not None else None

    def drain(self, limit: int | None = None) -> list[tuple[str, bytes]]:
        """Every sample waiting now (at most `limit`), oldest first, without blocking."""
        out: list[tuple[str, bytes]] = []
        while limit is None or len(out) < limit:
            item = self.try_recv()
            if item is None:
                break
            out.append(item)
        return out

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            _quiet(self._sub.undeclare)


def poll(
    subs: Sequence[Subscription], timeout: float | None = None, max_pause: float = POLL_MAX_S
) -> tuple[Subscription, tuple[str, bytes]] | None:
    """Wait for a sample on any of `subs`; (subscription, (key, payload)) or None on timeout.

    Subscriptions that share one doorbell are waited on it (woken at once); otherwise try_recv
    is polled with a back-off from 0.1 ms to `max_pause` (2 ms), the latency it may add. Either
    way each wait lasts at most `max_pause`, so signals and deadlines are honoured.
    """
    deadline = None if timeout is None else time.monotonic() + timeout
    bells = {s.bell for s in subs}
    bell = bells.pop() if len(bells) == 1 else None
    pause = _POLL_MIN_S
    while True:
        for s in subs:
            item = s.try_recv()
            if item is not None:
                return s, item
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            return None
        if bell is not None:
            bell.wait(max_pause if deadline is None else min(max_pause, deadline - now))
        else:
            time.sleep(pause if deadline is None else min(pause, deadline - now))
            pause = min(pause * 2.0, max_pause)


@dataclass
class LivelinessEvent:
    kind: Literal["joined", "left"]
    key: str
    t_mono: float  # time.monotonic() when this process noticed it


@dataclass
class LivelinessWatch:
    """Liveliness tokens under one key expression: the alive set and join/leave events.

    Call `poll()` (or `wait_for`) to move pending notifications from the channel into `alive`.
    Tokens present when the watch was declared are reported as "joined" (history).
    """

    _sub: zenoh.Subscriber
    key_expr: str
    alive: set[str] = field(default_factory=set)
    _closed: bool = False

    def poll(self) -> list[LivelinessEvent]:
        events: list[LivelinessEvent] = []
        while not self._closed:
            sample = self._sub.try_recv()
            if sample is None:
                break
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
                events.append(LivelinessEvent("joined", key, time.monotonic()))
            else:
                self.alive.discard(key)
                events.append(LivelinessEvent("left", key, time.monotonic()))
        return events

    def wait_for(self, key: str, alive: bool, timeout: float) -> LivelinessEvent | None:
        """Wait until `key` is (alive=True) or is not (alive=False) alive; the event that made it
        so, or None if it already was or the timeout expired (check `key in watch.alive`)."""
        deadline = time.monotonic() + timeout
        pause = _POLL_MIN_S
        while True:
            for ev in self.poll():
                if ev.key == key and (ev.kind == "joined") == alive:
                    return ev
            if (key in self.alive) == alive or time.monotonic() >= deadline:
                return None
            time.sleep(pause)
            pause = min(pause * 2.0, POLL_MAX_S)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            _quiet(self._sub.undeclare)


def _quiet(fn: object) -> None:
    """Undeclare something, ignoring the error zenoh raises if the session is already closed."""
    try:
        fn()  # type: ignore[operator]
    except Exception as e:  # closing must never fail half-way
        log.debug("ignored error while closing: %r", e)


class Bus:
    """One zenoh session of one process, and everything declared on it."""

    def __init__(self, config: BusConfig, name: str) -> None:
        self.config = config
        self.name = name
        self._lock = threading.Lock()
        self._closed = False
        self._pubs: list[Publisher] = []
        self._subs: list[Subscription] = []
        self.doorbell = Doorbell()
        self._watches: list[LivelinessWatch] = []
        self._tokens: list[zenoh.LivelinessToken] = []
        self._queryables: list[zenoh.Queryable] = []
        self._locators: list[str] | None = None
        self._session = zenoh.open(config.zenoh_config())
        # Close at interpreter exit even if the owner forgot: a declared subscriber left at
        # exit can hang the process. weakref so the Bus can still be garbage-collected.
        ref = weakref.ref(self)
        self._atexit = lambda: (b := ref()) is not None and b.close()
        atexit.register(self._atexit)

    def __enter__(self) -> Bus:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def zid(self) -> str:
        return str(self._session.zid())

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"bus {self.name!r} is closed")

    def publisher(self, key: str, *, block: bool = False, express: bool = False) -> Publisher:
        """Declare a publisher. `block=True` waits rather than drops when a link queue is full
        (for the lock-step clock and acks, where a lost message stalls the barrier)."""
        self._check_open()
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        pub = self._session.declare_publisher(key, congestion_control=cc, express=express)
        p = Publisher(pub, key)
        self._pubs.append(p)
        return p

    def subscribe(self, key_expr: str, capacity: int = 256, *, fifo: bool = False) -> Subscription:
        """Subscribe to `key_expr`, keeping up to `capacity` unread samples.

        Default: a ring on the bus's doorbell; when full the oldest sample goes (counted in
        `overflowed`; fresh state matters, and Zenoh is never blocked). `fifo=True`: a zenoh
        FifoChannel, polled, that never drops but, when full, makes Zenoh wait for this process
        (use a large capacity, e.g. the recorder)."""
        self._check_open()
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        if fifo:
            chan = zenoh.handlers.FifoChannel(capacity)
            s = Subscription(self._session.declare_subscriber(key_expr, chan), key_expr)
        else:
            s = self._ring_subscription(key_expr, capacity)
        self._subs.append(s)
        return s

    def _ring_subscription(self, key_expr: str, capacity: int) -> Subscription:
        ring: deque[tuple[str, bytes]] = deque(maxlen=capacity)  # append drops the oldest
        bell = self.doorbell

        def on_sample(sample: zenoh.Sample) -> None:
            # Only file the bytes and ring: decoding and validation stay in the main loop.
            if len(ring) == capacity:
                out.overflowed += 1  # the oldest goes
            ring.append((str(sample.key_expr), sample.payload.to_bytes()))
            bell.ring()

        # indirect=False: called on Zenoh's own thread (no extra Python thread and hop); it only
        # takes the GIL for an append.
        sub = self._session.declare_subscriber(
            key_expr, zenoh.handlers.Callback(on_sample, indirect=False)
        )
        out = Subscription(sub, key_expr, ring, bell)
        return out

    @property
    def overflowed(self) -> int:
        """Samples pushed out of full subscription rings before they were read."""
        return sum(s.overflowed for s in self._subs)

    def wait(self, timeout: float) -> None:
        """Until a subscription of this bus gets a sample, or `timeout` (s). With a channel among
        the subscriptions (they ring no bell) this sleeps at most POLL_MAX_S: the caller polls."""
        timeout = max(timeout, 0.0)
        if any(s.bell is None for s in self._subs):
            time.sleep(min(timeout, POLL_MAX_S))
        else:
            self.doorbell.wait(timeout)

    def serve(self, key: str, data: bytes) -> None:
        """Answer every query on `key` with `data` (e.g. the launcher serving the scenario to a
        process that joins by hand). The reply is a constant, so the callback stays trivial."""
        self._check_open()

        def reply(query: zenoh.Query) -> None:
            query.reply(key, data)

        self._queryables.append(self._session.declare_queryable(key, reply))

    def fetch(self, key: str, timeout: float = 5.0) -> bytes | None:
        """The first reply to a query on `key`, or None if nobody answered within `timeout`."""
        self._check_open()
        for reply in self._session.get(key, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def liveliness_token(self, key: str) -> None:
        """Declare a liveliness token (undeclared on close; vanishes if the process dies)."""
        self._check_open()
        self._tokens.append(self._session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, capacity: int = 1024) -> LivelinessWatch:
        """Watch tokens matching `key_expr`, existing ones included. FifoChannel: a join or a
        leave must never be dropped, and there are few of them."""
        self._check_open()
        sub = self._session.liveliness().declare_subscriber(
            key_expr, zenoh.handlers.FifoChannel(capacity), history=True
        )
        w = LivelinessWatch(sub, key_expr)
        self._watches.append(w)
        return w

    def locators(self, timeout: float = 2.0) -> list[str]:
        """The endpoints the session actually listens on (with the real port of a ':0')."""
        self._check_open()
        if not self.config.listen:
            return []
        if self._locators is None:
            key = f"@/{self.zid}/{self.config.mode}"
            for reply in self._session.get(key, timeout=timeout):
                if reply.ok is not None:
                    info = json.loads(reply.ok.payload.to_bytes())
                    self._locators = [str(x) for x in info.get("locators", [])]
            if self._locators is None:
                raise RuntimeError(f"no admin-space answer on {key}")
        return list(self._locators)

    def close(self) -> None:
        """Undeclare everything, then close the session. Idempotent and thread-safe."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for item in (*self._subs, *self._watches, *self._pubs):
            item.close()
        for tok in (*self._tokens, *self._queryables):
            _quiet(tok.undeclare)
        self._queryables.clear()
        self._subs.clear()
        self._watches.clear()
        self._pubs.clear()
        self._tokens.clear()
        _quiet(self._session.close)
        atexit.unregister(self._atexit)


class Shutdown(SystemExit):
    """Raised in the main thread on SIGTERM/SIGINT so `with Bus(...)` blocks unwind and close."""


def exit_on_signals(signals: Iterable[int] = (signal.SIGTERM, signal.SIGINT)) -> None:
    """Turn the given signals into `Shutdown(128 + signum)` in the main thread.

    The default SIGTERM action kills the interpreter without running `finally`/`__exit__`, so
    the session would not be closed; with this the exit code is still 128 + signum."""

    def handler(signum: int, frame: FrameType | None) -> None:
        for s in signals:  # a second signal must not interrupt the clean-up it started
            signal.signal(s, signal.SIG_IGN)
        raise Shutdown(128 + signum)

    signals = tuple(signals)

    for s in signals:
        signal.signal(s, handler)
