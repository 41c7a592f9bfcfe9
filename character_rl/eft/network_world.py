"""Foresight on a lane graph (SPEC §10, "along the lane graph"): the kinematic model D on a roundabout with arms.

Pure math on arrays, apart from SUMO. A state is every vehicle's graph lane (:class:`~character_rl.scenario.
lane_graph.LaneGraph` index), front-bumper position along that lane (m), speed (m/s), length (m), route hint (the
next route edges after the normal edge it is on or has just left, [N, H], -1 past the route's end: the env's
``NetworkTraffic._route_hints``) and what SUMO remembers of its way (the lanes its rear covers and when it entered
the junction it is on, from :class:`~character_rl.env.lane_history.LaneHistory`). D advances it one step of ``dt``
with accelerations ``a`` (m/s^2) and lane changes ``a^d`` in {-1, 0, +1}:

    v' = clip(v + a dt, 0, v_max)                     the ring's rule
    p' = p + v' dt along the lane; past the lane's end the vehicle goes on, with the remainder, on the successor
         that leads to its route's next edge (through a junction's internal lanes, over as many short lanes as
         the step reaches; of several, the one to the rightmost lane, as SUMO's choice here is)
    lane -> its right / left lane for a^d = -1 / +1   on the lane reached, where it is a normal lane with a lane
                                                      on that side that leads on along the route (else the lane
                                                      is kept: the lane graph's clip)

SUMO's order: it moves every vehicle, then changes lanes on the lanes reached (so a car leaving a junction can
change lane in the step it arrives on the ring); the lanes of one normal edge share their positions. Entering a
normal edge moves the route hint on by one edge. A vehicle whose front passes its route's end (within SUMO's
``POSITION_EPS`` of the last lane's end) has arrived and is dropped from that world, as SUMO takes it off: kept,
it would stand at the end of its exit arm as a leader that is not there. A vehicle whose lane does not lead on
along its route (the ring's inner lane before its exit, where SUMO would have moved it to the outer lane in time)
stops at the lane's end. After the move a copy of the env's lane history is updated with the predicted state at
t + dt, so the rear lanes and junction entry times follow SUMO's bookkeeping for the foreseen step, and the
observation is the env's own search (:func:`character_rl.env.neighbours_kernel.lane_graph_neighbours`) on it.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass

import numpy as np

from character_rl.eft.foresight import WorldConstants
from character_rl.env import neighbours_kernel
from character_rl.env.lane_history import MAX_REAR_LANES, LaneHistory
from character_rl.env.layout import I_V, OBS_DIM
from character_rl.scenario.lane_graph import LaneGraph

POSITION_EPS_M = 0.1  # SUMO's POSITION_EPS (m): a car arrives once its front is this close to its route's end


@functools.lru_cache(maxsize=8)
def continuations(graph: LaneGraph) -> np.ndarray:
    """[L, E]: the successor lane a car on lane ``l`` takes towards normal edge ``e`` (directly, or onto a junction's
    internal lane that leads there), -1 where none does. Of several, the one leading to the lowest lane index (the
    rightmost lane), as SUMO drives on this generator's networks (``tests/test_eft_network.py``)."""
    out = np.full((graph.n_lanes, len(graph.edge_ids)), -1, dtype=np.int64)
    best = np.full(out.shape, np.iinfo(np.int64).max)
    for lane in range(graph.n_lanes):
        for succ in graph.successors(lane).tolist():
            for end in _normal_lanes_reached(graph, succ):
                edge, index = int(graph.lane_edge[end]), int(graph.lane_index[end])
                if index < best[lane, edge]:
                    out[lane, edge], best[lane, edge] = succ, index
    out.flags.writeable = False
    return out


def _normal_lanes_reached(graph: LaneGraph, lane: int) -> list[int]:
    """The normal lanes reached from ``lane`` through internal lanes only (``lane`` itself when it is normal)."""
    found, todo, seen = [], [lane], {lane}
    while todo:
        here = todo.pop()
        if not graph.internal[here]:
            found.append(here)
            continue
        for nxt in graph.successors(here).tolist():
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return found


def fork(history: LaneHistory) -> LaneHistory:
    """A copy of ``history`` that an update leaves the original untouched by, in O(vehicles): its per-vehicle
    records are replaced by an update, never changed in place, so only the table of them is copied."""
    out = copy.copy(history)
    out._trails = dict(history._trails)
    return out


