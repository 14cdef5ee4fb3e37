"""Deadlock detection and the right-hand-rule resolution (agents.planner.deadlock): the rule on
its own, and two pairs meeting head-on in a corridor too narrow to pass without it."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from agents.apt import APT
from agents.collision import scaled_distance
from agents.model import rollout
from agents.planner import PlanInput, Planner
from agents.planner.deadlock import Deadlock, in_the_way, target, update, window_steps
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.geometry import HullConstraint

CFG = PlannerConfig()
GOAL = np.array([5.0, 0.0, 1.0])


def run(gaps: list[float], blocked: bool = True, dl: Deadlock | None = None) -> Deadlock:
    """The state after plans whose terminal points were `gaps` short of GOAL along x."""
    dl = dl or Deadlock()
    for gap in gaps:
        dl = update(CFG, dl, GOAL - np.array([gap, 0.0, 0.0]), GOAL, blocked)
    return dl


def test_no_progress_for_a_window_while_blocked_is_a_deadlock() -> None:
    W = window_steps(CFG)
    assert W == 5  # 1 s of 0.2 s steps
    assert run([2.0] * (W - 1)).level == 0  # less than a window seen
    assert run([2.0] * W).level == 1
    assert run([2.0] * W, blocked=False).level == 0  # no neighbour in the way
    assert run([0.2] * W).level == 0  # where it wants to be
    assert run([2.0 - 0.1 * k for k in range(W)]).level == 0  # moving on
    assert run([2.0] * (W + W)).level == 2  # a window more: turns further
    assert run([2.0] * (W * 10)).level == CFG.deadlock_max_level


def test_progress_winds_the_deadlock_down_a_level_per_window() -> None:
    W = window_steps(CFG)
    stuck = run([2.0] * (3 * W))
    assert stuck.level == 3
    moving = run([2.0 - 0.1 * k for k in range(1, W + 1)], dl=stuck)
    assert moving.level == 2
    assert run([2.0], blocked=False, dl=stuck).level == 0  # free: at once


def _neighbour(
    x: float, going: list[float] | None, cooperative: bool = True, final: bool = False
) -> APT:
    """Neighbour 1 hovering at (x, 0, 1), going to `going` (None: it does not say), which is
    its exit slot if `final`."""
    goal = None if going is None else np.asarray(going, dtype=float)
    points = np.tile([x, 0.0, 1.0], (CFG.K, 1))
    return APT(1, -CFG.h, CFG.h, points, cooperative, subgoal=goal, final=final)


def test_a_queue_is_not_a_deadlock_but_one_coming_our_way_or_parked_is() -> None:
    """Held up by a neighbour 0.5 m ahead on our way to GOAL (+x): going our way, or waiting
    where its sub-goal is, it is a queue (it clears the way as its own clears); coming our way,
    parked at its exit slot, or not cooperating, it will not clear it."""
    here, imposed = np.array([0.0, 0.0, 1.0]), np.array([1])

    def blocked(apt: APT, ids: np.ndarray = imposed) -> bool:
        return in_the_way(CFG, here, GOAL, [apt], ids, 0.0)

    assert not blocked(_neighbour(0.5, [6.0, 0.0, 1.0]))  # a queue
    assert blocked(_neighbour(0.5, [-5.0, 0.0, 1.0]))  # head-on
    assert blocked(_neighbour(0.5, [0.5, 0.1, 1.0], final=True))  # parked at its exit slot
    assert not blocked(_neighbour(0.5, [0.5, 0.1, 1.0]))  # waiting in a queue
    assert blocked(_neighbour(0.5, [6.0, 0.0, 1.0], cooperative=False))  # silent or dead
    assert not blocked(_neighbour(0.5, None))  # says nothing: taken as going our way
    assert not blocked(_neighbour(-0.5, [-5.0, 0.0, 1.0]))  # behind us
    assert not blocked(_neighbour(1.2, [-5.0, 0.0, 1.0]))  # not near yet
    assert not blocked(_neighbour(0.5, [-5.0, 0.0, 1.0]), np.array([], dtype=int))  # no rows


def test_the_target_turns_right_of_the_way_and_backs_off_first() -> None:
    here = np.array([0.0, 0.0, 1.0])
    assert np.allclose(target(CFG, Deadlock(), here, GOAL), GOAL)
    turned = target(CFG, Deadlock(level=2), here, GOAL)
    assert np.allclose(turned, [5.0, -2 * CFG.deadlock_shift, 1.0])  # way +x: right is -y
    backing = target(CFG, Deadlock(level=1, retreating=True), here, GOAL)
    assert np.allclose(backing, [-CFG.deadlock_retreat, -CFG.deadlock_shift, 1.0])
    off = msgspec.structs.replace(CFG, deadlock_resolution="off")
    assert np.allclose(target(off, Deadlock(level=2), here, GOAL), GOAL)


HALF_WIDTH = 0.6


def head_on(resolution: str, steps: int = 200) -> tuple[int, float, float, int]:
    """Two pairs side by side meeting head-on in a 1.2 m corridor (lanes y = -0.25, 0.25): the
    arrivals, the least distance between agents, the worst wall clearance (m, < 0 inside),
    and the highest deadlock level any plan reported."""
    cfg = msgspec.structs.replace(CFG, deadlock_resolution=resolution, time_budget_ms=1e9)
    starts = [np.array([s * 3.0, y, 1.0]) for s in (-1.0, 1.0) for y in (-0.25, 0.25)]
    goals = [np.array([-p[0], p[1], 1.0]) for p in starts]
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    b = np.array([5.0, 5.0, HALF_WIDTH, HALF_WIDTH])
    hulls = [HullConstraint(A=A, b=b, z_min=0.5, z_max=1.5, subgoal=g) for g in goals]
    n = len(starts)
    planners = [Planner(i, cfg) for i in range(n)]
    x = [np.concatenate([s, np.zeros(3)]) for s in starts]
    u = [np.zeros(3) for _ in range(n)]
    apts = [APT(i, -cfg.h, cfg.h, np.tile(s, (cfg.K, 1))) for i, s in enumerate(starts)]
    d_min, wall, level = np.inf, -np.inf, 0
    for step in range(steps):
        t = step * cfg.h
        outs = [
            planners[i].step(PlanInput(t, x[i], hulls[i], apts[:i] + apts[i + 1 :], u[i]))
            for i in range(n)
        ]
        for i, out in enumerate(outs):
            P, V = rollout(x[i], out.u[None], cfg.h)
            x[i], u[i], apts[i] = np.concatenate([P[0], V[0]]), out.u, out.apt
            wall = max(wall, abs(float(x[i][1])) - HALF_WIDTH)
            level = max(level, out.diag.deadlock)
        pos = np.array([xi[:3] for xi in x])
        d = scaled_distance(pos[:, None], pos[None], cfg.theta_z) + np.eye(n) * 1e9
        d_min = min(d_min, float(d.min()))
    arrived = sum(float(np.linalg.norm(x[i][:3] - goals[i])) < 0.1 for i in range(n))
    return arrived, d_min, wall, level


@pytest.mark.slow
def test_a_head_on_deadlock_is_detected_and_resolved_without_a_collision() -> None:
    arrived, _, _, level = head_on("off")
    assert arrived == 0 and level == CFG.deadlock_max_level  # jammed, and reported as such
    arrived, d_min, wall, level = head_on("right_hand")
    assert level >= 1  # it was a deadlock, and it was resolved:
    assert arrived == 4
    assert d_min >= CFG.r_safe - 1e-6 and wall < 0.0
