"""Exit slots handed out in order of arrival (tube_service.exits) and where arrival is detected."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarm_runtime.config import scenario as scenarios
from swarm_runtime.config.tube import HullConfig, TubeConfig
from swarm_runtime.messages import AgentState
from swarm_runtime.world import World
from tools.simulate import simulate
from tube_service.core import TubeServiceCore
from tube_service.exits import ExitAssigner
from tube_service.hull import AgentTask, HullManager
from tube_service.layout import build_layout
from tube_service.runner import TubeRunner
from tube_service.tube import Tube

SCENARIOS = Path(__file__).parent / "scenarios"
TUBE = Tube.straight((0.0, 0.0), (10.0, 0.0), 1.0, (0.5, 1.5), 0.4)
LANES = (-0.55, 0.0, 0.55)


def _rows() -> dict[int, AgentTask]:
    """Two exit rows of three, the deep one at x = 9.5 (agents 0-2), the other at 9.0 (3-5)."""
    slots = [(9.5, y) for y in LANES] + [(9.0, y) for y in LANES]
    return {i: AgentTask(y, np.array([x, y, 1.0])) for i, (x, y) in enumerate(slots)}


def _at(x: float, y: float) -> np.ndarray:
    return np.array([x, y, 1.0])


def test_slots_ride_with_the_tube_when_it_bends_away() -> None:
    """The elastic tube shifts its end 0.4 m sideways (an obstacle stopped beside the exit): a
    slot fixed in the world would be 0.4 m nearer one wall, the outer one outside the tube;
    riding, every slot keeps its lateral offset and its row, and the holders get the new place."""
    exits = ExitAssigner(TUBE, _rows(), claim_distance=2.0, park_distance=0.3)
    pos = {i: _at(8.0, y) for i, y in enumerate(LANES)}
    exits.step(pos)
    held = dict(exits.holds)
    shifted = TUBE.with_centreline(TUBE.centreline + np.array([0.0, 0.4]), TUBE.version + 1)
    assert not shifted.contains(np.array([9.5, -0.55]))  # where the right slot was
    changed = exits.step(pos, shifted)
    assert set(changed) == set(held)  # every holder told
    for a, j in held.items():
        assert changed[a].exit_slot == pytest.approx([*(exits.slots[j][:2]), 1.0])
    for j, (x, y) in enumerate([(9.5, y) for y in LANES] + [(9.0, y) for y in LANES]):
        assert exits.slots[j][:2] == pytest.approx([x, y + 0.4], abs=1e-9)
        assert shifted.clearance(exits.slots[j][:2]) == pytest.approx(TUBE.clearance([x, y]))
    assert exits.step(pos, shifted) == {}  # nothing moved: nobody retasked


def test_agents_away_from_the_exit_keep_their_slots() -> None:
    exits = ExitAssigner(TUBE, _rows(), claim_distance=2.0, park_distance=0.3)
    assert exits.step({i: _at(3.0, y) for i, y in enumerate(LANES * 2)}) == {}
    assert exits.holds == {}


def test_the_agents_ahead_take_the_deep_row_in_lateral_order() -> None:
    """The back row's agents (3-5) got ahead: they take the far row, each its own side."""
    exits = ExitAssigner(TUBE, _rows(), claim_distance=2.0, park_distance=0.3)
    pos = {3: _at(7.6, 0.5), 4: _at(7.6, -0.5), 5: _at(7.6, 0.0)}  # reordered laterally too
    new = exits.step(pos)
    got = {a: tuple(t.exit_slot[:2]) for a, t in new.items()}
    assert got == {3: (9.5, 0.55), 4: (9.5, -0.55), 5: (9.5, 0.0)}
    assert new[4].lane == -0.55
    assert all(t.wait_s is None for t in new.values())  # the deep row is open
    # Then the others arrive behind them: the near row is what is left, and they wait short of
    # it (0.5 m) until the deep row is parked, so that nobody parks in front of someone still
    # to pass.
    behind = {0: _at(7.0, -0.5), 1: _at(7.0, 0.0), 2: _at(7.0, 0.5)}
    new = exits.step({**pos, **behind})
    assert {a: tuple(t.exit_slot[:2]) for a, t in new.items()} == {
        0: (9.0, -0.55),
        1: (9.0, 0.0),
        2: (9.0, 0.55),
    }
    assert {t.wait_s for t in new.values()} == {8.5}
    parked = {3: _at(9.5, 0.55), 4: _at(9.5, -0.55), 5: _at(9.45, 0.0)}
    new = exits.step({**parked, **behind})
    assert set(new) == {0, 1, 2} and all(t.wait_s is None for t in new.values())


