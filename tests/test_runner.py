"""How an agent treats a neighbour's APT: by its age, and whether its process is gone."""

from __future__ import annotations

import numpy as np

from agents.runner import AgentRunner
from swarm_runtime.config.agent import AgentConfig
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.convert import apt_to_msg, hull_to_msg
from swarm_runtime.geometry import HullConstraint
from swarm_runtime.messages import AgentState, AptMsg, HullMsg
from swarm_runtime.world import state_msg

CFG = PlannerConfig()
H_NS = round(CFG.h * 1e9)


def flying_apt(t0_ns: int) -> AptMsg:
    """Neighbour 1's APT made at t0_ns: flying +x at 1 m/s."""
    points = np.array([[CFG.h * k, 0.0, 1.0] for k in range(1, CFG.K + 1)])
    return apt_to_msg(1, points, t0_ns, CFG.h, t0_ns, 1)


def test_a_one_step_old_apt_is_cooperative_and_taken_as_announced() -> None:
    runner = AgentRunner(0, CFG, AgentConfig())
    m = flying_apt(0)
    apt = runner.neighbour_apt(1, m, H_NS)
    assert apt.cooperative
    np.testing.assert_array_equal(apt.points, np.asarray(m.points))


def test_a_neighbour_silent_past_the_deadline_is_held_where_it_brakes_to() -> None:
    runner = AgentRunner(0, CFG, AgentConfig(silent_after=0.6))
    apt = runner.neighbour_apt(1, flying_apt(0), 4 * H_NS)  # 0.8 s old
    assert not apt.cooperative
    assert np.ptp(apt.points[-5:, 0]) == 0.0  # held still at the end
    assert apt.points[-1, 0] < CFG.h * CFG.K  # short of where its plan went
    # it may also be alive and cut off: what it announced is kept for the pair's shared plane
    np.testing.assert_array_equal(apt.announced, np.asarray(flying_apt(0).points))


def test_a_gone_neighbour_is_non_cooperative_at_once() -> None:
    """Liveliness says its process left: no need to wait for the silence deadline."""
    runner = AgentRunner(0, CFG, AgentConfig())
    fresh = runner.neighbour_apt(1, flying_apt(0), H_NS, gone=False)
    gone = runner.neighbour_apt(1, flying_apt(0), H_NS, gone=True)
    silent = runner.neighbour_apt(1, flying_apt(0), 4 * H_NS)
    assert fresh.cooperative and not gone.cooperative
    np.testing.assert_array_equal(gone.points, silent.points)  # the same braking hold
    assert gone.announced is None and fresh.announced is None  # dead, or heard as announced


def test_without_delay_handling_every_apt_is_one_step_old_and_cooperative() -> None:
    runner = AgentRunner(0, CFG, AgentConfig(delay_handling=False))
    apt = runner.neighbour_apt(1, flying_apt(0), 4 * H_NS, gone=True)
    assert apt.cooperative
    assert apt.t0 == 3 * CFG.h


def test_the_simulation_names_an_agent_gone_from_the_tick_after_it_died() -> None:
    """As the lockstep world does: it sees the process leave during the tick it died at, and
    the next tick says so; a restarted agent is back when it is up again."""
    from swarm_runtime.config.scenario import resolve
    from tools.simulate import SwarmSimulation

    s = resolve(
        "square-swap-4",
        [
            'faults.events=[{at=2.0, process="agent-1", action="kill"}, '
            '{at=1.0, process="agent-2", action="restart", duration=1.0}]'
        ],
    )
    sim = SwarmSimulation(s)
    at = {t: sim.gone_at(round(t * 1e9)) for t in (0.8, 1.0, 1.2, 1.8, 2.0, 2.2, 5.0)}
    assert at[0.8] == at[1.0] == frozenset()
    assert at[1.2] == at[1.8] == {2}
    assert at[2.0] == frozenset()  # agent-2 is back, agent-1 dies during this tick
    assert at[2.2] == at[5.0] == {1}


def _box_hull(goal: tuple[float, float, float]) -> HullMsg:
    """A 10 m x 2 m box around the origin, the sub-goal at `goal`."""
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    h = HullConstraint(A=A, b=np.array([5.0, 5.0, 1.0, 1.0]), z_min=0.5, z_max=1.5,
                       subgoal=np.array(goal))  # fmt: skip
    return hull_to_msg(h, 0, 0, 1)


def _state(t_ns: int) -> AgentState:
    return state_msg(0, np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), t_ns, t_ns // H_NS + 1)


def test_an_agent_holds_until_it_has_heard_every_other_agent() -> None:
    """It announces braking plans (rung 0) while agent 2 is unheard, and moves once it has
    heard both neighbours (an APT from each, of any age)."""
    runner = AgentRunner(0, CFG, AgentConfig(start_wait=1.0), others=[0, 1, 2])
    hull = _box_hull((4.0, 0.0, 1.0))
    only_1 = {1: flying_apt(0)}
    rungs = [runner.step(k * H_NS, _state(k * H_NS), hull, only_1).plan.diag.rung for k in range(3)]
    assert rungs == [0, 0, 0]
    both = {1: flying_apt(0), 2: flying_apt(0)}
    assert runner.step(3 * H_NS, _state(3 * H_NS), hull, both).plan.diag.rung >= 1
    assert runner.step(4 * H_NS, _state(4 * H_NS), hull, only_1).plan.diag.rung >= 1  # for good


def test_the_hold_ends_after_start_wait_or_when_the_unheard_are_gone() -> None:
    hull = _box_hull((4.0, 0.0, 1.0))
    waited = AgentRunner(0, CFG, AgentConfig(start_wait=0.4), others=[0, 1])
    assert [waited.step(k * H_NS, _state(k * H_NS), hull, {}).plan.diag.rung
            for k in range(3)] == [0, 0, 1]  # fmt: skip
    dead = AgentRunner(0, CFG, AgentConfig(start_wait=1.0), others=[0, 1])
    dead.step(0, _state(0), hull, {})
    assert dead.step(H_NS, _state(H_NS), hull, {}, gone={1}).plan.diag.rung >= 1
    paper = AgentRunner(0, CFG, AgentConfig(delay_handling=False), others=[0, 1])
    paper.step(0, _state(0), hull, {})
    assert paper.step(H_NS, _state(H_NS), hull, {}).plan.diag.rung >= 1
