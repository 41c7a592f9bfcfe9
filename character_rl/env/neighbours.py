"""The 14-number observation (SPEC §3) on any lane graph: leaders and followers along the lanes' continuation.

Distances run along lanes and on through their connections (junction internal lanes, next edges), front
bumper to front bumper; a leader's gap subtracts its length, a follower's the ego's (metres, >= 0). In the
left/same/right lane of the ego's edge (:mod:`character_rl.scenario.lane_graph`), the leader is the nearest
vehicle ahead (alongside counts as ahead) and the follower the nearest behind; nobody within the sensing
range is open road (gap = range, dv = 0), a lane that does not exist is a wall (gap 0, dv 0). These are
:func:`~character_rl.env.observation.ring_observations`' conventions: on a closed ring the two agree.

Where SUMO's ``getLeader`` / ``getFollower`` / ``getNeighbors`` are the better observation, the search follows
them (docs/math.md; ``runners/neighbour_agreement.py`` holds it against them): ahead along the ego's route (from
the junction's internal lane on), behind over every upstream branch whatever the other cars' routes, on the ego's
lane not back past a yielding link's stop line (``getFollower``), on the side lanes also past one
(``getNeighbors``). A leader is also seen by its rear, on the lanes the rear still covers, and on a junction's
internal lane merging into the way (a car placed nearer than a minGap counts a minGap past the stop line, where
SUMO lets one drive up to); of two cars on the junction where they merge, the one that entered it first leads. A
car whose rear is still on a lane behind the ego is its follower there when its front is on the ego's edge or the
ego's rear is within a minGap past that lane's end. Which lanes a rear covers and when a car entered its junction
come from :class:`~character_rl.env.lane_history.LaneHistory` (SUMO's own bookkeeping), when the caller keeps it.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from character_rl.env.layout import I_DP, I_DV, I_K, I_V, OBS_DIM
from character_rl.scenario.lane_graph import LaneGraph

MAX_PATHS = 4096  # lane paths per start lane and direction: beyond it the range is too long for the net
SUMO_MIN_GAP_M = 2.5  # SUMO's default minGap (m), that of every vehicle type here: its follower rule by the rear
_IS_LEADER = np.array([True, False])[:, None, None]
_Path = tuple[int, float, tuple[int, ...]]  # last lane, offset (m), normal edges entered


@functools.lru_cache(maxsize=32)
def _paths(graph: LaneGraph, reach_m: float, downstream: bool, past_yield: bool = False
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every lane path from each start lane within ``reach_m``, padded to P paths per start lane.

    Returns lane [L, P] (-1: padding), offset [L, P] (m; downstream: from the start lane's start to the
    path's last lane's start; upstream: from the last lane's start to the start lane's start; inf: padding)
    and the normal edges the ego enters along a downstream path [L, P, K] (-1: none; upstream: none). Path 0 is
    the start lane. Upstream, paths do not go back past a yielding link's stop line unless ``past_yield``, or the
    start lane is that link's internal lane (SUMO's ``getFollower`` / ``getNeighbors``, see the module).
    """
    rows: list[list[_Path]] = []
    target = _chain_targets(graph)
    for start in range(graph.n_lanes):
        limit = graph.length_m[start] + reach_m if downstream else reach_m
        found: list[_Path] = [(start, 0.0, ())]
        stack: list[_Path] = [(start, 0.0, ())]
        while stack:
            lane, offset, edges = stack.pop()
            if downstream:
                nxt, grow = graph.successors(lane), graph.length_m[lane]
                if offset + grow >= limit:
                    continue
            else:  # not back past a yielding link's stop line, unless the ego is on that link (SUMO's getFollower)
                nxt, grow = graph.predecessors(lane), 0.0
                if offset >= limit or (graph.yields[lane] and lane != start and not past_yield):
                    continue
            for other in nxt:
                step = float(grow if downstream else graph.length_m[other])
                entered = _entered(graph, target, start, int(lane), int(other), edges) if downstream else ()
                path = (int(other), offset + max(step, 1e-6), entered)
                found.append(path)
                stack.append(path)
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


def _chain_targets(graph: LaneGraph) -> np.ndarray:
    """Per lane, the normal edge a junction's internal lane leads to through its internal successors ([L]; -1: a
    normal lane, or an internal lane whose way on branches)."""
    target = np.full(graph.n_lanes, -1, dtype=np.int64)
    for lane in np.flatnonzero(graph.internal).tolist():
        here, seen = lane, {lane}
        while graph.internal[here] and len(graph.successors(here)) == 1 and int(graph.successors(here)[0]) not in seen:
            here = int(graph.successors(here)[0])
            seen.add(here)
        if not graph.internal[here]:
            target[lane] = graph.lane_edge[here]
    return target


