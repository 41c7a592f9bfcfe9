"""Compiled twin (numba) of :func:`character_rl.env.neighbours.lane_graph_neighbours`, the lane-graph search.

The numpy function is the documented reference: it compares every vehicle with every candidate on every lane
path at once ([3, N, P, M] arrays), which on a few dozen vehicles costs milliseconds per step. This twin does
the same search in plain loops over the same lane paths (the reference's tables,
:func:`~character_rl.env.neighbours._paths`, built once per graph and reach), looking only at the vehicles on
each path's lane: per vehicle and side lane, the paths in the reference's order and their vehicles in row
order, keeping the first of several at the same distance as the reference's argmin does. Same operations in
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
from character_rl.env.neighbours import _merging, _paths, _reach, search_inputs
from character_rl.scenario.lane_graph import LaneGraph

_DV = I_DV.start
_DP = I_DP.start
_NO_ROUTE = np.zeros((0, 0), dtype=np.int64)
_A = np.ndarray
_GraphArrays = tuple[_A, _A, _A, _A, _A, _A, _A, _A]
_PathTables = tuple[_A, _A, _A, _A, _A, _A, _A, _A]


@functools.lru_cache(maxsize=16)
def _graph_arrays(graph: LaneGraph) -> _GraphArrays:
    """The graph's arrays the search reads, plus the merging internal lanes as CSR (``merge[merge_ptr[l]:
    merge_ptr[l + 1]]``, in :func:`~character_rl.env.neighbours._merging`'s order): left, right, lane index,
    length (m), predecessors (ptr, lanes), merges (ptr, lanes)."""
    merging = _merging(graph)
    merge_ptr = np.zeros(graph.n_lanes + 1, dtype=np.int64)
    merge: list[int] = []
    for lane in range(graph.n_lanes):
        merge.extend(merging.get(lane, ()))
        merge_ptr[lane + 1] = len(merge)
    return (graph.left, graph.right, graph.lane_index, graph.length_m, graph.pred_ptr, graph.pred, merge_ptr,
            np.array(merge, dtype=np.int64))


@functools.lru_cache(maxsize=16)
def _path_tables(graph: LaneGraph, reach_m: float) -> _PathTables:
    """The reference's lane paths within ``reach_m`` (m), downstream then upstream: each direction's path lanes
    [L, P], offsets [L, P] (m), normal edges entered [L, P, K] and paths per start lane [L] (the rest padding)."""
    (down, down_offset, down_edges), (up, up_offset, up_edges) = (_paths(graph, reach_m, d) for d in (True, False))
    return (down, down_offset, down_edges, (down >= 0).sum(axis=1), up, up_offset, up_edges, (up >= 0).sum(axis=1))


def lane_graph_neighbours(graph: LaneGraph, lane: np.ndarray, position_m: np.ndarray, speed_mps: np.ndarray,
                          length_m: np.ndarray, sensing_range_m: float, route: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`character_rl.env.neighbours.lane_graph_neighbours`, compiled: the observations [N, 14] (m, m/s)
    and the six neighbours' rows [N, 6] (-1: a wall or nobody in range), with the same inputs and checks."""
    lane, p, v, length, hint = search_inputs(graph, lane, position_m, speed_mps, length_m, sensing_range_m, route)
    n = lane.shape[0]
    obs, neighbours = np.empty((n, OBS_DIM)), np.empty((n, 6), dtype=np.int64)
    if n:  # contiguous inputs: one compiled version serves every call
        lane, p, v, length = (np.ascontiguousarray(a) for a in (lane, p, v, length))
        tables = _path_tables(graph, _reach(sensing_range_m, length))
        _neighbours_into(lane, p, v, length, float(sensing_range_m),
                         _NO_ROUTE if hint is None else np.ascontiguousarray(hint), *_graph_arrays(graph), *tables,
                         obs, neighbours)
    return obs, neighbours


@njit(cache=True)
def _rear_walk(j: int, lane: np.ndarray, p: np.ndarray, length: np.ndarray, length_m: np.ndarray,
               pred_ptr: np.ndarray, pred: np.ndarray, on: np.ndarray, at: np.ndarray, filled: int) -> int:
    """Vehicle ``j``'s copies on the lanes its rear reaches back onto (see
    :func:`~character_rl.env.neighbours._rear_copies`), written from slot ``filled`` of ``on`` and ``at`` when
    they are not empty; returns ``filled`` plus their number."""
    here, front = lane[j], p[j]
    while front < length[j]:
        if pred_ptr[here + 1] - pred_ptr[here] != 1:
            break
        here = pred[pred_ptr[here]]
        front += length_m[here]
        if on.shape[0]:
            on[filled], at[filled] = here, front
        filled += 1
    return filled


