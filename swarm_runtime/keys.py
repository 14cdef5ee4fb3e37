"""Key expressions of one run, built and parsed in one place (docs/METHOD.md, "Key layout").

Every key lives under `swarm/<run>/`, with one run id per launch, so two runs sharing a Zenoh
network never see each other's messages: run ids are single key-expression chunks made of
`[a-z0-9_-]` only, so `swarm/<a>/**` and `swarm/<b>/**` cannot intersect unless a == b.
"""

from __future__ import annotations

import re
import time
from typing import NamedTuple

ROOT = "swarm"
_CHUNK = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
_RUN_ID = re.compile(r"[a-z0-9][a-z0-9_-]{0,39}")

WORLD = "world"
"""The world's process name: the one publisher of the run's own events (`Keys.event`)."""

AGENT_KINDS = ("state", "truth", "cmd", "apt", "hull", "diag")
"""Per-agent keys: swarm/<run>/agent/<i>/<kind>."""


def agent_process(i: int) -> str:
    """The process name of agent i (its liveliness token, ack key and fault links)."""
    return f"agent-{i}"


class ParsedKey(NamedTuple):
    """What a key is: `kind` (an AGENT_KINDS entry, "tube_state", "obstacle", "clock", "ack",
    "event" or "alive") and `id` (agent or obstacle number, process name, or None)."""

    kind: str
    id: int | str | None


def validate_run_id(run_id: str) -> str:
    """Return `run_id` if it is one safe key-expression chunk, else raise ValueError."""
    if not isinstance(run_id, str) or not _RUN_ID.fullmatch(run_id):
        raise ValueError(f"invalid run id {run_id!r}: want [a-z0-9][a-z0-9_-]{{0,39}}")
    return run_id


def validate_name(name: str) -> str:
    """Return a process name usable as one key chunk (ack/<name>, alive/<name>)."""
    if not isinstance(name, str) or not _CHUNK.fullmatch(name):
        raise ValueError(f"invalid process name {name!r}: want [a-z0-9][a-z0-9_-]{{0,63}}")
    return name


def new_run_id() -> str:
    """A fresh run id: UTC time to the second (sortable) plus 32 random bits (unique)."""
    import secrets  # here: the log tools parse keys and never make a run id

    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + secrets.token_hex(4)


def index(i: int) -> int:
    """Return `i` if it is an agent or obstacle number (an int >= 0), else raise ValueError."""
    if isinstance(i, bool) or not isinstance(i, int) or i < 0:
        raise ValueError(f"invalid index {i!r}: want an int >= 0")
    return i


