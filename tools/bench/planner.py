"""`python -m tools.bench planner [--json] [--steps N] [--seed S] [--cvxpy-every N]`.

A fixed, seeded synchronous loop: 12 agents in a 2 m wide, 10 m long straight corridor, two groups
of 6 crossing head-on, so that many steps have active collision rows. Every agent plans with its
neighbours' APTs of the previous step and the exact double integrator applies its command. Timed:
the planner's own total step time (assembly + solve), per agent step. Runs: risk-aware activation
with each backend, and the always-on (BVC) baseline with the default backend. A sample of the
steps is re-solved as the same QP written plainly in cvxpy, for comparison.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.apt import APT
from agents.collision import scaled_distance
from agents.model import rollout
from agents.planner import PlanInput, Planner
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.geometry import HullConstraint

HALF_WIDTH = 1.0  # corridor |y| <= 1 (2 m wide)
HALF_LENGTH = 5.0  # corridor |x| <= 5 (10 m long)
ALTITUDE = 1.0


@dataclass
class LoopResult:
    times_ms: np.ndarray
    rungs: np.ndarray
    d_min: float
    reached: int
    steps: int
    qps: list[tuple[np.ndarray, ...]]
    qp_ms: list[float]
    captured: tuple[Planner, PlanInput] | None = None  # agent 0's planner and input at a step


def corridor_hull(goal: np.ndarray) -> HullConstraint:
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    b = np.array([HALF_LENGTH, HALF_LENGTH, HALF_WIDTH, HALF_WIDTH])
    # the goal is the agent's own end: there it stays (what an exit slot is in a tube)
    return HullConstraint(A=A, b=b, z_min=0.5, z_max=1.5, subgoal=goal, is_final=True)


def scenario(seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Two groups of 6 (2 columns x 3 lanes) at the corridor ends; goals: the far group's slots."""
    rng = np.random.default_rng(seed)
    slots = [(x, y) for x in (4.3, 3.6) for y in (-0.6, 0.0, 0.6)]
    starts, goals = [], []
    for side in (-1.0, 1.0):
        for x, y in slots:
            jitter = rng.uniform(-0.04, 0.04, size=2)
            starts.append(np.array([side * x + jitter[0], y + jitter[1], ALTITUDE]))
            goals.append(np.array([-side * x, y + rng.uniform(-0.03, 0.03), ALTITUDE]))
    return starts, goals


def run_loop(
    cfg: PlannerConfig, steps: int, seed: int, cvxpy_every: int = 0, capture_at: int = -1
) -> LoopResult:
    starts, goals = scenario(seed)
    n = len(starts)
    planners = [Planner(i, cfg) for i in range(n)]
    x = [np.concatenate([s, np.zeros(3)]) for s in starts]
    u = [np.zeros(3) for _ in range(n)]
    apts = [APT(i, -cfg.h, cfg.h, np.tile(s, (cfg.K, 1))) for i, s in enumerate(starts)]
    hulls = [corridor_hull(g) for g in goals]
    times, rungs, qps, qp_ms = [], [], [], []
    captured = None
    d_min = np.inf
    for step in range(steps):
        t = step * cfg.h
        outs = []
        for i in range(n):
            others = [apts[j] for j in range(n) if j != i]
            inp = PlanInput(t, x[i], hulls[i], others, u[i])
            if step == capture_at and i == 0:
                captured = (planners[i], inp)
            out = planners[i].step(inp)
            outs.append(out)
            times.append(out.diag.total_ms)
            rungs.append(out.diag.rung)
            if cvxpy_every and (step * n + i) % cvxpy_every == 0 and out.diag.rung == 1:
                qps.append(planners[i].export_qp())
                qp_ms.append(out.diag.total_ms)
        for i, out in enumerate(outs):
            P, V = rollout(x[i], out.u[None], cfg.h)
            x[i], u[i], apts[i] = np.concatenate([P[0], V[0]]), out.u, out.apt
        pos = np.array([xi[:3] for xi in x])
        d = scaled_distance(pos[:, None], pos[None], cfg.theta_z) + np.eye(n) * 1e9
        d_min = min(d_min, float(d.min()))
    reached = sum(np.linalg.norm(x[i][:3] - goals[i]) < 0.1 for i in range(n))
    return LoopResult(
        np.array(times), np.array(rungs), d_min, int(reached), steps, qps, qp_ms, captured
    )


