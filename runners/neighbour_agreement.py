"""The neighbour search against SUMO's own queries on the learning agents' steps of a roundabout run (issue 27).

Drives ``--agents`` learning agents through :class:`~character_rl.env.network.NetworkTraffic` (random proto-actions,
the safety layer on, or the shipped policy) on a roundabout scenario (default: ``character-rl scenario roundabout
--lanes 2 --arms 4 --demand 300`` built in a temporary folder) for ``--steps`` steps at the env's sensing range, and
holds every observation the agents get, each of its six slots (left/same/right leader, then follower), against
SUMO's reference (:class:`Reference`): the neighbour and its gap (bumper to bumper, m: SUMO's gap plus the minGap
it leaves out) from ``vehicle.getLeader`` / ``getFollower`` / ``getNeighbors``. A slot agrees when both name the
same neighbour with gaps within 0.1 m, or both nobody within the range, or both a wall; an agent-step agrees when
all six slots do.

SUMO's queries do not all look as far as the sensing range: ``getNeighbors`` looks ahead only about its brake
distance past the end of the ego's lane, and ``getFollower`` (whatever ``dist`` it is given: SUMO 1.28 caps it) and
``getNeighbors`` look back only the lanes' maximum braking distance behind the ego's rear. Where a query did not
look, the reference goes on along SUMO's lanes (the net's connections in SUMO's order, lane lengths, SUMO's
vehicles on them) by the query's own rules (ahead along the ego's route; behind through every link, on the ego's
own lane not past a yielding one), so that both look the same distance; the output says how many slots and
agent-steps that decided. SUMO's gap < 0 (a car overlapping the ego) is read as the gap 0 the observation has by
SPEC §3 (gaps >= 0); the output counts those slots too. A side leader ``getNeighbors`` lists that is turning off
at the fork ahead (:func:`turning_off`: a link leader from the same source lane, which ``getLeader`` on that lane
never lists) is set aside, and the reference looks along the side lane by ``getLeader``'s rule instead (counted):
the side slots are the leader the ego would have on that lane. ``getNeighbors``' leaders of a car held at a lane's end
make a later ``simulationStep`` crash (SUMO 1.28, seen with the shipped policy, seed 1): that query is not asked
then, and the look beyond answers from the side lane itself (counted). Disagreements are printed by category
(:func:`category`), each a fact of the step a reader can check; ``--dump`` writes every one as a JSON line.

Run: .venv/bin/python runners/neighbour_agreement.py [--scenario rb] [--agents 12] [--steps 3000] [--seed 0]
     [--driver random|policy] [--sensing-range M] [--dump FILE]
"""

from __future__ import annotations

import contextlib
import json
import math
import tempfile
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from character_rl.cli import Parser, count_arg
from character_rl.env.config import EnvConfig
from character_rl.env.layout import I_DP
from character_rl.env.network import NetworkTraffic
from character_rl.scenario.lane_graph import LaneGraph
from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout

SLOTS = ("left leader", "leader", "right leader", "left follower", "follower", "right follower")
TOLERANCE_M = 0.1  # gaps agree within this (m)
Hit = tuple[str, float]  # a neighbour: vehicle id and gap (m, bumper to bumper)


@dataclass
class Agreement:
    """Counts over the agents' steps: agent-steps, agreeing ones, per slot, the disagreements' categories, and
    the agreeing slots that needed the reference's look beyond SUMO's query or SUMO's negative gap read as 0."""

    agent_steps: int = 0
    agent_steps_agree: int = 0
    slot_agree: np.ndarray = field(default_factory=lambda: np.zeros(6, dtype=np.int64))
    categories: Counter[str] = field(default_factory=Counter)
    agent_steps_beyond: int = 0  # agreeing agent-steps that needed the look beyond SUMO's query on some slot
    beyond_query: int = 0
    overlap_read_as_0: int = 0


def minor_lanes(net: Path) -> set[str]:
    """Lanes before and inside the yielding (minor, state 'm') links: the roundabout's entries."""
    import xml.etree.ElementTree as ET

    lanes: set[str] = set()
    for conn in ET.parse(net).getroot().iter("connection"):
        if conn.get("state", "M").islower() and conn.get("via"):
            lanes.update((f"{conn.get('from')}_{conn.get('fromLane')}", str(conn.get("via"))))
    return lanes