@dataclass(frozen=True)
class NetworkState:
    """Vehicles on a lane graph in one or more worlds (leading axes, e.g. [E] worlds of an ego each): ``lane``
    (int64), ``position_m`` (front bumper along the lane, m), ``speed_mps``, ``present`` (False: arrived, no longer
    on the road), each [..., N]; ``route`` [..., N, H] (edge indices, -1 past the end); ``rear_lanes``
    [..., N, R] and ``entered_s`` [..., N] (s, NaN off a junction) as the env's search takes them; ``length_m``
    [N] (m) and ``ids`` [N], the same in every world; ``history``: the lane history of each world (flattened
    leading axes) that produced ``rear_lanes`` and ``entered_s``, shared, never updated in place; ``time_s``
    (s): the simulation time of the state."""

    lane: np.ndarray
    position_m: np.ndarray
    speed_mps: np.ndarray
    present: np.ndarray
    route: np.ndarray
    rear_lanes: np.ndarray
    entered_s: np.ndarray
    length_m: np.ndarray
    ids: tuple[str, ...]
    history: tuple[LaneHistory, ...]
    time_s: float

    def copies(self, n_worlds: int) -> NetworkState:
        """``n_worlds`` copies of a single world [N] as [n_worlds, N]."""
        def repeat(a: np.ndarray) -> np.ndarray:
            return np.repeat(a[None], n_worlds, axis=0)

        return NetworkState(repeat(self.lane), repeat(self.position_m), repeat(self.speed_mps), repeat(self.present),
                            repeat(self.route), repeat(self.rear_lanes), repeat(self.entered_s), self.length_m,
                            self.ids, self.history * n_worlds, self.time_s)