def _entered(graph: LaneGraph, target: np.ndarray, start: int, lane: int, other: int, edges: tuple[int, ...]
             ) -> tuple[int, ...]:
    """The normal edges the ego enters along a path from ``start`` after the step from ``lane`` to ``other``, in
    driving order: a normal lane adds its edge, a junction's internal lane the edge it leads to (once per
    junction), so that a branch through a junction is told from another before its far end, as SUMO's
    ``getLeader`` follows the route's lanes into the junction."""
    if graph.internal[other]:
        first = not graph.internal[lane] or lane == start  # entering a junction (or leaving the start lane)
        return (*edges, int(target[other])) if first and target[other] >= 0 else edges
    known = graph.internal[lane] and lane != start and target[lane] == graph.lane_edge[other]
    return edges if known else (*edges, int(graph.lane_edge[other]))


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


def _rear_lanes(graph: LaneGraph, j: int, lane: np.ndarray, p: np.ndarray, length: np.ndarray,
                rear: np.ndarray | None) -> list[int]:
    """The lanes vehicle ``j``'s rear covers behind its front's lane, nearest first: ``rear[j]`` when the caller
    keeps them (SUMO's further lanes, :class:`~character_rl.env.lane_history.LaneHistory`), else the lanes back
    from its lane while the way back is unambiguous (one predecessor) and its length reaches."""
    if rear is not None:
        return [int(x) for x in rear[j] if x >= 0]
    out, here, front = [], int(lane[j]), float(p[j])
    while front < length[j]:
        before = graph.predecessors(here)
        if len(before) != 1:
            break
        here = int(before[0])
        front += float(graph.length_m[here])
        out.append(here)
    return out


def _leader_candidates(graph: LaneGraph, lane: np.ndarray, p: np.ndarray, length: np.ndarray,
                       rear: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Candidates of the leader search [M]: vehicle index, lane, front position along that lane (m), the
    junction at which the time rule applies (-1: none; see :func:`lane_graph_neighbours`), and whether it is a
    copy on a merging lane. First the vehicles themselves, then a copy of each vehicle on a junction's internal
    lane on every internal lane that merges with it, as far from that lane's end as it is from its own (SUMO's
    link leaders on merging foe lanes), then per vehicle a copy on each lane its rear covers
    (:func:`_rear_lanes`), at its front's distance along that lane's continuation, each followed by its copies on
    the internal lanes merging with that lane."""
    n = lane.shape[0]
    of, on, at, junction, merge = list(range(n)), lane.tolist(), p.tolist(), [-1] * n, [False] * n
    merging = _merging(graph)
    for j in np.flatnonzero(graph.internal[lane]).tolist():
        here = int(lane[j])
        for other in merging.get(here, ()):
            of.append(j)
            on.append(other)
            at.append(float(p[j] + graph.length_m[other] - graph.length_m[here]))
            junction.append(int(graph.junction[other]))
            merge.append(True)
    for j in range(n):
        front = float(p[j])
        for here in _rear_lanes(graph, j, lane, p, length, rear):
            front += float(graph.length_m[here])
            for other, pos in ((here, front), *((o, front + graph.length_m[o] - graph.length_m[here])
                                                 for o in merging.get(here, ()))):
                of.append(j)
                on.append(other)
                at.append(float(pos))
                junction.append(-1)
                merge.append(other != here)
    return (np.array(of, dtype=np.int64), np.array(on, dtype=np.int64), np.array(at, dtype=np.float64),
            np.array(junction, dtype=np.int64), np.array(merge, dtype=bool))


def _follower_candidates(graph: LaneGraph, lane: np.ndarray, p: np.ndarray, rear: np.ndarray | None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Candidates of the follower search [M]: vehicle index, lane, front position (m), and for a copy the edge
    of the vehicle's front lane (-1: the vehicle itself). The vehicles themselves; with ``rear``, also per
    vehicle a copy at the end of each lane its rear covers (SUMO's ``getFollowersOnConsecutive``: a car whose
    rear is still on a lane behind the ego is the follower there when its front is on the ego's edge, e.g. after
    a lane change just past a junction, or when the ego's rear is less than ``SUMO_MIN_GAP_M`` past that lane's
    end; else SUMO looks past it)."""
    n = lane.shape[0]
    of, on, at, edge = list(range(n)), lane.tolist(), p.tolist(), [-1] * n
    if rear is not None:
        for j in range(n):
            for here in (int(x) for x in rear[j] if x >= 0):
                of.append(j)
                on.append(here)
                at.append(float(graph.length_m[here]))
                edge.append(int(graph.lane_edge[lane[j]]))
    return (np.array(of, dtype=np.int64), np.array(on, dtype=np.int64), np.array(at, dtype=np.float64),
            np.array(edge, dtype=np.int64))