class SumoLanes:
    """SUMO's lanes as its network file gives them, in the order SUMO loads them (``NLHandler``): length (m), speed
    limit (m/s), edge, lanes side by side (left, right), the lanes each lane leads to (through internal lanes), and
    the lanes leading into each lane with whether through a priority link (SUMO's ``getIncomingLanes`` and
    ``viaLink->havePriority()``)."""

    def __init__(self, net: Path) -> None:
        import xml.etree.ElementTree as ET

        root = ET.parse(net).getroot()
        self.length: dict[str, float] = {}
        self.speed: dict[str, float] = {}
        self.edge: dict[str, str] = {}
        by_edge: dict[str, dict[int, str]] = {}
        for edge in root.iter("edge"):
            for lane in edge.iter("lane"):
                x = lane.attrib["id"]
                self.length[x], self.speed[x] = float(lane.attrib["length"]), float(lane.attrib["speed"])
                self.edge[x] = edge.attrib["id"]
                by_edge.setdefault(edge.attrib["id"], {})[int(lane.attrib["index"])] = x
        self.side = {x: (lanes.get(i + 1), lanes.get(i - 1)) for lanes in by_edge.values() for i, x in lanes.items()}
        self.out: dict[str, list[str]] = {x: [] for x in self.length}
        self.incoming: dict[str, list[tuple[str, bool]]] = {x: [] for x in self.length}
        for c in root.iter("connection"):
            source = f"{c.attrib['from']}_{c.attrib['fromLane']}"
            target = c.get("via") or f"{c.attrib['to']}_{c.attrib['toLane']}"
            if source in self.out and target in self.out:
                self.out[source].append(target)
                self.incoming[target].append((source, c.get("state", "M").isupper()))

    def normal_after(self, x: str) -> str:
        """The normal lane a junction's internal lane leads to (``x`` itself when it is normal)."""
        while x.startswith(":") and len(self.out[x]) == 1:
            x = self.out[x][0]
        return x


def turning_off(x: str, way: dict[str, float], lanes: SumoLanes) -> bool:
    """Whether a car on lane ``x`` turns off the slot's way at the junction ahead: ``x`` is a junction's internal
    lane off the way out of a lane of it (or of the lane before its first lane), or a normal lane after one. Such a
    car is what SUMO calls a link leader from the same source lane: ``getNeighbors`` lists it as a side leader until
    its rear clears the point where the two lanes part, ``getLeader`` never does (it follows the lanes of the
    route), and neither does the search."""
    if not x.startswith(":"):
        return any(turning_off(i, way, lanes) for i, _ in lanes.incoming[x] if i.startswith(":"))
    if x in way or not way:
        return False
    target = min(way, key=way.__getitem__)  # the lane looked along: its start is the nearest
    source = set(way) | {i for i, _ in lanes.incoming[target]}
    return any(i in source for i, _ in lanes.incoming[x])


def brake_gap(speed: float, decel: float, tau: float, dt: float) -> float:
    """SUMO's brake gap (m) under its default (semi-implicit Euler) update: ``MSCFModel::brakeGapEuler``."""
    reduction = decel * dt
    steps = int(speed / reduction)
    return dt * (steps * speed - reduction * steps * (steps + 1) / 2) + speed * tau


@dataclass
class Scene:
    """One step's vehicles from SUMO (id -> lane, lane position of the front, m; length, m; min gap, m; lane ->
    ids by position) and the fleet's figures SUMO's look-back depends on (largest speed factor, smallest decel,
    largest min gap among the vehicles departed so far)."""

    lane: dict[str, str]
    pos: dict[str, float]
    length: dict[str, float]
    min_gap: dict[str, float]
    on_lane: dict[str, list[str]]
    max_speed_factor: float
    min_decel: float
    max_min_gap: float


@dataclass
class Slot:
    """SUMO's reference for one slot: ``hit`` (id, gap m) or None within the range; ``sumo``, the query's own
    answer; whether the look beyond the query decided; the lanes the query looked at and the slot's way (ahead:
    the lanes along the route from the target lane; behind: the lanes leading into it by the query's links), each
    with its start's distance (m) from the ego's front (ahead) or from the target lane's start (behind)."""

    hit: Hit | None
    sumo: Hit | None
    beyond: bool
    looked: set[str]
    way: dict[str, float]


