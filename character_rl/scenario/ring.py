"""The paper's closed multi-lane ring ("L-lane roundabout"), built from arc-shaped edges by netconvert.

The ring is driven counter-clockwise, so lane index 0 is the outermost (rightmost) lane and "left" (+1) is
inward. It is cut into ``n_edges`` arcs; netconvert runs without internal junction links, so a vehicle's
position along the ring is its edge's offset plus its lane position, the same for every lane. Vehicles
circulate forever on looping routes (SUMO's route ``repeat``), one route starting on each edge.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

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
from character_rl.scenario.population import (
    AGENT_VTYPE,
    BACKGROUND_VTYPE,
    AgentGroup,
    Population,
    TrafficConfig,
    check_ring_capacity,
    place_on_ring,
)

MAX_LANES = 6
ROUTE_REPEAT = 1000  # laps a looping route lasts: 1000 x 300 m = 300 km, far beyond any episode
NAME = "ring"


@dataclass(frozen=True)
class RingSpec:
    """A closed ring: lane count, circumference (m), speed limit (m/s), default population size."""

    lanes: int = 3
    length_m: float = 300.0
    speed_limit_mps: float = 10.0
    vehicles: int = 21
    n_edges: int = 4
    arc_points: int = 32
    seed: int = 0

    def __post_init__(self) -> None:
        check_range("lanes", self.lanes, 1, MAX_LANES, integer=True)
        check_positive("length", self.length_m)
        check_positive("speed_limit", self.speed_limit_mps)
        check_range("vehicles", self.vehicles, 0, None, integer=True)
        check_range("n_edges", self.n_edges, 2, 64, integer=True)

    @property
    def radius_m(self) -> float:
        return self.length_m / (2 * math.pi)

    def population(self) -> Population:
        """The default population the .sumocfg shows: ``vehicles`` agent-type cars, driven by SUMO."""
        return Population(agents=(AgentGroup(self.vehicles),))


@dataclass(frozen=True)
class RingGeometry:
    """What the env needs to know of a built ring: edge order and offsets (m), circumference, lanes, and the
    speed limit of its fastest lane (m/s)."""

    edges: tuple[str, ...]
    edge_offset_m: dict[str, float]
    edge_length_m: dict[str, float]
    length_m: float
    n_lanes: int
    speed_limit_mps: float

    @classmethod
    def from_net(cls, net_file: Path | str) -> RingGeometry:
        """Read a ring's geometry from its .net.xml; clear error when the network is not a closed ring."""
        import sumolib

        if not Path(net_file).is_file():
            raise ValueError(f"net: file not found: {net_file}")
        try:
            net = sumolib.net.readNet(str(net_file))
        except Exception as exc:  # sumolib's SAX parser raises parse, key and value errors alike
            raise ValueError(f"net: {net_file} is not a SUMO network ({type(exc).__name__}: {exc})") from None
        edges = [e for e in net.getEdges() if not e.getID().startswith(":")]
        if not edges:
            raise ValueError(f"net: {net_file} has no edges")
        by_id = {e.getID(): e for e in edges}
        order = [edges[0]]
        while True:
            nxt = [e for e in order[-1].getOutgoing() if e.getID() in by_id]
            if len(nxt) != 1:
                raise ValueError(f"net: {net_file} is not a ring (edge {order[-1].getID()} has {len(nxt)} successors)")
            if nxt[0] is order[0]:
                break
            if nxt[0] in order:
                raise ValueError(f"net: {net_file} is not a ring (the loop does not close at its first edge)")
            order.append(nxt[0])
        if len(order) != len(edges):
            raise ValueError(f"net: {net_file} is not a ring ({len(edges) - len(order)} edges off the loop)")
        lanes = {e.getLaneNumber() for e in order}
        if len(lanes) != 1:
            raise ValueError(f"net: {net_file} is not a ring of constant width (lane counts {sorted(lanes)})")
        offsets, lengths, total = {}, {}, 0.0
        for e in order:
            offsets[e.getID()] = total
            lengths[e.getID()] = e.getLength()
            total += e.getLength()
        speed_limit = max(lane.getSpeed() for e in order for lane in e.getLanes())
        return cls(tuple(e.getID() for e in order), offsets, lengths, total, lanes.pop(), speed_limit)

    def has_speed_limit(self, v_mps: float) -> bool:
        """Whether ``v_mps`` is the ring's speed limit (to 1e-6 m/s): the speed scale v_max a policy needs here."""
        return abs(self.speed_limit_mps - v_mps) <= 1e-6

    def locate(self, position_m: float) -> tuple[str, float]:
        """The edge and lane position (m) of a ring position."""
        position_m = position_m % self.length_m
        for edge in reversed(self.edges):
            if position_m >= self.edge_offset_m[edge]:
                return edge, min(position_m - self.edge_offset_m[edge], self.edge_length_m[edge] - 1e-3)
        raise AssertionError("unreachable")  # pragma: no cover

    def ring_position(self, edge: np.ndarray | list[str], lane_position_m: np.ndarray) -> np.ndarray:
        """Ring positions (m) from edge ids and lane positions."""
        offsets = np.array([self.edge_offset_m[e] for e in edge], dtype=np.float64)
        return np.mod(offsets + np.asarray(lane_position_m, dtype=np.float64), self.length_m)


