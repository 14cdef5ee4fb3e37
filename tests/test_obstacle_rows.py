"""Moving obstacles in the plan: each hull names the obstacles near its agent and where they will
be (HullMsg.obstacles), and the planner keeps their disc plus r'/2 at every step of its plan.

The hull alone (tube_service.hull_cuts.clear_of) keeps an agent out of where an obstacle will be
only while the agent is outside that region: an obstacle that runs onto an agent, holding before
a stretch it blocks with the swarm packed behind, left it no constraint at all (generated
crossings: agents 0.2 m inside the footprint; tests/scenarios/gen-crossing-31.toml).
"""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pytest

from agents.planner import PlanInput, Planner
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.config.scenario import resolve
from swarm_runtime.config.tube import TubeConfig
from swarm_runtime.convert import hull_from_msg, hull_to_msg
from swarm_runtime.geometry import HullConstraint, ObstaclePath
from swarm_runtime.messages import HullMsg, decode, encode
from swarm_runtime.obstacles import Obstacle
from swarm_runtime.validate import Context, check_hull
from tools.simulate import simulate
from tube_service.core import TubeServiceCore
from tube_service.hull import AgentTask
from tube_service.tube import Tube

SCENARIOS = Path(__file__).parent / "scenarios"
CFG = PlannerConfig(time_budget_ms=float("inf"))


def _open_hull(goal: tuple[float, float, float], paths=()) -> HullConstraint:
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    b = np.array([10.0, 10.0, 1.5, 1.5])  # |x| <= 10, |y| <= 1.5
    return HullConstraint(
        A=A, b=b, z_min=0.5, z_max=1.5, subgoal=np.array(goal), obstacles=tuple(paths)
    )


def _oncoming(t0: float, radius: float = 0.3) -> ObstaclePath:
    """An obstacle 2 m ahead of the origin on the x axis coming at 0.5 m/s."""
    times = np.arange(21) * CFG.h
    centres = np.column_stack([2.0 - 0.5 * times, np.zeros_like(times)])
    return ObstaclePath(0, radius, t0, CFG.h, centres)


def _fly(cfg: PlannerConfig, steps: int) -> float:
    """Closed loop of one agent holding at the origin (its sub-goal) while the obstacle comes:
    the least distance between the agent and the obstacle's disc."""
    planner = Planner(0, cfg)
    x, u = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), np.zeros(3)
    least = np.inf
    for k in range(steps):
        t = k * cfg.h
        path = _oncoming(0.0)
        hull = _open_hull((0.0, 0.0, 1.0), [path])
        out = planner.step(PlanInput(t, x, hull, [], u))
        u = out.u
        x = np.concatenate([out.positions[0], out.velocities[0]])
        centre = path.centres[min(k + 1, len(path.centres) - 1)]
        least = min(least, float(np.linalg.norm(x[:2] - centre)) - path.radius)
    return least


def test_an_agent_the_obstacle_runs_onto_gets_out_of_its_way() -> None:
    """Its sub-goal is where it is; the obstacle comes straight at it. With the rows it keeps
    r'/2 from the obstacle's disc; without, it waits where it is and is hit."""
    steps = 20  # 4 s: the obstacle passes the origin at 4 s
    assert _fly(CFG, steps) >= 0.5 * CFG.r_safe - 0.01
    paper = msgspec.structs.replace(CFG, obstacle_rows=False)
    assert _fly(paper, steps) < 0.0


def test_obstacle_rows_are_horizontal_and_not_in_the_diag() -> None:
    planner = Planner(0, CFG)
    x = np.array([1.0, 0.05, 1.0, 0.0, 0.0, 0.0])
    hull = _open_hull((1.0, 0.0, 1.0), [_oncoming(0.0)])
    planner.step(PlanInput(0.0, x, hull, [], np.zeros(3)))  # first step announces
    out = planner.step(PlanInput(CFG.h, x, hull, [], np.zeros(3)))
    assert any(j < 0 for j, _ in out.diag.active)  # the obstacle is imposed, as id -1
    assert all(j >= 0 for j in out.shortfalls)
    # Every planned point is at least the disc plus r'/2 from the obstacle, in x-y.
    path = _oncoming(0.0)
    times = CFG.h + CFG.h * np.arange(1, CFG.K + 1)
    centres = np.array([np.interp(times, path.t0 + path.h * np.arange(21), path.centres[:, i])
                        for i in range(2)]).T  # fmt: skip
    gap = np.linalg.norm(out.positions[:, :2] - centres, axis=1) - path.radius
    assert np.all(gap >= 0.5 * CFG.r_safe - 1e-3) or out.diag.rung >= 2


