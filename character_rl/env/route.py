"""Route inputs: what a driver knows of its way out, as two more policy inputs (``EnvConfig.route_inputs``).

On a network a car's route decides where it must be: in a lane that leads on to its next edge, and how soon it
leaves. With route inputs on, the policy input gains, after v*/v_max
(:data:`~character_rl.env.layout.ROUTE_INPUT_NAMES`):

- ``exit_distance``: the distance d (m) along the route from the car's front bumper to the start of the route's
  last edge (on a roundabout the exit arm: where the car leaves the circle), through each junction's internal
  lanes; 0 on the last edge. Scaled like the gaps, ``2 min(d / range, 1) - 1`` with the sensing range.
- ``exit_lane``: +1 when the car's lane leads on to its route's next edge without a lane change (or it has none),
  -1 when it does not (its way on needs another lane).

On the ring, which has no exits, both are +1. They are map knowledge, not sensing: sensor noise leaves them exact.
The env measures them on the routes SUMO gives its cars; the trajectory and FCD readers on the path each car is
seen to drive (its normal edges in order, :func:`path_route_inputs`), which is the same route when the car's path
is seen to its last edge. Pure arithmetic on a :class:`~character_rl.scenario.lane_graph.LaneGraph`; no SUMO.
"""

from __future__ import annotations

import numpy as np

from character_rl.env.layout import ROUTE_INPUT_DIM
from character_rl.scenario.lane_graph import LaneGraph

RING_ROUTE_INPUTS = np.ones(ROUTE_INPUT_DIM)  # no exit within range, every lane leads on


