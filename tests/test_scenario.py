"""Scenario files: every built-in resolves, layering works, bad input names the field."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from swarm_runtime.config import scenario as sc
from tube_service.tube import Tube

EXPECTED = {
    "paper-static-10": 10,
    "paper-dynamic-12": 12,
    "hw-static-4": 4,
    "hw-dynamic-3": 3,
    "corridor-swap-2": 2,
    "square-swap-4": 4,
    "square-swap-8": 8,
    "swap-ends-16": 16,
    "head-on-corridor-12": 12,
}


def test_builtins_are_listed_and_resolve() -> None:
    assert set(EXPECTED) <= set(sc.builtin_names())
    for name, agents in EXPECTED.items():
        s = sc.resolve(name)
        assert s.name == name
        assert s.swarm.agents == agents


def test_every_builtin_says_how_it_was_reconstructed() -> None:
    for name in EXPECTED:
        first = sc.builtin_text(name).splitlines()[0]
        assert first.startswith("#"), f"{name} has no leading comment"


def test_layers_defaults_then_file_then_overrides() -> None:
    s = sc.resolve("hw-static-4")
    assert s.planner.h == 0.5  # from the file
    assert s.planner.K == 15  # built-in default
    s = sc.resolve("hw-static-4", ["planner.K=20", "planner.activation=always"])
    assert s.planner.K == 20 and s.planner.activation == "always"
    s = sc.resolve("hw-static-4", {"run.seed": 7, "swarm.agents": None})
    assert s.run.seed == 7 and s.swarm.agents == 4


def test_resolved_toml_round_trips(tmp_path: Path) -> None:
    for name in EXPECTED:
        s = sc.resolve(name, ["run.seed=3"])
        path = tmp_path / f"{name}.toml"
        path.write_text(sc.to_toml(s))
        assert sc.resolve(path) == s


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("planner.K=x", "planner.K"),
        ("planner.nope=1", "nope"),
        ("swarm.agents=0", "swarm"),
        ("geometry.z_max=0.0", "geometry"),
        ("planner.activation=sometimes", "planner.activation"),
        ("run.duration=-1", "run"),
    ],
)
def test_bad_values_name_the_field(override: str, field: str) -> None:
    with pytest.raises(sc.ScenarioError) as err:
        sc.resolve("corridor-swap-2", [override])
    assert field in str(err.value)


def test_bad_files_give_one_clear_error(tmp_path: Path) -> None:
    broken = tmp_path / "broken.toml"
    broken.write_text("[planner\nK = 3")
    with pytest.raises(sc.ScenarioError, match="not valid TOML"):
        sc.resolve(broken)
    with pytest.raises(sc.ScenarioError, match="does not exist"):
        sc.resolve(tmp_path / "missing.toml")
    with pytest.raises(sc.ScenarioError, match="unknown scenario"):
        sc.resolve("no-such-scenario")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(sc.ScenarioError):
        sc.resolve(binary)


def test_override_syntax_is_checked() -> None:
    with pytest.raises(sc.ScenarioError, match="KEY=VALUE"):
        sc.resolve("corridor-swap-2", ["planner.K"])
    with pytest.raises(sc.ScenarioError, match="not a table"):
        sc.resolve("corridor-swap-2", ["geometry.kind.x=1"])


def test_agent_overrides_are_validated() -> None:
    with pytest.raises(sc.ScenarioError, match="ids must be in"):
        sc.resolve("corridor-swap-2", ["swarm.agents=1"])


def test_r_safe_set_or_derived() -> None:
    assert sc.resolve("corridor-swap-2").planner.r_safe == 0.4
    derived = sc.resolve("corridor-swap-2", ['planner.r_min_prime="derived"']).planner
    assert derived.r_safe == pytest.approx(0.2 + 2 * 0.09, abs=1e-4)  # 3 sigma at delta 0.0027
    with pytest.raises(sc.ScenarioError, match="r_min_prime"):
        sc.resolve("corridor-swap-2", ["planner.r_min_prime=nan"])


# --- bad files through the CLI: exit 2 and one message naming the file and the field ----------

STRAIGHT = '[geometry]\nkind = "straight"\nstart = [0.0, 0.0]\nend = [10.0, 0.0]\n'
BAD_FILES = {
    # rich markup must not eat the brackets of a table's name
    "ids": (STRAIGHT + "[swarm]\nagents = 2\n[[agents]]\nid = 5\n", "[[agents]] ids must be in"),
    "exit-outside": (
        STRAIGHT + "[swarm]\nagents = 2\n[[agents]]\nid = 1\nexit = [30.0, 0.0, 1.0]\n",
        "agents[1].exit: [30.0, 0.0, 1.0] is outside the tube",
    ),
    "s-bend-radii": (
        '[geometry]\nkind = "s_bend"\nradii = [1.0, 0.8, 1.0]\n',
        'geometry: radii with kind = "s_bend" takes two values',
    ),
    "speed-one-point": (
        STRAIGHT + "[[obstacles]]\nid = 0\npath = [[5.0, 3.0]]\nspeed = 0.4\n",
        "obstacles[0]: speed moves an obstacle along a path of two or more points",
    ),
    "no-geometry": ("[swarm]\nagents = 2\n", "geometry: missing; a scenario needs a [geometry]"),
    "segments-fold": (
        '[geometry]\nkind = "segments"\n[[geometry.segments]]\nkind = "line"\nlength = 3.0\n'
        '[[geometry.segments]]\nkind = "arc"\nradius = 0.8\nangle = 90.0\n',
        "geometry.segments[1]: arc radius 0.8 m is not larger than the tube's effective radius",
    ),
    "corner-radius-fit": (
        "[geometry]\nwaypoints = [[0.0, 0.0], [5.0, 0.0], [5.0, 3.0], [10.0, 3.0]]\n"
        "corner_radius = 4.0\n",
        "corner_radius 4 m does not fit the corner at waypoint 1",
    ),
}


# every file through `simulate`; one through the commands that read a scenario otherwise
COMMANDS = [(case, ["simulate"]) for case in sorted(BAD_FILES)]
COMMANDS += [("ids", ["launch"]), ("ids", ["scenarios", "show"])]


@pytest.mark.parametrize(("case", "command"), COMMANDS)
def test_a_bad_file_exits_2_naming_the_file_and_the_field(
    tmp_path: Path, case: str, command: list[str]
) -> None:
    text, message = BAD_FILES[case]
    path = tmp_path / f"[{case}].toml"  # brackets in the path are printed as written too
    path.write_text(text)
    out = subprocess.run(
        [sys.executable, "-m", "tools.cli", *command, str(path)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "400"},
    )
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: "), out.stderr
    assert message in lines[0], out.stderr
    assert not (tmp_path / "runs").exists()  # nothing half-started


def test_s_bend_and_arc_radii_are_a_start_end_profile() -> None:
    from tube_service.layout import build_tube

    g = sc.GeometrySpec(kind="s_bend", length=12.0, amplitude=2.0, radii=[1.2, 0.8])
    tube = build_tube(g, 0.4)
    assert tube.radii[0] == pytest.approx(1.2) and tube.radii[-1] == pytest.approx(0.8)
    g = sc.GeometrySpec(kind="straight", start=(0.0, 0.0), end=(8.0, 0.0), radii=[1.0, 0.7])
    assert build_tube(g, 0.4).radii[-1] == pytest.approx(0.7)


def test_s_bend_heading_turns_it_about_its_start() -> None:
    from tube_service.layout import build_tube

    g = sc.GeometrySpec(
        kind="s_bend", start=(1.0, 1.0), length=12.0, amplitude=2.0, heading=math.pi / 2
    )
    tube = build_tube(g, 0.4)
    assert tube.centreline[-1] == pytest.approx([1.0 - 2.0, 1.0 + 12.0], abs=1e-9)
    assert tube.tangents[0] == pytest.approx([0.0, 1.0], abs=0.02)  # the first chord rises


def test_a_one_point_obstacle_moves_by_velocity() -> None:
    tree = {"geometry": {"kind": "straight"}, "obstacles": [{"id": 0, "path": [[5.0, 3.0]]}]}
    tree["obstacles"][0]["velocity"] = [0.0, -0.4]
    assert sc.from_tree("x", tree).obstacles[0].velocity == (0.0, -0.4)
    tree["obstacles"][0]["speed"] = 0.4
    with pytest.raises(sc.ScenarioError, match="obstacles\\[0\\]: speed"):
        sc.from_tree("x", tree)


# --- geometry a user can write: lines and arcs, corner radius, exits past the end -------------

S_BEND = Path(__file__).parent / "scenarios" / "segments-s-bend.toml"


def _circumradii(points: np.ndarray) -> np.ndarray:
    """Radius of the circle through every three consecutive points (inf on a straight)."""
    a, b, c = points[:-2], points[1:-1], points[2:]
    ab, bc, ca = (np.linalg.norm(u - v, axis=1) for u, v in ((b, a), (c, b), (a, c)))
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    with np.errstate(divide="ignore"):
        return ab * bc * ca / (2.0 * cross)


def _segments(*segments: dict[str, object], **geometry: object) -> sc.GeometrySpec:
    tree = {"geometry": {"kind": "segments", "segments": list(segments), **geometry}}
    return sc.from_tree("test", tree).geometry


def test_segments_build_lines_and_arcs_end_to_end() -> None:
    from tube_service.layout import build_tube

    g = _segments(
        {"kind": "line", "length": 4.0},
        {"kind": "arc", "radius": 3.0, "angle": 60.0},
        {"kind": "arc", "radius": 3.0, "angle": -60.0},
        {"kind": "line", "length": 4.0},
        start=[1.0, 2.0],
    )
    tube = build_tube(g, 0.4)
    arc = 3.0 * math.pi / 3.0
    # Arcs are sampled by chords at most `spacing` apart: 1e-3 of their length covers the gap.
    assert tube.length == pytest.approx(8.0 + 2.0 * arc, rel=1e-3)
    shift = 2.0 * 3.0 * (1.0 - math.cos(math.pi / 3.0))  # lateral offset of the S
    ahead = 8.0 + 2.0 * 3.0 * math.sin(math.pi / 3.0)
    assert tube.centreline[-1] == pytest.approx([1.0 + ahead, 2.0 + shift], abs=1e-9)
    assert tube.tangents[-1] == pytest.approx([1.0, 0.0], abs=1e-9)
    s = tube.cum_length
    on_arc = (s > 4.0 + 0.3) & (s < 4.0 + 2.0 * arc - 0.3) & (np.abs(s - 4.0 - arc) > 0.3)
    assert _circumradii(tube.centreline)[on_arc[1:-1]] == pytest.approx(3.0, rel=1e-9)
    chords = np.diff(tube.centreline, axis=0)
    turns = np.abs(np.diff(np.unwrap(np.arctan2(chords[:, 1], chords[:, 0]))))
    assert turns.max() <= g.spacing / 3.0 + 1e-9  # no kink at the joints: tangent-continuous


def test_segments_tube_radius_is_linear_between_segment_ends() -> None:
    from tube_service.layout import build_tube

    g = _segments(
        {"kind": "line", "length": 4.0, "tube_radius": 0.8},
        {"kind": "arc", "radius": 5.0, "angle": -90.0},  # keeps 0.8
        {"kind": "line", "length": 2.0, "tube_radius": 1.2},
        radius=1.2,
        heading=math.pi / 2.0,
    )
    tube = build_tube(g, 0.4)
    assert tube.tangents[0] == pytest.approx([0.0, 1.0], abs=1e-12)
    s = tube.cum_length
    expected = np.interp(s, [0.0, 4.0, s[-1] - 2.0, s[-1]], [1.2, 0.8, 0.8, 1.2])
    assert tube.radii == pytest.approx(expected, abs=1e-3)
    assert tube.tangents[-1] == pytest.approx([1.0, 0.0], abs=1e-9)  # turned right by 90 deg


@pytest.mark.parametrize(
    ("segments", "message"),
    [
        ([], 'kind = "segments" needs at least one [[geometry.segments]]'),
        ([{"kind": "line", "length": 0.0}], "geometry.segments[0]: a line needs length"),
        ([{"kind": "line", "length": 1.0, "angle": 30.0}], "geometry.segments[0]: a line takes"),
        (
            [{"kind": "line", "length": 1.0}, {"kind": "arc", "radius": 3.0}],
            "geometry.segments[1]: an arc needs angle",
        ),
        ([{"kind": "arc", "radius": 0.0, "angle": 30.0}], "geometry.segments[0]: an arc needs"),
        (
            [{"kind": "arc", "radius": 2.0, "angle": 30.0, "length": 1.0}],
            "geometry.segments[0]: an arc's length is radius x angle",
        ),
        (
            [{"kind": "line", "length": 1.0, "tube_radius": -1.0}],
            "geometry.segments[0].tube_radius: Expected `float` > 0.0",
        ),
        ([{"kind": "spiral", "length": 1.0}], "geometry.segments[0].kind"),
    ],
)
def test_bad_segments_name_the_segment(segments: list[dict[str, object]], message: str) -> None:
    with pytest.raises(sc.ScenarioError) as err:
        _segments(*segments)
    assert message in str(err.value)


def test_an_arc_tighter_than_the_tube_is_an_error_naming_the_segment() -> None:
    from tube_service.layout import build_tube

    # Tube radius 1.5 at the arc's end: effective 1.3 m, against an arc of 1.2 m.
    g = _segments(
        {"kind": "line", "length": 2.0},
        {"kind": "arc", "radius": 1.2, "angle": 45.0, "tube_radius": 1.5},
    )
    with pytest.raises(sc.ScenarioError, match=r"geometry\.segments\[1\]: arc radius 1\.2 m"):
        build_tube(g, 0.4)
    build_tube(msgspec.structs.replace(g, radius=1.3, segments=g.segments[:1]), 0.4)


def test_kind_specific_fields_with_another_kind_are_errors() -> None:
    line = {"kind": "line", "length": 1.0}
    cases = [
        ({"waypoints": [[0.0, 0.0], [1.0, 0.0]], "segments": [line]}, "read only with kind"),
        ({"kind": "straight", "corner_radius": 1.0}, 'corners of kind = "polyline"'),
        ({"kind": "segments", "segments": [line], "radii": [1.0, 1.0]}, "radii does not apply"),
    ]
    for geometry, message in cases:
        with pytest.raises(sc.ScenarioError, match="geometry: .*" + message):
            sc.from_tree("test", {"geometry": geometry})
    bad_radius = {"waypoints": [[0.0, 0.0], [1.0, 0.0]], "corner_radius": -1.0}
    with pytest.raises(sc.ScenarioError, match=r"geometry\.corner_radius: Expected `float` > 0"):
        sc.from_tree("test", {"geometry": bad_radius})


CORNERS = [(0.0, 0.0), (5.0, 0.0), (5.0, 5.0), (10.0, 7.0)]  # a left and a right turn


def test_corner_radius_is_the_fillet_radius_at_every_corner() -> None:
    from tube_service.layout import build_tube

    for radius in (1.0, 2.0, 2.4):
        g = sc.GeometrySpec(kind="polyline", waypoints=CORNERS, corner_radius=radius)
        tube = build_tube(g, 0.4)
        curved = _circumradii(tube.centreline)
        curved = curved[curved < 1e3]  # the fillets' points (straights give inf or huge)
        # Points at the ends of a fillet sit on a straight too: the inner ones are on the circle.
        assert np.median(curved) == pytest.approx(radius, rel=1e-9)
        assert np.sum(np.isclose(curved, radius, rtol=1e-9)) >= len(curved) - 4


def test_corner_radius_unset_keeps_the_default_rounding() -> None:
    from tube_service.layout import build_tube

    g = sc.GeometrySpec(kind="polyline", waypoints=CORNERS)
    default = Tube.polyline(np.array(CORNERS), 1.0, (0.9, 1.1), 0.4)
    assert np.array_equal(build_tube(g, 0.4).centreline, default.centreline)
    curved = _circumradii(default.centreline)
    assert np.median(curved[curved < 1e3]) == pytest.approx(1.5 * 0.8)  # 1.5 x effective


def test_a_corner_radius_that_does_not_fit_names_the_corner_and_what_fits() -> None:
    from tube_service.layout import build_tube

    # Corner 1 turns 90 deg and may take half of the 5 m leg after it: R x tan(45 deg) <= 2.5 m.
    g = sc.GeometrySpec(kind="polyline", waypoints=CORNERS, corner_radius=3.0)
    with pytest.raises(
        sc.ScenarioError, match=r"waypoint 1 .* largest radius that fits there is 2\.50"
    ):
        build_tube(g, 0.4)
    g = msgspec.structs.replace(g, corner_radius=0.7)  # effective radius 0.8 m: it would fold
    with pytest.raises(sc.ScenarioError) as err:
        build_tube(g, 0.4)
    assert "corner_radius 0.7 m at waypoint 1" in str(err.value)
    assert "effective radius there (0.80 m" in str(err.value)
    assert "the largest that fits there is 2.50 m" in str(err.value)


def test_exit_beyond_places_the_exit_rows_past_the_end_in_a_straight_stretch() -> None:
    from tube_service.layout import build_layout

    base = {"geometry": {"kind": "straight", "end": [10.0, 0.0]}, "swarm": {"agents": 5}}
    inside = build_layout(sc.from_tree("t", base))
    tree = {**base, "swarm": {"agents": 5, "exit_beyond": 1.0}}
    layout = build_layout(sc.from_tree("t", tree))
    # 3 slots per row at 0.55 m (effective radius 0.8 m): 2 rows, the nearer 1 m past the end,
    # the deeper `spacing` beyond it, `exit_margin` before the stretch's end.
    assert layout.tube.length == pytest.approx(10.0 + 1.0 + 0.55 + 0.3)
    xs = sorted({round(float(t.exit_slot[0]), 9) for t in layout.tasks.values()})
    assert xs == pytest.approx([11.0, 11.55])
    assert all(layout.tube.contains(t.exit_slot) for t in layout.tasks.values())
    assert np.array_equal(layout.tube.centreline[: inside.tube.n], inside.tube.centreline)
    assert [s.tolist() for s in layout.starts.values()] == [
        s.tolist() for s in inside.starts.values()
    ]


def test_exit_beyond_follows_the_final_direction_of_a_curved_tube() -> None:
    from tube_service.layout import build_layout, build_tube

    tree = sc.parse_toml("t", S_BEND.read_text())
    tree["geometry"]["segments"][3] = {"kind": "arc", "radius": 4.0, "angle": 90.0}
    tree["swarm"]["exit_beyond"] = 2.0
    s = sc.from_tree("t", tree)
    end = build_tube(s.geometry, s.planner.r_safe)
    layout = build_layout(s)
    # The tube's final direction is its last chord: +y after the last left turn, to within half
    # the angle one chord of at most `spacing` subtends on the 4 m arc.
    along = end.tangents[-1]
    assert along == pytest.approx([0.0, 1.0], abs=0.25 / 4.0 / 2.0)
    past = [float((t.exit_slot[:2] - end.centreline[-1]) @ along) for t in layout.tasks.values()]
    assert min(past) == pytest.approx(2.0)
    assert max(past) == pytest.approx(2.0 + 3 * 0.55)  # 12 agents: 4 rows of 3
    assert len(layout.tasks) == 12 and all(
        layout.tube.contains(t.exit_slot) for t in layout.tasks.values()
    )


def test_the_segments_example_resolves_and_round_trips(tmp_path: Path) -> None:
    from tube_service.layout import build_layout

    s = sc.resolve(S_BEND)
    assert s.geometry.kind == "segments" and len(s.geometry.segments) == 4
    assert s.swarm.agents == 12
    assert len(build_layout(s).starts) == 12
    path = tmp_path / "again.toml"
    path.write_text(sc.to_toml(s))
    assert sc.resolve(path) == s


def test_messages_anywhere_on_a_segments_tube_are_plausible() -> None:
    """The receivers' plausibility box (swarm_runtime.validate) holds the whole centreline."""
    from swarm_runtime.validate import Context
    from tube_service.layout import build_tube

    s = sc.from_tree(
        "t",
        {
            "geometry": {
                "kind": "segments",
                "start": [5.0, -3.0],
                "segments": [
                    {"kind": "line", "length": 150.0},
                    {"kind": "arc", "radius": 20.0, "angle": -180.0},
                    {"kind": "line", "length": 150.0},
                ],
            }
        },
    )
    points = build_tube(s.geometry, s.planner.r_safe).centreline
    ctx = Context.from_scenario(s)
    assert np.all(points >= np.array(ctx.lo[:2])) and np.all(points <= np.array(ctx.hi[:2]))
