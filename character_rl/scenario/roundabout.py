"""A true roundabout with approach arms: SUMO's `<roundabout>` element gives right of way to the ring.

Ring nodes sit on a circle of ``radius``; the circulating edges between them are arcs, driven
counter-clockwise. Each arm is a two-way road of ``arm_length`` from an outer node to its ring node, with
``arm_lanes`` lanes each way (1 to the ring's lanes: a wider arm would end in lanes with no way into the ring).
Background flows (``demand`` vehicles/hour per arm, Poisson arrivals) enter on every arm and leave on
every other arm in equal shares. :class:`RoundaboutScenario` is a built one as the env drives it: its files,
its lane graph and its arms, and ``check(env)``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from character_rl.scenario.files import (
    arc_shape,
    build_command,
    build_scenario,
    check_positive,
    check_range,
    finish_scenario,
    node_xml,
    write_network,
    write_text,
)
from character_rl.scenario.lane_graph import LaneGraph, read_lane_graph
from character_rl.scenario.population import BACKGROUND_VTYPE, TrafficConfig, min_spacing_m
from character_rl.scenario.ring import MAX_LANES

MAX_ARMS = 8
MAX_LAPS = 5  # extra full circles a trip may make (EnvConfig.laps)
MAX_DEMAND_VPH_PER_LANE = 3600.0  # one car a second on each entry lane, more than a lane admits at a yield line;
# beyond it SUMO only piles up cars waiting for insertion (memory and time without bound)
MAX_SEED = 2**31 - 1  # SUMO reads its --seed as a C int; a larger one makes a .sumocfg it refuses to open
ENTRY_MARGIN_M = 30.0  # the last metres of an entry arm, kept free of agents at reset (room to queue at the yield)
LANE_WIDTH_M = 3.2
NAME = "roundabout"


@dataclass(frozen=True)
class RoundaboutSpec:
    """Lanes on the ring (1..MAX_LANES), ring radius (m, at least ``2 * lanes * LANE_WIDTH_M``), arm count
    (0..MAX_ARMS), arm length (m) and lanes of each arm's entry and exit edge (1..``lanes``), demand per arm
    (vehicles/hour, up to MAX_DEMAND_VPH_PER_LANE per arm lane); the flows' IDM desired time headway ``flow_tau_s``
    (s) and standstill gap ``flow_min_gap_m`` (m), SUMO's tau and minGap (shorter ones make followers that come
    close, which the reward's R2 weighs); ``seed``: SUMO's random seed in the .sumocfg (the flows' random departures,
    0..MAX_SEED). Every bad value is one ValueError naming its field."""

    lanes: int = 2
    radius_m: float = 30.0
    arms: int = 4
    arm_length_m: float = 150.0
    arm_lanes: int = 1
    demand_vph: float = 300.0
    flow_tau_s: float = BACKGROUND_VTYPE.tau_s
    flow_min_gap_m: float = BACKGROUND_VTYPE.min_gap_m
    speed_limit_mps: float = 10.0
    duration_s: float = 3600.0
    arc_points: int = 16
    seed: int = 0

    def __post_init__(self) -> None:
        check_range("lanes", self.lanes, 1, MAX_LANES, integer=True)
        if not _whole_in(self.arm_lanes, 1, self.lanes):
            raise ValueError(f"arm_lanes: must be an integer in [1, {self.lanes}] (an arm has at most the ring's "
                             f"{self.lanes} lane(s), --lanes), got {self.arm_lanes}")
        check_positive("radius", self.radius_m)
        check_range("arms", self.arms, 0, MAX_ARMS, integer=True)
        check_positive("arm_length", self.arm_length_m)
        top = MAX_DEMAND_VPH_PER_LANE * self.arm_lanes
        if not (math.isfinite(self.demand_vph) and 0 <= self.demand_vph <= top):
            raise ValueError(f"demand: must be a number in [0, {top:g}] vehicles/hour per arm "
                             f"({MAX_DEMAND_VPH_PER_LANE:g} per arm lane, {self.arm_lanes} here), "
                             f"got {self.demand_vph:g}")
        if not _whole_in(self.seed, 0, MAX_SEED):
            raise ValueError(f"seed: must be an integer in [0, {MAX_SEED}] (SUMO's random seed), got {self.seed}")
        check_positive("flow_tau", self.flow_tau_s)
        if not (math.isfinite(self.flow_min_gap_m) and self.flow_min_gap_m >= 0):
            raise ValueError(f"flow_min_gap: must be a number >= 0 m, got {self.flow_min_gap_m:g}")
        check_positive("speed_limit", self.speed_limit_mps)
        check_positive("duration", self.duration_s)
        check_range("arc_points", self.arc_points, 1, None, integer=True)
        min_radius = 2 * self.lanes * LANE_WIDTH_M
        if self.radius_m < min_radius - 1e-9:  # 2 * 3 * 3.2 is 19.200000000000003 in floats
            raise ValueError(
                f"radius: a {self.lanes}-lane roundabout needs a radius of at least {min_radius:g} m, "
                f"got {self.radius_m:g}"
            )

    @property
    def n_ring_nodes(self) -> int:
        return max(self.arms, 3)


def _whole_in(value: float, low: int, high: int) -> bool:
    """Whether ``value`` is a whole number in ``low..high``."""
    return math.isfinite(value) and int(value) == value and low <= value <= high


DEFAULT_ROUNDABOUT_SPEC = RoundaboutSpec(arm_lanes=2)
"""The shipped default roundabout (``sumo_nets/roundabout_2lane_4arm``, the scenario name "roundabout"): 2 ring lanes,
4 arms of 2 lanes each way, 300 veh/h per arm. Arms as wide as the ring let the agents' lane actions act from the
entry on (with 1-lane arms most requests met no lane, and the c3 trend did not show: docs/results.md)."""


def _angle(spec: RoundaboutSpec, i: int) -> float:
    return 2 * math.pi * i / spec.n_ring_nodes


def _arm_nodes(spec: RoundaboutSpec) -> list[int]:
    """Ring-node index of each arm (arms spread evenly over the ring nodes)."""
    return [round(a * spec.n_ring_nodes / spec.arms) for a in range(spec.arms)] if spec.arms else []


def _plain_xml(spec: RoundaboutSpec) -> tuple[str, str]:
    r, n = spec.radius_m, spec.n_ring_nodes
    nodes, edges = [], []
    for i in range(n):
        nodes.append(node_xml(f"r{i}", r, _angle(spec, i)))
    ring_edges = []
    for i in range(n):
        shape = arc_shape(r, _angle(spec, i), _angle(spec, i + 1), spec.arc_points)
        ring_edges.append(f"c{i}")
        edges.append(
            f'    <edge id="c{i}" from="r{i}" to="r{(i + 1) % n}" numLanes="{spec.lanes}" '
            f'speed="{spec.speed_limit_mps:g}" shape="{shape}"/>'
        )
    for a, i in enumerate(_arm_nodes(spec)):
        nodes.append(node_xml(f"o{a}", r + spec.arm_length_m, _angle(spec, i)))
        common = f'numLanes="{spec.arm_lanes}" speed="{spec.speed_limit_mps:g}"'
        edges.append(f'    <edge id="in{a}" from="o{a}" to="r{i}" {common}/>')
        edges.append(f'    <edge id="out{a}" from="r{i}" to="o{a}" {common}/>')
    ring_nodes = " ".join(f"r{i}" for i in range(n))
    edges.append(f'    <roundabout nodes="{ring_nodes}" edges="{" ".join(ring_edges)}"/>')
    return (
        "<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n",
        "<edges>\n" + "\n".join(edges) + "\n</edges>\n",
    )


def _routes_xml(spec: RoundaboutSpec) -> str:
    vtype = replace(BACKGROUND_VTYPE, tau_s=spec.flow_tau_s, min_gap_m=spec.flow_min_gap_m)
    lines = ["<routes>", f"    {vtype.to_xml()}"]
    if spec.arms >= 2:
        per_pair = spec.demand_vph / (spec.arms - 1)
        for a in range(spec.arms):
            for b in range(spec.arms):
                if a != b and per_pair > 0:
                    lines.append(
                        f'    <flow id="f{a}_{b}" type="{BACKGROUND_VTYPE.id}" begin="0" end="{spec.duration_s:g}" '
                        f'from="in{a}" to="out{b}" period="exp({per_pair / 3600:.6g})" departLane="best" '
                        'departSpeed="max"/>'
                    )
    lines.append("</routes>")
    return "\n".join(lines) + "\n"


def roundabout_command(spec: RoundaboutSpec, out: Path | str) -> str:
    """The command that builds this roundabout: the CLI's, or the library call when the spec sets a field the CLI
    has no option for (:func:`~character_rl.scenario.files.build_command`)."""
    cli = ["character-rl", "scenario", "roundabout", "--lanes", str(spec.lanes), "--radius", f"{spec.radius_m:g}",
           "--arms", str(spec.arms), "--arm-length", f"{spec.arm_length_m:g}", "--arm-lanes", str(spec.arm_lanes),
           "--demand", f"{spec.demand_vph:g}", "--flow-tau", f"{spec.flow_tau_s:g}", "--flow-min-gap",
           f"{spec.flow_min_gap_m:g}", "--seed", str(spec.seed), "--out", str(out)]  # fmt: skip
    cli_fields = {"lanes", "radius_m", "arms", "arm_length_m", "arm_lanes", "demand_vph", "flow_tau_s",
                  "flow_min_gap_m", "seed"}
    return build_command(cli, spec, cli_fields, "build_roundabout", out)


def build_roundabout(spec: RoundaboutSpec, out: Path | str, step_length_s: float = 0.1) -> Path:
    """Generate the roundabout scenario folder ``out`` (atomically: all files or none)."""
    out = Path(out)

    def build(tmp: Path) -> None:
        files, netconvert = write_network(tmp, NAME, *_plain_xml(spec), [])
        files["routes"] = f"{NAME}.rou.xml"
        write_text(tmp / files["routes"], _routes_xml(spec))
        finish_scenario(tmp, NAME, files, ["routes"], step_length_s, {"kind": "roundabout", **asdict(spec)},
                        roundabout_command(spec, out), netconvert, sumo_seed=spec.seed)

    return build_scenario(out, build)


@dataclass(frozen=True)
class Arm:
    """One approach arm: its entry edge (towards the ring), exit edge (away from it) and the index of its ring
    node (the ring edge ``ring_edges[node]`` leaves that node)."""

    entry: str
    exit: str
    node: int


@dataclass(frozen=True)
class RoundaboutScenario:
    """A roundabout the env can drive (:func:`character_rl.scenario.load`): its folder, files, lane graph, arms,
    circulating edges in driving order, speed limit (m/s) and spec (lengths in m).

    Learning agents make trips from an entry arm around the ring to an exit arm (``laps`` extra circles) among
    the SUMO flows of its routes file; :meth:`route` gives a trip's edges."""

    path: Path
    net: Path
    route_files: tuple[Path, ...]
    sumocfg: Path | None
    spec: RoundaboutSpec
    graph: LaneGraph
    arms: tuple[Arm, ...]
    ring_edges: tuple[str, ...]
    speed_limit_mps: float

    @classmethod
    def read(cls, root: Path, files: dict[str, str], params: dict[str, object]) -> RoundaboutScenario:
        """The roundabout of the scenario folder ``root`` (its scenario.json's ``files`` and ``params``; a field
        they lack takes its default, so a folder built before ``arm_lanes`` existed has 1-lane arms). ValueError
        when the net is not this generator's or its lanes disagree with ``params``."""
        fields = {f: params[f] for f in RoundaboutSpec.__dataclass_fields__ if f in params}
        spec = RoundaboutSpec(**fields)  # type: ignore[arg-type]
        if spec.arms < 2:
            raise ValueError(f"scenario: {root} is a roundabout with {spec.arms} arm(s); learning agents' trips need "
                             "at least 2 (character-rl scenario roundabout --arms 2..8)")
        net = root / files["net"]
        graph = read_lane_graph(net)
        arms = tuple(Arm(f"in{a}", f"out{a}", node) for a, node in enumerate(_arm_nodes(spec)))
        ring = tuple(f"c{i}" for i in range(spec.n_ring_nodes))
        for field, lanes, edges in (("lanes", spec.lanes, ring),
                                    ("arm_lanes", spec.arm_lanes, [e for a in arms for e in (a.entry, a.exit)])):
            for edge in edges:
                found = int((graph.lane_edge == graph.edge(edge)).sum())  # ValueError when the net is not ours
                if found != lanes:
                    raise ValueError(f"{field}: {root}'s scenario.json says {lanes}, but its net has {found} lane(s) "
                                     f"on {edge}; rebuild the folder (character-rl scenario roundabout)")
        routes = tuple(root / files[k] for k in ("routes",) if k in files)
        cfg = root / files["sumocfg"] if "sumocfg" in files else None
        return cls(root, net, routes, cfg, spec, graph, arms, ring, spec.speed_limit_mps)

    @property
    def n_lanes(self) -> int:
        """Lanes of the widest edge (the lane index ``k`` is scaled by it)."""
        return int(self.graph.lane_index.max()) + 1

    @property
    def circumference_m(self) -> float:
        """Length of the ring's outer lane, junctions included (m)."""
        g = self.graph
        outer = [i for i in range(g.n_lanes) if g.lane_index[i] == 0 and g.edge_ids[g.lane_edge[i]] in self.ring_edges]
        through = {int(s) for i in outer for s in g.successors(i) if g.internal[s]
                   and any(g.edge_ids[g.lane_edge[t]] in self.ring_edges for t in g.successors(int(s)))}
        return float(sum(g.length_m[i] for i in outer) + sum(g.length_m[i] for i in through))

    def entry_length_m(self) -> float:
        """Length of an entry arm's lane 0 (m)."""
        return float(self.graph.length_m[self.graph.lane(f"{self.arms[0].entry}_0")])

    def agents_per_arm(self, spacing_m: float) -> int:
        """Agents one entry arm holds at reset, ``spacing_m`` (m) apart, clear of its last ``ENTRY_MARGIN_M``: on
        its lane 0 alone, where the env adds them (SUMO's strategic lane changes take them to the lanes they need)."""
        length = self.entry_length_m()
        return max(int((length - ENTRY_MARGIN_M) // spacing_m), 0)  # on lane 0

    def route(self, origin: int, exit_arm: int, laps: int = 0) -> tuple[str, ...]:
        """The edges of a trip from arm ``origin`` to arm ``exit_arm`` with ``laps`` extra circles (the same arm:
        one full circle)."""
        n = len(self.ring_edges)
        start, end = self.arms[origin].node, self.arms[exit_arm].node
        count = (end - start) % n or n
        ring = [self.ring_edges[(start + k) % n] for k in range(count + laps * n)]
        return (self.arms[origin].entry, *ring, self.arms[exit_arm].exit)

    def check(self, env: TrafficConfig, given_as: str | None = None, *, traffic: bool = True,
              agents: bool = True) -> None:
        """One ValueError unless ``env`` can drive here: v_max (m/s) is the speed limit, ``laps`` is in
        0..MAX_LAPS, there are no background groups (the flows of the routes file are the background) and, with
        ``agents``, the learning agents fit on the entry arms at reset."""
        where = f"{given_as}: {self.path}" if given_as else f"scenario {self.path}"
        v = env.v_max_mps
        if abs(self.speed_limit_mps - v) > 1e-6:
            raise ValueError(f"v_max_mps: must be the speed limit of the {where} ({self.speed_limit_mps:g} m/s), got "
                             f"{v:g}; or build it with RoundaboutSpec(speed_limit_mps={v:g})")
        laps = getattr(env, "laps", 0)
        if not (isinstance(laps, int) and 0 <= laps <= MAX_LAPS):
            raise ValueError(f"laps: must be an integer in 0..{MAX_LAPS} (extra circles per trip), got {laps!r}")
        population = env.population()
        if traffic and population.n_background:
            raise ValueError(f"background: a roundabout's background traffic is its SUMO flows (--demand); the env "
                             f"places no background groups there, got {population.n_background} car(s)")
        if not (traffic and agents):
            return
        spacing = min_spacing_m(population.agent_vtype)
        room = self.agents_per_arm(spacing) * len(self.arms)
        if population.n_agents > room:
            raise ValueError(f"n_agents: the {where} has {len(self.arms)} entry arm(s) of {self.spec.arm_length_m:g} m,"
                             f" which hold at most {room} learning agents at reset (on each arm's lane 0, {spacing:g} "
                             f"m each, the last {ENTRY_MARGIN_M:g} m kept free), got {population.n_agents}; use at "
                             f"most {room} agents, longer arms (--arm-length) or more arms (--arms)")