class Reference:
    """SUMO's six neighbours of a vehicle at the sensing range ``sensing_m`` (m), and where SUMO's queries looked.

    Leaders: ``getLeader(ego, range + minGap)`` (it looks that far, but only a brake distance past a lane slower than
    the ego) and ``getNeighbors`` modes 2 / 3 (the side lane, then lanes whose start is within max(brake gap, 10 m)
    + minGap of the ego's front). Followers: ``getFollower`` and ``getNeighbors`` modes 0 / 1 (the lane behind the
    ego, the lanes into it, then further upstream lanes while their start is nearer behind the ego's rear than the
    smallest maximum braking distance of the lanes looked at so far: SUMO's ``getFollowersOnConsecutive``;
    ``getFollower`` never back past a yielding link, ``getNeighbors`` also past one). Beyond, the nearest car on the
    lanes the query did not reach, by the same rules, counts too (the reference then looks as far as the range).
    """

    def __init__(self, api: Any, lanes: SumoLanes, sensing_m: float) -> None:
        self.api, self.lanes, self.sensing_m = api, lanes, sensing_m
        self.dt = float(api.simulation.getDeltaT())
        self._fleet: dict[str, tuple[float, float, float]] = {}
        self.skipped = 0  # getNeighbors leader queries not asked (see slots)
        self.turned_off = 0  # getNeighbors side leaders set aside as turning off (see slots)
        self.scene = self.read()

    def read(self) -> Scene:
        """The simulation's vehicles now."""
        v = self.api.vehicle
        ids = list(v.getIDList())
        for x in ids:
            if x not in self._fleet:
                self._fleet[x] = (float(v.getSpeedFactor(x)), float(v.getDecel(x)), float(v.getMinGap(x)))
        lane = {x: str(v.getLaneID(x)) for x in ids}
        pos = {x: float(v.getLanePosition(x)) for x in ids}
        on_lane: dict[str, list[str]] = {}
        for x in sorted(ids, key=pos.__getitem__):
            on_lane.setdefault(lane[x], []).append(x)
        fleet = list(self._fleet.values()) or [(1.0, 4.5, 2.5)]
        self.scene = Scene(lane, pos, {x: float(v.getLength(x)) for x in ids}, {x: self._fleet[x][2] for x in ids},
                           on_lane, max(f[0] for f in fleet), min(f[1] for f in fleet), max(f[2] for f in fleet))
        return self.scene

    def max_brake_dist(self, lane: str) -> float:
        """``MSLane::getMaximumBrakeDist``: the farthest any departed vehicle brakes from the lane's limit (m)."""
        s = self.scene
        return min((self.lanes.speed[lane] * s.max_speed_factor) ** 2 * 0.5 / s.min_decel + s.max_min_gap, 1000.0)

    def slots(self, ego: str) -> list[Slot]:
        """The six slots of ``ego`` (left, same, right leader, then follower)."""
        v, s, lanes = self.api.vehicle, self.scene, self.lanes
        lane, g = s.lane[ego], s.min_gap[ego]
        leader = v.getLeader(ego, self.sensing_m + g)
        sumo: dict[int, Hit | None] = {1: (leader[0], leader[1] + g) if leader and leader[0] else None}
        follower = v.getFollower(ego, self.sensing_m)
        sumo[4] = (follower[0], follower[1] + s.min_gap[follower[0]]) if follower and follower[0] else None
        # getNeighbors' leaders of a car exactly at its lane's end make a later simulationStep crash (SUMO 1.28):
        # then only the look beyond the side lane answers
        at_end = s.pos[ego] >= lanes.length[lane] - 0.01  # SUMO holds a car 1 mm short of a lane end it cannot pass
        self.skipped += sum(at_end and x is not None for x in lanes.side[lane])
        for slot, mode in ((0, 2), (2, 3), (3, 0), (5, 1)):  # getNeighbors: bit 1 = right, bit 2 = leaders
            near = () if at_end and slot < 3 else v.getNeighbors(ego, mode)
            j, gap = min(near, key=lambda n: n[1]) if near else ("", 0.0)
            sumo[slot] = (j, gap + (g if slot < 3 else s.min_gap[j])) if j else None
        speed, decel, tau = float(v.getSpeed(ego)), float(v.getDecel(ego)), float(v.getTau(ego))
        route = list(v.getRoute(ego))[int(v.getRouteIndex(ego)) + 1:]
        out = []
        for slot in range(6):
            target = lane if slot % 3 == 1 else lanes.side[lane][slot % 3 // 2]
            if target is None:  # a wall: SUMO has no lane there either
                out.append(Slot(sumo[slot], sumo[slot], False, set(), {}))
                continue
            if slot == 1:
                beyond, looked, way = self._ahead(ego, target, route, self.sensing_m + g, False, speed, decel, tau)
            elif slot < 3:
                dist = -1.0 if at_end else max(brake_gap(speed, decel, tau, self.dt), 10.0) + g
                beyond, looked, way = self._ahead(ego, target, route, dist, True, speed, decel, tau)
                hit = sumo[slot]
                if hit is not None and turning_off(s.lane[hit[0]], way, lanes):
                    # a car turning off at the fork ahead, which getLeader on that lane skips: look along the side
                    # lane by getLeader's rule instead, from the side lane itself (as where the query is not asked)
                    self.turned_off += 1
                    sumo[slot] = None
                    beyond, looked, way = self._ahead(ego, target, route, -1.0, True, speed, decel, tau)
            else:
                beyond, looked, way = self._behind(ego, target, minor=slot != 4)
            best, by_beyond = sumo[slot], False
            if beyond is not None and (best is None or beyond[1] < best[1] - 1e-9):
                best, by_beyond = beyond, True
            out.append(Slot(None if best is None or best[1] > self.sensing_m else best, sumo[slot], by_beyond,
                            looked, way))
        return out

    def _ahead(self, ego: str, target: str, route: list[str], dist: float, neighbors: bool, speed: float,
               decel: float, tau: float) -> tuple[Hit | None, set[str], dict[str, float]]:
        """The nearest car past the lanes SUMO's leader query looked at, along ``target``'s continuation on the
        ego's route; the lanes looked at; the way. ``getLeader`` (``MSLane::getLeaderOnConsecutive``) looks at the
        next lane while the distance to its start is <= ``dist``, or after an internal lane; ``getNeighbors``
        (``getLeadersOnConsecutive``) while the distance to the current lane's start is < ``dist``, or after an
        internal lane. ``dist`` shrinks to the brake gap at a lane slower than the ego."""
        s, lanes = self.scene, self.lanes
        seen = lanes.length[s.lane[ego]] - s.pos[ego]  # from the ego's front to its lane's end
        looked, way = {target}, {target: -s.pos[ego]}
        look = (seen <= dist and (seen < dist or target.startswith(":"))) if neighbors else (
            seen <= dist or s.lane[ego].startswith(":"))
        here, k, found = target, 0, None
        if dist < 0:  # the query was not asked: the side lane itself too
            found = self._first_on(target, -s.pos[ego], route[0] if route else "", ego)
        while seen < self.sensing_m + max(s.length.values()) and k < len(route):
            nxt = [x for x in lanes.out[here] if lanes.edge[lanes.normal_after(x)] == route[k]]
            if not nxt:
                break
            here = nxt[0]
            way[here] = seen
            if look:
                looked.add(here)
            if not look and found is None:
                found = self._first_on(here, seen, route[k + 1] if not here.startswith(":") and k + 1 < len(route)
                                       else route[k] if k < len(route) else "")
            vmax = min(lanes.speed[here] * self._fleet[ego][0], float(self.api.vehicle.getMaxSpeed(ego)))
            if vmax < speed:
                dist = brake_gap(vmax, decel, tau, self.dt)
            start, seen = seen, seen + lanes.length[here]
            look = look and ((start < dist if neighbors else seen <= dist) or here.startswith(":"))
            if not here.startswith(":"):
                k += 1
        return found, looked, way

    def _first_on(self, here: str, seen: float, next_edge: str, ego: str = "") -> Hit | None:
        """The nearest car (id, gap m) on way lane ``here`` whose start lies ``seen`` m ahead of the ego's front
        (on the ego's edge: ahead of or alongside ``ego``): a car on it, a car on a junction's internal lane
        merging with it (as far before the merge as it is from it), or a car whose rear is still on it while its
        front has turned off onto another lane (one way in)."""
        s, lanes = self.scene, self.lanes
        on = [x for x in s.on_lane.get(here, []) if not ego or (x != ego and s.pos[x] >= s.pos[ego])]
        hits = [(x, seen + s.pos[x] - s.length[x]) for x in on[:1]]
        if here.startswith(":") and len(lanes.out[here]) == 1:
            for m in (x for x, out in lanes.out.items() if out == lanes.out[here] and x != here and x.startswith(":")):
                hits += [(x, seen + s.pos[x] + lanes.length[here] - lanes.length[m] - s.length[x])
                         for x in s.on_lane.get(m, [])]
        for off in lanes.out[here]:
            if lanes.edge[lanes.normal_after(off)] != next_edge and len(lanes.incoming[off]) == 1:
                hits += [(x, seen + lanes.length[here] + s.pos[x] - s.length[x]) for x in s.on_lane.get(off, [])
                         if s.pos[x] < s.length[x]]
        return min(hits, key=lambda h: h[1]) if hits else None

    def _behind(self, ego: str, target: str, minor: bool) -> tuple[Hit | None, set[str], dict[str, float]]:
        """The nearest car behind on the lanes SUMO's follower query did not reach; the lanes it looked at; the
        way. ``getFollowersOnConsecutive``: the lanes into ``target`` are looked at, and a looked-at lane's own
        incoming lanes while its start is nearer behind the target's start than the search distance (the smallest
        of the looked-at lanes' maximum braking distance, minus the ego's rear position); through priority links
        only, unless ``minor`` (``getNeighbors``); lanes of the target's edge are never looked at again."""
        s, lanes = self.scene, self.lanes
        back = s.pos[ego] - s.length[ego]  # the ego's rear along the target lane (m)
        search = self.max_brake_dist(target) - back
        visited = {x for x, e in lanes.edge.items() if e == lanes.edge[target]}
        level = [(x, lanes.length[x], True) for x, _ in lanes.incoming[target]]  # (lane, start behind, looked)
        looked, way = {target}, {target: 0.0}
        best: Hit | None = None
        while level:
            nxt = []
            for here, behind, look in level:
                way.setdefault(here, behind)
                if look:
                    looked.add(here)
                    search = min(search, self.max_brake_dist(here) - back)
                cars = s.on_lane.get(here, [])
                if cars and not look:
                    car = cars[-1]
                    gap = behind - s.pos[car] + back
                    if best is None or gap < best[1]:
                        best = car, gap
                if behind > self.sensing_m + s.length[ego] + back:
                    continue
                for before, prio in lanes.incoming[here]:
                    if (prio or minor) and before not in visited:
                        visited.add(before)
                        nxt.append((before, behind + lanes.length[before], look and behind < search))
            level = nxt
        return best, looked, way


def category(slot: int, ego: str, ours: tuple[str, str, float] | None, ref: Slot, scene: Scene,
             lanes: SumoLanes) -> str:
    """Why ours (id, lane, gap) and SUMO's reference differ, where a definition explains it, else 'unexplained'.
    Each category is a fact of this step a reader can check in SUMO (lanes, positions, what SUMO returned)."""
    theirs = None if ref.hit is None else (ref.hit[0], scene.lane[ref.hit[0]], ref.hit[1])
    ego_lane = scene.lane[ego]
    if theirs is not None and slot % 3 != 1 and theirs[1] == ego_lane:
        return "lane change this step (SUMO's side lists still hold the car on the ego's lane)"
    if slot >= 3:
        if ours is not None and lanes.edge[ours[1]] == lanes.edge[ego_lane] and scene.pos[ours[0]] >= scene.pos[ego]:
            return "around the ring: the car ahead on the ego's edge is also behind, by the ring's convention " \
                   "(SUMO never looks back onto the ego's edge)"
        if theirs is not None and theirs[2] < -scene.length[ego] - TOLERANCE_M:
            return "SUMO's follower is ahead of the ego's front (its rear still on a lane behind)"
        behind = ref.way.get(theirs[1], math.inf) - lanes.length[theirs[1]] if theirs is not None else 0.0
        if theirs is not None and behind > theirs[2] + scene.length[ego] + TOLERANCE_M:  # not on the lanes behind
            return "SUMO's follower is not on the lanes behind: a car turning off, or a junction foe, near the " \
                   "ego's rear while that is still on the junction (SUMO's follower rules at a junction)"
        if theirs is not None and ours is not None and theirs[2] > ours[2] + TOLERANCE_M and ours[1] in ref.looked:
            return "SUMO picks the most critical follower, not the nearest"
        return "unexplained"

    def merging(x: str) -> bool:  # an internal lane off the way that ends where a lane of the way ends
        return x.startswith(":") and x not in ref.way and any(
            w.startswith(":") and lanes.out[w] == lanes.out[x] for w in ref.way)

    if ego_lane.startswith(":") and any(x is not None and merging(x[1]) and x[1].split("_")[0] ==
                                        ego_lane.split("_")[0] for x in (ours, theirs)):
        return "merging at the junction the ego is on: SUMO's right of way differs from ours (who entered first)"
    if ours is not None and merging(ours[1]):
        if theirs is not None and theirs[1] == ego_lane:
            return "ours: a car merging ahead, placed before the stop line, comes before the car waiting at it " \
                   "(SUMO: the cars on the ego's lane first)"
        return "a car merging at the junction ahead: SUMO's getLeader lists it only once it is in the way at the " \
               "merge (past where the two lanes meet, from the junction's shapes), ours from its stop line"
    reach = max(ref.way[x] + lanes.length[x] for x in ref.looked)  # where SUMO's query stopped looking (m)
    if ours is not None and ours[1] not in ref.way and (ref.beyond or ours[2] >= reach - TOLERANCE_M):
        return "beyond SUMO's look: ours sees a car by its rear (SUMO's further lane), the look beyond sees fronts"
    return "unexplained"


def compare(ref: Reference, graph: LaneGraph, ids: list[str], rows: list[int], lanes: np.ndarray, obs: np.ndarray,
            who: np.ndarray, counts: Agreement, dump: IO[str] | None = None, step: int = 0) -> None:
    """Add the agents at ``rows`` of the snapshot ``ids`` (lanes, observations, neighbours) to ``counts``."""
    scene = ref.read()
    for i in rows:
        ego = ids[i]
        all_agree, any_beyond = True, False
        for slot, r in enumerate(ref.slots(ego)):
            side = (graph.left, None, graph.right)[slot % 3]
            j = int(who[i, slot])
            ours = None if j < 0 else (ids[j], graph.lane_ids[lanes[j]], float(obs[i, I_DP][slot]))
            sumo = None if r.hit is None else (r.hit[0], scene.lane[r.hit[0]], max(r.hit[1], 0.0))
            if side is not None and side[lanes[i]] < 0:
                same = r.hit is None
            else:
                same = (ours is None and sumo is None) or (
                    ours is not None and sumo is not None and ours[0] == sumo[0]
                    and abs(ours[2] - sumo[2]) <= TOLERANCE_M)
            if same:
                counts.slot_agree[slot] += 1
                counts.beyond_query += r.beyond and sumo is not None
                any_beyond |= r.beyond and sumo is not None
                counts.overlap_read_as_0 += r.hit is not None and r.hit[1] < -TOLERANCE_M
                continue
            all_agree = False
            kind = category(slot, ego, ours, r, scene, ref.lanes)
            counts.categories[f"{SLOTS[slot]}: {kind}"] += 1
            if dump is not None:
                dump.write(json.dumps({"step": step, "ego": ego, "lane": scene.lane[ego], "pos": scene.pos[ego],
                                       "slot": SLOTS[slot], "ours": ours, "sumo": sumo, "sumo_gap": r.hit and r.hit[1],
                                       "query": r.sumo, "beyond": r.beyond, "kind": kind,
                                       "looked": sorted(r.looked)}) + "\n")
        counts.agent_steps += 1
        counts.agent_steps_agree += all_agree
        counts.agent_steps_beyond += all_agree and any_beyond


def measure(config: EnvConfig, steps: int, seed: int, act: Callable[[np.ndarray, np.random.Generator], np.ndarray],
            dump: IO[str] | None = None) -> tuple[Agreement, int, int]:
    """Every observation the driving agents get in ``steps`` steps (and at the reset), held against SUMO's; how
    many getNeighbors leader queries were not asked, and how many of its side leaders were set aside as turning
    off (see the module)."""
    core = NetworkTraffic(config)
    rng = np.random.default_rng(seed)
    counts = Agreement()
    observe = core._observe
    refs: dict[int, Reference] = {}
    step = [0]

    def observe_and_compare() -> bool:
        changed = observe()
        api = core.sim.api
        if id(api) not in refs:
            refs.clear()
            refs[id(api)] = Reference(api, SumoLanes(Path(core.world.net)), core.sensing_range_m)
        driving = core.alive & core.on_road
        rows = [core._index[a] for a, d in zip(core.agent_ids, driving.tolist(), strict=True)
                if d and a in core._index]
        compare(refs[id(api)], core.graph, core._vehicle_ids, rows, core._lane_all, core._obs_phys_all,
                core._neighbours_all, counts, dump, step[0])
        step[0] += 1
        return changed

    core._observe = observe_and_compare  # type: ignore[method-assign]
    try:
        core.reset(seed, config.character_space.sample(rng, config.n_agents), np.full(config.n_agents, 3.5))
        x = core.policy_inputs(core.observations()[1])
        for _ in range(steps):
            if not core.alive.any():
                break
            x = core.next_inputs(core.step(np.asarray(act(x, rng), dtype=np.float64)))
        return counts, sum(r.skipped for r in refs.values()), sum(r.turned_off for r in refs.values())
    finally:
        core.close()


def main(argv: Sequence[str] | None = None) -> None:
    """Print the agreement; bad input is one line ``error: ...`` and exit code 2."""
    parser = Parser(prog=Path(__file__).name, description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", type=Path, help="a roundabout scenario folder (default: a 2-lane, 4-arm one, "
                        "300 veh/h per arm, built in a temporary folder)")
    parser.add_argument("--agents", type=count_arg, default=12, help="learning agents (default 12)")
    parser.add_argument("--steps", type=count_arg, default=3000, help="env steps (default 3000)")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    parser.add_argument("--driver", choices=("random", "policy"), default="random",
                        help="uniformly random proto-actions (default) or the shipped policy")
    parser.add_argument("--sensing-range", type=float, default=None, help="m (default: the env's, the ring's "
                        "circumference)")
    parser.add_argument("--dump", type=Path, default=None, help="write every disagreeing slot as a JSON line here")
    args = parser.parse_args(argv)
    if args.driver == "random":
        def act(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
            return rng.uniform(-1.0, 1.0, size=(len(x), 2))
    else:
        from character_rl.rl import Policy

        policy = Policy.default()

        def act(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
            return policy.act(x)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            scenario = args.scenario or build_roundabout(RoundaboutSpec(lanes=2, arms=4, demand_vph=300.0),
                                                         Path(tmp) / "rb")
            config = EnvConfig(scenario=str(scenario), n_agents=args.agents, sensing_range_m=args.sensing_range)
            with open(args.dump, "w") if args.dump else contextlib.nullcontext() as dump:
                c, skipped, turned_off = measure(config, args.steps, args.seed, act, dump)
        except ValueError as exc:
            parser.error(str(exc))
    n = max(c.agent_steps, 1)
    print(f"{c.agent_steps:,} agent-steps ({args.driver}, seed {args.seed}): all six slots agree on "
          f"{100 * c.agent_steps_agree / n:.2f} %")
    print("per slot: " + ", ".join(f"{s} {100 * a / n:.2f} %" for s, a in zip(SLOTS, c.slot_agree.tolist(),
                                                                              strict=True)))
    total = 6 * n
    print(f"agreeing slots decided by the look beyond SUMO's query: {c.beyond_query:,}; with SUMO's gap < 0 read "
          f"as 0: {c.overlap_read_as_0:,} (of {total:,} slots); agreeing agent-steps that needed the look beyond: "
          f"{c.agent_steps_beyond:,}; getNeighbors leader queries not asked (a car held at its lane's end): "
          f"{skipped:,}; getNeighbors side leaders set aside as turning off: {turned_off:,}")
    for kind, k in c.categories.most_common():
        print(f"  {kind}: {k} slots ({100 * k / total:.3f} % of slots, {100 * k / n:.3f} % of agent-steps)")


if __name__ == "__main__":
    main()
