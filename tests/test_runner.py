"""How an agent treats a neighbour's APT: by its age, and whether its process is gone."""

from __future__ import annotations

import numpy as np

from agents.runner import AgentRunner
from swarm_runtime.config.agent import AgentConfig
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.messages import AptMsg, apt_to_msg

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


def test_a_gone_neighbour_is_non_cooperative_at_once() -> None:
    """Liveliness says its process left: no need to wait for the silence deadline."""
    runner = AgentRunner(0, CFG, AgentConfig())
    fresh = runner.neighbour_apt(1, flying_apt(0), H_NS, gone=False)
    gone = runner.neighbour_apt(1, flying_apt(0), H_NS, gone=True)
    silent = runner.neighbour_apt(1, flying_apt(0), 4 * H_NS)
    assert fresh.cooperative and not gone.cooperative
    np.testing.assert_array_equal(gone.points, silent.points)  # the same braking hold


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
