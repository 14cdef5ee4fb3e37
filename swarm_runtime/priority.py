"""Real-time scheduling for the state-to-command path under the wall clock.

On a machine with few cores a state-to-command trip (world -> router -> agent -> router ->
world) waits behind whatever else is runnable: the tube service rebuilding hulls, the launcher
analysing the run. With `swarm launch --clock wall --rt-priority N` the processes on that path
run under SCHED_RR and preempt everything else: the agents at N, the message carriers (the
launcher's Zenoh router threads, the world, MAVLink point-mass vehicles) at N + 1, so a message
in flight never waits behind a solve. The tube service, the recorder and the launcher's own
Python thread stay at normal priority: their work is off the path (a hull stays valid for
several planning steps).

Linux threads inherit the policy of the thread that creates them, so a process sets it on its
main thread before it opens its Zenoh session: the session's runtime threads inherit it.
Only for the wall clock: a sim-clock run uses all the CPU it can get, and real-time processes
that never sleep would starve the machine.
"""

from __future__ import annotations

import os

POLICY = os.SCHED_RR


class PriorityError(RuntimeError):
    """The real-time priority asked for is out of range or not permitted here."""


def priority_range() -> tuple[int, int]:
    return os.sched_get_priority_min(POLICY), os.sched_get_priority_max(POLICY)


def range_problem(priority: int, headroom: int = 0) -> str:
    """Why `priority` (and `headroom` levels above it) is not a real-time priority (one line),
    or "" when it is one."""
    lo, hi = priority_range()
    if lo <= priority <= hi - headroom:
        return ""
    return f"--rt-priority must be in {lo}..{hi - headroom}, not {priority}"


def set_realtime(priority: int) -> None:
    """Put the calling thread (and every thread it creates from now on) under SCHED_RR."""
    if problem := range_problem(priority):
        raise PriorityError(problem)
    try:
        os.sched_setscheduler(0, POLICY, os.sched_param(priority))
    except PermissionError:
        raise PriorityError(
            f"real-time priority {priority} is not permitted for this user: run as root, grant "
            f"CAP_SYS_NICE, or raise the limit (ulimit -r {priority})"
        ) from None


def set_normal() -> None:
    """The calling thread back to the default time-sharing policy."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def realtime_problem(priority: int) -> str:
    """Whether this process may use `priority` (tried on the calling thread, then undone):
    one line saying why not, or "" when it may."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        set_realtime(priority)
    except PriorityError as exc:
        return str(exc)
    os.sched_setscheduler(0, policy, param)
    return ""


def thread_policies(pid: int) -> dict[int, int]:
    """Scheduling policy of each thread of a process (thread id -> os.SCHED_*)."""
    out: dict[int, int] = {}
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except FileNotFoundError:
        return out
    for tid in tids:
        try:
            out[tid] = os.sched_getscheduler(tid)
        except (ProcessLookupError, PermissionError):
            continue  # a thread that just ended
    return out
