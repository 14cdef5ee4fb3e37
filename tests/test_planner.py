"""The per-agent DMPC planner: cost, constraints, activation, ladder, and closed-loop behaviour."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

import agents.planner.problems as problems_mod
from agents.apt import APT
from agents.collision import fallback_normals, halfspaces, scaled_distance
from agents.model import rollout
from agents.planner import PlanInput, Planner, cost_matrices, cost_value, limit_facets
from agents.qp import QPResult
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.config.scenario import resolve
from swarm_runtime.geometry import HullConstraint
from tools.simulate import simulate


def paper_config(**overrides) -> PlannerConfig:
    """The paper's rules (PlannerConfig.paper_rules), then the test's own settings: the row checks
    below recompute the paper's rows, which our safer defaults deliberately change. No wall-time
    budget unless a test sets one: what a test asserts must not depend on how loaded CI is."""
    settings = {"time_budget_ms": math.inf, **overrides}
    return msgspec.structs.replace(PlannerConfig().paper_rules(), **settings)


BACKENDS = ["daqp", "osqp"]
# The paper's rule activates at exactly r'_min; a plan that changes by a few millimetres between
# steps can then dip below it (seen: 0.3969 m for 0.4 m head-on). A small activation margin closes
# that gap; the closed-loop tests use it and then demand the full r'_min.
MARGIN = 0.05


def box_hull(xmin, xmax, ymin, ymax, goal, z=(0.5, 1.5)) -> HullConstraint:
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    b = np.array([xmax, -xmin, ymax, -ymin])
    return HullConstraint(A=A, b=b, z_min=z[0], z_max=z[1], subgoal=np.asarray(goal, float))


def hold_apt(agent_id: int, p: np.ndarray, cfg: PlannerConfig, t0: float = -0.2) -> APT:
    return APT(agent_id, t0, cfg.h, np.tile(np.asarray(p, float), (cfg.K, 1)))


def closed_loop(cfg, starts, goals, hull_of, steps, x0=None):
    """Synchronous loop: everyone plans on the others' previous APTs; the exact plant applies u."""
    n = len(starts)
    planners = [Planner(i, cfg) for i in range(n)]
    x = x0 or [np.concatenate([np.asarray(s, float), np.zeros(3)]) for s in starts]
    u = [np.zeros(3) for _ in range(n)]
    apts = [hold_apt(i, x[i][:3], cfg) for i in range(n)]
    d_min, worst_hull, rungs = np.inf, -np.inf, []
    for step in range(steps):
        t = step * cfg.h
        outs = [
            planners[i].step(
                PlanInput(t, x[i], hull_of(i), [a for a in apts if a.agent_id != i], u[i])
            )
            for i in range(n)
        ]
        for i, out in enumerate(outs):
            P, V = rollout(x[i], out.u[None], cfg.h)
            x[i], u[i], apts[i] = np.concatenate([P[0], V[0]]), out.u, out.apt
            rungs.append(out.diag.rung)
            h = hull_of(i)
            worst_hull = max(worst_hull, float(np.max(h.A @ x[i][:2] - h.b)))
        for i in range(n):
            for j in range(i + 1, n):
                d_min = min(d_min, float(scaled_distance(x[i][:3], x[j][:3], cfg.theta_z)))
    goal_err = max(float(np.linalg.norm(x[i][:3] - goals[i])) for i in range(n))
    return d_min, worst_hull, goal_err, np.array(rungs), x


# --------------------------------------------------------------------------------- cost


def test_condensed_cost_matches_direct_evaluation() -> None:
    cfg = paper_config(w_stage=1.3, w_terminal=7.0, w_u=0.2, w_d=0.9, K=8, h=0.25)
    from agents.model import prediction_matrices

    pred = prediction_matrices(cfg.h, cfg.K)
    H, F_z = cost_matrices(pred, cfg)
    rng = np.random.default_rng(1)
    x0, g, u_prev = rng.normal(size=6), rng.normal(size=3), rng.normal(size=3)
    f = F_z @ np.concatenate([x0, g, u_prev])
    offsets = []
    for _ in range(20):
        U = rng.normal(size=3 * cfg.K) * 3
        offsets.append(cost_value(U, x0, g, u_prev, cfg) - (0.5 * U @ H @ U + f @ U))
    np.testing.assert_allclose(offsets, offsets[0], atol=1e-8 * max(1.0, abs(offsets[0])))
    assert np.all(np.linalg.eigvalsh(H) > 0)


def test_each_cost_term_is_present() -> None:
    """Dropping any weight changes the condensed cost: no term is silently missing."""
    from agents.model import prediction_matrices

    pred = prediction_matrices(0.2, 5)
    base = paper_config(K=5)
    H0, F0 = cost_matrices(pred, base)
    for field in ("w_stage", "w_terminal", "w_u", "w_d"):
        cfg = paper_config(K=5, **{field: 0.0})
        H, F = cost_matrices(pred, cfg)
        assert not (np.allclose(H, H0) and np.allclose(F, F0)), field


# --------------------------------------------------------------------------------- constraints


def check_plan(cfg: PlannerConfig, planner: Planner, out, x0, hull, neighbour: APT, t: float):
    """Every imposed row, recomputed independently of the planner's matrices."""
    tol_lim = 5e-4 if cfg.solver == "osqp" else 1e-7  # limits carry no back-off
    D, rho = limit_facets(cfg.limit_shape, cfg.polytope_facets)
    tv, tu = np.array(cfg.theta_v), np.array(cfg.theta_u)
    assert np.all((out.velocities * tv) @ D.T <= cfg.v_max * rho + tol_lim)
    assert np.all((out.inputs * tu) @ D.T <= cfg.a_max * rho + tol_lim)
    P = out.positions
    assert np.all(P @ np.c_[hull.A, np.zeros(len(hull.b))].T <= hull.b + 1e-7)
    assert np.all((P[:, 2] >= hull.z_min - 1e-7) & (P[:, 2] <= hull.z_max + 1e-7))
    # Collision rows: own APT on a first step is the constant-velocity rollout.
    steps = np.arange(1, cfg.K + 1)[:, None] * cfg.h
    own = x0[:3] + steps * x0[3:]
    other = neighbour.at(t + steps[:, 0])
    c, rhs = halfspaces(
        own,
        other[None],
        cfg.r_safe,
        cfg.theta_z,
        np.array([True]),
        np.zeros(1),
        fallback_normals(0, [neighbour.agent_id]),
    )
    ((nid, k_risk),) = out.diag.active
    assert nid == neighbour.agent_id
    for k in range(k_risk - 1, cfg.K):
        assert c[0, k] @ P[k] >= rhs[0, k] - 1e-7
    np.testing.assert_allclose(out.positions, rollout(x0, out.inputs, cfg.h)[0], atol=1e-9)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shape", ["box", "polytope"])
