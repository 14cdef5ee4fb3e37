"""Planning for the moment a command lands: the world flies schedules by time, the agent's lead
follows its measured response, and an agent that cannot keep up slows down (agents.lead)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.lead import CommandLead
from agents.runner import AgentRunner
from swarm_runtime.config.agent import AgentConfig
from swarm_runtime.config.planner import PlannerConfig
from swarm_runtime.convert import hull_to_msg
from swarm_runtime.geometry import HullConstraint
from swarm_runtime.messages import Command
from swarm_runtime.world import InputSchedule, World, exact_step, fly, state_msg

CFG = PlannerConfig(sigma=0.0)
H = CFG.h
DT = 0.02  # the world's wall-clock integration step


def _world(x0: np.ndarray) -> World:
    return World(initial={0: x0}, exit_slots={0: np.array([50.0, 0.0, 1.0])}, a_max=CFG.a_max)


def test_a_schedule_takes_effect_at_its_start_within_a_step_and_changes_input_every_h() -> None:
    x0 = np.array([0.0, 0.0, 1.0, 0.5, 0.0, 0.0])
    w = _world(x0)
    w.set_command(0, np.array([0.3, 0.0, 0.0]))
    u = np.array([[1.0, 0.0, 0.0], [-1.0, 0.5, 0.0], [0.0, 0.0, 0.2]])
    w.schedule_command(0, u, start=0.013, h=H, valid_until=0.013 + 2.5 * H, landed=0.004)
    for _ in range(25):
        w.step(DT)
    # Exactly: 13 ms of the old command, then each input for its h, the last one until 0.5 s.
    want = exact_step(x0, np.array([0.3, 0.0, 0.0]), 0.013)
    for k, dt in enumerate([H, H, 0.5 - 0.013 - 2 * H]):
        want = exact_step(want, u[k], dt)
    np.testing.assert_allclose(w.snapshot().truth[0], want, atol=1e-12)
    assert w.late_commands[0] == 0


def test_a_late_schedule_is_flown_by_time_from_when_it_landed_and_counted() -> None:
    x0 = np.zeros(6)
    w = _world(x0)
    u = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    w.schedule_command(0, u, start=0.0, h=H, valid_until=2.5 * H, landed=0.25)
    for _ in range(20):
        w.step(DT)
    # Nothing until it landed at 0.25 s; by then the plan is in its second input.
    want = exact_step(x0, np.zeros(3), 0.25)
    want = exact_step(want, u[1], 0.4 - 0.25)
    np.testing.assert_allclose(w.snapshot().truth[0], want, atol=1e-12)
    assert w.late_commands[0] == 1 and w.late_by == [pytest.approx(0.25)]


def test_an_expired_schedule_brakes_to_a_hover() -> None:
    w = _world(np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0]))
    w.schedule_command(0, np.zeros((1, 3)), start=0.0, h=H, valid_until=0.1, landed=0.0)
    for _ in range(100):
        w.step(DT)
    assert np.linalg.norm(w.snapshot().truth[0][3:]) < 1e-9


def test_fly_is_one_exact_step_when_nothing_changes() -> None:
    """The sim clock's path: a held command gives the same bits as before schedules existed."""
    x = np.array([0.1, 0.2, 1.0, 0.3, -0.2, 0.0])
    held = InputSchedule(np.array([[0.4, -0.1, 0.05]]), valid_until=10.0)
    assert np.array_equal(fly(x, held, 0.2, H), exact_step(x, held.inputs[0], H))


def _box_hull() -> object:
    A = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    h = HullConstraint(A=A, b=np.array([20.0, 5.0, 2.0, 2.0]), z_min=0.5, z_max=1.5,
                       subgoal=np.array([10.0, 0.0, 1.0]))  # fmt: skip
    return hull_to_msg(h, 0, 0, 1)


