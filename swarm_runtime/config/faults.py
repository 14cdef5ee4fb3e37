"""Typed configuration of injected faults (docs/ARCHITECTURE.md, "Faults"): a scenario's
`[faults]` table.

Faults are injected at the receiver of every directed link `src -> dst` between processes
(process names as the launcher spawns them: `world`, `tube`, `agent-<i>`, ...), so one agent's
messages can be late for one neighbour and on time for another. Example:

    [faults]
    seed = 7                              # omitted: the run's seed

    [[faults.links]]                      # first matching entry wins, like firewall rules
    links = ["agent-*->agent-*"]
    kinds = ["apt"]
    latency = 0.05
    jitter = 0.02
    drop = 0.1
    burst = { p_good_to_bad = 0.01, p_bad_to_good = 0.3 }

    [[faults.partitions]]                 # agents 0-1 cannot hear agents 2-3 for 5 s
    groups = [["agent-0", "agent-1"], ["agent-2", "agent-3"]]
    start = 10.0
    end = 15.0

    [[faults.events]]
    at = 20.0
    process = "agent-2"
    action = "freeze"
    duration = 1.5

Numeric bounds are msgspec constraints, so a bad file fails with the field's path
(`Expected float <= 1.0 - at $.links[0].drop`); `check_fields` (swarm_runtime.config.constraints)
checks the same constraints on structs built in code (msgspec checks them only when decoding), and
`__post_init__` writes out only what spans several fields and the process-name globs.
"""

from __future__ import annotations

import math
import re
from fnmatch import fnmatchcase
from typing import Annotated, Literal

import msgspec

from swarm_runtime.config.constraints import NonNegative, Prob, check_fields

NonEmpty = Annotated[str, msgspec.Meta(min_length=1)]
Group = Annotated[list[str], msgspec.Meta(min_length=1)]  # a partition's group of name globs

# A process-name glob: the launcher's names are [a-z0-9_-]; globs add * ? [ ] and ! inside [].
_GLOB = re.compile(r"[A-Za-z0-9_*?\[\]!.-]+")