@njit(cache=True)
def _candidates(lane: np.ndarray, p: np.ndarray, length: np.ndarray, length_m: np.ndarray, pred_ptr: np.ndarray,
                pred: np.ndarray, merge_ptr: np.ndarray, merge: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The leader search's candidates [M] in the reference's order (:func:`~character_rl.env.neighbours.
    _rear_copies`): vehicle row, lane, front position along that lane (m)."""
    n, none_i, none_f = lane.shape[0], np.empty(0, dtype=np.int64), np.empty(0)
    m = n
    for j in range(n):
        m += merge_ptr[lane[j] + 1] - merge_ptr[lane[j]]
    for j in range(n):
        m = _rear_walk(j, lane, p, length, length_m, pred_ptr, pred, none_i, none_f, m)
    of, on, at = np.empty(m, dtype=np.int64), np.empty(m, dtype=np.int64), np.empty(m)
    for j in range(n):
        of[j], on[j], at[j] = j, lane[j], p[j]
    filled = n
    for j in range(n):  # only internal lanes have merging lanes
        here = lane[j]
        for other in merge[merge_ptr[here]:merge_ptr[here + 1]]:
            of[filled], on[filled], at[filled] = j, other, p[j] + length_m[other] - length_m[here]
            filled += 1
    for j in range(n):
        start = filled
        filled = _rear_walk(j, lane, p, length, length_m, pred_ptr, pred, on, at, filled)
        of[start:filled] = j
    return of, on, at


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
def _leader(i: int, start: int, p: np.ndarray, route: np.ndarray, cand: tuple[np.ndarray, ...],
            paths: tuple[np.ndarray, ...]) -> tuple[int, float]:
    """The nearest candidate ahead of vehicle ``i`` along start lane ``start``'s downstream paths and its
    distance front to front (m); (-1, inf) for nobody. ``cand``: candidates' row, front position, grouped rows
    and group starts by lane; ``paths``: lanes, offsets, edges entered, paths per start lane."""
    of, at, rows, group = cand
    path_lane, offset, edges, count = paths
    best, best_d = -1, np.inf
    for q in range(count[start]):
        here = path_lane[start, q]
        if group[here] == group[here + 1] or (route.shape[0] and not _follows(edges[start, q], route, i)):
            continue
        for c in rows[group[here]:group[here + 1]]:
            if of[c] == i or (q == 0 and not at[c] >= p[i]):
                continue
            d = offset[start, q] + at[c] - p[i]
            if d < best_d:
                best, best_d = of[c], d
    return best, best_d


@njit(cache=True)
def _follower(i: int, start: int, p: np.ndarray, route: np.ndarray, veh: tuple[np.ndarray, np.ndarray],
              paths: tuple[np.ndarray, ...]) -> tuple[int, float]:
    """The nearest vehicle behind vehicle ``i`` along start lane ``start``'s upstream paths (with a route: one
    whose route follows the path) and its distance front to front (m); (-1, inf) for nobody. ``veh``: rows
    grouped by lane and group starts; ``paths`` as in :func:`_leader`."""
    rows, group = veh
    path_lane, offset, edges, count = paths
    best, best_d = -1, np.inf
    for q in range(count[start]):
        here = path_lane[start, q]
        for j in rows[group[here]:group[here + 1]]:
            if (here == start and p[j] == p[i]) or (q == 0 and not p[j] < p[i]):
                continue
            if route.shape[0] and not _follows(edges[start, q], route, j):
                continue
            d = offset[start, q] + p[i] - p[j]
            if d < best_d:
                best, best_d = j, d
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
                     route: np.ndarray, left: np.ndarray, right: np.ndarray, lane_index: np.ndarray,
                     length_m: np.ndarray, pred_ptr: np.ndarray, pred: np.ndarray, merge_ptr: np.ndarray,
                     merge: np.ndarray, down_lane: np.ndarray, down_offset: np.ndarray, down_edges: np.ndarray,
                     down_count: np.ndarray, up_lane: np.ndarray, up_offset: np.ndarray, up_edges: np.ndarray,
                     up_count: np.ndarray, obs: np.ndarray, neighbours: np.ndarray) -> None:
    """:func:`lane_graph_neighbours` of N >= 1 checked vehicles, written into ``obs`` and ``neighbours``;
    ``route`` [N, H] or [0, 0] for none."""
    n_lanes = left.shape[0]
    of, on, at = _candidates(lane, p, length, length_m, pred_ptr, pred, merge_ptr, merge)
    cand = (of, at, *group_rows(on, n_lanes))
    veh = group_rows(lane, n_lanes)
    down = (down_lane, down_offset, down_edges, down_count)
    up = (up_lane, up_offset, up_edges, up_count)
    for i in range(lane.shape[0]):
        obs[i, I_V] = v[i]
        obs[i, I_K] = lane_index[lane[i]]
        for side in range(3):  # left, same, right
            start = left[lane[i]] if side == 0 else (lane[i] if side == 1 else right[lane[i]])
            wall = start < 0
            lead, lead_d = (-1, np.inf) if wall else _leader(i, start, p, route, cand, down)
            follow, follow_d = (-1, np.inf) if wall else _follower(i, start, p, route, veh, up)
            gap = max(lead_d - length[lead], 0.0) if lead >= 0 else np.inf
            _write(obs, neighbours, i, side, lead, gap, wall, v, sensing_range_m)
            gap = max(follow_d - length[i], 0.0) if follow >= 0 else np.inf
            _write(obs, neighbours, i, 3 + side, follow, gap, wall, v, sensing_range_m)