def search_inputs(graph: LaneGraph, lane: np.ndarray, position_m: np.ndarray, speed_mps: np.ndarray,
                  length_m: np.ndarray, sensing_range_m: float, route: np.ndarray | None,
                  rear_lanes: np.ndarray | None = None, entered_s: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None,
                             np.ndarray | None]:
    """The search's inputs as arrays (lanes and route int64, the rest float64), checked: one ValueError naming
    what is wrong."""
    lane = np.asarray(lane).astype(np.int64, copy=False)
    p = np.asarray(position_m, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    length = np.asarray(length_m, dtype=np.float64)
    hint = None if route is None else np.asarray(route).astype(np.int64, copy=False)
    rear = None if rear_lanes is None else np.asarray(rear_lanes).astype(np.int64, copy=False)
    entered = None if entered_s is None else np.asarray(entered_s, dtype=np.float64)
    _check(graph, (lane, p, v, length), lane, sensing_range_m, hint)
    n = lane.shape[0]
    if rear is not None and (rear.ndim != 2 or rear.shape[0] != n or (rear.size and rear.max() >= graph.n_lanes)):
        raise ValueError(f"rear_lanes needs shape [N, R] with N = {n} of the graph's lanes (-1: none), got "
                         f"{rear.shape}")
    if entered is not None and entered.shape != (n,):
        raise ValueError(f"entered_s needs shape [N] with N = {n}, got {entered.shape}")
    return lane, p, v, length, hint, rear, entered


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
                            length_m: np.ndarray, sensing_range_m: float, route: np.ndarray | None = None,
                            rear_lanes: np.ndarray | None = None, entered_s: np.ndarray | None = None
                            ) -> np.ndarray:
    """Physical observations [N, 14] of N vehicles on a lane graph (see :func:`lane_graph_neighbours`)."""
    return lane_graph_neighbours(graph, lane, position_m, speed_mps, length_m, sensing_range_m, route,
                                 rear_lanes, entered_s)[0]