def test_solved_plan_satisfies_every_imposed_row(backend: str, shape: str) -> None:
    cfg = paper_config(solver=backend, limit_shape=shape)
    planner = Planner(0, cfg)
    x0 = np.array([0.0, 0.0, 1.0, 0.6, 0.0, 0.0])  # inside the polytope's speed limit too
    hull = box_hull(-1, 6, -0.5, 0.5, [5.0, 0.3, 1.2], z=(0.8, 1.2))
    # A neighbour flying at us along the same line: collision rows become active.
    pts = np.array([[2.0 - 0.8 * 0.2 * k, 0.02, 1.0] for k in range(1, cfg.K + 1)])
    neighbour = APT(1, 0.0, cfg.h, pts)
    out = planner.step(PlanInput(0.0, x0, hull, [neighbour], np.zeros(3)))
    assert out.diag.rung == 1, out.diag.status
    assert out.diag.active and out.diag.active[0][1] > 1  # not every step: risk-aware
    check_plan(cfg, planner, out, x0, hull, neighbour, 0.0)
    # DAQP solves to machine precision; OSQP to its eps_abs / eps_rel, polished
    assert out.diag.max_violation <= (1e-6 if backend == "daqp" else 5e-4)
    assert out.apt.t0 == 0.0 and out.apt.agent_id == 0
    np.testing.assert_array_equal(out.apt.points, out.positions)
    np.testing.assert_array_equal(out.u, out.inputs[0])


def test_live_rows_count_only_finite_bounds() -> None:
    cfg = paper_config()
    out = Planner(0, cfg).step(
        PlanInput(
            0.0,
            np.array([0, 0, 1.0, 0, 0, 0]),
            box_hull(-1, 1, -1, 1, [0.5, 0, 1]),
            [],
            np.zeros(3),
        )
    )
    K = cfg.K
    # velocity 3K + acceleration 3K + altitude 2K + 4 hull faces x K; no collision rows.
    assert out.diag.live_rows == 3 * K + 3 * K + 2 * K + 4 * K
    assert out.diag.active == () and out.diag.rejected_apts == 0


# --------------------------------------------------------------------------------- activation


def neighbours_at(distances, cfg, ids=None):
    ids = ids or list(range(1, len(distances) + 1))
    return [hold_apt(i, [d, 0.0, 1.0], cfg) for i, d in zip(ids, distances, strict=True)]


def plan_once(cfg, neighbours):
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    hull = box_hull(-10, 10, -10, 10, [0.0, 0.0, 1.0])
    return Planner(0, cfg).step(PlanInput(0.0, x0, hull, neighbours, np.zeros(3)))


def test_always_imposes_every_neighbour_in_range_at_every_step() -> None:
    cfg = paper_config(activation="always", comm_range=4.0)
    out = plan_once(cfg, neighbours_at([1.0, 2.0, 3.5, 6.0], cfg))
    assert sorted(out.diag.active) == [(1, 1), (2, 1), (3, 1)]
    assert out.diag.rung == 1


def test_risk_imposes_only_neighbours_predicted_inside_r_safe() -> None:
    cfg = paper_config(activation="risk")
    out = plan_once(cfg, neighbours_at([1.0, 0.39, 2.0], cfg))
    assert out.diag.active == ((2, 1),)
    cfg = paper_config(activation="risk", activation_margin=0.7)
    out = plan_once(cfg, neighbours_at([1.0, 0.39, 2.0], cfg))
    assert sorted(out.diag.active) == [(1, 1), (2, 1)]


def test_a_neighbour_whose_plan_moves_is_activated_earlier_by_as_much() -> None:
    # 0.7 m away: outside r'_min + margin. Held there, it stays inactive; arriving there from
    # 1.5 m in one step (its plan moved 0.8 m), it may move as much again: active.
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    hull = box_hull(-10, 10, -10, 10, [0.0, 0.0, 1.0])
    for drift in (False, True):
        cfg = paper_config(activation="risk", activation_margin=0.05, activation_drift=drift)
        for before, active in ((0.7, ()), (1.5, ((1, 1),) if drift else ())):
            planner = Planner(0, cfg)
            first = hold_apt(1, [before, 0.0, 1.0], cfg, t0=-0.2)
            planner.step(PlanInput(0.0, x0, hull, [first], np.zeros(3)))
            then = hold_apt(1, [0.7, 0.0, 1.0], cfg, t0=-0.1)
            out = planner.step(PlanInput(cfg.h, x0, hull, [then], np.zeros(3)))
            assert out.diag.active == active, (drift, before)
    # Heard again 2 s (10 steps) after its previous version: 0.08 m per step, inactive.
    cfg = paper_config(activation="risk", activation_margin=0.05, activation_drift=True)
    planner = Planner(0, cfg)
    planner.step(PlanInput(0.0, x0, hull, [hold_apt(1, [1.5, 0.0, 1.0], cfg, -2.1)], np.zeros(3)))
    then = hold_apt(1, [0.7, 0.0, 1.0], cfg, t0=-0.1)
    assert planner.step(PlanInput(cfg.h, x0, hull, [then], np.zeros(3))).diag.active == ()


def test_beyond_max_neighbours_the_nearest_are_kept() -> None:
    cfg = paper_config(activation="always", max_neighbours=2)
    out = plan_once(cfg, neighbours_at([3.0, 1.0, 2.0, 1.5], cfg, ids=[5, 6, 7, 8]))
    assert sorted(i for i, _ in out.diag.active) == [6, 8]