def test_an_agent_overtaken_on_the_way_gives_its_deep_slot_up() -> None:
    exits = ExitAssigner(TUBE, _rows(), claim_distance=2.0, park_distance=0.3)
    exits.step({0: _at(7.5, 0.0)})
    assert tuple(exits.slots[exits.holds[0]][:2]) == (9.5, 0.0)
    pos = {0: _at(7.8, 0.0), 1: _at(7.75, 0.55), 2: _at(7.7, -0.55)}
    exits.step(pos)
    assert {exits._row[j] for j in exits.holds.values()} == {0}  # three agents, three deep slots
    # A fourth, further ahead than all of them: the last of the three moves to the near row.
    new = exits.step({**pos, 3: _at(8.4, 0.0)})
    assert exits._row[exits.holds[3]] == 0
    assert set(new) >= {2, 3} and new[2].exit_slot[0] == 9.0
    assert {a for a, j in exits.holds.items() if exits._row[j] == 0} == {0, 1, 3}


def test_a_parked_agent_keeps_its_slot_for_good() -> None:
    exits = ExitAssigner(TUBE, _rows(), claim_distance=2.0, park_distance=0.3)
    exits.step({0: _at(7.5, 0.0)})
    exits.step({0: _at(9.4, 0.05)})  # within park_distance of (9.5, 0)
    assert 0 in exits.parked
    # Pushed back out of it, with another agent nearer the slot: the slot stays 0's.
    new = exits.step({0: _at(8.8, 0.0), 1: _at(9.3, 0.0)})
    assert 0 not in new and tuple(exits.slots[exits.holds[0]][:2]) == (9.5, 0.0)
    assert tuple(new[1].exit_slot[:2]) != (9.5, 0.0)


def test_an_agent_that_reaches_its_slot_while_told_to_wait_parks_and_is_released() -> None:
    """paper-static-10, seed 1: an agent given a near-row slot with a wait was already at the
    slot; it parked there, the wait stayed on its task and pulled it back out for good."""
    exits = ExitAssigner(TUBE, _rows(), claim_distance=2.0, park_distance=0.3)
    near = exits.step({0: _at(8.95, 0.0)})  # deep row free: the near row waits
    assert near[0].exit_slot[0] == 9.5 and near[0].wait_s is None
    ahead = {1: _at(9.3, 0.0), 2: _at(9.3, 0.55), 3: _at(9.3, -0.55)}
    new = exits.step({0: _at(8.95, 0.0), **ahead})
    assert tuple(new[0].exit_slot[:2]) == (9.0, 0.0) and new[0].wait_s == 8.5
    new = exits.step({0: _at(9.0, 0.05), **ahead})  # it is at its slot already
    assert 0 in exits.parked
    assert new[0].wait_s is None and tuple(new[0].exit_slot[:2]) == (9.0, 0.0)
    assert 0 not in exits.step({0: _at(9.0, 0.05), **ahead})  # told once


def _parked(exits: ExitAssigner, holds: dict[int, int], parked: set[int]) -> None:
    """A state a flight reached: who holds which slot, who has parked."""
    exits.holds, exits.parked = dict(holds), set(parked)
    exits._waits = dict.fromkeys(holds)


