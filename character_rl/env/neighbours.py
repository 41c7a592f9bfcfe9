"""The 14-number observation (SPEC §3) on any lane graph: leaders and followers along the lanes' continuation.

Distances run along lanes and on through their connections (junction internal lanes, next edges), front
bumper to front bumper; a leader's gap subtracts its length, a follower's the ego's (metres, >= 0). In the
left/same/right lane of the ego's edge (:mod:`character_rl.scenario.lane_graph`), the leader is the nearest
vehicle ahead (alongside counts as ahead) and the follower the nearest behind; nobody within the sensing
range is open road (gap = range, dv = 0), a lane that does not exist is a wall (gap 0, dv 0). These are
:func:`~character_rl.env.observation.ring_observations`' conventions: on a closed ring the two agree.
Continuation, see :func:`lane_graph_neighbours`: ahead along the ego's route when one is given, else every
branch; behind over every upstream branch (with routes: of the vehicles headed onto the ego's lane). As SUMO's
``getLeader`` / ``getFollower`` (docs/math.md): a leader is also seen by its rear, where that is still on the
way (and the way back from its lane is unambiguous), and on a junction's internal lane merging into the way; a
follower is not looked for past a yielding link's stop line, nor on the yielding links of junctions further
back than the first (unless the ego itself is on a yielding link).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from character_rl.env.layout import I_DP, I_DV, I_K, I_V, OBS_DIM
from character_rl.scenario.lane_graph import LaneGraph

MAX_PATHS = 4096  # lane paths per start lane and direction: beyond it the range is too long for the net
_IS_LEADER = np.array([True, False])[:, None, None]
_Path = tuple[int, float, tuple[int, ...]]  # last lane, offset (m), normal edges entered


@functools.lru_cache(maxsize=16)
def _paths(graph: LaneGraph, reach_m: float, downstream: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every lane path from each start lane within ``reach_m``, padded to P paths per start lane.

    Returns lane [L, P] (-1: padding), offset [L, P] (m; downstream: from the start lane's start to the
    path's last lane's start; upstream: from the last lane's start to the start lane's start; inf: padding)
    and the normal edges entered along the way [L, P, K] (-1: none; upstream: those a vehicle on the last
    lane enters on its way to the start lane). Path 0 is the start lane.
    """
    rows: list[list[_Path]] = []
    for start in range(graph.n_lanes):
        limit = graph.length_m[start] + reach_m if downstream else reach_m
        found: list[_Path] = [(start, 0.0, ())]
        # and whether a normal lane other than the start lane is on the way
        stack: list[tuple[int, float, tuple[int, ...], bool]] = [(start, 0.0, (), False)]
        while stack:
            lane, offset, edges, passed = stack.pop()
            if downstream:
                nxt, grow = graph.successors(lane), graph.length_m[lane]
                if offset + grow >= limit:
                    continue
            else:  # yielding links (unless the start lane yields too): not back past their stop line, and
                # only the first junction's, those the ego has just come through (as SUMO's getFollower)
                nxt, grow = graph.predecessors(lane), 0.0
                passed = passed or (lane != start and not graph.internal[lane])
                if offset >= limit or (graph.yields[lane] and not graph.yields[start]):
                    continue
                if passed and not graph.yields[start]:
                    nxt = nxt[~graph.yields[nxt]]
            for other in nxt:
                step = float(grow if downstream else graph.length_m[other])
                if downstream:  # the normal edges the ego enters, in order
                    entered = edges if graph.internal[other] else (*edges, int(graph.lane_edge[other]))
                else:  # the normal edges a vehicle on ``other`` enters on its way to the start lane, in order
                    entered = edges if graph.internal[lane] else (int(graph.lane_edge[lane]), *edges)
                path = (int(other), offset + max(step, 1e-6), entered)
                found.append(path)
                stack.append((*path, passed))
            if len(found) > MAX_PATHS:
                raise ValueError(f"sensing_range_m: more than {MAX_PATHS} lane paths within {reach_m:g} m of lane "
                                 f"{graph.lane_ids[start]!r}; use a shorter sensing range")
        rows.append(found)
    width = max(len(r) for r in rows)
    depth = max((len(p[2]) for r in rows for p in r), default=0)
    last_lane = np.full((graph.n_lanes, width), -1, dtype=np.int64)
    last_offset = np.full((graph.n_lanes, width), np.inf)
    entered_edges = np.full((graph.n_lanes, width, max(depth, 1)), -1, dtype=np.int64)
    for s, found in enumerate(rows):
        for p, (last, off, entered) in enumerate(found):
            last_lane[s, p], last_offset[s, p] = last, off
            entered_edges[s, p, : len(entered)] = entered
    for array in (last_lane, last_offset, entered_edges):
        array.flags.writeable = False  # shared by every call of this graph and reach
    return last_lane, last_offset, entered_edges