def test_r_safe_derived_when_not_set() -> None:
    cfg = paper_config(r_min_prime="derived")
    assert math.isclose(cfg.r_safe, cfg.r_min + 2 * cfg.eps)
    assert math.isclose(cfg.eps, 3 * cfg.sigma, rel_tol=1e-3)  # 3 sigma at delta = 0.0027
    assert Planner(0, cfg).r_safe == cfg.r_safe


# --------------------------------------------------------------------------------- allocation


@pytest.mark.parametrize("backend", BACKENDS)
def test_problems_are_allocated_once(backend: str, monkeypatch) -> None:
    calls = []
    real = problems_mod.make_solver
    monkeypatch.setattr(
        problems_mod, "make_solver", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    cfg = paper_config(solver=backend)
    planner = Planner(0, cfg)
    assert len(calls) == 2  # the hard problem and the slack problem, once
    pattern = (planner.problems.A.indices.copy(), planner.problems.A.indptr.copy())
    x0 = np.array([0.0, 0.0, 1.0, 0.5, 0.0, 0.0])
    for step in range(12):
        nbrs = neighbours_at([0.3 + 0.2 * step, 0.5], cfg)  # active sets change every step
        hull = box_hull(-5, 5 + step, -1, 1, [3.0, 0, 1])  # and so does the hull
        planner.step(PlanInput(0.2 * step, x0, hull, nbrs, np.zeros(3)))
    assert len(calls) == 2
    np.testing.assert_array_equal(planner.problems.A.indices, pattern[0])
    np.testing.assert_array_equal(planner.problems.A.indptr, pattern[1])


# --------------------------------------------------------------------------------- closed loop


@pytest.mark.parametrize("backend", BACKENDS)
def test_head_on_in_a_corridor(backend: str) -> None:
    cfg = paper_config(solver=backend, activation_margin=MARGIN)
    starts = [np.array([-4.0, 0.05, 1.0]), np.array([4.0, -0.05, 1.0])]
    goals = [np.array([4.0, -0.05, 1.0]), np.array([-4.0, 0.05, 1.0])]
    corridor = [box_hull(-6, 6, -0.8, 0.8, g) for g in goals]  # 1.6 m wide
    d_min, worst_hull, goal_err, rungs, _ = closed_loop(
        cfg, starts, goals, corridor.__getitem__, 120
    )
    assert d_min >= cfg.r_safe, d_min
    assert worst_hull <= 1e-9
    assert goal_err < 0.02
    assert np.all(rungs == 1)


@pytest.mark.parametrize("backend", BACKENDS)
def test_four_agents_swap_corners(backend: str) -> None:
    # The shipped defaults: under the paper's rules (per-step normals, rows from k_risk) this
    # symmetric swap ends below r'_min (0.392 m), the failure the defaults exist for.
    cfg = PlannerConfig(solver=backend)
    corners = [(-2, -2), (2, -2), (2, 2), (-2, 2)]
    starts = [np.array([*c, 1.0]) for c in corners]
    goals = [
        np.array([*corners[(i + 2) % 4], 1.0]) + np.array([0.03 * i, 0.02, 0]) for i in range(4)
    ]
    hulls = [box_hull(-3, 3, -3, 3, g) for g in goals]
    d_min, worst_hull, goal_err, rungs, _ = closed_loop(cfg, starts, goals, hulls.__getitem__, 120)
    assert d_min >= cfg.r_safe, d_min
    assert worst_hull <= 1e-9
    assert goal_err < 0.02
    assert np.all(rungs < 3)


# --------------------------------------------------------------------------------- the ladder


@pytest.mark.parametrize("backend", BACKENDS)
def test_overlapping_start_takes_the_ladder_and_recovers(backend: str) -> None:
    cfg = paper_config(solver=backend, activation_margin=MARGIN)
    starts = [np.array([0.0, -0.1, 1.0]), np.array([0.0, 0.1, 1.0])]  # 0.2 m: inside r'_min
    goals = [np.array([0.0, -0.1, 1.0]), np.array([0.0, 0.1, 1.0])]
    hulls = [box_hull(-2, 2, -1, 1, g) for g in goals]
    cfg_run = cfg
    planners = [Planner(i, cfg_run) for i in range(2)]
    x = [np.concatenate([s, np.zeros(3)]) for s in starts]
    apts = [hold_apt(i, s, cfg) for i, s in enumerate(starts)]
    first = [
        planners[i].step(PlanInput(0.0, x[i], hulls[i], [apts[1 - i]], np.zeros(3)))
        for i in range(2)
    ]
    assert [o.diag.rung for o in first] == [2, 2]
    _, _, _, rungs, xs = closed_loop(cfg, starts, goals, hulls.__getitem__, 40)
    final = scaled_distance(xs[0][:3], xs[1][:3], cfg.theta_z)
    assert final >= cfg.r_safe - 1e-6
    assert np.all(rungs[-10:] == 1)  # back on the hard QP once separated


@pytest.mark.parametrize("backend", BACKENDS)
def test_agent_outside_its_hull_comes_back(backend: str) -> None:
    cfg = paper_config(solver=backend)
    planner = Planner(0, cfg)
    hull = box_hull(-2, 2, -0.5, 0.5, [1.0, 0.0, 1.0])
    x = np.array([0.0, 0.9, 1.0, 0.0, 0.0, 0.0])  # 0.4 m outside the y <= 0.5 face
    rungs = []
    for step in range(30):
        out = planner.step(PlanInput(0.2 * step, x, hull, [], np.zeros(3)))
        rungs.append(out.diag.rung)
        P, V = rollout(x, out.u[None], cfg.h)
        x = np.concatenate([P[0], V[0]])
    assert rungs[0] == 2
    assert hull.contains(x[:3])
    assert rungs[-1] == 1


@pytest.mark.parametrize("backend", BACKENDS)
def test_over_budget_falls_to_a_braking_plan(backend: str) -> None:
    cfg = paper_config(solver=backend, time_budget_ms=1e-6)
    planner = Planner(0, cfg)
    x0 = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0])
    out = planner.step(PlanInput(0.0, x0, box_hull(-5, 5, -1, 1, [4, 0, 1]), [], np.zeros(3)))
    assert out.diag.rung == 3 and "budget" in out.diag.status
    # Braking along -v within the acceleration box; stopped by the end of the horizon.
    assert np.all(np.abs(out.inputs) <= cfg.a_max + 1e-12)
    np.testing.assert_allclose(out.velocities[-1], 0.0, atol=1e-9)
    assert out.inputs[0][0] < 0
    # Next step: the previous plan shifted by one step, still braking to a stop.
    x1 = np.concatenate([out.positions[0], out.velocities[0]])
    out2 = planner.step(PlanInput(0.2, x1, box_hull(-5, 5, -1, 1, [4, 0, 1]), [], out.u))
    np.testing.assert_allclose(out2.inputs[: cfg.K - 1], out.inputs[1:], atol=1e-12)
    np.testing.assert_allclose(out2.positions[: cfg.K - 1], out.positions[1:], atol=1e-9)
    assert planner.counters["rung3"] == 2