@dataclass(frozen=True)
class RingScenario:
    """A ring the env can drive (:func:`character_rl.scenario.load`): the folder it was read from (``path``; a bare
    net file for SUMO FCD, :meth:`from_net`), its files and its geometry."""

    path: Path
    net: Path
    route_files: tuple[Path, ...]  # what the env starts SUMO with: the vTypes and looping routes (none: a bare net)
    sumocfg: Path | None  # what `sumo -c` opens: net, routes and the default vehicles
    geometry: RingGeometry

    @classmethod
    def read(cls, root: Path, files: dict[str, str]) -> RingScenario:
        """The ring of the scenario folder ``root``, whose scenario.json names ``files`` (the net among them)."""
        if "routes" not in files:
            raise ValueError(f"scenario: {root}'s scenario.json names no routes file under 'files'; the env drives a "
                             "ring from its net and its routes (make one with `character-rl scenario ring ...`)")
        net, cfg = root / files["net"], root / files["sumocfg"] if "sumocfg" in files else None
        return cls(root, net, (root / files["routes"],), cfg, RingGeometry.from_net(net))

    @classmethod
    def from_net(cls, net: Path) -> RingScenario:
        """The ring of a bare net file (SUMO FCD's): geometry, no routes."""
        return cls(net, net, (), None, RingGeometry.from_net(net))

    def check(self, env: TrafficConfig, given_as: str | None = None, *, traffic: bool = True,
              agents: bool = True) -> None:
        """One ValueError unless ``env`` can drive here: its v_max (m/s) is the ring's speed limit and, with
        ``traffic``, its background groups keep to the ring's lanes and, with ``agents`` too (their count final),
        all its vehicles fit. ``given_as`` names how a user gave the ring (``--scenario``, ``fcd``): ``env`` is then
        a policy's and the error speaks of it; without, the error names the env's own field (and a missing lane
        comes up in the capacity's terms)."""
        g, population, v = self.geometry, env.population(), env.v_max_mps
        where = f"{given_as}: {self.path}" if given_as else None
        if traffic and where and (beyond := population.lane_beyond(g.n_lanes)) is not None:
            (i, lane), groups = beyond, population.background
            need = max(max(b.lanes or (0,)) for b in groups) + 1
            raise ValueError(f"{where} has {g.n_lanes} lane(s), 0..{g.n_lanes - 1}; the policy was trained with "
                             f"background traffic on lane {lane} (background[{i}].lanes = {list(groups[i].lanes or ())}"
                             f", {groups[i].count} SUMO car(s), in its config.env): drive it on a ring with at least "
                             f"{need} lanes (character-rl scenario ring --lanes {need}), or use a policy trained "
                             "without background traffic there")
        if not g.has_speed_limit(v):
            raise ValueError(
                f"{where} has a speed limit of {g.speed_limit_mps:g} m/s, but the policy was trained with v_max = "
                f"{v:g} m/s (its config.env.v_max_mps, the scale of its speed inputs and the cap of every speed); "
                f"build the ring with character-rl scenario ring --speed-limit {v:g}" if where else
                f"v_max_mps: must be the speed limit of the scenario {self.path} ({g.speed_limit_mps:g} m/s; it "
                f"scales the speed inputs and bounds the agents), got {v:g}; or build a ring with --speed-limit {v:g}")
        if not (traffic and agents):
            return
        try:
            check_ring_capacity(population, g.length_m, g.n_lanes)
        except ValueError as exc:
            if where is None:
                raise
            raise ValueError(f"{where} cannot hold {population.n_agents} learning agent(s) beside the policy's "
                             f"{population.n_background} SUMO car(s) ({exc})") from None


