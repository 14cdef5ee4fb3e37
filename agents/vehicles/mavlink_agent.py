"""An agent process flying its own MAVLink vehicle (wall clock): the shell around the bridge.

Between planning steps the agent polls the bridge often, which streams 30 Hz setpoints sampled
from the current plan; every new LOCAL_POSITION_NED sample (already ENU) is published as the
agent's own state on agent/<i>/state, stamped in the run clock (`RunClock`), because the tube
service needs it and nobody else measures this vehicle now. At a planning step the agent plans
from its newest sample and hands the plan to the bridge.

When the vehicle is lost (`bridge.healthy` false) the agent says so (Event "vehicle.lost"),
stops commanding (the vehicle's own failsafe holds it, as PX4 does when offboard setpoints stop)
and from then on publishes a NON-cooperative APT holding its last known position, so neighbours
keep the whole separation from it instead of trusting a plan nobody flies. Once a second the
bridge's counters go out as an Event "mavlink", so the recording summarises the MAVLink traffic.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable

import numpy as np

from agents.runner import AgentOutput
from agents.vehicles.mavlink_bridge import MavlinkBridge
from agents.vehicles.run_clock import RunClock
from swarm_runtime.convert import apt_to_msg, vec
from swarm_runtime.messages import AgentState, ClockTick, Diag
from swarm_runtime.node import Node

POLL_S = 0.005  # longest sleep between bridge polls (the setpoint stream is 30 Hz)
REPORT_PERIOD_S = 1.0  # Event "mavlink" with the bridge counters
LOST_MARGIN_MAX = 0.5  # m: cap of the extra margin a lost vehicle asks its neighbours for

Plan = Callable[[AgentState], AgentOutput | None]


class VehicleLink:
    """One agent's vehicle in its wall loop. `plan(state)` is the agent's planning step."""

    def __init__(
        self,
        node: Node,
        agent_id: int,
        bridge: MavlinkBridge,
        clock: RunClock,
        *,
        h: float,
        horizon: int,
        a_max: float,
        state_timeout: float,
    ) -> None:
        self.node, self.keys, self.id = node, node.keys, agent_id
        self.bridge, self.clock = bridge, clock
        self.h, self.horizon, self.a_max = h, horizon, a_max
        self.state_timeout_ns = round(state_timeout * 1e9)
        self.state: AgentState | None = None  # newest own measurement, as published
        self.lost = False
        self._hold: tuple[np.ndarray, float] | None = None  # lost: (position, margin)
        self._telemetry_seen = 0
        self._next_report = time.monotonic() + REPORT_PERIOD_S
        self.deadlines_missed = 0

    # -- between planning steps ------------------------------------------------------------------

    def idle(self, until: float) -> None:
        """Pump the bus and poll the vehicle until monotonic time `until`."""
        while True:
            self.poll()
            left = until - time.monotonic()
            if left <= 0:
                return
            self.pump(min(POLL_S, left))

    def pump(self, timeout: float) -> None:
        for _key, msg in self.node.pump(timeout=timeout):
            if isinstance(msg, ClockTick) and msg.phase == "wall":
                self.clock.observe(msg.t_ns)

    def poll(self) -> None:
        """Stream the setpoint due now, publish a new telemetry sample, notice a lost vehicle."""
        self.bridge.poll(self.clock.now_s())
        seen = self.bridge.counters["telemetry_received"]
        if seen != self._telemetry_seen and self.clock.started and not self.lost:
            self._telemetry_seen = seen
            self._publish_state()
        if not self.lost and not self.bridge.healthy:
            self._lose()
        if time.monotonic() >= self._next_report:
            self._next_report += REPORT_PERIOD_S
            self.report()

    def wait_fresh(self, timeout: float) -> None:
        """Wait up to `timeout` for the next telemetry sample (as the world-plant agent waits for
        the next motion-capture frame), so the plan starts from a measurement milliseconds old."""
        seen, until = self._telemetry_seen, time.monotonic() + timeout
        while self._telemetry_seen == seen and time.monotonic() < until and not self.lost:
            self.pump(min(POLL_S, max(0.0, until - time.monotonic())))
            self.poll()

    def _publish_state(self) -> None:
        got = self.bridge.state()
        if got is None:
            return
        x, age = got
        key = self.keys.state(self.id)
        msg = AgentState(
            stamp_ns=max(0, self.clock.now_ns() - round(age * 1e9)),
            seq=self.node.next_seq(key),
            agent_id=self.id,
            p=vec(x[:3]),  # type: ignore[arg-type]
            vel=vec(x[3:]),  # type: ignore[arg-type]
        )
        self.node.put(key, msg, block=True)
        self.state = msg

    # -- planning steps --------------------------------------------------------------------------

    def step(self, plan: Plan) -> bool:
        """One planning step: plan from the newest sample and hand the plan to the vehicle; a
        lost vehicle instead repeats its non-cooperative hold. False if nothing was planned."""
        if self.lost:
            self._publish_hold()
            return False
        state, now_ns = self.state, self.clock.now_ns()
        if state is None or not self.clock.started:
            return False
        if now_ns - state.stamp_ns > self.state_timeout_ns:
            return False  # the vehicle flies the rest of its last plan, which ends in a hold
        out = plan(state)
        if out is None:
            return False
        p = out.plan
        # Row 0 is the measured state at t (the plan's p_1..p_K follow at t + k h), so the
        # bridge's Hermite segments reproduce the planned double integrator from t on.
        self.bridge.set_plan(
            state.stamp_ns * 1e-9,
            self.h,
            np.vstack([state.p, p.positions]),
            np.vstack([state.vel, p.velocities]),
            np.vstack([p.inputs, np.zeros((1, 3))]),
        )
        return True

    def _lose(self) -> None:
        """Stop commanding and tell everyone: from now on this agent is an obstacle that holds."""
        self.lost = True
        self.bridge.streaming = False
        now_ns = self.clock.now_ns()
        pos, margin = np.zeros(3), LOST_MARGIN_MAX
        if self.state is not None:
            pos = np.asarray(self.state.p, dtype=float)
            speed = float(np.linalg.norm(self.state.vel))
            age = max(0.0, (now_ns - self.state.stamp_ns) * 1e-9)
            # How far it may have gone since it was last heard, and braking from there.
            margin = min(LOST_MARGIN_MAX, speed * age + speed * speed / (2.0 * self.a_max))
        self._hold = (pos, margin)
        self.node.event(
            now_ns, "vehicle.lost", agent=self.id, url=self.bridge.url, margin=margin,
            **self.bridge.counters,
        )  # fmt: skip
        self._publish_hold()

    def _publish_hold(self) -> None:
        if self._hold is None:
            return
        pos, margin = self._hold
        now_ns, key = self.clock.now_ns(), self.keys.apt(self.id)
        points = np.tile(pos, (self.horizon, 1))
        apt = apt_to_msg(
            self.id, points, now_ns, self.h, now_ns, self.node.next_seq(key),
            cooperative=False, margin=margin,
        )  # fmt: skip
        self.node.put(key, apt)
        key = self.keys.diag(self.id)
        diag = Diag(
            stamp_ns=now_ns, seq=self.node.next_seq(key), agent_id=self.id,
            status="vehicle lost: holding, non-cooperative", deadlines_missed=self.deadlines_missed,
        )  # fmt: skip
        self.node.put(key, diag)

    # -- reporting and the end -------------------------------------------------------------------

    def report(self) -> None:
        """Event "mavlink": the bridge's counters (setpoints sent, telemetry, modes, acks)."""
        self.node.event(
            self.clock.now_ns(), "mavlink", agent=self.id, healthy=self.bridge.healthy,
            lost=self.lost, **self.bridge.counters,
        )  # fmt: skip

    def close(self) -> None:
        """Last counters into the recording (best effort: the bus may be going), then the link."""
        try:
            with contextlib.suppress(Exception):  # the link is closed whatever the bus does
                self.report()
        finally:
            self.bridge.close()