def garbage_inputs(cfg):
    hull = box_hull(-5, 5, -1, 1, [4, 0, 1])
    good = np.array([0.0, 0.0, 1.0, 0.3, 0.0, 0.0])
    nan_apt = APT(1, 0.0, cfg.h, np.full((cfg.K, 3), np.nan))
    empty = HullConstraint(
        A=np.zeros((0, 2)), b=np.zeros(0), z_min=0.5, z_max=1.5, subgoal=np.array([1.0, 0, 1])
    )
    bad_hull = HullConstraint(
        A=np.array([[np.nan, 1.0]]),
        b=np.array([1.0]),
        z_min=2.0,
        z_max=1.0,
        subgoal=np.array([np.nan, 0, 0]),
    )
    return [
        ("nan state", PlanInput(0.0, good * np.nan, hull, [], np.zeros(3))),
        ("nan apt", PlanInput(0.0, good, hull, [nan_apt], np.zeros(3))),
        ("empty hull", PlanInput(0.0, good, empty, [], np.zeros(3))),
        ("nan hull", PlanInput(0.0, good, bad_hull, [], np.zeros(3))),
        ("wrong shape state", PlanInput(0.0, np.zeros(4), hull, [], np.zeros(3))),
        ("None state", PlanInput(0.0, None, hull, [], np.zeros(3))),
        ("nan time", PlanInput(float("nan"), good, hull, [], np.zeros(3))),
        ("inf u_prev", PlanInput(0.0, good, hull, [], np.full(3, np.inf))),
        ("neighbours not a list", PlanInput(0.0, good, hull, None, np.zeros(3))),
        ("hull None", PlanInput(0.0, good, None, [], np.zeros(3))),
        (
            "wrong-shaped apt",
            PlanInput(0.0, good, hull, [APT(2, 0.0, 0.2, np.zeros((3, 2)))], np.zeros(3)),
        ),
    ]


@pytest.mark.parametrize("backend", BACKENDS)
def test_garbage_never_raises(backend: str) -> None:
    cfg = paper_config(solver=backend)
    for name, inp in garbage_inputs(cfg):
        for warm in (False, True):
            planner = Planner(0, cfg)
            if warm:  # with a previous plan to fall back on
                planner.step(
                    PlanInput(
                        -0.2,
                        np.array([0, 0, 1.0, 0.3, 0, 0]),
                        box_hull(-5, 5, -1, 1, [4, 0, 1]),
                        [],
                        np.zeros(3),
                    )
                )
            out = planner.step(inp)
            assert np.all(np.isfinite(out.u)), name
            assert out.u.shape == (3,) and out.positions.shape == (cfg.K, 3), name
            assert np.all(np.abs(out.u) <= cfg.a_max + 1e-3), name


def test_rejected_apts_are_counted_and_unused() -> None:
    cfg = paper_config()
    nan_apt = APT(1, 0.0, cfg.h, np.full((cfg.K, 3), np.nan))
    close = hold_apt(2, [0.3, 0.0, 1.0], cfg)
    out = plan_once(cfg, [nan_apt, close, APT(3, 0.0, 0.2, np.zeros((4, 2)))])
    assert out.diag.rejected_apts == 2
    assert out.diag.active == ((2, 1),)
    assert out.diag.rung in (1, 2)


def test_reset_forgets_the_previous_plan() -> None:
    cfg = paper_config(time_budget_ms=1e-6)  # rung 3 shows what the planner falls back on
    planner = Planner(0, cfg)
    x0 = np.array([0.0, 0.0, 1.0, 0.5, 0.0, 0.0])
    hull = box_hull(-5, 5, -1, 1, [4, 0, 1])
    planner.step(PlanInput(0.0, x0, hull, [], np.zeros(3)))
    planner.reset()
    assert planner.counters["rung3"] == 0
    out = planner.step(PlanInput(0.2, x0, hull, [], np.zeros(3)))
    assert out.diag.rung == 3  # no previous plan: brake from now
    assert out.inputs[0][0] < 0


def test_a_step_is_a_function_of_its_state_which_it_leaves_unchanged() -> None:
    """Planner.plan(state, inputs) -> (outputs, state): the state it is given is not changed,
    so a second call on it (as the relinearised retry makes) plans the same step again."""
    cfg = paper_config()
    planner = Planner(0, cfg)
    x0 = np.array([0.0, 0.0, 1.0, 0.5, 0.0, 0.0])
    hull = box_hull(-5, 5, -1, 1, [4, 0, 1])
    planner.step(PlanInput(0.0, x0, hull, neighbours_at([1.0], cfg), np.zeros(3)))
    state = planner.state
    values, plan = state.values.copy(), state.plan
    inp = PlanInput(cfg.h, x0, hull, neighbours_at([0.8], cfg), np.zeros(3))
    first, after = planner.plan(state, inp)
    second, again = planner.plan(state, inp)
    assert planner.state is state and state.plan is plan and after.plan is not None
    np.testing.assert_array_equal(state.values, values)
    assert after.plan.t == cfg.h and first.diag.active == second.diag.active != ()
    np.testing.assert_allclose(second.inputs, first.inputs, atol=1e-9)  # up to the warm start
    np.testing.assert_array_equal(again.values, after.values)