def _fly_swarm_of_one(lead_s: float, response_s: float, steps: int = 12) -> list[float]:
    """One agent and a world: each command lands `response_s` after the state it was planned
    from; the agent leads by `lead_s`. Returns how far the vehicle is, at each plan's second
    point in time, from where that plan put it."""
    x0 = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    world = _world(x0)
    runner = AgentRunner(0, CFG, AgentConfig(start_wait=0.0), others=[])
    hull = _box_hull()
    errors: list[float] = []
    pending: list[tuple[float, Command]] = []
    planned: list[tuple[float, np.ndarray]] = []
    lead_ns = round(lead_s * 1e9)
    for n in range(round(steps * H / DT) + 1):
        t = round(world.t / DT) * DT
        for at, cmd in [p for p in pending if p[0] <= t + 1e-9]:
            inputs = np.array([cmd.u, *cmd.then])
            start = cmd.start_ns * 1e-9  # type: ignore[operator]
            world.schedule_command(0, inputs, start, H, cmd.valid_until_ns * 1e-9, at)
            pending.remove((at, cmd))
        truth = world.snapshot().truth[0]
        for _when, p in [q for q in planned if abs(q[0] - t) < 1e-9]:
            errors.append(float(np.linalg.norm(truth[:3] - p)))
        if n % round(H / DT) == 0:
            t_ns = round(t * 1e9)
            out = runner.step(t_ns, state_msg(0, truth, t_ns, n + 1), hull, {}, lead_ns=lead_ns,
                              schedule=True)  # fmt: skip
            pending.append((t + response_s, out.cmd))
            planned.append((t + lead_s + H, out.plan.positions[0]))
        world.step(DT)
    return errors[3:]  # after the first (announced) steps


def test_a_plan_made_for_when_its_command_lands_is_flown_as_planned() -> None:
    on_time = _fly_swarm_of_one(lead_s=0.06, response_s=0.05)
    assert len(on_time) >= 5 and max(on_time) < 1e-9
    blind = _fly_swarm_of_one(lead_s=0.0, response_s=0.05)  # planned as if it landed at once
    assert max(blind) > 1e-3


def _respond(lead: CommandLead, seq: int, response_s: float) -> None:
    """Command `seq` planned with the current lead, then the vehicle's report of it, twice (every
    measured state repeats the newest command's landing until the next one)."""
    lead.planned(seq, lead.lead_s)
    lead.landed(seq, response_s)
    lead.landed(seq, response_s)


def test_the_lead_covers_the_measured_response_on_a_grid_and_comes_down_slowly() -> None:
    cfg = AgentConfig(lead_window=5, lead_quantile=0.9, lead_guard_ms=2.0, lead_grid_ms=10.0)
    lead = CommandLead(H, CFG.v_max, CFG.a_max, cfg)
    for seq in range(1, 6):
        _respond(lead, seq, 0.033)  # 33 ms from measurement to landing
    assert lead.lead_s == pytest.approx(0.04) and lead.speed_share == 1.0
    assert lead.late_steps == 1  # the first, planned with no lead; each counted once
    leads = []
    for seq in range(6, 19):  # quicker now: 5 ms
        _respond(lead, seq, 0.005)
        leads.append(round(lead.lead_s, 6))
    # The window's 90 % quantile needs less from the 4th quick command on; the lead comes down
    # one grid step once a whole window (5) has needed less, then again after another window.
    assert leads == [0.04] * 7 + [0.03] * 5 + [0.02]
    assert lead.late_steps == 1


def test_an_agent_that_cannot_keep_up_slows_down_gradually_and_not_below_the_floor() -> None:
    cfg = AgentConfig(lead_window=3, min_speed_share=0.3)
    lead = CommandLead(H, CFG.v_max, CFG.a_max, cfg)
    shares = []
    for seq in range(1, 13):
        _respond(lead, seq, 0.4)  # twice the step, four times the most it may lead by
        shares.append(lead.speed_share)
    assert lead.lead_s == pytest.approx(cfg.lead_max_share * H)
    assert lead.late_steps == 12
    step = 0.5 * CFG.a_max * H / CFG.v_max
    assert all(a - b <= step + 1e-12 for a, b in zip([1.0, *shares], shares, strict=False))
    assert shares[-1] == pytest.approx(max(0.1 / 0.402, 0.3))
    for seq in range(13, 30):  # it keeps up again: back to full speed, gradually
        _respond(lead, seq, 0.02)
    assert lead.speed_share == 1.0


