"""What SUMO remembers of each vehicle's way that its lane and position do not tell, kept step by step.

The lane-graph neighbour search (:func:`character_rl.env.neighbours.lane_graph_neighbours`) sees a car by its rear
where that is still on a lane of the way, and, at a junction where two lanes merge, lets the car that entered the
junction first lead. Which lanes a car's rear covers depends on how it got there: SUMO keeps them as the car's
"further lanes" (``MSVehicle``), and after a lane change just past a junction, where the new lane has no lane
behind it on the same junction edge, the rear stays on the lane it was on (a car that changes lane right after
entering a roundabout keeps its rear on the entry's internal lane). :class:`LaneHistory` follows the same rules from
the states of consecutive steps, so the env (every step) and the FCD reader (every recorded step) give the search
the same inputs: ``rear_lanes`` [N, R] (lane indices, nearest first, -1 padding) and ``entered_s`` [N] (s, when the
car entered the junction its front is on; NaN on a normal lane).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from character_rl.scenario.lane_graph import LaneGraph

MAX_REAR_LANES = 6  # lanes a rear can cover: a car up to ~100 m long over the shortest junction lanes
_SEARCH_DEPTH = 4  # lanes a car can pass in one step (a short internal lane at full speed)


@dataclass
class _Trail:
    lane: int
    rear: list[int]
    entered_s: float


class LaneHistory:
    """Per vehicle id: its lane at the last :meth:`update`, the lanes its rear covers and when it entered the
    junction its front is on. Moving on from lane A to a lane B reached through A's connections, the lanes
    passed stay under the rear, nearest first; a lane change (B on the same edge as a lane reached) moves each rear
    lane to the lane leading into the new one from that rear lane's edge, and keeps it where no such lane exists
    (SUMO's ``MSVehicle::enterLaneAtLaneChange``); then only the lanes the car's length still reaches stay. A car
    seen for the first time (or that jumped, e.g. teleported) gets the lanes back from its lane while the way back
    is unambiguous."""

    def __init__(self, graph: LaneGraph) -> None:
        self.graph = graph
        self._trails: dict[str, _Trail] = {}
        self._last: tuple[list[str], np.ndarray, np.ndarray, np.ndarray] | None = None  # ids, lanes, rear, entered

    def reset(self) -> None:
        """Forget every vehicle (a new episode or file)."""
        self._trails.clear()
        self._last = None

    def update(self, ids: Sequence[str], lane: np.ndarray, position_m: np.ndarray, length_m: np.ndarray,
               time_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Record the vehicles' states at ``time_s`` (s; lane indices, front positions and lengths in m) and give
        the search's ``rear_lanes`` [N, MAX_REAR_LANES] and ``entered_s`` [N] for them. Vehicles not in ``ids``
        are forgotten. With the same vehicles as last time, only the rows that changed lane or have a rear on
        another lane are worked out again."""
        g = self.graph
        lane = np.asarray(lane, dtype=np.int64)
        names = list(ids)
        same = self._last is not None and names == self._last[0]
        if same and self._last is not None:
            redo = np.flatnonzero((lane != self._last[1]) | (self._last[2][:, 0] >= 0)).tolist()
            if not redo:
                return self._last[2], self._last[3]
            rear, entered = self._last[2].copy(), self._last[3].copy()
            trails = self._trails
        else:
            rear = np.full((len(ids), MAX_REAR_LANES), -1, dtype=np.int64)
            entered = np.full(len(ids), math.nan)
            redo, trails = list(range(len(ids))), {}
        lanes, positions = lane.tolist(), np.asarray(position_m, dtype=float)
        lengths = np.asarray(length_m, dtype=float)
        for row in redo:
            vid, now, pos, length = ids[row], lanes[row], float(positions[row]), float(lengths[row])
            before = self._trails.get(vid)
            if before is not None and before.lane == now:  # on: only the rear's length to cut
                covered = self._trim(before.rear, length - pos)
                trails[vid] = _Trail(now, covered, before.entered_s)
                rear[row] = -1
                rear[row, : len(covered)] = covered
                entered[row] = before.entered_s
                continue
            moved = self._rear_after(before, now) if before is not None else None
            covered = self._trim(self._walk_back(now, length - pos) if moved is None else moved, length - pos)
            if not g.internal[now]:
                since = math.nan
            elif before is not None and g.internal[before.lane] and g.junction[before.lane] == g.junction[now]:
                since = before.entered_s
            else:
                since = time_s
            trails[vid] = _Trail(now, covered, since)
            rear[row] = -1
            rear[row, : len(covered)] = covered[:MAX_REAR_LANES]
            entered[row] = since
        self._trails = trails
        self._last = (names, lane.copy(), rear, entered)  # the caller only reads what it is given
        return rear, entered

    def _rear_after(self, before: _Trail, now: int) -> list[int] | None:
        """The rear lanes after the move from ``before`` onto lane ``now`` (before trimming); None when ``now``
        is not reached from the last lane through its connections, with or without one lane change."""
        g = self.graph
        if now == before.lane:
            return list(before.rear)
        way = self._way(before.lane, lambda x: x == now)
        if way is not None:
            return [*reversed(way[:-1]), *before.rear]
        way = self._way(before.lane, lambda x: g.lane_edge[x] == g.lane_edge[now])
        if way is None:
            return None
        moved = [*reversed(way[:-1]), *before.rear]
        out: list[int] = []
        here = now
        for kept in moved:  # the lane change: each rear lane to the new lane's way in from its edge, if any
            into = [int(x) for x in g.predecessors(here)] if here >= 0 else []
            same = [x for x in into if g.lane_edge[x] == g.lane_edge[kept]]
            here = same[0] if same else -1
            out.append(same[0] if same else kept)
        return out

    def _way(self, start: int, reached: Callable[[int], bool]) -> list[int] | None:
        """The lanes from ``start`` to the first lane (breadth first, up to a few lanes on) for which
        ``reached(lane)`` holds, both ends included; None when there is none."""
        frontier: list[list[int]] = [[start]]
        for _ in range(_SEARCH_DEPTH + 1):
            for way in frontier:
                if reached(way[-1]):
                    return way
            frontier = [[*way, int(x)] for way in frontier for x in self.graph.successors(way[-1])]
        return None

    def _walk_back(self, now: int, behind_m: float) -> list[int]:
        """The lanes back from ``now`` while there is one way in and the rear (``behind_m`` m behind the lane's
        start) reaches."""
        out: list[int] = []
        here = now
        while behind_m > 0 and len(out) < MAX_REAR_LANES:
            into = self.graph.predecessors(here)
            if len(into) != 1:
                break
            here = int(into[0])
            out.append(here)
            behind_m -= float(self.graph.length_m[here])
        return out

    def _trim(self, lanes: list[int], behind_m: float) -> list[int]:
        """The leading ``lanes`` that the rear, ``behind_m`` m behind the front lane's start, still covers."""
        out: list[int] = []
        for here in lanes:
            if behind_m <= 0 or len(out) == MAX_REAR_LANES:
                break
            out.append(here)
            behind_m -= float(self.graph.length_m[here])
        return out