def test_hull_marked_outside_goes_straight_to_soft_tube_rows() -> None:
    cfg = paper_config()
    hull = box_hull(-2, 2, -0.5, 0.5, [1.0, 0.0, 1.0])
    outside = HullConstraint(
        A=hull.A, b=hull.b, z_min=hull.z_min, z_max=hull.z_max, subgoal=hull.subgoal, outside=True
    )
    x0 = np.array([0.0, 0.9, 1.0, 0.0, 0.0, 0.0])
    out = Planner(0, cfg).step(PlanInput(0.0, x0, outside, [], np.zeros(3)))
    assert out.diag.rung == 2 and "outside" in out.diag.status
    assert out.velocities[0][1] < 0  # heading back in


def test_a_late_plan_keeps_clear_of_where_the_walls_may_have_come() -> None:
    """A hull holds for `valid_for` s after its stamp; a plan whose first step lands later keeps
    `wall_speed` times the excess more from every face (agents.planner.tube.late_margin):
    nothing on time (the sim clock), 0.6 m/s x (0.7 + 0.2 - 0.4) s = 0.3 m for a plan made
    0.7 s after a stamp, and nothing from a tube at rest."""
    cfg = PlannerConfig(announce_first_step=False, time_budget_ms=math.inf)
    box = box_hull(-5, 5, -1.0, 1.0, [3.0, 0.9, 1.0])
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])

    def highest(hull: HullConstraint, t: float) -> float:
        out = Planner(0, cfg).step(PlanInput(t, x0, hull, [], np.zeros(3)))
        assert out.diag.rung == 1, out.diag.status
        return float(out.positions[:, 1].max())

    moving = dataclasses.replace(box, valid_for=0.4, wall_speed=0.6)
    on_time = highest(moving, 0.0)
    assert on_time == pytest.approx(1.0 - cfg.eps, abs=0.01)  # it leans on the face
    assert highest(moving, 0.2) == pytest.approx(on_time, abs=1e-6)  # within valid_for
    assert highest(moving, 0.7) == pytest.approx(on_time - 0.3, abs=0.01)
    assert highest(dataclasses.replace(moving, wall_speed=0.0), 0.7) == pytest.approx(on_time)


def test_more_faces_than_allocated_keeps_the_nearest() -> None:
    cfg = paper_config()
    planner = Planner(0, cfg, max_hull_faces=4)
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    A = np.c_[np.cos(angles), np.sin(angles)]
    b = np.full(8, 1.0)
    b[0] = 0.3  # the +x face is the nearest: it must be kept
    hull = HullConstraint(A=A, b=b, z_min=0.5, z_max=1.5, subgoal=np.array([2.0, 0, 1]))
    out = planner.step(PlanInput(0.0, np.array([0, 0, 1.0, 0, 0, 0]), hull, [], np.zeros(3)))
    assert out.diag.rung == 1 and "faces" in out.diag.status
    assert np.all(out.positions[:, 0] <= 0.3 + 1e-7)


# --------------------------------------------------------------------------- noise robustness


def test_observer_plans_from_the_prediction_corrected_by_the_measurement() -> None:
    cfg = PlannerConfig(state_filter_gain=0.25)
    planner = Planner(0, cfg)
    hull = box_hull(-3, 3, -3, 3, [2.0, 0.0, 1.0])
    x = np.array([0.0, 0.0, 1.0, 0.5, 0.0, 0.0])
    out = planner.step(PlanInput(0.0, x, hull, [], np.zeros(3)))
    noise = np.array([0.04, -0.02, 0.03, 0.0, 0.0, 0.0])
    # Gain 1/n over the first measurements (the mean of what has been seen), then the floor L.
    for k, gain in enumerate([1 / 2, 1 / 3, 0.25, 0.25], start=1):
        pred = np.concatenate([out.positions[0], out.velocities[0]])
        out = planner.step(PlanInput(k * cfg.h, pred + noise, hull, [], out.u))
        expect = pred + gain * noise
        free = expect[:3] + cfg.h * expect[3:] + 0.5 * cfg.h**2 * out.inputs[0]
        np.testing.assert_allclose(out.positions[0], free, atol=1e-9)
    # A deviation beyond state_reset is taken as it is (a real disturbance, not noise).
    third = Planner(0, cfg)
    first = third.step(PlanInput(0.0, x, hull, [], np.zeros(3)))
    pred = np.concatenate([first.positions[0], first.velocities[0]])
    far = pred + np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = third.step(PlanInput(cfg.h, far, hull, [], first.u))
    p1 = far[:3] + cfg.h * far[3:] + 0.5 * cfg.h**2 * out.inputs[0]
    np.testing.assert_allclose(out.positions[0], p1, atol=1e-9)


def test_a_first_measurement_off_by_its_noise_is_averaged_out() -> None:
    """The first plan starts from one raw measurement; every later exact one halves, thirds ...
    its error (least squares), where a constant gain would keep (1 - L)^n of it."""
    cfg = PlannerConfig()
    hull = box_hull(-3, 3, -3, 3, [3.0, 0.0, 1.0], z=(0.5, 1.5))
    truth = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    offset = np.array([0.0, 0.0, 0.075, 0.0, 0.0, 0.0])  # 2.5 sigma, as seen on a start
    planner = Planner(0, cfg)
    out = planner.step(PlanInput(0.0, truth + offset, hull, [], np.zeros(3)))
    for k in range(1, 5):  # the plant flies the plan exactly; measurements are now exact
        truth = np.concatenate(
            [
                truth[:3] + cfg.h * truth[3:] + 0.5 * cfg.h**2 * out.u,
                truth[3:] + cfg.h * out.u,
            ]
        )
        out = planner.step(PlanInput(k * cfg.h, truth, hull, [], out.u))
    # After 5 measurements the estimate is off by their mean error, 0.075 / 5.
    predicted_truth = truth[:3] + cfg.h * truth[3:] + 0.5 * cfg.h**2 * out.u
    error = out.positions[0] - predicted_truth
    np.testing.assert_allclose(error, offset[:3] / 5, atol=1e-9)