def test_a_parked_agent_moves_up_into_the_hole_beside_it() -> None:
    """gen-bottleneck-155 (30 agents, 0.7 m neck): agent 16 parked in a near-row slot while a
    deep-row slot beside it was still free; that slot's holder, boxed in behind it, stopped
    0.92 m short, and the twelve agents behind waited for the row for good. The parked agent,
    nearer the hole than its holder, takes it; the holder gets the slot it left."""
    exits = ExitAssigner(TUBE, _rows(), claim_distance=2.0, park_distance=0.3)
    _parked(exits, {0: 0, 2: 2, 3: 4, 4: 1}, {0, 2, 3})  # slot 1 = (9.5, 0), slot 4 = (9.0, 0)
    pos = {0: _at(9.5, -0.55), 2: _at(9.5, 0.55), 3: _at(9.0, 0.02), 4: _at(8.6, 0.3)}
    new = exits.step(pos)
    assert exits.holds[3] == 1 and 3 in exits.parked
    assert tuple(new[3].exit_slot[:2]) == (9.5, 0.0) and new[3].wait_s is None
    assert exits._row[exits.holds[4]] == 1 and new[4].exit_slot[0] == 9.0
    assert len(set(exits.holds.values())) == len(exits.holds)  # one slot each
    # The deep row full, nobody moves up again.
    assert 3 not in exits.step({**pos, 3: _at(9.5, 0.0)})


def test_nobody_moves_up_past_a_nearer_holder_or_a_row() -> None:
    exits = ExitAssigner(TUBE, _rows(), claim_distance=2.0, park_distance=0.3)
    # The deep row's holders are all nearer their slots than parked agent 3 is.
    _parked(exits, {3: 4, 5: 0, 6: 1, 7: 2}, {3})
    pos = {3: _at(9.0, 0.0), 5: _at(9.2, -0.5), 6: _at(9.3, 0.0), 7: _at(9.2, 0.5)}
    assert 3 not in exits.step(pos) and exits.holds[3] == 4
    # Three rows: an agent parked two rows back does not cross the parked row between.
    tube = Tube.straight((0.0, 0.0), (10.0, 0.0), 1.0, (0.5, 1.5), 0.4)
    slots = [(9.5, 0.0), (9.0, 0.0), (8.5, 0.0)]
    tasks = {i: AgentTask(0.0, np.array([x, y, 1.0])) for i, (x, y) in enumerate(slots)}
    exits = ExitAssigner(tube, tasks, claim_distance=2.0, park_distance=0.3)
    _parked(exits, {1: 1, 2: 2}, {2})  # the deep slot is free, the middle one nearly taken
    new = exits.step({1: _at(8.65, 0.3), 2: _at(8.5, 0.0)})
    assert exits.holds[2] == 2 and 2 not in new


def _low(x: float, y: float) -> np.ndarray:
    return np.array([x, y, 0.7])  # hw-dynamic-3 flies at 0.6-0.8 m


def _hw_dynamic_3() -> tuple[ExitAssigner, dict[int, np.ndarray]]:
    """hw-dynamic-3's exit as a wall-clock flight beside two busy processes left it (0 of 3
    arrived in 90 s): agent 0 overshot its deep-row slot's row on the wrong side and stands
    0.22 m from agent 2's slot, in the tube's corner; agent 2, parked 0.22 m short of that
    slot, can come no nearer (it keeps 0.4 m from agent 0) and stands in agent 0's way down
    to its own slot; agent 1 waits short of the row behind them."""
    layout = build_layout(scenarios.resolve("hw-dynamic-3"))
    exits = ExitAssigner(layout.tube, layout.tasks, claim_distance=3.0, park_distance=0.3)
    slot = {tuple(np.round(exits.slots[j][:2], 2)): j for j in range(len(exits.slots))}
    _parked(exits, {0: slot[(3.35, 1.65)], 2: slot[(3.35, 2.15)], 1: slot[(2.85, 1.65)]}, {2})
    exits._waits[1] = float(exits._s[slot[(2.85, 1.65)]]) - exits.wait_standoff
    return exits, {0: _low(3.54, 2.26), 1: _low(2.34, 1.73), 2: _low(3.16, 2.03)}