@dataclass(frozen=True, eq=False, kw_only=True)
class LaneGraphWorld(WorldConstants):
    """A lane graph ``graph`` and the constants of D and of the observation."""

    graph: LaneGraph

    def observe(self, state: NetworkState) -> np.ndarray:
        """Physical observations [..., N, 14] of every vehicle of every world of ``state``, by the env's search on
        the vehicles present (an arrived one's row is zeros: it acts on nothing that is kept)."""
        n = state.lane.shape[-1]
        flat = [a.reshape(-1, n) for a in (state.lane, state.position_m, state.speed_mps, state.entered_s)]
        present = state.present.reshape(-1, n)
        route, rear = state.route.reshape(-1, n, state.route.shape[-1]), state.rear_lanes.reshape(-1, n, MAX_REAR_LANES)
        out = np.zeros((present.shape[0], n, OBS_DIM))
        for w in range(present.shape[0]):
            rows = slice(None) if present[w].all() else np.flatnonzero(present[w])
            out[w, rows] = neighbours_kernel.lane_graph_neighbours(
                self.graph, flat[0][w, rows], flat[1][w, rows], flat[2][w, rows], state.length_m[rows],
                self.sensing_range_m, route[w, rows], rear[w, rows], flat[3][w, rows])[0]
        return out.reshape(*state.lane.shape, OBS_DIM)

    def step(self, state: NetworkState, accel_mps2: np.ndarray, lane_change: np.ndarray) -> NetworkState:
        """D (module docstring): the state one step of ``dt_s`` later, for accelerations ``accel_mps2`` (m/s^2) and
        lane changes ``lane_change`` (-1, 0, +1), both shaped like the state's [..., N] arrays."""
        g, toward = self.graph, continuations(self.graph)
        speed = np.clip(state.speed_mps + accel_mps2 * self.dt_s, 0.0, self.v_max_mps)
        lane, route, present = state.lane.copy(), state.route.copy(), state.present.copy()
        position = state.position_m + speed * self.dt_s
        for _ in range(g.n_lanes + 1):  # each pass leaves a whole lane behind
            over = np.flatnonzero((present & (position > g.length_m[lane])).ravel())
            if not over.size:
                break
            flat_lane, flat_pos, flat_route = lane.reshape(-1), position.reshape(-1), route.reshape(-1, route.shape[-1])
            edge = flat_route[over, 0]
            nxt = np.where(edge >= 0, toward[flat_lane[over], edge], -1)
            go, end = over[nxt >= 0], over[(nxt < 0) & (edge >= 0)]
            flat_pos[go] -= g.length_m[flat_lane[go]]
            flat_lane[go] = nxt[nxt >= 0]
            onto = go[~g.internal[flat_lane[go]]]  # entered a normal edge: the hint moves on
            flat_route[onto] = np.concatenate([flat_route[onto, 1:], np.full((len(onto), 1), -1)], axis=1)
            flat_pos[end] = g.length_m[flat_lane[end]]  # no way on along the route: it stops at the lane's end
            speed.reshape(-1)[end] = 0.0
            present.reshape(-1)[over[edge < 0]] = False  # past its route's end: arrived
        else:
            raise RuntimeError("eft: a vehicle passed more lanes in one step than the graph has")
        last = present & (route[..., 0] < 0) & ~g.internal[lane]
        present &= ~(last & (position > g.length_m[lane] - POSITION_EPS_M))
        change = np.asarray(lane_change, dtype=np.int64)
        target = np.where(change > 0, g.left[lane], g.right[lane])
        on_route = (route[..., 0] < 0) | (toward[target, route[..., 0]] >= 0)  # (a -1 index reads a row ignored)
        lane = np.where((change != 0) & (target >= 0) & ~g.internal[lane] & on_route, target, lane)
        return self._remembered(state, lane, position, speed, present, route)

    def _remembered(self, state: NetworkState, lane: np.ndarray, position: np.ndarray, speed: np.ndarray,
                    present: np.ndarray, route: np.ndarray) -> NetworkState:
        """The moved state with its rear lanes and junction entry times: each world's lane history, copied and
        updated with the vehicles present at t + dt."""
        n, time_s = lane.shape[-1], state.time_s + self.dt_s
        flat_lane, flat_pos, flat_present = lane.reshape(-1, n), position.reshape(-1, n), present.reshape(-1, n)
        rear = np.full((*flat_lane.shape, MAX_REAR_LANES), -1, dtype=np.int64)
        entered = np.full(flat_lane.shape, math.nan)
        histories = []
        for w, before in enumerate(state.history):
            rows = np.flatnonzero(flat_present[w])
            history = fork(before)
            ids = list(state.ids) if len(rows) == n else [state.ids[r] for r in rows.tolist()]
            rear[w, rows], entered[w, rows] = history.update(ids, flat_lane[w, rows], flat_pos[w, rows],
                                                             state.length_m[rows], time_s)
            histories.append(history)
        return NetworkState(lane, position, speed, present, route, rear.reshape(*lane.shape, MAX_REAR_LANES),
                            entered.reshape(lane.shape), state.length_m, state.ids, tuple(histories), time_s)


def state_of(obs_phys: np.ndarray, ids: list[str], lane: np.ndarray, position_m: np.ndarray, length_m: np.ndarray,
             route: np.ndarray, history: LaneHistory, time_s: float, present: np.ndarray | None = None
             ) -> NetworkState:
    """The lane-graph state [N] of the vehicles ``ids`` now (``time_s``, s): their physical observations [N, 14]
    (own speed), graph lanes, lane positions (m), lengths (m) and route hints [N, H], as the env read them, with a
    copy of the env's lane history brought to this state (which gives the rear lanes and entry times the env's
    search saw; the env's own history is left as it is). ``present`` (default: all): False for a vehicle the env
    takes off before the next step (an agent at its trip's end)."""
    n = len(ids)
    keep = np.ones(n, dtype=bool) if present is None else np.asarray(present, dtype=bool)
    history = fork(history)
    rows = np.flatnonzero(keep)
    rear = np.full((n, MAX_REAR_LANES), -1, dtype=np.int64)
    entered = np.full(n, math.nan)
    rear[rows], entered[rows] = history.update(list(ids) if keep.all() else [ids[r] for r in rows.tolist()],
                                               np.asarray(lane)[rows], np.asarray(position_m)[rows],
                                               np.asarray(length_m)[rows], time_s)
    return NetworkState(np.asarray(lane, dtype=np.int64).copy(), np.asarray(position_m, dtype=np.float64).copy(),
                        np.ascontiguousarray(obs_phys[:, I_V], dtype=np.float64), keep,
                        np.asarray(route, dtype=np.int64).copy(), rear, entered,
                        np.asarray(length_m, dtype=np.float64), tuple(ids), (history,), time_s)
