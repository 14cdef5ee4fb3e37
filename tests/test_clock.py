"""Wall-clock planning slots: on the run clock, staggered, one plan per step."""

from __future__ import annotations

import pytest

from swarm_runtime.clock import SLOT_TOLERANCE_NS, Barrier, Inbox, PlanningSlots

MS = 1_000_000
H = 200 * MS  # planning step
FRAME = 20 * MS  # the world's 50 Hz measurements


def planned_frames(slots: PlanningSlots, frames: range) -> list[int]:
    """The frame stamps an agent plans from, fed every frame as run_wall is."""
    out, slot = [], None
    for t in frames:
        slot = slots.first_at_or_after(t) if slot is None else slot
        if slots.due(t, slot):
            out.append(t)
            slot = slots.after(t)
    return out


def test_one_plan_per_step_in_the_agents_slot() -> None:
    frames = range(0, 2_000 * MS, FRAME)
    got = planned_frames(PlanningSlots(H, 50 * MS), frames)
    assert got == [k * H + 60 * MS for k in range(10)]  # the first frame at or after 50 ms


def test_the_slot_does_not_depend_on_when_the_agent_started_listening() -> None:
    slots = PlanningSlots(H, 100 * MS)
    late = planned_frames(slots, range(1_340 * MS, 3_000 * MS, FRAME))
    early = planned_frames(slots, range(0, 3_000 * MS, FRAME))
    assert late == [t for t in early if t >= 1_340 * MS]


def test_staggered_phases_spread_twelve_agents_over_the_frames() -> None:
    """The launcher's phases i h / N: at most two of twelve agents plan from one 50 Hz frame
    (ten frames per step), whatever their start times (each one starts at its own frame)."""
    n = 12
    per_frame: dict[int, int] = {}
    for i in range(n):
        start = (7 * i % 5) * 260 * MS  # arbitrary, different start-up moments
        slots = PlanningSlots(H, round(i * H / n))
        for t in planned_frames(slots, range(start - start % FRAME, 4_000 * MS, FRAME)):
            if t >= 2_000 * MS:  # every agent has started
                per_frame[t] = per_frame.get(t, 0) + 1
    assert max(per_frame.values()) == 2
    assert sum(per_frame.values()) == n * 10


def test_a_rounded_stamp_just_before_the_slot_serves_it() -> None:
    slots = PlanningSlots(H, 100 * MS)
    assert slots.due(100 * MS - SLOT_TOLERANCE_NS // 2, 100 * MS)
    assert not slots.due(100 * MS - 2 * SLOT_TOLERANCE_NS, 100 * MS)
    assert slots.after(100 * MS - 3) == 300 * MS


def test_a_gap_in_the_measurements_is_planned_from_at_once_then_back_in_the_slot() -> None:
    """No measurements for 0.5 s (a lost state stream): no plans then (the vehicle brakes); the
    first measurement after the gap is planned from at once, the next one in the agent's slot."""
    frames = [t for t in range(0, 1_000 * MS, FRAME) if not 300 * MS < t < 800 * MS]
    got = planned_frames(PlanningSlots(H, 100 * MS), frames)  # type: ignore[arg-type]
    assert got == [100 * MS, 300 * MS, 800 * MS, 900 * MS]


def test_phase_wraps_and_period_must_be_positive() -> None:
    assert PlanningSlots(H, H + 10 * MS).phase_ns == 10 * MS
    with pytest.raises(ValueError):
        PlanningSlots(0)


def test_a_restarted_sender_replaces_its_old_session_and_late_old_messages_are_dropped() -> None:
    """seq counts within a sender's session: after a restart (a new session from seq 1) the old
    session's higher seqs must not hide the new messages, and its late messages are dropped."""
    box = Inbox()
    for seq in range(1, 26):
        box.add("hull", seq, f"old-{seq}", session=7)
    box.add("hull", 1, "new-1", session=8)
    assert box.latest("hull") == "new-1" and box.last_seq("hull") == 1
    box.add("hull", 26, "old-26", session=7)  # in flight when its sender died
    box.add("hull", 2, "new-2", session=8)
    assert box.latest("hull") == "new-2" and box.latest("hull", upto=1) == "new-1"
    box.add("apt", 3, "no-session")  # session 0 (logs written before sessions): seq alone
    assert box.latest("apt") == "no-session"


def test_a_barrier_takes_a_restarted_publishers_lower_seq() -> None:
    b = Barrier({"tube"})
    b.start(1, "tube")
    b.ack("tube", 1, "tube", {"hull": 25})
    b.start(2, "tube")
    b.ack("tube", 2, "tube", {"hull": 1})  # restarted: its new session counts from 1
    assert b.published == {"hull": 1}