def _context() -> Context:
    return Context.from_scenario(resolve("paper-dynamic-12"))


def test_obstacle_paths_travel_in_the_hull_and_are_checked() -> None:
    ctx = _context()
    t = 3.0
    path = ObstaclePath(0, 0.3, t, ctx.h, np.array([[5.0, 0.5], [5.0, 0.4], [5.0, 0.3]]))
    msg = hull_to_msg(_open_hull((1.0, 0.0, 1.0), [path]), 2, round(t * 1e9), 7)
    back = decode(HullMsg, encode(msg))
    assert encode(back) == encode(msg) and check_hull(back, ctx) is None
    got = hull_from_msg(back).obstacles[0]
    assert got.obstacle_id == 0 and got.t0 == pytest.approx(t) and got.h == ctx.h
    np.testing.assert_array_equal(got.centres, path.centres)
    bad = {
        "not the run's": msgspec.structs.replace(back.obstacles[0], obstacle_id=99),
        "h": msgspec.structs.replace(back.obstacles[0], h=0.05),
        "from": msgspec.structs.replace(back.obstacles[0], t0_ns=back.stamp_ns + 10**10),
        "centre": msgspec.structs.replace(back.obstacles[0], centres=[(1e7, 0.0)]),
        "radius": msgspec.structs.replace(back.obstacles[0], radius=1e9),
    }
    for why, o in bad.items():
        reason = check_hull(msgspec.structs.replace(back, obstacles=[o]), ctx)
        assert reason is not None, why


def test_a_hull_names_the_obstacles_whose_keep_out_holds_its_agent() -> None:
    tube = Tube.straight((0.0, 0.0), (30.0, 0.0), 1.2, (0.9, 1.1), 0.4)
    tasks = {i: AgentTask(0.0, np.array([29.0, 0.5 * i - 0.5, 1.0])) for i in range(3)}
    core = TubeServiceCore(tube, tasks, TubeConfig(), planning_step=0.2)
    coming = Obstacle(
        0, "circle", (0.3, 0.3), 2.0, path=np.array([[4.0, 1.0]]), velocity=(0.0, -0.4)
    )
    low = Obstacle(1, "circle", (0.3, 0.3), 0.5, path=np.array([[10.0, 0.0]]), velocity=(0.0, 0.0))
    agents = {
        0: np.array([4.0, 0.3, 1.0]),
        1: np.array([1.0, 0.0, 1.0]),
        2: np.array([10.0, 0.0, 1.0]),
    }
    up = core.step(1.0, 0.2, agents, [coming, low])
    ids = {a: [o.obstacle_id for o in h.obstacles] for a, h in up.hulls.items()}
    # 0 is where obstacle 0 will be within predict_horizon; 1 is clear of it (its hull is cut);
    # 2 sits on obstacle 1, which is below the band.
    assert ids == {0: [0], 1: [], 2: []}
    path = up.hulls[0].obstacles[0]
    assert path.t0 == 1.0 and path.h == 0.2 and len(path.centres) == 21
    np.testing.assert_allclose(path.centres[5], coming.position_at(2.0))


@pytest.mark.slow
def test_a_generated_crossing_keeps_every_agent_off_the_obstacle() -> None:
    """gen-crossing-31: an ellipse crossing the tube's end at 0.22 m/s; without the rows two
    agent-steps had their centre on its footprint (0.0004 m from it)."""
    m = simulate(resolve(SCENARIOS / "gen-crossing-31.toml")).metrics
    assert m.obstacle_collisions == 0 and m.min_obstacle_distance_m >= 0.5 * m.r_min_m
    assert m.collisions == 0 and m.arrived == m.agents
