"""A true roundabout with approach arms: SUMO's `<roundabout>` element gives right of way to the ring.

Ring nodes sit on a circle of ``radius``; the circulating edges between them are arcs, driven
counter-clockwise. Each arm is a two-way road of ``arm_length`` from an outer node to its ring node.
Background flows (``demand`` vehicles/hour per arm, Poisson arrivals) enter on every arm and leave on
every other arm in equal shares.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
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
from character_rl.scenario.population import BACKGROUND_VTYPE
from character_rl.scenario.ring import MAX_LANES

MAX_ARMS = 8
LANE_WIDTH_M = 3.2
NAME = "roundabout"


@dataclass(frozen=True)
class RoundaboutSpec:
    """Lanes on the ring, ring radius (m), arm count and length (m), demand per arm (vehicles/hour); ``seed``:
    SUMO's random seed in the .sumocfg (the flows' random departures)."""

    lanes: int = 2
    radius_m: float = 30.0
    arms: int = 4
    arm_length_m: float = 150.0
    arm_lanes: int = 1
    demand_vph: float = 300.0
    speed_limit_mps: float = 10.0
    duration_s: float = 3600.0
    arc_points: int = 16
    seed: int = 0

    def __post_init__(self) -> None:
        check_range("lanes", self.lanes, 1, MAX_LANES, integer=True)
        check_range("arm_lanes", self.arm_lanes, 1, MAX_LANES, integer=True)
        check_positive("radius", self.radius_m)
        check_range("arms", self.arms, 0, MAX_ARMS, integer=True)
        check_positive("arm_length", self.arm_length_m)
        check_range("demand", self.demand_vph, 0, None)
        check_positive("speed_limit", self.speed_limit_mps)
        check_positive("duration", self.duration_s)
        min_radius = 2 * self.lanes * LANE_WIDTH_M
        if self.radius_m < min_radius:
            raise ValueError(
                f"radius: a {self.lanes}-lane roundabout needs a radius of at least {min_radius:g} m, "
                f"got {self.radius_m:g}"
            )

    @property
    def n_ring_nodes(self) -> int:
        return max(self.arms, 3)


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
    lines = ["<routes>", f"    {BACKGROUND_VTYPE.to_xml()}"]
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
           "--arms", str(spec.arms), "--arm-length", f"{spec.arm_length_m:g}", "--demand", f"{spec.demand_vph:g}",
           "--seed", str(spec.seed), "--out", str(out)]  # fmt: skip
    return build_command(cli, spec, {"lanes", "radius_m", "arms", "arm_length_m", "demand_vph", "seed"},
                         "build_roundabout", out)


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
