"""Learning agents making trips on a roundabout among SUMO flows: the ring's step pipeline on a lane graph.

:class:`NetworkTraffic` runs :class:`~character_rl.env.core.RingTraffic`'s step (the same kernels: post-processor,
safety layer, outcome and reward) over another world: observations from :mod:`character_rl.env.neighbours` on the
scenario's lane graph (each vehicle's route as the hint), agents placed on the entry arms, and trips. A trip runs
from an entry arm around the ring to an exit arm drawn from the episode's stream (at least one exit passed, plus
``laps`` circles) and ends ``TRIP_END_M`` before the exit arm's end: the car is taken off, not crashed, and the
agent starts its next trip at an arm with room, on the road from a later step. Lane rules before the safety layer
refuse a request on a junction, towards no lane, or into a lane that does not lead on along the route (r_fail);
SUMO's strategic changes bring an agent to the lane its exit needs. See docs/architecture.md.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from character_rl.env import kernel, neighbours_kernel
from character_rl.env.config import EnvConfig
from character_rl.env.core import Command, RingTraffic
from character_rl.env.lane_history import LaneHistory
from character_rl.env.layout import I_K, OBS_DIM
from character_rl.env.route import RouteMeter, scale_route_inputs
from character_rl.env.step_result import StepResult
from character_rl.scenario import kind_of
from character_rl.scenario.population import AGENT_VTYPE, min_spacing_m
from character_rl.scenario.roundabout import RoundaboutScenario

TRIP_END_M = 20.0  # a trip ends this far before the end of its exit arm (m), before SUMO would let the car arrive
RIGHT_OF_WAY_ZONE_M = 40.0  # the last metres of an entry arm, where SUMO's yielding may brake an agent (m)
HELD_TOLERANCE_MPS2 = 1e-6  # realised below applied by more than this (m/s^2): SUMO held the agent back
ROUTE_HORIZON = 12  # route edges ahead given to the neighbour search
SUMO_DEFAULT_VTYPE = "DEFAULT_VEHTYPE"  # SUMO's built-in Krauss type, the base of the agents' type here
REFUSED_BY = ("", "safety", "no_lane", "junction", "route", "merge")  # codes of StepResult.world["refused_by"]
LIMITED_BY = ("", "right_of_way", "speed_limit", "sumo_safe_speed", "lane_end")  # why SUMO realised less
_SAFETY, _NO_LANE, _JUNCTION, _ROUTE, _MERGE = 1, 2, 3, 4, 5


def make_traffic(config: EnvConfig, *, gui: bool = False) -> RingTraffic:
    """The engine of ``config.scenario``'s kind: :class:`RingTraffic` on a ring, :class:`NetworkTraffic` on a
    roundabout."""
    engine = NetworkTraffic if kind_of(config.scenario) == "roundabout" else RingTraffic
    return engine(config, gui=gui)


def world_info(world: dict[str, np.ndarray], i: int) -> dict[str, Any]:
    """The ``info`` entries a roundabout adds for agent row ``i`` (see :class:`NetworkTraffic`)."""
    return {
        "trip": {"number": int(world["trip"][i]), "origin_arm": int(world["origin"][i]),
                 "exit_arm": int(world["exit"][i]), "ended": bool(world["trip_ended"][i]), "acted": True},
        "lane_refused_by": REFUSED_BY[int(world["refused_by"][i])] or None,
        "lane_change_by_sumo": int(world["by_sumo"][i]),
        "accel_limited_by": LIMITED_BY[int(world["limited_by"][i])] or None,
    }


class NetworkTraffic(RingTraffic):
    """Learning agents on trips through a :class:`~character_rl.scenario.roundabout.RoundaboutScenario`.

    ``alive`` [n_agents] is False only after a crash; ``on_road`` says who drives now (an agent between two
    trips is alive but off the road until SUMO inserts its next car). :meth:`agent_ids_driving` and
    :meth:`next_inputs` give who acts next. A trip's end is a truncation of that agent's chain, not a crash:
    its last transition bootstraps from the final observation (``terminated`` False), and the next trip starts
    a new chain. ``trips_started`` and ``trips_ended`` count the episode's trips (ended: at their exit).
    """

    def _world_shape(self) -> tuple[int, float]:
        if not isinstance(self.scenario, RoundaboutScenario):
            raise ValueError(f"scenario: NetworkTraffic drives roundabouts, {self.scenario.path} is not one")
        self.world = self.scenario
        g = self.graph = self.scenario.graph
        n = self.config.n_agents
        self.meter = RouteMeter(g)
        self._next_edges = self.meter.edges_after  # per lane, the normal edges it leads to
        self._leads = self.meter.leads  # [lane, edge]: in _next_edges
        entries = {g.edge(a.entry) for a in self.world.arms}
        self._entry_lane = g.lanes([f"{a.entry}_0" for a in self.world.arms])
        self._on_entry = np.array([int(g.lane_edge[lane]) in entries for lane in range(g.n_lanes)])
        self._entry_junction = np.array([bool(g.internal[lane]) and any(self._on_entry[p] for p in g.predecessors(lane))
                                         for lane in range(g.n_lanes)])
        self._spacing_m = min_spacing_m(self.config.population().agent_vtype)
        self.on_road = np.zeros(n, dtype=bool)
        self._trip, self._origin, self._exit = (np.zeros(n, dtype=np.int64) for _ in range(3))
        self._exit_edge = np.zeros(n, dtype=np.int64)
        self._pending = np.zeros(n, dtype=bool)  # a car added to SUMO and not yet on the road
        self._trip_rng = np.random.default_rng(0)
        self._routes: dict[str, np.ndarray] = {}  # each vehicle's route (edge indices) and where on it it is
        self._route_pos: dict[str, int] = {}
        self._to_exit: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # RouteMeter.to_exit of each route
        self._exit_base = np.zeros(0)  # RouteMeter.base_m of each row (with route inputs)
        self._history = LaneHistory(g)  # rear lanes and junction entry times of every vehicle, for the search
        self._new_routes = False
        self._code_graph_lane = np.zeros(0, dtype=np.int64)
        self._lane_all, self._pos_all = np.zeros(0, dtype=np.int64), np.zeros(0)
        self._hint = np.zeros((0, ROUTE_HORIZON), dtype=np.int64)
        self._hint_edge = np.zeros(0, dtype=np.int64)  # the edge of each row when its hint was looked up
        self._changes: dict[tuple[int, int], int] = {}  # LaneGraph.lane_change_between, as asked
        self._lanes_before = self._approved = np.zeros(0, dtype=np.int64)
        self._pos_before = self._speed_before = np.zeros(0)
        self._hint_before = np.zeros(0, dtype=np.int64)
        self._refused_by = self._by_sumo = np.zeros(0, dtype=np.int64)
        self._next: np.ndarray | None = None
        self.trips_started = self.trips_ended = 0
        return self.world.n_lanes, self.world.circumference_m

    # ---- episode ----------------------------------------------------------------------------------------
    def reset(self, seed: int, characters: np.ndarray, v_target: np.ndarray) -> None:
        """Start an episode: SUMO reloaded with ``seed`` (its flows start empty), every agent on an entry arm at
        seeded random, ``spacing`` apart, with a trip drawn from the episode's trip stream."""
        self._begin_episode(seed, characters, v_target)
        rng = np.random.default_rng(seed)
        self._trip_rng = np.random.default_rng([seed, 17])
        self._routes.clear()
        self._route_pos.clear()
        self._to_exit.clear()
        self._history.reset()
        self._trip[:] = 0
        self.trips_started = self.trips_ended = 0
        n, arms = self.config.n_agents, len(self.world.arms)
        per_arm = self.world.agents_per_arm(self._spacing_m)
        slot = rng.choice(per_arm * arms, size=n, replace=False)
        arm_of = slot // per_arm
        length = self.population.agent_vtype.length_m
        for a in range(arms):
            members = np.flatnonzero(arm_of == a)
            free = per_arm * self._spacing_m - len(members) * self._spacing_m
            u = np.sort(rng.uniform(0.0, free, size=len(members)))
            for k, i in enumerate(members):
                self._start_trip(int(i), a, length + float(u[k]) + k * self._spacing_m)
        self.on_road[:] = True
        self._pending[:] = False
        self._next = None
        self._finish_reset(seed)

    def _prepare_agent_vtype(self) -> None:
        """The roundabout's routes file has no agent type: define it from SUMO's Krauss default."""
        self.sim.define_vtype(self.population.agent_vtype, SUMO_DEFAULT_VTYPE)

    def _start_trip(self, i: int, origin: int, position_m: float) -> None:
        """Add agent ``i``'s next car at ``position_m`` (front bumper, m) of arm ``origin``'s entry lane 0."""
        arms = len(self.world.arms)
        exit_arm = (origin + int(self._trip_rng.integers(2, arms + 1))) % arms  # at least one exit passed
        laps = self.config.laps
        route = f"trip_{origin}_{exit_arm}_{laps}"
        self.sim.add_route(route, self.world.route(origin, exit_arm, laps))
        vid = self.agent_ids[i]
        self.sim.add_vehicle(vid, route, AGENT_VTYPE.id, 0, position_m, self.config.initial_speed_mps)
        self.sim.control(vid, backstop=self.config.sumo_checks_on, strategic=True)
        self._routes.pop(vid, None)
        self._to_exit.pop(vid, None)
        self._new_routes = True  # the same id may be back on the road with the same set of ids
        self._trip[i] += 1
        self._origin[i], self._exit[i] = origin, exit_arm
        self._exit_edge[i] = self.graph.edge(self.world.arms[exit_arm].exit)
        self._pending[i] = True
        self.trips_started += 1

    def _driving(self) -> np.ndarray:
        return self.alive & self.on_road

    # ---- observation ------------------------------------------------------------------------------------
    def _observe(self) -> bool:
        """Read every vehicle, follow it along its route and its lanes (:class:`LaneHistory`: where its rear is,
        when it entered its junction) and run the lane-graph neighbour search."""
        state, changed = self._read_vehicles()
        fresh = changed or self._new_routes  # rows or routes changed: every route hint anew
        if fresh:
            self._new_routes = False
            for vid in state.ids:
                if vid not in self._routes:
                    self._routes[vid] = self.graph.edges(list(self.sim.route_of(vid)))
                    self._route_pos[vid] = 0
                    if self.config.route_inputs:
                        self._to_exit[vid] = self.meter.to_exit(self._routes[vid])
        if len(state.lanes.edge) != len(self._code_graph_lane):
            self._code_graph_lane = np.array([-1] + [self.graph.lane(lane) for lane in list(state.lanes)[1:]],
                                             dtype=np.int64)
        lane = self._code_graph_lane[state.lane_code]
        if (lane < 0).any():
            raise RuntimeError(f"vehicles on no lane: {[v for v, ln in zip(state.ids, lane, strict=True) if ln < 0]}")
        self._lane_all, self._pos_all = lane, state.lane_position_m
        self._hint = self._route_hints(state.ids, lane, fresh)
        rear, entered = self._history.update(state.ids, lane, state.lane_position_m, self._lengths, self.sim.time_s)
        self._obs_phys_all, self._neighbours_all = neighbours_kernel.lane_graph_neighbours(
            self.graph, lane, state.lane_position_m, state.speed_mps, self._lengths, self.sensing_range_m, self._hint,
            rear, entered)
        return changed

    def _route_hints(self, ids: list[str], lane: np.ndarray, fresh: bool) -> np.ndarray:
        """The next ``ROUTE_HORIZON`` route edges of every vehicle after the one it is on ([N, H], -1 past the end);
        unless ``fresh`` (other rows or routes than the last snapshot's), only the rows whose edge changed are
        looked up again."""
        edge_now = self.graph.lane_edge[lane]
        if fresh or len(self._hint_edge) != len(ids):
            hint, redo = np.full((len(ids), ROUTE_HORIZON), -1, dtype=np.int64), list(range(len(ids)))
            base = np.zeros(len(ids))
        else:
            hint, redo = self._hint.copy(), np.flatnonzero(edge_now != self._hint_edge).tolist()
            base = self._exit_base.copy() if redo else self._exit_base
        self._hint_edge = edge_now
        edge, internal = edge_now.tolist(), self.graph.internal[lane].tolist()
        for row in redo:
            vid = ids[row]
            hint[row] = -1
            route, pos = self._routes[vid], self._route_pos[vid]
            if not internal[row] and route[pos] != edge[row]:
                later = np.flatnonzero(route[pos:] == edge[row])
                pos = pos + int(later[0]) if later.size else pos
                self._route_pos[vid] = pos
            ahead = route[pos + 1 : pos + 1 + ROUTE_HORIZON]
            hint[row, : len(ahead)] = ahead
            if self.config.route_inputs:
                base[row] = self.meter.base_m(int(lane[row]), pos, *self._to_exit[vid])
        self._exit_base = base
        return hint

    def _route_inputs(self, rows: np.ndarray) -> np.ndarray:
        """The scaled route inputs [n, 2] of the vehicles at snapshot ``rows`` (env/route.py): the distance along
        the route to its last edge and whether the lane leads on to the route's next edge, by SUMO's routes."""
        lane = self._lane_all[rows]
        distance = self.meter.exit_distance_m(lane, self._pos_all[rows], self._exit_base[rows])
        return scale_route_inputs(distance, self.meter.lane_leads_on(lane, self._hint[rows, 0]), self.sensing_range_m)

    # ---- the world's part of a step ---------------------------------------------------------------------
    def _command(self, obs_now: np.ndarray, proto: np.ndarray) -> Command:
        """The lane rules, then the safety layer and its merge rule: a refused request keeps the lane (its
        proto-action is taken as "keep" by the kernel) and is reported as requested and refused, so it earns
        r_fail; ``refused_by`` names the rule."""
        rows = self._agent_rows
        self._lanes_before, self._pos_before = self._lane_all[rows], self._pos_all[rows]
        self._speed_before = obs_now[:, 0]
        if not np.isfinite(proto).all():
            return kernel.command(obs_now, proto, self._constants)  # RingTraffic.step names the bad agents
        command = kernel.command(obs_now, proto, self._constants)
        asked = command[1][0]  # the requests, post-processed by the kernel
        self._hint_before = self._hint[rows, 0]
        rule = self._lane_rule(self._lanes_before, asked, self._hint_before)
        blocked = rule > 0
        if blocked.any():
            command = self._command_refusing(obs_now, proto, blocked, asked)
        command, late = self._resolve_merges(obs_now, proto, command, blocked)
        refused = command[2][1]
        self._refused_by = np.where(blocked, rule, np.where(refused, _SAFETY, 0))
        if late is not None:
            self._refused_by[late] = _MERGE
        self._approved = command[1][1].copy()
        return command

    def _merge_frame(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, float | None]:
        """:meth:`RingTraffic._merge_frame` on the lane graph: lane positions (lanes of one edge share them),
        the graph's right and left lanes as keys, no period."""
        lane = self._lane_all[rows]
        return self._pos_all[rows], np.stack([self.graph.right[lane], self.graph.left[lane]], axis=1), None

    def _lane_rule(self, lane: np.ndarray, asked: np.ndarray, next_edge: np.ndarray) -> np.ndarray:
        """Per agent, the rule that refuses its lane request (0: none): on a junction's internal lane, no lane
        that way, or a target lane that does not lead to the route's next edge (its exit would be unreachable)."""
        g = self.graph
        target = np.where(asked > 0, g.left[lane], g.right[lane])
        off_route = (next_edge >= 0) & ~self._leads[target, next_edge]  # (a -1 index reads a row it then ignores)
        rule = np.where(g.internal[lane], _JUNCTION, np.where(target < 0, _NO_LANE, np.where(off_route, _ROUTE, 0)))
        return np.where(asked != 0, rule, 0)

    def all_vehicle_walls(self) -> np.ndarray:
        """:meth:`RingTraffic.all_vehicle_walls` on the lane graph: the lanes without a right / left neighbour
        (one-lane arms, a junction's internal lanes)."""
        return np.stack([self.graph.right[self._lane_all] < 0, self.graph.left[self._lane_all] < 0], axis=1)

    def lane_change_between(self, before: str, after: str) -> int:
        """The lane change (-1, 0, +1) from lane id ``before`` to ``after`` in one step, along the lanes'
        continuation through junctions and across edges (:meth:`LaneGraph.lane_change_between`)."""
        return self._lane_change(self.graph.lane(before), self.graph.lane(after))

    def _lane_change(self, before: int, after: int) -> int:
        """:meth:`LaneGraph.lane_change_between` of graph lanes, remembered (a car keeps its lane most steps)."""
        if before == after:
            return 0
        if (key := (before, after)) not in self._changes:
            self._changes[key] = self.graph.lane_change_between(before, after)
        return self._changes[key]

    def lane_closed(self, result: StepResult) -> np.ndarray:
        """:meth:`RingTraffic.lane_closed`, and the lane rules (a junction, no lane that way, a lane off the route)
        for the lanes and routes the agents had before the step."""
        n = len(self._lanes_before)
        closed = super().lane_closed(result)
        for side, direction in enumerate((-1, 1)):
            closed[:, side] |= self._lane_rule(self._lanes_before, np.full(n, direction), self._hint_before) > 0
        return closed

    def world_flags(self, result: StepResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`RingTraffic.world_flags`: held wherever SUMO realised less than the applied acceleration by
        more than ``HELD_TOLERANCE_MPS2`` (its right of way, a slower lane ahead, its own safe speed: an
        observer then knows only that the agent asked for at least what it did), ``lane_change_by_sumo``
        nonzero, ``trip.ended``."""
        assert result.world is not None
        held = result.accel_realised < result.accel_applied - HELD_TOLERANCE_MPS2
        return held & ~result.crashed, result.world["by_sumo"] != 0, result.world["trip_ended"]

    def agent_trips(self) -> np.ndarray:
        return self._trip.copy()

    def lane_graph_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, LaneHistory]:
        """What the neighbour search read, in the rows of :meth:`all_vehicle_observations`: every vehicle's graph
        lane, lane position (m, front bumper), length (m) and route hint ([N, ROUTE_HORIZON] edges, -1 past the
        route's end), and the lane history it was given (the env's own: copy it before updating it)."""
        return self._lane_all.copy(), self._pos_all.copy(), self._lengths.copy(), self._hint.copy(), self._history

    def _lane_reference(self, obs_now: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """``obs_now`` with ``k`` set so that the kernel's ``k_new - k`` is the agent's own executed lane change:
        lane indices change along a route without any lane change, and a change SUMO made for the route
        (strategic) is not the agent's (reported as ``lane_change_by_sumo``, no R3)."""
        ref = obs_now.copy()
        self._by_sumo = np.zeros(len(rows), dtype=np.int64)
        for i, row in enumerate(rows.tolist()):
            if row < 0:
                continue
            change = self._lane_change(int(self._lanes_before[i]), int(self._lane_all[row]))
            own = change if change != 0 and change == self._approved[i] else 0
            self._by_sumo[i] = change - own
            ref[i, I_K] = self._obs_phys_all[row, I_K] - own
        return ref

    def _after_step(self, result: StepResult, changed: bool) -> None:
        """Crashes end agents; trips at their exit end (the car is taken off); agents between trips start the next
        one where an arm has room; the result gets the world's per-agent arrays."""
        ids, idx = list(self._alive_ids), self._alive_idx
        rows = self._rows_after() if changed else self._agent_rows
        ended = (rows >= 0) & ~result.crashed  # on the road after the step: those at their exit's end are done
        if ended.any():
            row = rows[ended]
            lane = self._lane_all[row]
            ended[ended] = ((self.graph.lane_edge[lane] == self._exit_edge[idx[ended]])
                            & (self._pos_all[row] >= self.graph.length_m[lane] - TRIP_END_M))
        for i in np.flatnonzero(ended).tolist():
            self.sim.remove_vehicle(ids[i])
        self.alive[idx[result.crashed]] = False
        self.on_road[idx[result.crashed | ended]] = False
        self.trips_ended += int(ended.sum())
        limited = result.backstop_accel & (result.accel_realised < result.accel_applied)
        reason = np.zeros(len(ids), dtype=np.int64)
        for i in np.flatnonzero(limited).tolist():
            lane = int(self._lanes_before[i])
            v_applied = self._speed_before[i] + result.accel_applied[i] * self.config.step_length_s
            nxt = int(self._hint_before[i])
            if not self.graph.internal[lane] and nxt >= 0 and nxt not in self._next_edges[lane]:
                reason[i] = 4  # its lane does not lead on along the route: SUMO brakes before its end
            elif v_applied > self._speed_limit_ahead(lane, nxt) + 1e-6:
                reason[i] = 2
            else:
                reason[i] = 1 if self._in_yield_zone(lane, float(self._pos_before[i])) else 3
        result.world = {"trip": self._trip[idx], "origin": self._origin[idx], "exit": self._exit[idx],
                        "trip_ended": ended, "refused_by": self._refused_by, "by_sumo": self._by_sumo,
                        "limited_by": reason}
        arrived = self._pending.copy()
        if arrived.any():
            arrived &= np.array([a in self._index for a in self.agent_ids])
        self.on_road |= arrived
        self._pending &= ~arrived
        self._respawn()
        if changed or result.n_crashed or ended.any() or arrived.any():
            self._refresh_agents()
            self._next = self._inputs_after(result, ids)
        else:
            self._next = None

    def _speed_limit_ahead(self, lane: int, next_edge: int) -> float:
        """The lowest speed limit (m/s) of ``lane`` and the junction lanes after it on the way to ``next_edge``
        (-1: any way): SUMO slows a car down before a slower turn, which the safety layer does not model."""
        g, limit = self.graph, float(self.graph.speed_mps[lane])
        for s in g.successors(lane).tolist():
            if g.internal[s] and (next_edge < 0 or next_edge in self._next_edges[s]):
                limit = min(limit, float(g.speed_mps[s]))
        return limit

    def _in_yield_zone(self, lane: int, position_m: float) -> bool:
        """Whether a car at ``position_m`` of ``lane`` may be held by SUMO's right of way: an entry arm's last
        ``RIGHT_OF_WAY_ZONE_M`` or the junction lanes that follow it (the ring's cars have the right of way)."""
        if self._entry_junction[lane]:
            return True
        return bool(self._on_entry[lane]) and position_m >= self.graph.length_m[lane] - RIGHT_OF_WAY_ZONE_M

    def _respawn(self) -> None:
        """Start the next trip of every alive agent between trips, at an arm drawn among those with room."""
        waiting = np.flatnonzero(self.alive & ~self.on_road & ~self._pending)
        if not waiting.size:
            return
        busy = set(self._origin[self._pending].tolist())
        near = self._pos_all < 2.0 * self._spacing_m
        for i in waiting.tolist():
            room = [a for a, lane in enumerate(self._entry_lane.tolist())
                    if a not in busy and not (near & (self._lane_all == lane)).any()]
            if not room:
                return
            origin = room[int(self._trip_rng.integers(len(room)))]
            self._start_trip(i, origin, self.population.agent_vtype.length_m)
            busy.add(origin)

    def _inputs_after(self, result: StepResult, before: list[str]) -> np.ndarray:
        """The policy inputs of the agents driving next: the step's for those that drove on, fresh ones (with the
        perception noise) for those whose new trip just reached the road."""
        x = self._alive_inputs.copy()
        row_of = {a: i for i, a in enumerate(before)}
        fresh = [j for j, a in enumerate(self._alive_ids) if a not in row_of]
        for j, a in enumerate(self._alive_ids):
            if a in row_of:
                x[j] = result.inputs[row_of[a]]
        if fresh:
            new = x[fresh]
            new[:, :OBS_DIM] = self.scale(self._obs_phys_all[self._agent_rows[fresh]])
            self._perceive(new)
            x[fresh] = new
        return x

    def next_inputs(self, result: StepResult) -> np.ndarray:
        return result.inputs if self._next is None else self._next