class Keys:
    """All key expressions of run `run_id`."""

    def __init__(self, run_id: str) -> None:
        self.run_id = validate_run_id(run_id)
        self.prefix = f"{ROOT}/{run_id}"

    def __repr__(self) -> str:
        return f"Keys({self.run_id!r})"

    # Concrete keys (what publishers put on).
    def agent(self, i: int, kind: str) -> str:
        if kind not in AGENT_KINDS:
            raise ValueError(f"unknown agent key kind {kind!r}")
        return f"{self.prefix}/agent/{index(i)}/{kind}"

    def state(self, i: int) -> str:
        return self.agent(i, "state")

    def truth(self, i: int) -> str:
        return self.agent(i, "truth")

    def cmd(self, i: int) -> str:
        return self.agent(i, "cmd")

    def apt(self, i: int) -> str:
        return self.agent(i, "apt")

    def hull(self, i: int) -> str:
        return self.agent(i, "hull")

    def diag(self, i: int) -> str:
        return self.agent(i, "diag")

    def tube_state(self) -> str:
        return f"{self.prefix}/tube/state"

    def obstacle(self, o: int) -> str:
        return f"{self.prefix}/obstacle/{index(o)}"

    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def ack(self, process: str) -> str:
        return f"{self.prefix}/clock/ack/{validate_name(process)}"

    def event(self) -> str:
        """The run's events (arrived, finished, latency, process.left): the world's only."""
        return f"{self.prefix}/event"

    def process_event(self, process: str) -> str:
        """The events of one process other than the world (injected faults, hull rebuilds,
        MAVLink counters): under its own key, so that access control can give each process
        its own and no one else the run's."""
        return f"{self.prefix}/event/{validate_name(process)}"

    def scenario(self) -> str:
        """Queryable: the run's explicit scenario TOML, served by the launcher."""
        return f"{self.prefix}/scenario"

    def alive(self, process: str) -> str:
        """Liveliness token of one process."""
        return f"{self.prefix}/alive/{validate_name(process)}"

    # Wildcard expressions (what subscribers declare).
    def all(self) -> str:
        """Everything of the run (the recorder's subscription)."""
        return f"{self.prefix}/**"

    def all_agents(self, kind: str) -> str:
        """One kind of key for every agent, e.g. all_agents("apt")."""
        if kind not in AGENT_KINDS:
            raise ValueError(f"unknown agent key kind {kind!r}")
        return f"{self.prefix}/agent/*/{kind}"

    def all_obstacles(self) -> str:
        return f"{self.prefix}/obstacle/*"

    def all_acks(self) -> str:
        return f"{self.prefix}/clock/ack/*"

    def all_alive(self) -> str:
        return f"{self.prefix}/alive/*"

    def build(self, kind: str, id: int | str | None = None) -> str:
        """Inverse of `parse`: the concrete key of (kind, id)."""
        if kind in AGENT_KINDS:
            return self.agent(id, kind)  # type: ignore[arg-type]
        builders = {
            "tube_state": lambda: self.tube_state(),
            "obstacle": lambda: self.obstacle(id),  # type: ignore[arg-type]
            "clock": lambda: self.clock(),
            "ack": lambda: self.ack(id),  # type: ignore[arg-type]
            "event": lambda: self.event() if id is None else self.process_event(id),  # type: ignore[arg-type]
            "alive": lambda: self.alive(id),  # type: ignore[arg-type]
        }
        if kind not in builders:
            raise ValueError(f"unknown key kind {kind!r}")
        if kind != "event" and (id is None) != (kind in ("tube_state", "clock")):
            raise ValueError(f"key kind {kind!r} with id {id!r}")
        return builders[kind]()

    def parse(self, key: str) -> ParsedKey:
        """(kind, id) of a concrete key of this run; ValueError for anything else."""
        head = self.prefix + "/"
        if not isinstance(key, str) or not key.startswith(head):
            raise ValueError(f"key {key!r} is not under {head}")
        parts = key[len(head) :].split("/")
        parsed = _parse_tail(parts)
        if parsed is None:
            raise ValueError(f"unknown key {key!r}")
        return parsed


def _int_chunk(s: str) -> int | None:
    """Canonical non-negative decimal (no sign, no leading zeros) or None."""
    if s.isascii() and s.isdigit() and (s == "0" or not s.startswith("0")):
        return int(s)
    return None


def _parse_tail(parts: list[str]) -> ParsedKey | None:
    match parts:
        case ["agent", i, kind] if kind in AGENT_KINDS and _int_chunk(i) is not None:
            return ParsedKey(kind, _int_chunk(i))
        case ["tube", "state"]:
            return ParsedKey("tube_state", None)
        case ["obstacle", o] if _int_chunk(o) is not None:
            return ParsedKey("obstacle", _int_chunk(o))
        case ["clock"]:
            return ParsedKey("clock", None)
        case ["clock", "ack", name] if _CHUNK.fullmatch(name):
            return ParsedKey("ack", name)
        case ["event"]:
            return ParsedKey("event", None)
        case ["event", name] if _CHUNK.fullmatch(name):
            return ParsedKey("event", name)
        case ["alive", name] if _CHUNK.fullmatch(name):
            return ParsedKey("alive", name)
    return None