def test_tube_rows_are_tightened_by_eps_except_where_step_one_cannot_reach() -> None:
    cfg = PlannerConfig(announce_first_step=False)  # the first step solves
    planner = Planner(0, cfg)
    hull = box_hull(-3, 3, -0.5, 0.5, [3.0, 0.45, 1.0], z=(0.5, 1.5))  # sub-goal at the wall
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    out = planner.step(PlanInput(0.0, x, hull, [], np.zeros(3)))
    assert out.diag.rung == 1
    assert np.all(out.positions[:, 1] <= 0.5 - cfg.eps - cfg.constraint_backoff + 1e-7)
    # Measured just beyond the tightened face (noise): step 1 gives way, the QP stays hard.
    x = np.array([0.0, 0.5 - 0.02, 1.0, 0.0, 0.0, 0.0])
    out = Planner(0, cfg).step(PlanInput(0.0, x, hull, [], np.zeros(3)))
    assert out.diag.rung == 1
    assert out.positions[0, 1] <= 0.5 - cfg.constraint_backoff + 1e-7
    assert np.all(out.positions[2:, 1] <= 0.5 - cfg.eps - cfg.constraint_backoff + 1e-7)


def test_a_stale_neighbours_rows_are_priced_higher_not_changed() -> None:
    """A neighbour's APT older than 1.5 steps: its collision rows are scaled by
    stale_collision_price (dearer to violate in the slack QP), the constraint they state is the
    same, so the hard plan is too."""
    # The first step solves; fresh rows priced alike at every step (step_price_exponent inf),
    # so the stale price is the only factor between the two.
    cfg = PlannerConfig(announce_first_step=False, step_price_exponent=math.inf)
    hull = box_hull(-3, 3, -3, 3, [2.0, 0.0, 1.0])
    x = np.array([0.0, 0.0, 1.0, 0.5, 0.0, 0.0])
    qps, plans = [], []
    for t0 in (-cfg.h, -3 * cfg.h):  # one step old (fresh), three (stale)
        planner = Planner(0, cfg)
        neighbour = hold_apt(1, np.array([0.7, 0.0, 1.0]), cfg, t0=t0)
        plans.append(planner.step(PlanInput(0.0, x, hull, [neighbour], np.zeros(3))))
        qps.append(planner.export_qp())
    (_, _, G1, l1, _), (_, _, G2, l2, _) = qps
    assert G1.shape == G2.shape
    changed = ~np.all(np.isclose(G1, G2), axis=1)
    assert changed.any()
    np.testing.assert_allclose(G2[changed], cfg.stale_collision_price * G1[changed])
    np.testing.assert_allclose(l2[changed], cfg.stale_collision_price * l1[changed])
    np.testing.assert_allclose(plans[0].positions, plans[1].positions, atol=1e-6)


def _cut_off(plane: str, goals: list, cut: tuple[float, float], steps: int = 60):
    """Two agents flying to `goals` from the far sides of a 12 m box, unable to hear each other
    during `cut` (s): each keeps the other's last APT, cooperative until silent_after (0.6 s)
    and then held where the other would brake to with what it announced kept, as AgentRunner
    does. Returns the smallest true separation and each agent's distance to its goal."""
    cfg = PlannerConfig(stale_plane=plane, time_budget_ms=math.inf)
    starts = [-np.asarray(g, float) * [1, 1, 0] + [0, 0, 1] for g in goals]
    x = [np.concatenate([s, np.zeros(3)]) for s in starts]
    u = [np.zeros(3), np.zeros(3)]
    planners = [Planner(i, cfg) for i in range(2)]
    heard = [hold_apt(1 - i, x[1 - i][:3], cfg) for i in range(2)]  # what i holds of the other
    d_min = math.inf
    for step in range(steps):
        t = step * cfg.h
        outs = []
        for i in range(2):
            a = heard[i]
            if t - a.t0 - cfg.h > 0.6 + 1e-9:  # silent: held where it brakes to
                held = a.points.copy()
                held[4:] = held[3]
                a = APT(a.agent_id, a.t0, a.h, held, False, announced=a.points)
            hull = box_hull(-6, 6, -6, 6, goals[i])
            outs.append(planners[i].step(PlanInput(t, x[i], hull, [a], u[i])))
        for i, out in enumerate(outs):
            P, V = rollout(x[i], out.u[None], cfg.h)
            x[i], u[i] = np.concatenate([P[0], V[0]]), out.u
        if not cut[0] <= t < cut[1]:
            heard = [outs[1].apt, outs[0].apt]
        d_min = min(d_min, float(scaled_distance(x[0][:3], x[1][:3], cfg.theta_z)))
    return d_min, [float(np.linalg.norm(x[i][:3] - goals[i])) for i in range(2)], cfg.r_safe


@pytest.mark.parametrize("cut", [(1.0, 4.0), (1.6, 4.6), (2.4, 5.4)])
@pytest.mark.parametrize("way", ["crossing", "head-on"])
def test_a_pair_cut_off_from_each_other_keeps_to_the_plane_it_last_shared(cut, way) -> None:
    """A partition as the pair meet: each side draws the pair's plane from the last plans they
    exchanged (stale_plane = "shared"), so the two halves still add up to r'_min however each
    has flown since. From our latest plan instead, the planes differ and the pair collide."""
    goals = [[4.0, 0.0, 1.0], [0.0, 4.0, 1.0]] if way == "crossing" else [[4.0, 0.0, 1.0]] * 2
    if way == "head-on":
        goals[1] = [-4.0, 0.1, 1.0]
    d_min, left, r_safe = _cut_off("shared", goals, cut)
    assert d_min >= r_safe, d_min
    assert max(left) < 0.1, left  # and both get there
    d_latest, _, _ = _cut_off("latest", goals, cut)
    assert d_latest < 0.3, d_latest


# --------------------------------------------------------------------------------- start-up


