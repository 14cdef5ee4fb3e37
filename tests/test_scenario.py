"""Scenario files: every built-in resolves, layering works, bad input names the field."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from swarm_runtime.config import scenario as sc

EXPECTED = {
    "paper-static-10": 10,
    "paper-dynamic-12": 12,
    "hw-static-4": 4,
    "hw-dynamic-3": 3,
    "corridor-swap-2": 2,
    "square-swap-4": 4,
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
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_a_bad_file_exits_2_naming_the_file_and_the_field(tmp_path: Path, case: str) -> None:
    text, message = BAD_FILES[case]
    path = tmp_path / f"{case}.toml"
    path.write_text(text)
    out = subprocess.run(
        [sys.executable, "-m", "tools.cli", "simulate", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "400"},
    )
    assert out.returncode == 2, out.stderr
    assert out.stderr.startswith(f"error: {path}: "), out.stderr
    assert message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


def test_s_bend_and_arc_radii_are_a_start_end_profile() -> None:
    from tube_service.layout import build_tube

    g = sc.GeometrySpec(kind="s_bend", length=12.0, amplitude=2.0, radii=[1.2, 0.8])
    tube = build_tube(g, 0.4)
    assert tube.radii[0] == pytest.approx(1.2) and tube.radii[-1] == pytest.approx(0.8)
    g = sc.GeometrySpec(kind="straight", start=(0.0, 0.0), end=(8.0, 0.0), radii=[1.0, 0.7])
    assert build_tube(g, 0.4).radii[-1] == pytest.approx(0.7)


def test_a_one_point_obstacle_moves_by_velocity() -> None:
    tree = {"geometry": {"kind": "straight"}, "obstacles": [{"id": 0, "path": [[5.0, 3.0]]}]}
    tree["obstacles"][0]["velocity"] = [0.0, -0.4]
    assert sc.from_tree("x", tree).obstacles[0].velocity == (0.0, -0.4)
    tree["obstacles"][0]["speed"] = 0.4
    with pytest.raises(sc.ScenarioError, match="obstacles\\[0\\]: speed"):
        sc.from_tree("x", tree)
