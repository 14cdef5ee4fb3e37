"""Exit slots handed out in order of arrival, one row at a time.

The layout pairs start rows with exit rows so that nobody has to overtake (tube_service.layout),
but obstacles and neighbours reorder a swarm on the way. Rows of parked agents 0.55 m apart leave
no gap an agent of r'_min = 0.4 m can pass, so an agent that reaches the exit behind its own
slot's row is boxed in for good, with fixed slots and with slots by arrival whose rows park in any
order alike (measured: docs/REPRODUCTION.md). With `exits = "by_arrival"`, every step, the
agents within `claim_distance` of the exit rows that have not parked are ranked by progress
along the tube and fill the free slots row by row from the far end, within a row by
the assignment of least total squared distance (scipy's linear_sum_assignment), which keeps
their lateral order so that their straight paths to the slots do not cross (Turpin et al.,
CAPT). Only the deepest row with a free slot is open: the agents given a slot in a row nearer
the entrance wait `wait_standoff` short of it (AgentTask.wait_s) until the rows beyond are
parked, so nobody parks in front of someone still to pass. Re-ranking every step follows the
swarm when it reorders. An agent measured within `park_distance` of its slot has parked and
keeps it for good: the world detects arrival at the slot the hull names (HullMsg.exit_slot)
from true positions within 0.15 m, which the measurement (sigma 0.03 m) puts inside 0.3 m, so
an arrived agent's slot does not change under it.

Slots ride with the tube: each is kept as a station along the centreline (a fractional
waypoint index, which deformation keeps), a lateral offset and an altitude, and placed on the
deformed tube every step (`ExitAssigner.step(positions, tube)`). A slot fixed in the world is
left outside the tube when an obstacle stops beside the exit and the elastic tube bends away
from it, and its holder hovers at the wall for good (generated: an obstacle stopped 2 m short
of the exit rows put two slots 0.01 and 0.23 m outside); riding along, the rows keep their
spacing and their distance to the walls as the tube bends.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.optimize import linear_sum_assignment

from tube_service.hull import AgentTask
from tube_service.layout import lateral_offset
from tube_service.tube import Tube

_ROW_TOLERANCE = 0.05  # m of arc length: slots closer than this along the tube share a row
# m: a slot that rode less than this is not renamed (each rename rebuilds its holder's hull);
# a third of the world's arrival tolerance (0.15 m).
_RIDE_TOLERANCE = 0.05


class ExitAssigner:
    """The pool of exit slots and who holds which; `step` reassigns the unparked ones."""

    def __init__(
        self,
        tube: Tube,
        tasks: Mapping[int, AgentTask],
        claim_distance: float,
        park_distance: float,
        wait_standoff: float = 0.5,
    ) -> None:
        self.tube = tube
        self.slots = np.array([task.exit_slot for _, task in sorted(tasks.items())])
        s = self._s = np.array([tube.project(p[:2]) for p in self.slots])
        self._lateral = np.array([lateral_offset(tube, p) for p in self.slots])
        self._station = np.array([tube.station(float(v)) for v in s])
        # Row index per slot, 0 the deepest: slots sorted by arc length, grouped by tolerance.
        self._row = np.zeros(len(self.slots), dtype=int)
        row, prev = 0, None
        for j in np.argsort(-s, kind="stable"):
            if prev is not None and s[prev] - s[j] > _ROW_TOLERANCE:
                row += 1
            self._row[j], prev = row, j
        self.s_claim = float(s.min()) - claim_distance if len(s) else float("inf")
        self.park_distance = park_distance
        self.wait_standoff = wait_standoff
        # How far apart the agents keep (the tube's r'): the width of a way another stands in.
        self.separation = tube.r_safe
        self._waits: dict[int, float | None] = {}
        self.holds: dict[int, int] = {}  # agent id -> slot index
        self.parked: set[int] = set()  # agents that reached their slot: it is theirs for good

    def task(self, j: int, wait_s: float | None = None) -> AgentTask:
        return AgentTask(
            lane=float(self._lateral[j]), exit_slot=self.slots[j].copy(), wait_s=wait_s
        )

    def step(
        self, positions: Mapping[int, np.ndarray], tube: Tube | None = None
    ) -> dict[int, AgentTask]:
        """The agents whose slot changed this step, with their new task; `tube`: the tube as
        it is now (deformed), which the slots ride with (None: where they are)."""
        pos = {a: np.asarray(p, dtype=float)[:3] for a, p in sorted(positions.items())}
        changed: dict[int, AgentTask] = {}
        if tube is not None:
            self._ride(tube, changed)
        for a, j in self.holds.items():
            if a in self.parked or a not in pos:
                continue
            if np.linalg.norm(pos[a] - self.slots[j]) <= self.park_distance:
                self.parked.add(a)
                # An agent told to wait can reach its slot anyway (it was there before its row
                # closed): it parks, and a wait left on its task would pull it back out for good.
                if self._waits.get(a) is not None:
                    self._waits[a] = None
                    changed[a] = self.task(j)
        self._promote(pos, changed)
        self._unbox(pos, changed)
        self._make_way(pos, self._free())
        movers = [a for a, p in pos.items() if a not in self.parked and self._claims(p)]
        free = self._free()
        if not movers or not free:
            return changed
        # Row by row from the far end, the agents furthest ahead fill the free slots; within
        # a row, the assignment of least total squared distance keeps their lateral order. Only
        # the deepest row with a free slot is open: the others' agents wait short of their row.
        movers.sort(key=lambda a: (-self.tube.project(pos[a][:2]), a))
        rows = sorted({int(self._row[j]) for j in free})
        for row in rows:
            if not movers:
                break
            slots = [j for j in free if self._row[j] == row]
            group, movers = movers[: len(slots)], movers[len(slots) :]
            cost = np.array([[np.sum((pos[a] - self.slots[j]) ** 2) for j in slots] for a in group])
            for r, c in zip(*linear_sum_assignment(cost), strict=True):
                a, j = group[r], slots[c]
                wait = None if row == rows[0] else float(self._s[j]) - self.wait_standoff
                if self.holds.get(a) != j or self._waits.get(a) != wait:
                    self.holds[a], self._waits[a] = j, wait
                    changed[a] = self.task(j, wait)
        return changed

    def _ride(self, tube: Tube, changed: dict[int, AgentTask]) -> None:
        """Place every slot at its station and lateral offset on `tube`; the holders of those
        that moved by more than _RIDE_TOLERANCE get their slot's new place."""
        if self.slots.size == 0:  # no agent has an exit slot: nothing rides
            return
        s = np.array([tube.s_at_station(float(u)) for u in self._station])
        placed = tube.point_at(s) + self._lateral[:, None] * tube.normal_at(s)
        moved = np.linalg.norm(placed - self.slots[:, :2], axis=1) > _RIDE_TOLERANCE
        if not np.any(moved):
            return
        self.slots[moved, :2] = placed[moved]
        for a, j in self.holds.items():
            if moved[j]:
                changed[a] = self.task(j, self._waits.get(a))

    def _promote(self, pos: Mapping[int, np.ndarray], changed: dict[int, AgentTask]) -> None:
        """Parked agents move up into a free slot of the next deeper row when they are nearer to
        it than its holder is: a hole is filled from behind, never waited for.

        An agent can park in a row whose deeper row is not full (it reached its slot before the
        ranking moved it back a row), and then stands beside the way to the slot left free: that
        slot's holder, boxed in behind it, never arrives, and the rows behind wait for it for
        good. The parked agent keeps its claim (it moves to the new slot as parked) and its old
        slot goes back into the pool. Only the next row: rows of parked agents leave no gap to
        pass. Moves are only ever to a deeper row, so they end.
        """
        held = {j: a for a, j in self.holds.items()}
        for j in map(int, np.argsort(self._row, kind="stable")):
            holder = held.get(j)
            if holder in self.parked or (holder in pos and not self._claims(pos[holder])):
                continue  # a holder out of the claim would keep its old task: no new slot
            best, best_d = None, np.inf
            if holder in pos:
                best_d = float(np.linalg.norm(pos[holder] - self.slots[j]))
            for a in sorted(self.parked):
                if a in pos and self._row[self.holds[a]] == self._row[j] + 1:
                    d = float(np.linalg.norm(pos[a] - self.slots[j]))
                    if d < best_d:
                        best, best_d = a, d
            if best is None:
                continue
            del held[self.holds[best]]
            held[j] = best
            self.holds[best], self._waits[best] = j, None
            changed[best] = self.task(j)
            if holder is not None:
                del self.holds[holder]
                self._waits.pop(holder, None)

    def _unbox(self, pos: Mapping[int, np.ndarray], changed: dict[int, AgentTask]) -> None:
        """An agent standing on another's slot, kept from its own by that other, swaps with it.

        Two agents can each end up where the other needs to be (one overshot its row on the
        wrong side, or two that parked beside each other circled round): b stands within
        `park_distance` of a's slot, so a, keeping `separation` from b, can never come within
        the world's arrival tolerance of it; and a stands in b's way to its own slot, so b
        never gets there; each waits for the other for good. Then b takes a's slot (it has
        parked there) and a takes b's, which it is nearer to, when a's way to it is clear of
        b: the swap leaves one of them free to move, and nothing in it swaps them back. An
        agent that has arrived may be moved on: the world counts an arrival once.
        """
        held = {j: a for a, j in self.holds.items()}
        for b in sorted(self.holds):
            k = self.holds[b]
            if (
                b not in pos
                or not self._claims(pos[b])
                or self._distance(pos[b], k) <= self.park_distance
            ):
                continue
            for j in self._slots_under(pos[b], exclude=k):
                a = held.get(j)
                if a is None or a not in pos or not self._claims(pos[a]):
                    continue
                nearer = self._distance(pos[a], k) < self._distance(pos[b], k)
                if not nearer or not self._in_way(pos[a], pos[b], k):
                    continue
                if self._in_way(pos[b], pos[a], k):
                    continue  # swapped, a would be kept from b's slot by b: no better
                self._swap(b, a, held, changed)
                break

    def _free(self) -> list[int]:
        """The slots no parked agent has."""
        taken = {self.holds[a] for a in self.parked}
        return [j for j in range(len(self.slots)) if j not in taken]

    def _make_way(self, pos: Mapping[int, np.ndarray], free: list[int]) -> None:
        """A parked agent standing in the way of a holder of the open row's free slot is a mover
        again, so that the row's slots are assigned afresh among them below.

        An agent can reach the open row on the wrong side of an agent that parked in it (it
        overshot past the row, or the swarm reordered on the way): its straight way to its slot
        runs through the parked one, it keeps r' from it and never arrives, and every row behind
        waits for that row for good. The assignment of least total squared distance, made again
        with the parked one among the movers, gives each the slot on its own side (their paths
        no longer cross), or gives back the same slots, and the parked one parks again on the
        next step.
        """
        if not free:
            return
        open_row = min(int(self._row[j]) for j in free)
        for b, k in sorted(self.holds.items()):
            if b in self.parked or k not in free or self._row[k] != open_row or b not in pos:
                continue
            if not self._claims(pos[b]):
                continue
            for a in sorted(self.parked):
                same_row = a in pos and self._row[self.holds[a]] == open_row
                if same_row and self._in_way(pos[a], pos[b], k):
                    self.parked.discard(a)

    def _swap(self, b: int, a: int, held: dict[int, int], changed: dict[int, AgentTask]) -> None:
        """b takes a's slot, parked there; a takes b's and is a mover again."""
        j, k = self.holds[a], self.holds[b]
        self.holds[b], self.holds[a] = j, k
        held[j], held[k] = b, a
        self.parked.add(b)
        self.parked.discard(a)
        self._waits[b] = self._waits[a] = None
        changed[b], changed[a] = self.task(j), self.task(k)

    def _distance(self, p: np.ndarray, j: int) -> float:
        return float(np.linalg.norm(p - self.slots[j]))

    def _slots_under(self, p: np.ndarray, exclude: int) -> list[int]:
        """The slots within `park_distance` of p, nearest first."""
        d = np.linalg.norm(self.slots - p, axis=1)
        return [
            int(j)
            for j in np.argsort(d, kind="stable")
            if j != exclude and d[j] <= self.park_distance
        ]

    def _in_way(self, other: np.ndarray, p: np.ndarray, j: int) -> bool:
        """`other` stands within `separation` of the straight way from p to slot j."""
        a, b, q = p[:2], self.slots[j][:2], other[:2]
        ab = b - a
        u = float(np.clip(np.dot(q - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
        return bool(np.linalg.norm(q - (a + u * ab)) < self.separation)

    def _claims(self, p: np.ndarray) -> bool:
        """Near enough to the exit rows to be given a slot."""
        return self.tube.project(p[:2]) >= self.s_claim