def test_the_first_step_announces_a_braking_plan_then_solves() -> None:
    """No neighbour's APT is known on a first step: the agent publishes where it will be while
    braking (here, at rest: where it is) and solves from the next step on."""
    cfg = PlannerConfig(time_budget_ms=math.inf)
    planner = Planner(0, cfg)
    hull = box_hull(-3, 3, -3, 3, [2.0, 0.0, 1.0])
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    first = planner.step(PlanInput(0.0, x, hull, [], np.zeros(3)))
    assert first.diag.rung == 0 and planner.counters["rung0"] == 1
    np.testing.assert_allclose(first.u, 0.0)
    np.testing.assert_allclose(first.apt.points, np.tile(x[:3], (cfg.K, 1)), atol=1e-12)
    second = planner.step(PlanInput(cfg.h, x, hull, [], first.u))
    assert second.diag.rung == 1 and second.u[0] > 0
    # Moving when it (re)starts: the announcement brakes within the limits and stops.
    moving = Planner(1, cfg).step(PlanInput(0.0, np.r_[0, 0, 1, 0.8, 0, 0], hull, [], np.zeros(3)))
    assert moving.diag.rung == 0 and -cfg.a_max - 1e-9 <= moving.u[0] < 0
    assert np.linalg.norm(moving.velocities[-1]) < 1e-9


# --------------------------------------------------------------------------------- shortfalls


def _squeezed(cfg: PlannerConfig, given: np.ndarray | None = None, age_steps: float = 1.0):
    """Agent 0 against the wall x <= 0.05 with neighbour 1 held at x = 0.2: its half of the
    separation (x <= 0.1 - 0.2 = -0.1 in the paper's rule) is out of the hull's reach."""
    hull = box_hull(-0.05, 3.0, -3, 3, [0.0, 0.0, 1.0])
    neighbour = hold_apt(1, np.array([0.2, 0.0, 1.0]), cfg, t0=-age_steps * cfg.h)
    if given is not None:
        neighbour = APT(1, neighbour.t0, cfg.h, neighbour.points, shortfall=given)
    planner = Planner(0, cfg)
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    return planner, planner.step(PlanInput(0.0, x, hull, [neighbour], np.zeros(3)))


def test_a_plan_that_gives_up_part_of_its_half_says_how_much_per_step() -> None:
    cfg = paper_config(shortfall_margin=True, first_step_collision_price=1.0)
    _, out = _squeezed(cfg)
    assert out.diag.rung == 2 and set(out.shortfalls) == {1}
    got = out.shortfalls[1]
    assert got.shape == (cfg.K,) and got.max() > 0.01
    # The same figure from the plan itself: how far each point is from its half-space
    # x <= (x_bar_0 + 0.2) / 2 - 0.2, with x_bar_0 the own free response (at rest: 0).
    want = np.clip(out.positions[:, 0] - (0.0 + 0.2) / 2 + 0.2, 0.0, None)
    np.testing.assert_allclose(got, want, atol=2e-3)
    assert np.all(got <= cfg.r_safe / 2)
    roomy = box_hull(-3, 3, -3, 3, [-1, 0, 1])
    free = Planner(0, cfg).step(PlanInput(0.0, np.r_[-1, 0, 1, 0, 0, 0], roomy, [], np.zeros(3)))
    assert free.diag.rung == 1 and free.shortfalls == {}


def test_a_neighbours_shortfall_is_kept_on_top_of_our_half_if_fresh() -> None:
    """Rows against a neighbour that gave up s_k at our step times ask s_k more; from a stale
    APT they do not (its rows are priced up instead), nor with shortfall_margin off."""
    # Fresh rows priced alike at every step (step_price_exponent inf): the bounds compared are
    # in metres at every step.
    cfg = PlannerConfig(
        announce_first_step=False, time_budget_ms=math.inf, step_price_exponent=math.inf
    )
    given = np.linspace(0.0, 0.14, cfg.K)
    rows = {}
    for name, c, g, age in [
        ("none", cfg, None, 1.0),
        ("fresh", cfg, given, 1.0),
        ("stale", cfg, given, 3.0),
        ("off", msgspec.structs.replace(cfg, shortfall_margin=False), given, 1.0),
        ("stale-none", cfg, None, 3.0),
    ]:
        planner, _ = _squeezed(c, g, age)
        rows[name] = planner.export_qp()[3][-cfg.K :]  # the neighbour's rows are the last
    # One step old, point k+1 of its APT is our step k: the shortfall shifts by one.
    expected = np.r_[given[1:], given[-1]]
    np.testing.assert_allclose(rows["fresh"] - rows["none"], expected, atol=1e-12)
    np.testing.assert_allclose(rows["off"], rows["none"])
    np.testing.assert_allclose(rows["stale"], rows["stale-none"])


def test_a_shortfall_counts_only_what_falls_short_of_our_own_half() -> None:
    """Asked by a neighbour to carry its shortfall on top of our half, and boxed in so that we
    carry neither, we report only our own half's shortfall: echoed back, the neighbour's own
    deficit went to and fro in a boxed pair (which could carry it no better) and the requests
    grew step by step in a crowd (a generated bottleneck: 9 pairs of plans short)."""
    cfg = paper_config(shortfall_margin=True, first_step_collision_price=1.0)
    asked = np.full(cfg.K, 0.1)
    _, out = _squeezed(cfg, asked)
    assert out.diag.rung == 2 and set(out.shortfalls) == {1}
    own_half = np.clip(out.positions[:, 0] - (0.0 + 0.2) / 2 + 0.2, 0.0, cfg.r_safe / 2)
    np.testing.assert_allclose(out.shortfalls[1], own_half, atol=2e-3)
    assert out.shortfalls[1].max() < own_half.max() + 0.05  # not the 0.1 asked on top


# ------------------------------------------------------------------ non-cooperative neighbours


def _backed_off_beside_a_stopped_neighbour(relinearise: bool, outside: bool = True):
    """Agent 0 planned last step to back off (towards x = -1.5); now it is at rest 0.45 m above
    a stopped, non-cooperative neighbour, its sub-goal is ahead, the hull ends just behind it
    (x >= -0.1) and the tube service says the agent is outside the tube's part that stays
    admissible (a wall is closing in: tube rows soft). Rows along the previous plan's side (back
    and up from the neighbour) ask for x <= -0.2 late in the horizon, out of the hull; along the
    current relative position (straight up) they ask only y >= ~0.2, which the hull allows."""
    cfg = PlannerConfig(
        announce_first_step=False, time_budget_ms=math.inf, noncooperative_relinearise=relinearise
    )
    planner = Planner(0, cfg)
    x = np.array([0.0, 0.25, 1.0, 0.0, 0.0, 0.0])
    behind = box_hull(-3, 3, -3, 0.4, [-1.5, 0.25, 1.0])
    planner.step(PlanInput(0.0, x, behind, [], np.zeros(3)))
    stopped = np.tile([0.0, -0.2, 1.0], (cfg.K, 1))
    neighbour = APT(1, 0.0, cfg.h, stopped, cooperative=False)
    ahead = dataclasses.replace(box_hull(-0.1, 3, -3, 0.4, [2.0, 0.25, 1.0]), outside=outside)
    out = planner.step(PlanInput(cfg.h, x, ahead, [neighbour], np.zeros(3)))
    return cfg, planner, out, stopped