def _plain_xml(spec: RingSpec) -> tuple[str, str]:
    r, n = spec.radius_m, spec.n_edges
    nodes = [node_xml(f"n{i}", r, 2 * math.pi * i / n) for i in range(n)]
    edges = []
    for i in range(n):
        shape = arc_shape(r, 2 * math.pi * i / n, 2 * math.pi * (i + 1) / n, spec.arc_points)
        edges.append(
            f'    <edge id="e{i}" from="n{i}" to="n{(i + 1) % n}" numLanes="{spec.lanes}" '
            f'speed="{spec.speed_limit_mps:g}" shape="{shape}"/>'
        )
    return (
        "<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n",
        "<edges>\n" + "\n".join(edges) + "\n</edges>\n",
    )


def route_id(edge: str) -> str:
    """The looping route that starts on ``edge``."""
    return f"loop_{edge}"


def _routes_xml(spec: RingSpec, population: Population) -> str:
    n = spec.n_edges
    vtypes = {t.id: t for t in (AGENT_VTYPE, BACKGROUND_VTYPE, *population.vtypes())}
    lines = ["<routes>", *(f"    {t.to_xml()}" for t in vtypes.values())]
    for i in range(n):
        edges = " ".join(f"e{(i + k) % n}" for k in range(n))
        lines.append(f'    <route id="{route_id(f"e{i}")}" edges="{edges}" repeat="{ROUTE_REPEAT}"/>')
    lines.append("</routes>")
    return "\n".join(lines) + "\n"


def _vehicles_xml(spec: RingSpec, population: Population, geometry: RingGeometry) -> str:
    rng = np.random.default_rng(spec.seed)
    placement = place_on_ring(population, geometry.length_m, geometry.n_lanes, rng)
    order = np.argsort(placement.position_m, kind="stable")
    lines = ["<routes>"]
    for i in order:
        edge, pos = geometry.locate(float(placement.position_m[i]))
        lines.append(
            f'    <vehicle id="{placement.vehicle_ids[i]}" type="{placement.type_ids[i]}" '
            f'route="{route_id(edge)}" depart="0" departLane="{placement.lane[i]}" departPos="{pos:.2f}" '
            'departSpeed="0"/>'
        )
    lines.append("</routes>")
    return "\n".join(lines) + "\n"


NETCONVERT_ARGS = ["--no-internal-links", "true", "--junctions.corner-detail", "0"]
"""Beyond the common arguments: no junction-internal lanes, so the ring position is the same on every lane."""


def ring_command(spec: RingSpec, out: Path | str) -> str:
    """The command that builds this ring: the CLI's, or the library call when the spec sets a field the CLI has
    no option for (:func:`~character_rl.scenario.files.build_command`)."""
    cli = ["character-rl", "scenario", "ring", "--lanes", str(spec.lanes), "--length", f"{spec.length_m:g}",
           "--vehicles", str(spec.vehicles), "--speed-limit", f"{spec.speed_limit_mps:g}", "--seed", str(spec.seed),
           "--out", str(out)]  # fmt: skip
    return build_command(cli, spec, {"lanes", "length_m", "vehicles", "speed_limit_mps", "seed"}, "build_ring", out)


def build_ring(spec: RingSpec, out: Path | str, step_length_s: float = 0.1) -> Path:
    """Generate the ring scenario folder ``out`` (atomically: all files or none)."""
    out = Path(out)
    population = spec.population()
    check_ring_capacity(population, spec.length_m, spec.lanes)

    def build(tmp: Path) -> None:
        files, netconvert = write_network(tmp, NAME, *_plain_xml(spec), NETCONVERT_ARGS)
        geometry = RingGeometry.from_net(tmp / files["net"])
        files["routes"], files["vehicles"] = f"{NAME}.rou.xml", f"{NAME}.vehicles.rou.xml"
        write_text(tmp / files["routes"], _routes_xml(spec, population))
        write_text(tmp / files["vehicles"], _vehicles_xml(spec, population, geometry))
        params = {"kind": "ring", **asdict(spec), "circumference_m": geometry.length_m}
        finish_scenario(tmp, NAME, files, ["routes", "vehicles"], step_length_s, params, ring_command(spec, out),
                        netconvert)

    return build_scenario(out, build)