class _Spec(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    pass


def _check(checks: list[tuple[bool, str]]) -> None:
    for ok, message in checks:
        if not ok:
            raise ValueError(message)


def _check_glob(pattern: str, what: str) -> None:
    if not isinstance(pattern, str) or not _GLOB.fullmatch(pattern):
        raise ValueError(
            f"{what} {pattern!r}: want a process name or glob of [A-Za-z0-9_-*?[]!.] characters"
        )


def split_link_pattern(pattern: str) -> tuple[str, str]:
    """`"agent-*->agent-*"` -> `("agent-*", "agent-*")`; ValueError if not `src->dst`.

    Process names never contain `>`, so the single `>` (preceded by `-`) splits the pattern
    unambiguously even when a name ends in `-`.
    """
    if not isinstance(pattern, str) or pattern.count(">") != 1 or "->" not in pattern:
        raise ValueError(f"link pattern {pattern!r}: want 'src->dst', e.g. 'agent-*->agent-*'")
    left, dst = pattern.split(">")
    src = left[:-1]
    if not src or not dst:
        raise ValueError(f"link pattern {pattern!r}: both sides of '->' must be non-empty")
    _check_glob(src, f"link pattern {pattern!r}: source")
    _check_glob(dst, f"link pattern {pattern!r}: destination")
    return src, dst


class GilbertElliott(_Spec):
    """Bursty loss: a two-state Markov chain (good, bad) advanced once per message sequence number.

    In state good a message is lost with `drop_in_good`, in bad with `drop_in_bad`. The chain's
    stationary share of bad is p_gb / (p_gb + p_bg); a bad spell lasts 1 / p_bg messages on
    average (geometric).
    """

    p_good_to_bad: Prob
    p_bad_to_good: Prob
    drop_in_bad: Prob = 1.0
    drop_in_good: Prob = 0.0

    def __post_init__(self) -> None:
        check_fields(self)  # the bounds are on the fields; none spans several fields

    @property
    def stationary_bad(self) -> float:
        """Long-run share of messages sent in state bad (0 if the chain never leaves good)."""
        total = self.p_good_to_bad + self.p_bad_to_good
        return self.p_good_to_bad / total if total > 0 else 0.0

    @property
    def stationary_loss(self) -> float:
        """Long-run loss rate of the burst channel alone."""
        bad = self.stationary_bad
        return bad * self.drop_in_bad + (1.0 - bad) * self.drop_in_good


class LinkFault(_Spec):
    """Latency, jitter and loss on the links and message kinds that match.

    `links` are `src->dst` globs on process names; `kinds` are globs on message kinds (the key
    kinds: "apt", "hull", "state", "cmd", "tube_state", ...). The delay is `latency` plus a
    uniform draw in [0, jitter] (uniform, not gaussian: bounded, so a test can assert the bound
    and no draw is negative). A message is lost if the Bernoulli `drop` draw or the `burst`
    channel loses it (independent draws). `reorder = false` holds a message until every earlier
    delivered one on the same link and kind has been delivered (FIFO, like one TCP stream).
    """

    links: Annotated[list[str], msgspec.Meta(min_length=1)] = msgspec.field(
        default_factory=lambda: ["*->*"]
    )
    kinds: Annotated[list[NonEmpty], msgspec.Meta(min_length=1)] = msgspec.field(
        default_factory=lambda: ["*"]
    )
    latency: NonNegative = 0.0
    jitter: NonNegative = 0.0
    drop: Prob = 0.0
    burst: GilbertElliott | None = None
    reorder: bool = True

    def __post_init__(self) -> None:
        check_fields(self)
        for pattern in self.links:  # a pattern's message says what a link pattern looks like
            split_link_pattern(pattern)


class Partition(_Spec):
    """No message crosses between different `groups` during run time [start, end).

    Each group is a list of process-name globs; a process belongs to the first group that has a
    matching pattern, so `[["agent-3"], ["*"]]` cuts agent-3 off from everyone and
    `[["agent-3"], ["agent-*"]]` only from the other agents. A process in no group is not
    partitioned. `end` omitted: until the end of the run.
    """

    groups: Annotated[list[Group], msgspec.Meta(min_length=2)]
    start: NonNegative = 0.0
    end: float | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        if not (self.end is None or (math.isfinite(self.end) and self.end > self.start)):
            raise ValueError(f"end ({self.end}) must be greater than start ({self.start})")
        for group in self.groups:
            for pattern in group:
                _check_glob(pattern, "partition group pattern")

    def active(self, t: float) -> bool:
        return self.start <= t and (self.end is None or t < self.end)


class ProcessEvent(_Spec):
    """A process fault at run time `at` on every process matching the glob `process`.

    kill: SIGKILL, permanent (`duration` must be 0; use restart to bring it back).
    freeze: SIGSTOP for `duration` s (> 0), then SIGCONT.
    restart: SIGKILL, then spawn it again `duration` s later (0 = at once).
    """

    at: NonNegative
    process: str
    action: Literal["kill", "freeze", "restart"]
    duration: NonNegative = 0.0

    def __post_init__(self) -> None:
        check_fields(self)
        _check(
            [
                (
                    self.action != "freeze" or self.duration > 0,
                    "freeze needs a duration > 0 (how long the process stays stopped)",
                ),
                (
                    self.action != "kill" or self.duration == 0,
                    "kill is permanent and takes no duration; use action = 'restart' with a "
                    "duration to respawn the process later",
                ),
            ]
        )
        _check_glob(self.process, "process")

    def applies_to(self, name: str) -> bool:
        """Whether the process called `name` is hit by this event."""
        return fnmatchcase(name, self.process)

    @property
    def ends_at(self) -> float:
        """When a freeze resumes or a restart respawns (== `at` for kill)."""
        return self.at + self.duration


class FaultConfig(_Spec):
    """Every injected fault of a run. Empty (the default) means a perfect network."""

    seed: int | None = None  # None: the run's seed
    links: list[LinkFault] = []  # first entry matching (link, kind) applies
    partitions: list[Partition] = []
    events: list[ProcessEvent] = []

    @property
    def empty(self) -> bool:
        return not (self.links or self.partitions or self.events)

    @classmethod
    def from_flags(
        cls,
        latency: str | float | None = None,
        jitter: str | float | None = None,
        drop: str | float | None = None,
        seed: int | None = None,
    ) -> FaultConfig:
        """The `swarm launch --latency 50ms --jitter 20ms --drop 0.1 --seed N` shorthand: one
        fault on the agents' exchange of APTs (every agent-to-agent link), the communication the
        paper assumes synchronous and perfect. Raises ValueError naming the bad flag."""
        lat = parse_duration(latency, "--latency") if latency is not None else 0.0
        jit = parse_duration(jitter, "--jitter") if jitter is not None else 0.0
        p = _parse_probability(drop, "--drop") if drop is not None else 0.0
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise ValueError(f"--seed {seed!r}: want an integer")
        fault = LinkFault(
            links=["agent-*->agent-*"], kinds=["apt"], latency=lat, jitter=jit, drop=p
        )
        links = [fault] if (lat or jit or p) else []
        return cls(seed=seed, links=links)

    def overridden_by(self, other: FaultConfig) -> FaultConfig:
        """`other` layered on top of this one (command-line flags over a scenario's table):
        its link faults match first, partitions and events add up, its seed wins if set."""
        return FaultConfig(
            seed=other.seed if other.seed is not None else self.seed,
            links=[*other.links, *self.links],
            partitions=[*self.partitions, *other.partitions],
            events=[*self.events, *other.events],
        )


_DURATION = re.compile(r"\s*((?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(ms|s)?\s*")


def parse_duration(text: str | float, what: str = "duration") -> float:
    """`"50ms"` -> 0.05, `"0.2s"` -> 0.2, `"1.5"` -> 1.5 (bare numbers are seconds).

    Only `s` and `ms` are accepted: `"2m"` is rejected rather than guessed (minutes or metres or a
    typo for ms). Numbers pass through if finite and >= 0.
    """
    if isinstance(text, bool):
        raise ValueError(f"{what} {text!r}: want seconds, e.g. 0.05, 50ms or 0.2s")
    if isinstance(text, (int, float)):
        value = float(text)
    else:
        match = _DURATION.fullmatch(str(text))
        if match is None:
            raise ValueError(
                f"{what} {text!r}: want a number of seconds with an optional unit s or ms, "
                "e.g. 0.05, 50ms or 0.2s"
            )
        value = float(match.group(1)) * (1e-3 if match.group(2) == "ms" else 1.0)
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{what} {text!r}: want a finite duration >= 0")
    return value


def _parse_probability(text: str | float, what: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise ValueError(f"{what} {text!r}: want a probability in [0, 1], e.g. 0.1") from None
    if isinstance(text, bool) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{what} {text!r}: want a probability in [0, 1], e.g. 0.1")
    return value
