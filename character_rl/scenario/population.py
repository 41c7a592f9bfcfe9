"""Who drives: learning agents and SUMO background vehicles, their vehicle types, and their placement.

A population is declarative: groups of learning agents (their characters and target velocities are the
env's, set at every reset) and groups of SUMO-driven background vehicles (a vType: IDM parameters,
speed factor, lane-change model; optionally restricted to some lanes). `place_on_ring` puts them on a ring
at seeded random, non-overlapping positions over the allowed lanes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from character_rl.sim.vtype import VehicleType

AGENT_VTYPE = VehicleType(id="agent", car_follow_model="Krauss", color="1,0.2,0.2")
"""Learning agents: SUMO only applies their commands; its Krauss safe speed is the backstop that matches
the safety layer (`character_rl.env.safety`)."""

BACKGROUND_VTYPE = VehicleType(id="background", accel_mps2=1.5, sigma=0.2, color="0.6,0.6,0.6")
"""Default SUMO-driven background vehicle: IDM. (SUMO's IDM has no driver imperfection, sigma being Krauss's, so
with speed_dev 0 the background drives deterministically: an episode's randomness is its placement.)"""

# The car-following models a vType can be defined with at run time: each a copy of the scenario's type of that model
RUNTIME_VTYPE_BASES = {"IDM": BACKGROUND_VTYPE.id, "Krauss": AGENT_VTYPE.id}


@dataclass(frozen=True)
class AgentGroup:
    """``count`` learning agents (their characters and v* are the env's, set at every reset)."""

    count: int

    def __post_init__(self) -> None:
        if self.count < 0:
            raise ValueError(f"agents.count must be >= 0, got {self.count}")


@dataclass(frozen=True)
class BackgroundGroup:
    """``count`` SUMO-driven vehicles of ``vtype``, placed on ``lanes`` (None: any lane)."""

    count: int
    vtype: VehicleType = BACKGROUND_VTYPE
    lanes: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        if self.count < 0:
            raise ValueError(f"background.count must be >= 0, got {self.count}")


@dataclass(frozen=True)
class Population:
    """Everyone on the road: learning agent groups and background groups."""

    agents: tuple[AgentGroup, ...] = (AgentGroup(21),)
    background: tuple[BackgroundGroup, ...] = ()
    agent_vtype: VehicleType = AGENT_VTYPE

    def __post_init__(self) -> None:
        seen = {self.agent_vtype.id: self.agent_vtype}
        for i, g in enumerate(self.background):
            if seen.setdefault(g.vtype.id, g.vtype) != g.vtype:
                raise ValueError(f"background[{i}].vtype.id: {g.vtype.id!r} names another vType already (the agents' "
                                 "or an earlier group's, with other fields); give each vType its own id")

    @property
    def n_agents(self) -> int:
        return sum(g.count for g in self.agents)

    @property
    def n_background(self) -> int:
        return sum(g.count for g in self.background)

    @property
    def n_vehicles(self) -> int:
        return self.n_agents + self.n_background

    def vtypes(self) -> list[VehicleType]:
        """Every distinct vType used, agents' first."""
        out = [self.agent_vtype]
        for g in self.background:
            if g.vtype.id not in {t.id for t in out}:
                out.append(g.vtype)
        return out

    def lane_beyond(self, n_lanes: int) -> tuple[int, int] | None:
        """The first (background group index, lane) naming a lane a road of ``n_lanes`` does not have, or None."""
        return next(((i, lane) for i, g in enumerate(self.background) for lane in g.lanes or ()
                     if not 0 <= lane < n_lanes), None)


class TrafficConfig(Protocol):
    """What a scenario's ``check`` reads of an env config (:class:`character_rl.env.core.EnvConfig`)."""

    @property
    def v_max_mps(self) -> float: ...

    def population(self) -> Population: ...


@dataclass(frozen=True)
class Placement:
    """Where each vehicle starts: lane index and front-bumper position along the ring (m)."""

    lane: np.ndarray
    position_m: np.ndarray
    vehicle_ids: list[str] = field(default_factory=list)
    type_ids: list[str] = field(default_factory=list)


def min_spacing_m(vtype: VehicleType) -> float:
    """Front-to-front spacing a vehicle needs at placement (m): its length, its min gap, 1 m of slack."""
    return vtype.length_m + vtype.min_gap_m + 1.0


def _overfull_lanes(demand: dict[tuple[int, ...], int], free: np.ndarray) -> tuple[int, ...] | None:
    """A set of lanes that the vehicles kept to it cannot fit, or None when every vehicle can be given a lane
    (Hall's condition: for every lane set S, the vehicles whose allowed lanes lie in S fit S's ``free`` places).
    ``demand``: vehicles counted by their allowed lanes."""
    n = len(free)
    for mask in range(1, 1 << n):
        lanes = tuple(ln for ln in range(n) if mask >> ln & 1)
        if sum(c for allowed, c in demand.items() if set(allowed) <= set(lanes)) > free[list(lanes)].sum():
            return lanes
    return None


def _lane_demand(population: Population, n_lanes: int) -> dict[tuple[int, ...], int]:
    """Vehicles counted by the lanes they may take (agents: every lane)."""
    demand = {tuple(range(n_lanes)): population.n_agents}
    for g in population.background:
        lanes = tuple(sorted(set(g.lanes))) if g.lanes else tuple(range(n_lanes))
        demand[lanes] = demand.get(lanes, 0) + g.count
    return demand


def check_ring_capacity(population: Population, ring_length_m: float, n_lanes: int) -> None:
    """Raise ValueError when the vehicles cannot fit on the ring without overlapping, in all or in the lanes
    their groups are kept to."""
    spacing = max(min_spacing_m(t) for t in population.vtypes())
    per_lane = int(ring_length_m // spacing)
    if population.n_vehicles > per_lane * n_lanes:
        raise ValueError(
            f"vehicles: a {ring_length_m:g} m ring with {n_lanes} lane(s) holds at most {per_lane * n_lanes} "
            f"vehicles ({spacing:g} m each), but the population has {population.n_vehicles} "
            f"({population.n_agents} learning agents + {population.n_background} SUMO cars); use fewer vehicles "
            "or a longer ring"
        )
    if (beyond := population.lane_beyond(n_lanes)) is not None:
        raise ValueError(f"background[{beyond[0]}].lanes: lane {beyond[1]} outside 0..{n_lanes - 1}")
    demand = _lane_demand(population, n_lanes)
    if (lanes := _overfull_lanes(demand, np.full(n_lanes, per_lane))) is not None:
        kept = sum(c for allowed, c in demand.items() if set(allowed) <= set(lanes))
        raise ValueError(
            f"background: {kept} SUMO cars are kept to lanes {list(lanes)}, which hold at most "
            f"{per_lane * len(lanes)} on a {ring_length_m:g} m ring ({spacing:g} m each); use fewer cars "
            "there or allow them more lanes"
        )


def _place_lane(rng: np.random.Generator, n: int, ring_length_m: float, spacing_m: float) -> np.ndarray:
    """``n`` uniformly random positions on a circle of ``ring_length_m`` at least ``spacing_m`` apart."""
    free = ring_length_m - n * spacing_m
    if free < 0:
        raise ValueError(f"length: {n} vehicles need {n * spacing_m:g} m in one lane, the ring has {ring_length_m:g} m")
    u = np.sort(rng.uniform(0.0, free, size=n))
    return np.mod(u + spacing_m * np.arange(n) + rng.uniform(0.0, ring_length_m), ring_length_m)


def place_on_ring(
    population: Population, ring_length_m: float, n_lanes: int, rng: np.random.Generator
) -> Placement:
    """Seeded random placement of everyone over the allowed lanes, without overlaps.

    Vehicle ids: agents ``agent_0..``, background ``bg_0..`` (in group order).
    """
    check_ring_capacity(population, ring_length_m, n_lanes)
    spacing = max(min_spacing_m(t) for t in population.vtypes())
    per_lane = int(ring_length_m // spacing)
    ids: list[str] = [f"agent_{i}" for i in range(population.n_agents)]
    types: list[str] = [population.agent_vtype.id] * population.n_agents
    allowed: list[tuple[int, ...]] = [tuple(range(n_lanes))] * population.n_agents
    k = 0
    for g in population.background:
        for _ in range(g.count):
            ids.append(f"bg_{k}")
            types.append(g.vtype.id)
            allowed.append(g.lanes or tuple(range(n_lanes)))
            k += 1
    # Restricted vehicles choose first, so lanes they need are not filled by the unrestricted ones; a lane is an
    # option only if everyone still to choose can then be placed (with room to spare, every free lane is).
    order = sorted(range(len(ids)), key=lambda i: (len(allowed[i]), rng.random()))
    lane = np.empty(len(ids), dtype=np.int64)
    free = np.full(n_lanes, per_lane, dtype=np.int64)
    waiting = _lane_demand(population, n_lanes)
    for i in order:
        mine = tuple(sorted(set(allowed[i])))
        waiting[mine] -= 1
        options = [ln for ln in allowed[i] if free[ln] > 0
                   and _overfull_lanes(waiting, free - np.eye(n_lanes, dtype=np.int64)[ln]) is None]
        lane[i] = options[int(rng.integers(len(options)))]  # check_ring_capacity: there is always one
        free[lane[i]] -= 1
    position = np.empty(len(ids), dtype=np.float64)
    for ln in range(n_lanes):
        members = np.flatnonzero(lane == ln)
        position[members] = _place_lane(rng, len(members), ring_length_m, spacing)
    return Placement(lane=lane, position_m=position, vehicle_ids=ids, type_ids=types)
