"""Scenario files: every built-in resolves, layering works, bad input names the field."""

from __future__ import annotations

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