def after_sleep(planner: Planner, inp: PlanInput, pauses_s: tuple[float, ...]) -> dict[str, float]:
    """One step's wall time (median of 30, ms) hot and right after sleeping: a process that
    plans once a step sleeps in between, and on the 2-core VMs a step after any sleep runs
    at a fraction of its hot speed (caches and predictors lost across the context switch)."""
    out = {}
    for pause in (0.0, *pauses_s):
        times = []
        for _ in range(30):
            if pause:
                time.sleep(pause)
            t0 = time.perf_counter()
            planner.step(inp)
            times.append((time.perf_counter() - t0) * 1e3)
        out["hot" if pause == 0.0 else f"after_{pause * 1e3:g}ms"] = round(
            float(np.median(times)), 3
        )
    return out


def summary(res: LoopResult) -> dict[str, Any]:
    t = res.times_ms
    return {
        "solves": int(t.size),
        "mean_ms": round(float(t.mean()), 4),
        "p50_ms": round(float(np.percentile(t, 50)), 4),
        "p99_ms": round(float(np.percentile(t, 99)), 4),
        "max_ms": round(float(t.max()), 4),
        "fallbacks": int(np.count_nonzero(res.rungs > 1)),
        "rung3": int(np.count_nonzero(res.rungs == 3)),
        "d_min": round(res.d_min, 4),
        "reached": res.reached,
    }


def time_cvxpy(qps: list[tuple[np.ndarray, ...]]) -> list[float]:
    """Each sampled QP written plainly in cvxpy (build + solve with OSQP), wall time in ms."""
    import cvxpy as cp

    out = []
    for H, f, G, l, u in qps:
        t0 = time.perf_counter()
        U = cp.Variable(H.shape[0])
        lo, hi = np.isfinite(l), np.isfinite(u)
        cons = []
        if lo.any():
            cons.append(G[lo] @ U >= l[lo])
        if hi.any():
            cons.append(G[hi] @ U <= u[hi])
        prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(U, cp.psd_wrap(H)) + f @ U), cons)
        prob.solve(solver=cp.OSQP, eps_abs=1e-4, eps_rel=1e-4, polish=False)
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def run(as_json: bool, argv: list[str]) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="python -m tools.bench planner")
    p.add_argument("--steps", type=int, default=250)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--cvxpy-every", type=int, default=40, help="re-solve every Nth agent step")
    a = p.parse_args(argv)
    base = PlannerConfig()
    per_backend = {}
    for backend in ("daqp", "osqp"):
        cfg = PlannerConfig(solver=backend, activation="risk")
        every = a.cvxpy_every if backend == base.solver else 0
        capture = 40 if backend == base.solver else -1
        per_backend[backend] = run_loop(cfg, a.steps, a.seed, every, capture_at=capture)
    default = per_backend[base.solver]
    always = run_loop(PlannerConfig(solver=base.solver, activation="always"), a.steps, a.seed)
    result = summary(default)
    result["always"] = summary(always)
    result["always_over_risk_mean"] = round(result["always"]["mean_ms"] / result["mean_ms"], 3)
    result["backend"] = base.solver
    # The paper's rules exactly (activation at r'_min, rows from k_risk, per-step normals): what
    # the benchmark's time targets are set for; the defaults above add rows for safety.
    paper = run_loop(PlannerConfig(solver=base.solver).paper_rules(), a.steps, a.seed)
    result["paper_rules"] = summary(paper)
    paper_always = PlannerConfig(solver=base.solver, activation="always").paper_rules()
    result["paper_rules"]["always"] = summary(run_loop(paper_always, a.steps, a.seed))
    for backend, res in per_backend.items():
        result[backend] = summary(res)
    if default.captured is not None:
        result["step_after_sleep_ms"] = after_sleep(*default.captured, (0.001, 0.02, 0.2))
    cv = time_cvxpy(default.qps)
    result["cvxpy_samples"] = len(cv)
    result["cvxpy_over_ours_mean"] = round(float(np.mean(cv) / np.mean(default.qp_ms)), 1)
    if not as_json:
        _print_table(result)
    return result


def _print_table(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"planner step time (ms), default backend {result['backend']}")
    cols = ["solves", "mean_ms", "p50_ms", "p99_ms", "max_ms", "fallbacks", "d_min", "reached"]
    table.add_column("run")
    for c in cols:
        table.add_column(c, justify="right")
    rows = [("risk (default)", result), ("always", result["always"])]
    rows += [(f"risk / {b}", result[b]) for b in ("daqp", "osqp")]
    for name, r in rows:
        table.add_row(name, *(str(r[c]) for c in cols))
    console = Console()
    console.print(table)
    console.print(
        f"always/risk mean: {result['always_over_risk_mean']}   "
        f"cvxpy/ours mean: {result['cvxpy_over_ours_mean']} ({result['cvxpy_samples']} samples)"
    )
    if "step_after_sleep_ms" in result:
        console.print(
            f"one step (median ms), hot and after sleeping: {result['step_after_sleep_ms']}"
        )