def _reach(sensing_range_m: float, length: np.ndarray) -> float:
    """The path search's reach (m): the range plus the longest vehicle, rounded up to 10 m (fewer cache keys)."""
    longest = float(length.max()) if length.size else 0.0
    return 10.0 * math.ceil((sensing_range_m + longest) / 10.0 + 1e-9)


@functools.lru_cache(maxsize=16)
def _merging(graph: LaneGraph) -> dict[int, tuple[int, ...]]:
    """Per internal lane, the other internal lanes that end on its one successor lane (they merge there)."""
    into: dict[int, list[int]] = {}
    for lane in np.flatnonzero(graph.internal).tolist():
        nxt = graph.successors(lane)
        if len(nxt) == 1:
            into.setdefault(int(nxt[0]), []).append(lane)
    return {lane: tuple(o for o in group if o != lane) for group in into.values() if len(group) > 1 for lane in group}


def _rear_copies(graph: LaneGraph, lane: np.ndarray, p: np.ndarray, length: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidates of the leader search [M]: vehicle index, lane and front position (m) along that lane; the
    vehicles themselves, a copy of each vehicle on a junction's internal lane on every internal lane that merges
    with it, as far from that lane's end as it is from its own (SUMO's leaders on merging foe lanes), then, for a
    vehicle whose rear reaches back past its lane's start, a copy on the lane
    before (its only predecessor: on a junction's internal lane, or a lane with one way in), at that lane's
    length plus its position, and so on while the rear reaches further back."""
    n = lane.shape[0]
    of, on, at = list(range(n)), lane.tolist(), p.tolist()
    merging = _merging(graph)
    for j in np.flatnonzero(graph.internal[lane]).tolist():
        here = int(lane[j])
        for other in merging.get(here, ()):
            of.append(j)
            on.append(other)
            at.append(float(p[j] + graph.length_m[other] - graph.length_m[here]))
    for j in np.flatnonzero(p < length).tolist():
        here, front = int(lane[j]), float(p[j])
        while front < length[j]:
            before = graph.predecessors(here)
            if len(before) != 1:
                break
            here = int(before[0])
            front += float(graph.length_m[here])
            of.append(j)
            on.append(here)
            at.append(front)
    if len(of) == n:
        return np.arange(n), lane, p
    return np.array(of, dtype=np.int64), np.array(on, dtype=np.int64), np.array(at, dtype=np.float64)


def search_inputs(graph: LaneGraph, lane: np.ndarray, position_m: np.ndarray, speed_mps: np.ndarray,
                  length_m: np.ndarray, sensing_range_m: float, route: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The search's inputs as arrays (lane and route int64, the rest float64), checked: one ValueError naming
    what is wrong."""
    lane = np.asarray(lane).astype(np.int64, copy=False)
    p = np.asarray(position_m, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    length = np.asarray(length_m, dtype=np.float64)
    hint = None if route is None else np.asarray(route).astype(np.int64, copy=False)
    _check(graph, (lane, p, v, length), lane, sensing_range_m, hint)
    return lane, p, v, length, hint


def _check(graph: LaneGraph, arrays: tuple[np.ndarray, ...], lane: np.ndarray, sensing_range_m: float,
           route: np.ndarray | None) -> None:
    if not 0 < sensing_range_m < math.inf:
        raise ValueError(f"sensing_range_m must be a finite distance > 0, got {sensing_range_m}")
    shapes = {a.shape for a in arrays}
    if len(shapes) != 1 or lane.ndim != 1:
        raise ValueError(f"lane, position_m, speed_mps and length_m need one shape [N], got {sorted(shapes)}")
    if lane.size and (lane.min() < 0 or lane.max() >= graph.n_lanes):
        raise ValueError(f"lane must index the graph's {graph.n_lanes} lanes, got {lane.min()}..{lane.max()}")
    if route is not None and (route.ndim != 2 or route.shape[0] != lane.shape[0]):
        raise ValueError(f"route needs shape [N, H] with N = {lane.shape[0]}, got {route.shape}")


def lane_graph_observations(graph: LaneGraph, lane: np.ndarray, position_m: np.ndarray, speed_mps: np.ndarray,
                            length_m: np.ndarray, sensing_range_m: float, route: np.ndarray | None = None
                            ) -> np.ndarray:
    """Physical observations [N, 14] of N vehicles on a lane graph (see :func:`lane_graph_neighbours`)."""
    return lane_graph_neighbours(graph, lane, position_m, speed_mps, length_m, sensing_range_m, route)[0]


def lane_graph_neighbours(graph: LaneGraph, lane: np.ndarray, position_m: np.ndarray, speed_mps: np.ndarray,
                          length_m: np.ndarray, sensing_range_m: float, route: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Observations [N, 14] and who the six neighbours are (rows [N, 6], -1 for a wall or nobody in range).

    Inputs per vehicle: ``lane`` (index into ``graph``), ``position_m`` (front bumper along that lane, m),
    ``speed_mps``, ``length_m``. ``k`` (the last number) is the lane's index within its edge, 0 = rightmost.

    Continuation ahead, where a lane has several successors: ``route`` [N, H] gives each vehicle's next
    normal edges after the one it is on (graph edge indices; -1 = unknown), SUMO's ``getRoute()`` after
    ``getRouteIndex()``: only paths along them count, on the side lanes too, and a side lane that cannot
    follow the route ends there. SUMO's ``vehicle.getLeader`` likewise looks only along the vehicle's best
    lanes on its route. Where the route is unknown (no ``route``, -1, or past its end) every branch counts
    and the nearest vehicle wins. Behind, every upstream branch counts, but with ``route`` only for the
    vehicles whose own route leads them onto the ego's lane (as in SUMO's ``getFollower``); the nearest
    is the follower (SUMO picks the most critical one of several upstream lanes instead).
    """
    lane, p, v, length, hint = search_inputs(graph, lane, position_m, speed_mps, length_m, sensing_range_m, route)
    n = lane.shape[0]
    if n == 0:
        return np.empty((0, OBS_DIM), dtype=np.float64), np.empty((0, 6), dtype=np.int64)
    reach = _reach(sensing_range_m, length)

    # [3, N]: the lane looked at (left, same, right of the ego's lane); -1 = no such lane (a wall).
    target = np.stack([graph.left[lane], lane, graph.right[lane]])
    missing = target < 0
    start = np.where(missing, lane, target)  # a wall's row is computed on the ego's lane and blanked below
    others, same_pos = lane[None, :], p[None, :] == p[:, None]  # [1, N], [N, N]

    # Leaders are also seen by their rear: a copy of each vehicle on every lane its rear still reaches back onto
    # (where the way back is unambiguous), at its front's distance along that lane's continuation.
    cand_of, cand_lane, cand_pos = _rear_copies(graph, lane, p, length)
    ahead_others = cand_lane[None, :]
    ahead_usable = np.broadcast_to(cand_of[None, :] != np.arange(n)[:, None], (3, n, len(cand_of)))
    nearest_parts: list[np.ndarray] = []
    dist_parts: list[np.ndarray] = []
    for downstream in (True, False):
        path_lane, offset, edges = _paths(graph, reach, downstream)
        pl, off = path_lane[start], offset[start]  # [3, N, P]
        follows_route = None
        if hint is not None:
            k = edges.shape[2]
            wanted = np.full((n, k), -1, dtype=np.int64)
            wanted[:, : min(k, hint.shape[1])] = hint[:, :k]
            pe = edges[start]  # [3, N, P, K]
            if downstream:  # the ego's route
                w = wanted[None, :, None, :]
                off = np.where(np.all((pe < 0) | (w < 0) | (pe == w), axis=3), off, np.inf)
            else:  # the candidate follower's route, [3, N, P, N]
                w = wanted[None, None, None, :, :]
                pe5 = pe[:, :, :, None, :]
                follows_route = np.all((pe5 < 0) | (w < 0) | (pe5 == w), axis=4)
        if downstream:  # candidates: the vehicles and their rears' copies, [3, N, P, M]
            on_path = pl[..., None] == ahead_others[None, None]
            d = off[..., None] + cand_pos[None, None, None, :] - p[None, :, None, None]
            root_ok = cand_pos[None, :] >= p[:, None]  # on the start lane itself: ahead or alongside
            usable = ahead_usable
        else:
            on_path = pl[..., None] == others[None, None]  # [3, N, P, N]: candidate j's lane is this path's
            d = off[..., None] + p[None, :, None, None] - p[None, None, None, :]
            root_ok = p[None, :] < p[:, None]  # strictly behind: alongside is a leader
            usable = ~((lane[None, :] == start[:, :, None]) & same_pos[None])  # [3, N, N], self included
        on_path[:, :, 0, :] &= root_ok[None]
        if follows_route is not None:
            on_path &= follows_route
        d = np.where(on_path & usable[..., None, :], d, np.inf)
        m = d.shape[3]
        flat = d.reshape(3, n, -1)  # [3, N, P*M]
        best = flat.argmin(axis=2)
        nearest_parts.append(cand_of[best % m] if downstream else best % n)
        dist_parts.append(np.take_along_axis(flat, best[..., None], axis=2)[..., 0])
    nearest, nearest_dist = np.stack(nearest_parts), np.stack(dist_parts)  # [2, 3, N]: leaders, followers
    gap = np.maximum(nearest_dist - np.where(_IS_LEADER, length[nearest], length), 0.0)
    dv = v[nearest] - v
    blank = missing[None] | (gap > sensing_range_m)
    gap = np.where(missing[None], 0.0, np.minimum(gap, sensing_range_m))
    dv[blank] = 0.0

    obs = np.empty((n, OBS_DIM), dtype=np.float64)
    obs[:, I_V] = v
    obs[:, I_DV] = dv.reshape(6, n).T
    obs[:, I_DP] = gap.reshape(6, n).T
    obs[:, I_K] = graph.lane_index[lane]
    return obs, np.where(blank, -1, nearest).reshape(6, n).T