def test_two_agents_in_each_others_way_swap_slots() -> None:
    exits, pos = _hw_dynamic_3()
    deep_low, deep_high = exits.holds[0], exits.holds[2]
    new = exits.step(pos)
    # Agent 0 takes the slot it stands on and has parked there; agent 2 takes the one it is
    # nearer to, and its way there is clear.
    assert exits.holds[0] == deep_high and 0 in exits.parked and new[0].wait_s is None
    assert exits.holds[2] == deep_low and 2 not in exits.parked and new[2].wait_s is None
    assert not exits._in_way(pos[0], pos[2], deep_low)
    assert exits.holds[1] not in (deep_low, deep_high)  # the row behind still waits
    assert len(set(exits.holds.values())) == 3
    # Nothing swaps them back, while they stand there or as agent 2 moves off.
    assert {0, 2}.isdisjoint(exits.step(pos))
    assert {0, 2}.isdisjoint(exits.step({**pos, 2: _low(3.22, 1.85)}))
    assert exits.holds[0] == deep_high and exits.holds[2] == deep_low


def test_agents_swap_only_when_one_stands_in_the_others_way() -> None:
    # Agent 2 parked up and back (0.26 m from its slot): agent 0's way down to its own slot
    # passes 0.4 m off, so agent 0 gets there and agent 2 follows into its slot; no change.
    exits, pos = _hw_dynamic_3()
    before = dict(exits.holds)
    assert exits.step({**pos, 2: _low(3.1, 2.22)}) == {} and exits.holds == before
    # Agent 0 back from the slot it stood on (0.35 m): no swap; but agent 2, parked, stands in
    # agent 0's way down to its own slot, so the row is assigned afresh (_make_way): each takes
    # the slot it is nearer to.
    exits, pos = _hw_dynamic_3()
    assert set(exits.step({**pos, 0: _low(3.6, 2.35)})) == {0, 2}
    assert exits.holds[0] == before[2] and exits.holds[2] == before[0]
    # Agent 2 further from agent 0's slot than agent 0 is: no swap either.
    exits, pos = _hw_dynamic_3()
    exits.holds[2], exits.holds[0] = exits.holds[0], exits.holds[2]
    assert 0 not in exits.step(pos)


def _bottleneck_1() -> tuple[ExitAssigner, dict[int, np.ndarray]]:
    """The generated gen-bottleneck-1's exit as its flight left it (2 of 9 arrived): agents 3
    and 0 parked at the deep row's slots 0 and 1; agent 1, holding slot 2 at the row's far
    end, overshot past the row and stands below and between them, its straight way to slot 2
    through agent 0; the six agents behind wait for the row for good."""
    layout = build_layout(scenarios.resolve(SCENARIOS / "gen-bottleneck-1.toml"))
    exits = ExitAssigner(layout.tube, layout.tasks, claim_distance=3.0, park_distance=0.3)
    _parked(exits, {3: 0, 0: 1, 1: 2}, {3, 0})
    return exits, {3: _at(9.71, -10.16), 0: _at(10.41, -10.22), 1: _at(10.03, -10.47)}


def test_a_parked_agent_in_the_way_of_its_rows_last_slot_makes_way() -> None:
    exits, pos = _bottleneck_1()
    assert exits._in_way(pos[0], pos[1], 2)
    new = exits.step(pos)
    # The row is assigned afresh: agent 1 the slot beside it, agent 0 the far one, each on its
    # own side; neither way runs through another agent; agent 3 keeps its slot, parked.
    assert exits.holds[1] == 1 and exits.holds[0] == 2 and set(new) == {0, 1}
    assert not exits._in_way(pos[1], pos[0], 2)  # agent 0 moves off its old slot freely
    assert exits.holds[3] == 0 and 3 in exits.parked
    # As they move on, the assignment stays.
    halfway = {**pos, 0: _at(10.68, -10.2), 1: _at(10.2, -10.35)}
    assert {0, 1}.isdisjoint(exits.step(halfway))
    assert exits.holds[1] == 1 and exits.holds[0] == 2


def test_a_parked_agent_nobody_needs_to_pass_stays_parked() -> None:
    # Agent 1 on its own side of the row, beyond agent 0: its way is clear, nothing changes.
    exits, pos = _bottleneck_1()
    assert exits.step({**pos, 1: _at(10.75, -9.9)}) == {}
    assert exits.holds == {3: 0, 0: 1, 1: 2} and exits.parked == {3, 0}