def test_a_locked_side_against_a_non_cooperative_neighbour_is_relinearised() -> None:
    cfg, planner, out, stopped = _backed_off_beside_a_stopped_neighbour(relinearise=True)
    assert planner.counters["relinearised"] == 1
    assert "non-cooperative rows from the current position" in out.diag.status
    assert out.diag.max_violation < 1e-3
    assert out.positions[-1, 0] > 0.3  # on towards the sub-goal, past the neighbour
    gap = scaled_distance(out.positions, stopped, cfg.theta_z)
    assert gap.min() >= cfg.r_safe - 1e-3  # it keeps the whole separation alone
    assert sum(planner.counters[f"rung{r}"] for r in range(4)) == 2  # one rung per step


def test_without_relinearising_the_same_step_leaves_its_rows() -> None:
    _, planner, out, _ = _backed_off_beside_a_stopped_neighbour(relinearise=False)
    assert out.diag.rung == 2 and out.diag.max_violation > 0.05
    assert planner.counters["relinearised"] == 0


def test_inside_the_tube_the_previous_plans_side_is_kept() -> None:
    """A silent neighbour may still be flying (its APTs lost, not it): only when the agent is
    outside the tube, where the tube is what gives way, is another side tried."""
    _, planner, out, _ = _backed_off_beside_a_stopped_neighbour(relinearise=True, outside=False)
    assert planner.counters["relinearised"] == 0
    assert "non-cooperative" not in out.diag.status


@pytest.mark.parametrize(
    ("z_max", "sideways"),
    [
        (1.9, True),  # 0.9 m: taller than theta_z r'_min = 0.8 m, lower once tightened
        (1.7, True),  # 0.7 m: lower than theta_z r'_min itself
        (2.6, False),  # 1.6 m: a vertical separation fits, rows keep their z
    ],
)
def test_a_band_too_low_for_a_vertical_separation_separates_sideways(
    z_max: float, sideways: bool
) -> None:
    """planar_normals = "auto": an agent 0.3 m above a hovering neighbour moves away sideways
    when its band, less the altitude rows' margins, cannot hold theta_z (r'_min + 2 buffer)
    in z; a pair pushed apart vertically there only meets the floor and the ceiling."""
    cfg = msgspec.structs.replace(PlannerConfig(), time_budget_ms=math.inf)
    planner = Planner(0, cfg)
    above = np.array([0.0, 0.0, 1.45])
    hull = box_hull(-2, 2, -2, 2, above, z=(1.0, z_max))
    neighbour = hold_apt(1, [0.05, 0.0, 1.15], cfg, t0=0.0)
    x0 = np.concatenate([above, np.zeros(3)])
    planner.step(PlanInput(0.0, x0, hull, [neighbour], np.zeros(3)))  # announces a hover
    out = planner.step(PlanInput(cfg.h, x0, hull, [hold_apt(1, [0.05, 0, 1.15], cfg)], np.zeros(3)))
    rise = float(out.positions[-1, 2] - above[2])
    side = float(abs(out.positions[-1, 0] - above[0]))
    if sideways:
        assert abs(rise) < 1e-6 and side > 0.1, (rise, side)
    else:
        assert rise > 0.1, (rise, side)


def test_a_slack_problem_daqp_cannot_solve_goes_to_osqp_not_to_the_fallback(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The slack QP is always feasible; when DAQP fails on it (cycling, iteration limit) the
    step is still planned on the slack rung, by OSQP on the same problem, not by the fallback."""
    cfg = msgspec.structs.replace(PlannerConfig(), time_budget_ms=math.inf)
    planner = Planner(0, cfg)
    failed = QPResult(x=None, ok=False, status="iteration limit", iterations=4001,
                                  solve_ms=0.0)  # fmt: skip
    monkeypatch.setattr(planner.problems.slack, "solve", lambda time_limit_s=0.0: failed)
    hull = box_hull(-2, 2, -0.5, 0.5, [1.5, 0.0, 1.0])
    x0 = np.array([0.0, 0.9, 1.0, 0.0, 0.0, 0.0])  # outside its hull: straight to the slack rung
    hull = HullConstraint(A=hull.A, b=hull.b, z_min=0.5, z_max=1.5, subgoal=hull.subgoal,
                          outside=True)  # fmt: skip
    planner.step(PlanInput(0.0, x0, hull, [], np.zeros(3)))  # the first step announces
    out = planner.step(PlanInput(cfg.h, x0, hull, [], np.zeros(3)))
    assert out.diag.rung == 2, out.diag.status
    assert out.diag.status.startswith("hull outside") and "iteration limit; osqp" in out.diag.status
    assert planner.counters["slack_backup"] == 1
    assert out.velocities[0][1] < 0  # heading back in, as the slack plan does


@pytest.mark.slow  # 30 agents for 1.2 s: kept out of `make check`'s two minutes
def test_a_generated_start_that_made_daqp_cycle_never_falls_back() -> None:
    """tests/scenarios/gen-curved-84.toml (battery seed 0): 30 agents packed at the start; at
    0.8 s one agent's slack QP took DAQP past its iteration limit warm and cold, and the
    fallback plan then flew it 8 cm out of the tube."""
    path = str(Path(__file__).parent / "scenarios" / "gen-curved-84.toml")
    metrics = simulate(resolve(path, ["run.duration=1.2"])).metrics
    assert metrics.fallbacks.get("3", 0) == 0, metrics.fallbacks
    assert metrics.fallbacks.get("2", 0) > 0  # the slack rung was needed: the case is hard