def test_the_state_observer_follows_a_plan_made_between_two_of_its_steps() -> None:
    """A lead that changes from one step to the next puts the new plan between two steps of
    the previous one: the observer still corrects that plan's state there (interpolated by its
    own inputs) instead of restarting from the raw, noisy measurement."""
    from agents.planner import PlanInput, Planner
    from agents.planner.estimator import estimate, predicted

    planner = Planner(0, CFG)
    hull = HullConstraint(A=np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]),
                          b=np.array([20.0, 5.0, 2.0, 2.0]), z_min=0.5, z_max=1.5,
                          subgoal=np.array([10.0, 0.0, 1.0]))  # fmt: skip
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    out = None
    for k in range(3):
        out = planner.step(
            PlanInput(t=k * H, state=x, hull=hull, neighbours=[], u_prev=np.zeros(3))
        )
        x = np.concatenate([out.positions[0], out.velocities[0]])
    assert out is not None
    t = 3 * H + 0.013  # 13 ms past the previous plan's first step
    true = fly(np.concatenate([out.positions[0], out.velocities[0]]),
               InputSchedule(out.inputs[1:2]), 3 * H, 0.013)  # fmt: skip
    np.testing.assert_allclose(predicted(planner.state.plan, H, t, between=True), true, atol=1e-12)
    noisy = true + np.array([0.05, -0.05, 0.0, 0.0, 0.0, 0.0])
    state = planner.state
    estimated, _ = estimate(CFG, state.plan, state.filtered, t, noisy, between=True)
    assert np.linalg.norm(estimated[:3] - true[:3]) < 0.5 * 0.05 * math.sqrt(2)
    # A plan not flown by time (a vehicle's own controller follows its setpoints): between its
    # steps the observer has nothing to compare with and takes the measurement.
    assert predicted(planner.state.plan, H, t) is None


def test_the_state_observer_follows_a_plan_made_less_than_a_step_after_the_last() -> None:
    """Planning slots jitter on a busy core: a plan made 0.16 s after the last (h = 0.2 s)
    lies before that plan's first step. The observer flies the last plan from the state it was
    made from, by its first input, instead of restarting from the raw measurement (which put a
    true centre 5 cm off its estimate and out of a 0.2 m altitude band on one core)."""
    from agents.planner import PlanInput, Planner
    from agents.planner.estimator import estimate, predicted

    planner = Planner(0, CFG)
    hull = HullConstraint(A=np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]),
                          b=np.array([20.0, 5.0, 2.0, 2.0]), z_min=0.5, z_max=1.5,
                          subgoal=np.array([10.0, 0.0, 1.0]))  # fmt: skip
    x = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    for k in range(3):
        out = planner.step(
            PlanInput(t=k * H, state=x, hull=hull, neighbours=[], u_prev=np.zeros(3))
        )
        x = np.concatenate([out.positions[0], out.velocities[0]])
    plan = planner.state.plan
    assert plan is not None and plan.start is not None
    dt = 0.8 * H
    t = plan.t + dt
    true = fly(plan.start, InputSchedule(plan.inputs[0:1]), plan.t, dt)
    np.testing.assert_allclose(predicted(plan, H, t, between=True), true, atol=1e-12)
    noisy = true + np.array([0.05, -0.05, 0.0, 0.0, 0.0, 0.0])
    estimated, _ = estimate(CFG, plan, planner.state.filtered, t, noisy, between=True)
    assert np.linalg.norm(estimated[:3] - true[:3]) < 0.5 * 0.05 * math.sqrt(2)
    assert predicted(plan, H, t) is None  # not flown by time: the measurement, as before