def test_fixed_exits_never_change_and_hulls_name_the_slot() -> None:
    tasks = _rows()
    for mode, moved in (("fixed", False), ("by_arrival", True)):
        cfg = TubeConfig(exits=mode, exit_claim_distance=2.0)
        runner = TubeRunner(TubeServiceCore(TUBE, tasks, cfg))
        states = {
            i: AgentState(stamp_ns=0, seq=1, agent_id=i, p=(8.5, y, 1.0), vel=(0.0, 0.0, 0.0))
            for i, y in zip((3, 4, 5), LANES, strict=True)
        }
        out = runner.step(0, 0.2, states, [])
        slots = {i: tuple(out.hulls[i].exit_slot or ()) for i in states}
        own = {i: tuple(tasks[i].exit_slot) for i in states}
        assert (slots != own) == moved


def test_world_arrives_at_the_slot_it_was_given() -> None:
    world = World(
        initial={0: np.array([9.0, 0.0, 1.0, 0.0, 0.0, 0.0])},
        exit_slots={0: np.array([9.5, 0.0, 1.0])},
    )
    assert world.step(0.2).arrived == frozenset()
    world.set_exit(0, np.array([np.nan, 0.0, 1.0]))  # refused
    world.set_exit(7, np.array([9.0, 0.0, 1.0]))  # no such agent
    assert world.step(0.2).arrived == frozenset()
    world.set_exit(0, (9.0, 0.0, 1.0))
    assert world.step(0.2).arrived == frozenset({0})


def test_a_retasked_manager_aims_at_its_new_nearer_slot_and_stops_there() -> None:
    cfg = HullConfig()
    mgr = HullManager(0, AgentTask(0.0, np.array([9.5, 0.0, 1.0])), cfg)
    mgr.update(0.0, _at(8.0, 0.0), TUBE, False)
    mgr.retask(AgentTask(0.55, np.array([8.5, 0.55, 1.0])))
    hull, trigger = mgr.update(0.2, _at(8.1, 0.0), TUBE, False)
    assert trigger == "task" and hull.is_final
    np.testing.assert_array_equal(hull.subgoal, [8.5, 0.55, 1.0])


def test_a_waiting_agent_holds_short_of_its_row() -> None:
    cfg = HullConfig()
    slot = np.array([9.0, 0.0, 1.0])
    mgr = HullManager(0, AgentTask(0.0, slot, wait_s=8.5), cfg)
    for k in range(60):
        hull, _ = mgr.update(0.2 * k, _at(min(0.2 * k, 8.5), 0.0), TUBE, False)
        assert TUBE.project(hull.subgoal[:2]) <= 8.5 + 1e-9 and not hull.is_final
        assert hull.waiting == (TUBE.project(hull.subgoal[:2]) >= 8.5 - 1e-9)  # the hull says so
    assert hull.waiting
    mgr.retask(AgentTask(0.0, slot))  # released
    hull, trigger = mgr.update(12.0, _at(8.5, 0.0), TUBE, False)
    assert trigger == "task" and hull.is_final and np.array_equal(hull.subgoal, slot)


def test_subgoals_never_pass_the_agents_slot() -> None:
    cfg = HullConfig()
    slot = np.array([6.0, 0.3, 1.0])
    mgr = HullManager(0, AgentTask(0.3, slot), cfg)
    for k in range(40):
        hull, _ = mgr.update(0.2 * k, _at(min(0.2 * k, 6.0), 0.3), TUBE, False)
        assert TUBE.project(hull.subgoal[:2]) <= 6.0 + 1e-9
    assert hull.is_final and np.array_equal(hull.subgoal, slot)


@pytest.mark.slow
def test_a_reordered_swarm_still_all_arrives() -> None:
    """paper-dynamic-12, seed 3: the obstacles reorder the swarm; by arrival all twelve park,
    each in a slot of its own. (Whether fixed slots box one in depends on the flight; the unit
    tests above check the by-arrival rules themselves.)"""
    s = scenarios.resolve("paper-dynamic-12", ["run.seed=3"])
    m = simulate(s).metrics
    assert m.arrived == m.agents == 12 and m.collisions == 0 and m.tube_violations == 0
    layout = build_layout(s)
    assert len({tuple(t.exit_slot) for t in layout.tasks.values()}) == 12