def _up_paths(graph: LaneGraph, reach: float, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upstream path lanes and offsets [3, N, P] from the left, same and right start lanes [3, N]: behind on the
    ego's lane not past a yield line (SUMO's ``getFollower``), on the side lanes also past one (``getNeighbors``)."""
    tables = [_paths(graph, reach, False, past_yield=side != 1)[:2] for side in range(3)]
    width = max(t[0].shape[1] for t in tables)
    pad = [((0, 0), (0, width - t[0].shape[1])) for t in tables]
    lanes = [np.pad(t[0], w, constant_values=-1)[start[k]] for k, (t, w) in enumerate(zip(tables, pad, strict=True))]
    offsets = [np.pad(t[1], w, constant_values=np.inf)[start[k]] for k, (t, w) in enumerate(zip(tables, pad,
                                                                                               strict=True))]
    return np.stack(lanes), np.stack(offsets)


def lane_graph_neighbours(graph: LaneGraph, lane: np.ndarray, position_m: np.ndarray, speed_mps: np.ndarray,
                          length_m: np.ndarray, sensing_range_m: float, route: np.ndarray | None = None,
                          rear_lanes: np.ndarray | None = None, entered_s: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Observations [N, 14] and who the six neighbours are (rows [N, 6], -1 for a wall or nobody in range).

    Inputs per vehicle: ``lane`` (index into ``graph``), ``position_m`` (front bumper along that lane, m),
    ``speed_mps``, ``length_m``. ``k`` (the last number) is the lane's index within its edge, 0 = rightmost.

    Ahead, where a lane has several successors: ``route`` [N, H] gives each vehicle's next normal edges after
    the one it is on (graph edge indices; -1 = unknown), SUMO's ``getRoute()`` after ``getRouteIndex()``: only
    paths along them count (into a junction already), on the side lanes too, and a side lane that cannot follow
    the route ends there, as SUMO's ``getLeader`` follows the vehicle's best lanes. Where the route is unknown
    (no ``route``, -1, or past its end) every branch counts and the nearest vehicle wins. Behind, every upstream
    branch counts, whatever the other vehicles' routes (as SUMO's ``getFollower``), the nearest wins (SUMO picks
    the most critical one instead).

    What SUMO remembers of each vehicle, when the caller keeps it
    (:class:`~character_rl.env.lane_history.LaneHistory`): ``rear_lanes`` [N, R] the lanes its rear still covers
    behind its front's lane, nearest first (-1: none; SUMO's further lanes, which stay where they were after a
    lane change that has no parallel lane behind); without them, the lanes back while the way back is
    unambiguous. ``entered_s`` [N]: when it entered the junction its front is on (s; any value on a normal lane):
    of two cars merging at a junction, one on it sees the other as its leader only when that one entered first
    (SUMO's ``isLeader``); without it, always. With ``rear_lanes`` a car whose rear is still on a lane behind
    the ego is also a follower there when its front is on the ego's edge.
    """
    lane, p, v, length, hint, rear, entered = search_inputs(graph, lane, position_m, speed_mps, length_m,
                                                            sensing_range_m, route, rear_lanes, entered_s)
    n = lane.shape[0]
    if n == 0:
        return np.empty((0, OBS_DIM), dtype=np.float64), np.empty((0, 6), dtype=np.int64)
    reach = _reach(sensing_range_m, length)

    # [3, N]: the lane looked at (left, same, right of the ego's lane); -1 = no such lane (a wall).
    target = np.stack([graph.left[lane], lane, graph.right[lane]])
    missing = target < 0
    start = np.where(missing, lane, target)  # a wall's row is computed on the ego's lane and blanked below
    ego = np.arange(n)[:, None]
    nearest_parts: list[np.ndarray] = []
    dist_parts: list[np.ndarray] = []
    for downstream in (True, False):
        if downstream:
            c_of, c_lane, c_pos, c_junction, c_merge = _leader_candidates(graph, lane, p, length, rear)
            sees = c_of[None, :] != ego  # [N, M]
            if entered is not None:  # merging at the junction the ego is on: only a car that entered it first
                later = (c_junction[None, :] >= 0) & (c_junction[None, :] == graph.junction[lane][:, None]) & (
                    entered[c_of][None, :] > entered[:, None])
                sees &= ~later
            path_lane, offset, edges = _paths(graph, reach, True)
            pl, off = path_lane[start], offset[start]  # [3, N, P]
            if hint is not None:  # only the paths along the ego's route
                k = edges.shape[2]
                wanted = np.full((n, k), -1, dtype=np.int64)
                wanted[:, : min(k, hint.shape[1])] = hint[:, :k]
                pe, w = edges[start], wanted[None, :, None, :]  # [3, N, P, K], [1, N, 1, K]
                off = np.where(np.all((pe < 0) | (w < 0) | (pe == w), axis=3), off, np.inf)
            d = off[..., None] + c_pos[None, None, None, :] - p[None, :, None, None]  # [3, N, P, M]
            # a merging car nearer than a minGap (as placed): a minGap past its lane's start, as SUMO's getLeader
            # lets one drive up to the stop line; not on the ego's own lane
            short = c_merge[None, None, None, :] & (d - length[c_of][None, None, None, :] < SUMO_MIN_GAP_M)
            short[:, :, 0, :] = False
            d = np.where(short, off[..., None] - p[None, :, None, None] + (length[c_of] + SUMO_MIN_GAP_M)[None, None,
                                                                                                           None, :], d)
            root_ok = c_pos[None, :] >= p[:, None]  # on the start lane itself: ahead or alongside
            usable = np.broadcast_to(sees, (3, n, len(c_of)))[..., None, :]
        else:
            c_of, c_lane, c_pos, c_edge = _follower_candidates(graph, lane, p, rear)
            pl, off = _up_paths(graph, reach, start)
            d = off[..., None] + p[None, :, None, None] - c_pos[None, None, None, :]
            root_ok = c_pos[None, :] < p[:, None]  # strictly behind: alongside is a leader
            sees = (c_edge[None, :] < 0) | (c_edge[None, :] == graph.lane_edge[lane][:, None])  # [N, M]
            near = (c_edge[None, None, None, :] >= 0) & (d - length[None, :, None, None] <= SUMO_MIN_GAP_M)
            usable = (sees[None, :, None, :] | near) & (c_of[None, :] != ego)[None, :, None, :] & ~(
                (c_lane[None, None, :] == start[:, :, None]) & (c_pos[None, :] == p[:, None])[None])[..., None, :]
        on_path = pl[..., None] == c_lane[None, None, None, :]  # [3, N, P, M]
        on_path[:, :, 0, :] &= root_ok[None]
        d = np.where(on_path & usable, d, np.inf)
        m = d.shape[3]
        flat = d.reshape(3, n, -1)  # [3, N, P*M]
        best = flat.argmin(axis=2)
        nearest_parts.append(c_of[best % m])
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