class RouteMeter:
    """Distances along routes of one lane graph, and which lanes lead on to which edges.

    ``edges_after[lane]``: the normal edges a car on ``lane`` reaches without a lane change (through a junction's
    internal lanes); ``leads`` [L, E] the same as a table. ``extent_m`` [L]: metres from a lane's start to the start
    of the next normal edge (a normal lane: its length; an internal lane: its length and the internal lanes after
    it).
    """

    def __init__(self, graph: LaneGraph) -> None:
        self.graph = graph
        self.edges_after = [self._reached(lane) for lane in range(graph.n_lanes)]
        self.leads = np.zeros((graph.n_lanes, len(graph.edge_ids)), dtype=bool)
        for lane, edges in enumerate(self.edges_after):
            self.leads[lane, list(edges)] = True
        self.extent_m = np.array([self._extent(lane) for lane in range(graph.n_lanes)])
        self._edge_length_m = np.zeros(len(graph.edge_ids))
        np.maximum.at(self._edge_length_m, graph.lane_edge, graph.length_m)
        self._links: dict[tuple[int, int], float] = {}

    def _reached(self, lane: int) -> frozenset[int]:
        g, out, todo = self.graph, set(), [int(s) for s in self.graph.successors(lane)]
        while todo:
            nxt = todo.pop()
            if g.internal[nxt]:
                todo.extend(int(s) for s in g.successors(nxt))
            else:
                out.add(int(g.lane_edge[nxt]))
        return frozenset(out)

    def _extent(self, lane: int) -> float:
        """A lane's length, and for an internal lane those of the internal lanes after it (their first way on)."""
        g, total, at = self.graph, float(self.graph.length_m[lane]), lane
        while g.internal[at] and len(succ := g.successors(at)) and g.internal[succ[0]]:
            at = int(succ[0])
            total += float(g.length_m[at])
        return total

    def link_m(self, edge: int, next_edge: int) -> float:
        """The shortest way (m) through the junction from the end of normal ``edge`` to the start of ``next_edge``
        (0 without internal lanes, or when no lane links them: a car seen to jump)."""
        key = (edge, next_edge)
        if key not in self._links:
            g = self.graph
            ways = [self.extent_m[s] for lane in np.flatnonzero(g.lane_edge == edge)
                    for s in g.successors(int(lane)).tolist() if g.internal[s] and next_edge in self.edges_after[s]]
            self._links[key] = float(min(ways)) if ways else 0.0
        return self._links[key]

    def to_exit(self, route: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For each edge p of ``route`` (normal edge indices), the distance (m) to the start of the route's last
        edge from the end of edge p (-inf for the last edge) and from the start of edge p (0 for the last)."""
        n = len(route)
        from_end, from_start = np.full(n, -np.inf), np.zeros(n)
        for p in range(n - 2, -1, -1):
            from_end[p] = self.link_m(int(route[p]), int(route[p + 1])) + from_start[p + 1]
            from_start[p] = self._edge_length_m[route[p]] + from_end[p]
        return from_end, from_start

    def base_m(self, lane: int, route_pos: int, from_end: np.ndarray, from_start: np.ndarray) -> float:
        """The distance (m) to the exit from the start of ``lane``, less its :attr:`extent_m`, for a car at
        ``route_pos`` of its route (on a junction: the last normal edge passed); :func:`exit_distance_m` adds the
        rest."""
        if not self.graph.internal[lane]:
            return float(from_end[route_pos])
        return float(from_start[route_pos + 1]) if route_pos + 1 < len(from_start) else 0.0

    def exit_distance_m(self, lane: np.ndarray, position_m: np.ndarray, base_m: np.ndarray) -> np.ndarray:
        """Distances (m) to the exit [n] of cars on ``lane`` at ``position_m`` (front bumper) with :meth:`base_m`."""
        return np.maximum(base_m + self.extent_m[lane] - position_m, 0.0)

    def lane_leads_on(self, lane: np.ndarray, next_edge: np.ndarray) -> np.ndarray:
        """[n] bool: the lane leads on to the route's next edge (-1, none: True)."""
        return (next_edge < 0) | self.leads[lane, np.maximum(next_edge, 0)]


def scale_route_inputs(exit_distance_m: np.ndarray, leads_on: np.ndarray, range_m: float) -> np.ndarray:
    """The route inputs [n, 2] as the policy sees them: ``2 min(d / range, 1) - 1`` and +1 / -1."""
    out = np.empty((len(exit_distance_m), ROUTE_INPUT_DIM))
    out[:, 0] = 2.0 * np.minimum(np.asarray(exit_distance_m, dtype=np.float64) / range_m, 1.0) - 1.0
    out[:, 1] = np.where(leads_on, 1.0, -1.0)
    return out


def path_route_inputs(meter: RouteMeter, lane: np.ndarray, position_m: np.ndarray, range_m: float) -> np.ndarray:
    """The scaled route inputs [T, 2] of one car at each of its steps in time order (graph lanes [T], front-bumper
    positions [T] m), its route being the normal edges it is seen on, in order: what the env gives a car whose
    path is seen to its route's last edge."""
    g = meter.graph
    lane = np.asarray(lane, dtype=np.int64)
    normal = ~g.internal[lane]
    edge = g.lane_edge[lane]
    new = normal.copy()
    seen = np.flatnonzero(normal)
    if seen.size:
        new[seen[1:]] = edge[seen[1:]] != edge[seen[:-1]]  # a new normal edge after the last one seen
    route = edge[new]
    passed = np.cumsum(new) - 1  # the normal edge of each step, or the last one passed (-1: none yet)
    from_end, from_start = meter.to_exit(route)
    base = np.zeros(len(lane))
    next_edge = np.full(len(lane), -1, dtype=np.int64)
    for t, (ln, p) in enumerate(zip(lane.tolist(), passed.tolist(), strict=True)):
        if p >= 0:
            base[t] = meter.base_m(ln, p, from_end, from_start)
        elif len(route):  # on a junction before its first normal edge: the way on is the route's first edge
            base[t] = from_start[0]
        if p + 1 < len(route):
            next_edge[t] = route[p + 1]
    distance = meter.exit_distance_m(lane, np.asarray(position_m, dtype=np.float64), base)
    return scale_route_inputs(distance, meter.lane_leads_on(lane, next_edge), range_m)
