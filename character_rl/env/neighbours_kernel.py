"""Compiled twin (numba) of :func:`character_rl.env.neighbours.lane_graph_neighbours`, the lane-graph search.

The numpy function is the documented reference: it compares every vehicle with every candidate on every lane
path at once ([3, N, P, M] arrays), which on a few dozen vehicles costs milliseconds per step. This twin does
the same search in plain loops over the same lane paths (the reference's tables,
:func:`~character_rl.env.neighbours._paths`, built once per graph and reach), looking only at the candidates on
each path's lane (the vehicles and their copies by the rear and on merging lanes, in the reference's order): per
vehicle and side lane, the paths in the reference's order and their candidates in order, keeping the first of
several at the same distance as the reference's argmin does. Same operations in
the same order, so bit-identical outputs (observations [N, 14] in m and m/s, neighbour rows [N, 6]);
``tests/test_neighbours_kernel.py`` checks it.
Compiled once per machine (``cache=True``), as :mod:`character_rl.env.kernel`.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit

from character_rl.env.kernel import group_rows
from character_rl.env.layout import I_DP, I_DV, I_K, I_V, OBS_DIM
from character_rl.env.neighbours import SUMO_MIN_GAP_M, _merging, _paths, _reach, search_inputs
from character_rl.scenario.lane_graph import LaneGraph

_DV = I_DV.start
_DP = I_DP.start
_NO_ROUTE = np.zeros((0, 0), dtype=np.int64)
_NO_REAR = np.zeros((0, 0), dtype=np.int64)
_NO_TIME = np.zeros(0)
_A = np.ndarray
_GraphArrays = tuple[_A, _A, _A, _A, _A, _A, _A, _A, _A, _A]
_PathTables = tuple[_A, _A, _A, _A, _A, _A, _A]


@functools.lru_cache(maxsize=16)
def _graph_arrays(graph: LaneGraph) -> _GraphArrays:
    """The graph's arrays the search reads, plus the merging internal lanes as CSR (``merge[merge_ptr[l]:
    merge_ptr[l + 1]]``, in :func:`~character_rl.env.neighbours._merging`'s order): left, right, lane index,
    length (m), edge and junction (-1: normal lane) of each lane, predecessors (ptr, lanes), merges (ptr, lanes)."""
    merging = _merging(graph)
    merge_ptr = np.zeros(graph.n_lanes + 1, dtype=np.int64)
    merge: list[int] = []
    for lane in range(graph.n_lanes):
        merge.extend(merging.get(lane, ()))
        merge_ptr[lane + 1] = len(merge)
    return (graph.left, graph.right, graph.lane_index, graph.length_m, graph.lane_edge, graph.junction,
            graph.pred_ptr, graph.pred, merge_ptr, np.array(merge, dtype=np.int64))


@functools.lru_cache(maxsize=16)
def _path_tables(graph: LaneGraph, reach_m: float) -> _PathTables:
    """The reference's lane paths within ``reach_m`` (m): downstream path lanes [L, P], offsets [L, P] (m),
    normal edges entered [L, P, K] and paths per start lane [L] (the rest padding); then upstream path lanes,
    offsets [2, L, P'] and paths per start lane [2, L], on the ego's lane (not past a yield line) and on the side
    lanes (also past one), padded to one width as the reference pads them."""
    down, down_offset, down_edges = _paths(graph, reach_m, True)
    never, always = (_paths(graph, reach_m, False, past_yield=y)[:2] for y in (False, True))
    width = max(never[0].shape[1], always[0].shape[1])
    up = np.stack([np.pad(t[0], ((0, 0), (0, width - t[0].shape[1])), constant_values=-1) for t in (never, always)])
    up_offset = np.stack([np.pad(t[1], ((0, 0), (0, width - t[1].shape[1])), constant_values=np.inf)
                          for t in (never, always)])
    return down, down_offset, down_edges, (down >= 0).sum(axis=1), up, up_offset, (up >= 0).sum(axis=2)


def lane_graph_neighbours(graph: LaneGraph, lane: np.ndarray, position_m: np.ndarray, speed_mps: np.ndarray,
                          length_m: np.ndarray, sensing_range_m: float, route: np.ndarray | None = None,
                          rear_lanes: np.ndarray | None = None, entered_s: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`character_rl.env.neighbours.lane_graph_neighbours`, compiled: the observations [N, 14] (m, m/s)
    and the six neighbours' rows [N, 6] (-1: a wall or nobody in range), with the same inputs and checks."""
    lane, p, v, length, hint, rear, entered = search_inputs(graph, lane, position_m, speed_mps, length_m,
                                                            sensing_range_m, route, rear_lanes, entered_s)
    n = lane.shape[0]
    obs, neighbours = np.empty((n, OBS_DIM)), np.empty((n, 6), dtype=np.int64)
    if n:  # contiguous inputs: one compiled version serves every call
        lane, p, v, length = (np.ascontiguousarray(a) for a in (lane, p, v, length))
        tables = _path_tables(graph, _reach(sensing_range_m, length))
        _neighbours_into(lane, p, v, length, float(sensing_range_m),
                         _NO_ROUTE if hint is None else np.ascontiguousarray(hint),
                         _NO_REAR if rear is None else np.ascontiguousarray(rear),
                         _NO_TIME if entered is None else np.ascontiguousarray(entered),
                         *_graph_arrays(graph), *tables, obs, neighbours)
    return obs, neighbours


@njit(cache=True)
def _rear_lanes(j: int, lane: np.ndarray, p: np.ndarray, length: np.ndarray, rear: np.ndarray,
                length_m: np.ndarray, pred_ptr: np.ndarray, pred: np.ndarray, out: np.ndarray) -> int:
    """Vehicle ``j``'s rear lanes (:func:`~character_rl.env.neighbours._rear_lanes`) written into ``out`` (at
    least as long as the graph has lanes plus ``rear``'s width); returns how many."""
    count = 0
    if rear.shape[0]:
        for x in rear[j]:
            if x >= 0:
                out[count] = x
                count += 1
        return count
    here, front = lane[j], p[j]
    while front < length[j] and count < out.shape[0]:
        if pred_ptr[here + 1] - pred_ptr[here] != 1:
            break
        here = pred[pred_ptr[here]]
        front += length_m[here]
        out[count] = here
        count += 1
    return count


@njit(cache=True)
def _leader_candidates(lane: np.ndarray, p: np.ndarray, length: np.ndarray, rear: np.ndarray, length_m: np.ndarray,
                       junction: np.ndarray, pred_ptr: np.ndarray, pred: np.ndarray, merge_ptr: np.ndarray,
                       merge: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The leader search's candidates [M] in the reference's order (:func:`~character_rl.env.neighbours.
    _leader_candidates`): vehicle row, lane, front position along that lane (m), junction of the time rule,
    whether a copy on a merging lane."""
    n = lane.shape[0]
    buf = np.empty(length_m.shape[0] + rear.shape[1] + 1, dtype=np.int64)
    m = n
    for j in range(n):
        m += merge_ptr[lane[j] + 1] - merge_ptr[lane[j]]
        for k in range(_rear_lanes(j, lane, p, length, rear, length_m, pred_ptr, pred, buf)):
            m += 1 + merge_ptr[buf[k] + 1] - merge_ptr[buf[k]]
    of, on, at = np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64), np.empty(m)
    at_junction = np.full(m, -1, dtype=np.int64)
    merged = np.zeros(m, dtype=np.bool_)
    for j in range(n):
        of[j], on[j], at[j] = j, lane[j], p[j]
    filled = n
    for j in range(n):  # only internal lanes have merging lanes
        here = lane[j]
        for other in merge[merge_ptr[here]:merge_ptr[here + 1]]:
            of[filled], on[filled], at[filled] = j, other, p[j] + length_m[other] - length_m[here]
            at_junction[filled], merged[filled] = junction[other], True
            filled += 1
    for j in range(n):
        front = p[j]
        for k in range(_rear_lanes(j, lane, p, length, rear, length_m, pred_ptr, pred, buf)):
            here = buf[k]
            front += length_m[here]
            of[filled], on[filled], at[filled] = j, here, front
            filled += 1
            for other in merge[merge_ptr[here]:merge_ptr[here + 1]]:
                of[filled], on[filled], at[filled] = j, other, front + length_m[other] - length_m[here]
                merged[filled] = True
                filled += 1
    return of, on, at, at_junction, merged


@njit(cache=True)
def _follower_candidates(lane: np.ndarray, p: np.ndarray, rear: np.ndarray, length_m: np.ndarray,
                         lane_edge: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The follower search's candidates [M] in the reference's order (:func:`~character_rl.env.neighbours.
    _follower_candidates`): vehicle row, lane, front position (m), edge the ego must be on (-1: any)."""
    n = lane.shape[0]
    m = n
    if rear.shape[0]:
        for j in range(n):
            for x in rear[j]:
                m += x >= 0
    of, on, at = np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64), np.empty(m)
    edge = np.full(m, -1, dtype=np.int64)
    for j in range(n):
        of[j], on[j], at[j] = j, lane[j], p[j]
    filled = n
    if rear.shape[0]:
        for j in range(n):
            for x in rear[j]:
                if x >= 0:
                    of[filled], on[filled], at[filled], edge[filled] = j, x, length_m[x], lane_edge[lane[j]]
                    filled += 1
    return of, on, at, edge


@njit(cache=True)
def _follows(edges: np.ndarray, route: np.ndarray, row: int) -> bool:
    """Whether the normal edges ``edges`` [K] (-1: none) of a path agree with vehicle ``row``'s route (-1 or
    past its end: unknown, agrees)."""
    for k in range(edges.shape[0]):
        wanted = route[row, k] if k < route.shape[1] else -1
        if edges[k] >= 0 and wanted >= 0 and edges[k] != wanted:
            return False
    return True


@njit(cache=True)
def _leader(i: int, start: int, p: np.ndarray, ego_junction: int, entered: np.ndarray, route: np.ndarray,
            cand: tuple[np.ndarray, ...], paths: tuple[np.ndarray, ...]) -> tuple[int, float]:
    """The nearest candidate ahead of vehicle ``i`` (its lane on junction ``ego_junction``, -1: a normal lane)
    along start lane ``start``'s downstream paths and its distance front to front (m); (-1, inf) for nobody.
    ``cand``: candidates' row, front position, time-rule junction, merge flag, the vehicles' lengths (m), grouped
    rows and group starts by lane; ``paths``: lanes, offsets, edges entered, paths per start lane. A merging
    copy nearer than a minGap counts a minGap past its lane's start (see the reference)."""
    of, at, at_junction, merged, length, rows, group = cand
    path_lane, offset, edges, count = paths
    best, best_d = -1, np.inf
    for q in range(count[start]):
        here = path_lane[start, q]
        if group[here] == group[here + 1] or (route.shape[0] and not _follows(edges[start, q], route, i)):
            continue
        for c in rows[group[here]:group[here + 1]]:
            if of[c] == i or (q == 0 and not at[c] >= p[i]):
                continue
            if entered.shape[0] and at_junction[c] >= 0 and at_junction[c] == ego_junction \
                    and entered[of[c]] > entered[i]:
                continue
            d = offset[start, q] + at[c] - p[i]
            if merged[c] and q > 0 and d - length[of[c]] < SUMO_MIN_GAP_M:
                d = offset[start, q] - p[i] + (length[of[c]] + SUMO_MIN_GAP_M)
            if d < best_d:
                best, best_d = of[c], d
    return best, best_d


@njit(cache=True)
def _follower(i: int, start: int, p: np.ndarray, ego_edge: int, cand: tuple[np.ndarray, ...],
              path_lane: np.ndarray, offset: np.ndarray, count: np.ndarray) -> tuple[int, float]:
    """The nearest candidate behind vehicle ``i`` (on edge ``ego_edge``) along start lane ``start``'s upstream
    paths (lanes [L, P], offsets [L, P] m, paths per start lane [L]), whatever its route, and its distance front
    to front (m); (-1, inf) for nobody. ``cand``: candidates' row, front position, front edge of a rear copy
    (-1: the vehicle), the vehicles' lengths (m), grouped rows and group starts by lane."""
    of, at, edge, length, rows, group = cand
    best, best_d = -1, np.inf
    for q in range(count[start]):
        here = path_lane[start, q]
        for c in rows[group[here]:group[here + 1]]:
            if of[c] == i or (here == start and at[c] == p[i]) or (q == 0 and not at[c] < p[i]):
                continue
            d = offset[start, q] + p[i] - at[c]
            if edge[c] >= 0 and edge[c] != ego_edge and not d - length[i] <= SUMO_MIN_GAP_M:
                continue
            if d < best_d:
                best, best_d = of[c], d
    return best, best_d


@njit(cache=True)
def _write(obs: np.ndarray, neighbours: np.ndarray, i: int, col: int, other: int, gap: float, wall: bool,
           v: np.ndarray, sensing_range_m: float) -> None:
    """Neighbour slot ``col`` of vehicle ``i``: gap (m, before the range's cap) and dv of ``other`` (-1: nobody),
    a wall's zeros, open road beyond the range."""
    blank = wall or other < 0 or gap > sensing_range_m
    obs[i, _DP + col] = 0.0 if wall else min(gap, sensing_range_m)
    obs[i, _DV + col] = 0.0 if blank else v[other] - v[i]
    neighbours[i, col] = -1 if blank else other


@njit(cache=True)
def _neighbours_into(lane: np.ndarray, p: np.ndarray, v: np.ndarray, length: np.ndarray, sensing_range_m: float,
                     route: np.ndarray, rear: np.ndarray, entered: np.ndarray, left: np.ndarray, right: np.ndarray,
                     lane_index: np.ndarray, length_m: np.ndarray, lane_edge: np.ndarray, junction: np.ndarray,
                     pred_ptr: np.ndarray, pred: np.ndarray, merge_ptr: np.ndarray, merge: np.ndarray,
                     down_lane: np.ndarray, down_offset: np.ndarray, down_edges: np.ndarray, down_count: np.ndarray,
                     up_lane: np.ndarray, up_offset: np.ndarray, up_count: np.ndarray, obs: np.ndarray,
                     neighbours: np.ndarray) -> None:
    """:func:`lane_graph_neighbours` of N >= 1 checked vehicles, written into ``obs`` and ``neighbours``;
    ``route`` [N, H], ``rear`` [N, R] and ``entered`` [N], or empty for none; ``up_*`` [2, ...]: upstream tables
    of the ego's lane, then of the side lanes."""
    n_lanes = left.shape[0]
    l_of, l_on, l_at, l_junction, l_merged = _leader_candidates(lane, p, length, rear, length_m, junction,
                                                                pred_ptr, pred, merge_ptr, merge)
    lead_cand = (l_of, l_at, l_junction, l_merged, length, *group_rows(l_on, n_lanes))
    f_of, f_on, f_at, f_edge = _follower_candidates(lane, p, rear, length_m, lane_edge)
    follow_cand = (f_of, f_at, f_edge, length, *group_rows(f_on, n_lanes))
    down = (down_lane, down_offset, down_edges, down_count)
    for i in range(lane.shape[0]):
        obs[i, I_V] = v[i]
        obs[i, I_K] = lane_index[lane[i]]
        for side in range(3):  # left, same, right
            start = left[lane[i]] if side == 0 else (lane[i] if side == 1 else right[lane[i]])
            wall = start < 0
            table = 0 if side == 1 else 1
            lead, lead_d = (-1, np.inf) if wall else _leader(i, start, p, junction[lane[i]], entered, route,
                                                             lead_cand, down)
            follow, follow_d = (-1, np.inf) if wall else _follower(i, start, p, lane_edge[lane[i]], follow_cand,
                                                                   up_lane[table], up_offset[table], up_count[table])
            gap = max(lead_d - length[lead], 0.0) if lead >= 0 else np.inf
            _write(obs, neighbours, i, side, lead, gap, wall, v, sensing_range_m)
            gap = max(follow_d - length[i], 0.0) if follow >= 0 else np.inf
            _write(obs, neighbours, i, 3 + side, follow, gap, wall, v, sensing_range_m)
