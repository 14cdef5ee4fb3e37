"""Scenarios: typed, validated, layered configuration of a whole run.

Layers, each overriding the one before (after Crazyswarm2's all -> type -> robot layering):

1. built-in defaults: the struct defaults below (the paper's Table 1 for the planner);
2. the scenario file (TOML), either a built-in name (`swarm scenarios`) or a user's path;
3. command-line overrides, as dotted keys (`planner.activation=always`, `swarm.agents=4`).

Per-robot tables (`[[agents]]`) override the swarm-wide layout for single agents. A bad file or
value raises `ScenarioError` with one message naming the field and what was expected; nothing is
half-configured because the whole tree is validated before anything runs.
"""

from __future__ import annotations

import copy
import math
import sys
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec

from swarm_runtime.config.agent import AgentConfig
from swarm_runtime.config.constraints import NonNegative, Positive, check_fields
from swarm_runtime.config.faults import FaultConfig
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.config.tube import TubeConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]
PositiveVec2 = tuple[Positive, Positive]


class ScenarioError(ValueError):
    """A scenario that cannot run: the message names the field and what was expected."""


class _Spec(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    pass


class SegmentSpec(_Spec):
    """One piece of a `segments` centreline: a straight `line` or a circular `arc`."""

    kind: Literal["line", "arc"]
    length: float | None = None  # line (m)
    radius: float | None = None  # arc: radius of curvature of the centreline (m)
    angle: float | None = None  # arc (degrees): positive turns left (counter-clockwise)
    tube_radius: Positive | None = None  # tube radius at the segment's end (m); None: unchanged

    def __post_init__(self) -> None:
        line, arc = self.kind == "line", self.kind == "arc"
        checks = [
            (
                not line or (self.radius is None and self.angle is None),
                'a line takes length (and tube_radius); radius and angle are for kind = "arc"',
            ),
            (not line or (self.length or 0.0) > 0, "a line needs length = L (m), > 0"),
            (
                not arc or self.length is None,
                "an arc's length is radius x angle: give radius and angle, not length",
            ),
            (not arc or (self.radius or 0.0) > 0, "an arc needs radius = R (m), > 0"),
            (
                not arc or 0 < abs(self.angle or 0.0) <= 360,
                "an arc needs angle = A (degrees; positive turns left, negative right), "
                "0 < |A| <= 360",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        check_fields(self)

    @property
    def arc_length(self) -> float:
        """Length of the segment along the centreline (m)."""
        if self.kind == "line":
            return float(self.length or 0.0)
        return float(self.radius or 0.0) * math.radians(abs(self.angle or 0.0))


class GeometrySpec(_Spec):
    """The nominal tube. `polyline` takes waypoints and a radius per waypoint (or one radius);
    `segments` takes a start, a heading and a chain of lines and arcs."""

    kind: Literal["straight", "arc", "s_bend", "polyline", "segments"] = "polyline"
    waypoints: list[Vec2] = []  # polyline
    radii: list[Positive] = []  # polyline: one per waypoint; others: (start, end); [] = `radius`
    radius: Positive = 1.0
    corner_radius: Positive | None = None  # polyline: centreline radius of every corner (m)
    start: Vec2 = (0.0, 0.0)  # straight, s_bend, segments
    end: Vec2 = (10.0, 0.0)  # straight
    heading: float = 0.0  # segments, s_bend: initial direction (rad, counter-clockwise from +x)
    segments: list[SegmentSpec] = []  # segments
    length: float = 10.0  # s_bend: along-track length
    amplitude: float = 1.0  # s_bend: lateral offset of the bend
    centre: Vec2 = (0.0, 0.0)  # arc
    arc_radius: float = 5.0  # arc: radius of curvature of the centreline
    angle_start: float = 0.0  # arc (rad)
    angle_end: float = 1.57  # arc (rad)
    z_min: float = 0.9
    z_max: float = 1.1
    spacing: Positive = 0.25  # waypoint resampling (m)

    def __post_init__(self) -> None:
        check_fields(self)
        if self.z_max <= self.z_min:
            raise ValueError("z_max must be greater than z_min")
        self._check_kind_fields()
        if self.kind == "polyline" and len(self.waypoints) < 2:
            raise ValueError("a polyline tube needs at least 2 waypoints")
        if self.kind == "polyline" and self.radii and len(self.radii) != len(self.waypoints):
            raise ValueError(
                f"radii must have one value per waypoint ({len(self.waypoints)} waypoints, "
                f"{len(self.radii)} radii), or be left out to use `radius` everywhere"
            )
        if self.kind not in ("polyline", "segments") and self.radii and len(self.radii) != 2:
            raise ValueError(
                f'radii with kind = "{self.kind}" takes two values, the tube radius at the '
                f"start and at the end (a linear profile), not {len(self.radii)}; or leave "
                "radii out and set one `radius`"
            )

    def _check_kind_fields(self) -> None:
        """Fields of one kind given with another: say so rather than ignore them silently."""
        if self.segments and self.kind != "segments":
            raise ValueError(
                f'[[geometry.segments]] is read only with kind = "segments" (kind is "{self.kind}")'
            )
        if self.kind == "segments" and not self.segments:
            raise ValueError(
                'kind = "segments" needs at least one [[geometry.segments]] table, e.g. '
                'kind = "line", length = 5.0 or kind = "arc", radius = 3.0, angle = 90.0'
            )
        if self.kind == "segments" and self.radii:
            raise ValueError(
                'radii does not apply to kind = "segments": `radius` is the tube radius at the '
                "start, and each segment's tube_radius the radius at its end"
            )
        if self.corner_radius is not None and self.kind != "polyline":
            raise ValueError(
                f'corner_radius rounds the corners of kind = "polyline" (kind is "{self.kind}")'
            )


class ObstacleSpec(_Spec, kw_only=True):
    """A non-cooperative moving obstacle (see swarm_runtime.obstacles.Obstacle)."""

    id: int
    shape: Literal["circle", "ellipse", "box"] = "ellipse"
    size: PositiveVec2 = (0.3, 0.2)  # circle (r, r); ellipse semi-axes; box half-extents
    height: Positive = 2.0
    heading: float = 0.0
    path: Annotated[
        list[Vec2], msgspec.Meta(min_length=1)
    ]  # one point: constant velocity from it; more: waypoints at `speed`
    velocity: Vec2 = (0.0, 0.0)
    speed: float = 0.0
    t_start: float = 0.0

    def __post_init__(self) -> None:
        check_fields(self)
        if len(self.path) == 1 and self.speed != 0.0:
            raise ValueError(
                "speed moves an obstacle along a path of two or more points; with a one-point "
                "path it is unused: give velocity = [vx, vy] (m/s) to move it from that point, "
                "or a second path point"
            )


class SwarmSpec(_Spec):
    """Where the agents start and where they leave: grids at the tube's two ends."""

    agents: Annotated[int, msgspec.Meta(ge=1)] = 4
    spacing: Positive = 0.55  # grid spacing of start and exit slots (m), > r'_min
    start_s: NonNegative = 0.3  # arc length of the first start row (m)
    exit_margin: NonNegative = 0.3  # arc length from the tube end to the last exit row (m)
    # > 0: the tube gets a straight stretch past its end and the exit rows start this far past
    # the end of the geometry (tube_service.layout); 0: the exits are inside the geometry.
    exit_beyond: NonNegative = 0.0
    altitude: float | None = None  # flight altitude; default: middle of the band

    def __post_init__(self) -> None:
        check_fields(self)  # the bounds are on the fields; none spans several fields


class AgentSpec(_Spec):
    """Per-robot override of the swarm-wide layout."""

    id: int
    start: Vec3 | None = None
    exit: Vec3 | None = None


class RunSpec(_Spec):
    duration: Positive = 120.0  # timeout (s of run time)
    seed: int = 0
    arrival_tolerance: Positive = 0.15  # distance to the exit slot that counts as arrived (m)
    noise: bool = True  # measurement noise N(0, sigma^2) on what agents see

    def __post_init__(self) -> None:
        check_fields(self)  # the bounds are on the fields; none spans several fields


class Scenario(_Spec):
    name: str = "unnamed"
    description: str = ""
    planner: PlannerConfig = msgspec.field(default_factory=PlannerConfig)
    agent: AgentConfig = msgspec.field(default_factory=AgentConfig)
    tube: TubeConfig = msgspec.field(default_factory=TubeConfig)
    geometry: GeometrySpec = msgspec.field(default_factory=GeometrySpec)
    swarm: SwarmSpec = msgspec.field(default_factory=SwarmSpec)
    agents: list[AgentSpec] = []
    obstacles: list[ObstacleSpec] = []
    run: RunSpec = msgspec.field(default_factory=RunSpec)
    faults: FaultConfig = msgspec.field(default_factory=FaultConfig)

    def __post_init__(self) -> None:
        ids = [a.id for a in self.agents]
        if any(i < 0 or i >= self.swarm.agents for i in ids):
            raise ValueError(f"[[agents]] ids must be in 0..{self.swarm.agents - 1}")
        if len(set(ids)) != len(ids):
            raise ValueError("[[agents]] ids must be distinct")
        if len({o.id for o in self.obstacles}) != len(self.obstacles):
            raise ValueError("obstacle ids must be distinct")
        if self.tube.elastic.v_shift > self.planner.v_max:
            raise ValueError(
                f"tube.elastic.v_shift ({self.tube.elastic.v_shift} m/s) must not exceed "
                f"planner.v_max ({self.planner.v_max} m/s): agents could not follow the walls"
            )


# --- loading -------------------------------------------------------------------------------------

_BUILTIN_PACKAGE = "swarm_runtime.scenarios"


def builtin_names() -> list[str]:
    """Names of the scenarios shipped with the package."""
    folder = resources.files(_BUILTIN_PACKAGE)
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def builtin_text(name: str) -> str:
    return resources.files(_BUILTIN_PACKAGE).joinpath(f"{name}.toml").read_text()


def _read_source(source: str | Path) -> tuple[str, str]:
    """(label, TOML text) for a built-in name or a path to a user's file."""
    path = Path(source)
    if str(source) in builtin_names():
        return str(source), builtin_text(str(source))
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ScenarioError(f"scenario file {path} does not exist")
        try:
            return str(path), path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"cannot read scenario file {path}: {exc}") from exc
    known = ", ".join(builtin_names())
    raise ScenarioError(
        f"unknown scenario {source!r}: expected a path to a .toml file or one of {known}"
    )


def parse_toml(label: str, text: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{label}: not valid TOML: {exc}") from exc


def parse_override(item: str) -> tuple[list[str], Any]:
    """`planner.activation=always` -> (["planner", "activation"], "always"); values are TOML."""
    if "=" not in item:
        raise ScenarioError(f"override {item!r}: expected KEY=VALUE, e.g. planner.K=20")
    key, raw = item.split("=", 1)
    parts = [p.strip() for p in key.strip().split(".")]
    if not all(parts):
        raise ScenarioError(f"override {item!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # a bare word: a string
    return parts, value


def _apply_override(tree: dict[str, Any], parts: list[str], value: Any) -> None:
    node = tree
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ScenarioError(f"override {'.'.join(parts)}: {part} is not a table")
        node = child
    node[parts[-1]] = value


def resolve(source: str | Path, overrides: dict[str, Any] | list[str] | None = None) -> Scenario:
    """Load a scenario by name or path, apply overrides, validate the whole tree.

    `overrides` is either a list of `dotted.key=value` strings or a dict of dotted keys to values.
    """
    label, text = _read_source(source)
    return from_tree(label, overridden(parse_toml(label, text), overrides))


def overridden(
    tree: dict[str, Any], overrides: dict[str, Any] | list[str] | None = None
) -> dict[str, Any]:
    """A copy of a scenario tree with the overrides (as `resolve` takes them) applied."""
    items: list[tuple[list[str], Any]] = []
    if isinstance(overrides, dict):
        items = [(k.split("."), v) for k, v in overrides.items() if v is not None]
    elif overrides:
        items = [parse_override(o) for o in overrides]
    tree = copy.deepcopy(tree)
    for parts, value in items:
        _apply_override(tree, parts, value)
    return tree


def from_tree(label: str, tree: dict[str, Any]) -> Scenario:
    if "geometry" not in tree:  # the default polyline has no waypoints: say what is missing
        raise ScenarioError(
            f"{label}: geometry: missing; a scenario needs a [geometry] table, e.g. kind = "
            '"straight" with start = [0.0, 0.0], end = [10.0, 0.0] and radius = 1.0'
        )
    if (where := _nonfinite(tree)) is not None:
        raise ScenarioError(f"{label}: {where[0]}: must be a finite number, not {where[1]!r}")
    try:
        return msgspec.convert(tree, Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{label}: {_describe(exc)}") from exc


def _nonfinite(tree: Any, path: str = "") -> tuple[str, float] | None:
    """The first NaN or infinite number in the tree, with its dotted field name (no field of a
    scenario takes one; a comparison with NaN is False, so range checks let it through)."""
    if isinstance(tree, float) and not math.isfinite(tree):
        return path or "value", tree
    items: Any = ()
    if isinstance(tree, dict):
        items = ((f"{path}.{k}" if path else str(k), v) for k, v in tree.items())
    elif isinstance(tree, (list, tuple)):
        items = ((f"{path}[{i}]", v) for i, v in enumerate(tree))
    for where, value in items:
        if (found := _nonfinite(value, where)) is not None:
            return found
    return None


def _describe(exc: msgspec.ValidationError) -> str:
    """msgspec says '... - at `$.planner.K`'; say 'planner.K: ...' instead."""
    text = str(exc)
    if " - at `$." in text:
        message, where = text.rsplit(" - at `$.", 1)
        return f"{where.rstrip('`')}: {message}"
    return text


def to_toml(scenario: Scenario) -> str:
    """The fully resolved scenario as TOML (what `swarm scenarios show` prints)."""
    return _dump_toml(msgspec.to_builtins(scenario))


def tree_to_toml(tree: dict[str, Any]) -> str:
    """A scenario tree as TOML, only the fields it sets (defaults stay the defaults)."""
    return _dump_toml(tree)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return msgspec.json.encode(value).decode()
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def _dump_toml(tree: dict[str, Any], prefix: str = "") -> str:
    """A small TOML writer for the resolved tree (scalars, arrays, tables, arrays of tables)."""
    lines: list[str] = []
    tables: list[tuple[str, dict[str, Any]]] = []
    arrays: list[tuple[str, list[dict[str, Any]]]] = []
    for key, value in tree.items():
        if value is None:
            continue
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            tables.append((name, value))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            arrays.append((name, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    out = "\n".join(lines)
    for name, table in tables:
        out += f"\n\n[{name}]\n" + _dump_toml(table, f"{name}.")
    for name, items in arrays:
        for item in items:
            out += f"\n\n[[{name}]]\n" + _dump_toml(item, f"{name}.")
    return out.strip("\n") + "\n" if not prefix else out.strip("\n")
