"""The neighbour search against SUMO's own queries on the learning agents' steps of a roundabout run (issue 27).

Drives ``--agents`` learning agents through :class:`~character_rl.env.network.NetworkTraffic` (random proto-actions,
the safety layer on, or the shipped policy) on a roundabout scenario (default: ``character-rl scenario roundabout
--lanes 2 --arms 4 --demand 300`` built in a temporary folder) for ``--steps`` steps at the env's sensing range, and
holds every observation the agents get, each of its six slots (left/same/right leader, then follower), against
SUMO's ``vehicle.getLeader`` / ``getFollower`` / ``getNeighbors`` (their gaps plus the minGap SUMO leaves out): a
slot agrees when both name the same neighbour with gaps within 0.1 m, or both nobody within the range (or both a
wall); an agent-step agrees when all six slots do. It prints the shares per agent-step and per slot, and the
disagreeing slots by category (see :func:`category`): "beyond SUMO's look-ahead" slots are where SUMO looks less
far than the sensing range (it does not look the same distance), so the share that agrees where both look the same
distance is printed too. Known issue: with these queries on, libsumo can crash (segfault in a later
``simulationStep``) on some runs in which the env takes cars off at their trip's end; the same runs without the
queries (``roundabout_check.py``) do not crash. Seed 0 runs through with both drivers.

Run: .venv/bin/python runners/neighbour_agreement.py [--scenario rb] [--agents 12] [--steps 3000] [--seed 0]
     [--driver random|policy] [--sensing-range M]
"""

from __future__ import annotations

import tempfile
import xml.etree.ElementTree as ET
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from character_rl.cli import Parser, count_arg
from character_rl.env.core import EnvConfig
from character_rl.env.layout import I_DP
from character_rl.env.network import NetworkTraffic
from character_rl.scenario.lane_graph import LaneGraph
from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout

SLOTS = ("left leader", "leader", "right leader", "left follower", "follower", "right follower")
LOOK_RANGE = ("beyond SUMO's leader look-ahead", "beyond getNeighbors' look-ahead",
              "beyond SUMO's follower look-back")  # SUMO does not look as far as the sensing range
OVERLAP = "overlap at a merge (SUMO's gap < 0)"  # SUMO's side lists hold an overlapping car with a gap < 0


@dataclass
class Agreement:
    """Counts over the agents' steps: agent-steps, agreeing ones, per slot, and the disagreements' categories."""

    agent_steps: int = 0
    agent_steps_agree: int = 0
    agent_steps_same_look: int = 0  # agree wherever both look the same distance (LOOK_RANGE slots left out)
    agent_steps_clamped: int = 0  # ... and reading SUMO's gap < 0 of the same neighbour as the gap 0 it is here
    slot_agree: np.ndarray = field(default_factory=lambda: np.zeros(6, dtype=np.int64))
    categories: Counter[str] = field(default_factory=Counter)


def minor_lanes(net: Path) -> set[str]:
    """Lanes before and inside the yielding (minor, state 'm') links: the roundabout's entries."""
    lanes = set()
    for conn in ET.parse(net).getroot().iter("connection"):
        if conn.get("state", "M").islower() and conn.get("via"):
            lanes.update((f"{conn.get('from')}_{conn.get('fromLane')}", str(conn.get("via"))))
    return lanes


def category(slot: int, ego_lane: str, ours: tuple[str, str, float] | None,
             sumo: tuple[str, str, float, float] | None, minor: set[str]) -> str:
    """Why ours (id, lane, gap) and SUMO's (id, lane, gap, the neighbour's lane position) differ, where a
    definition explains it, else 'unexplained'."""
    follower = slot >= 3
    if sumo is not None and sumo[2] < -0.1:
        return OVERLAP
    if follower and ours is not None and ours[1] in minor and ego_lane not in minor:
        return "follower behind a yield link (SUMO skips it)"
    if slot % 3 != 1 and sumo is not None and sumo[1] == ego_lane:
        return "lane change this step (SUMO's side lane lists lag)"
    if sumo is not None and sumo[3] < 5.0:
        return "partial occupation (SUMO's neighbour's rear is still on the path)"
    if any(n is not None and n[1].startswith(":") for n in (ours, sumo)) or ego_lane.startswith(":"):
        return "junction: foe or partial occupation of internal lanes"
    if sumo is None and ours is not None:
        return LOOK_RANGE[2] if follower else LOOK_RANGE[0] if slot == 1 else LOOK_RANGE[1]
    return "unexplained"


def compare(api: Any, graph: LaneGraph, minor: set[str], ids: list[str], rows: list[int], lanes: np.ndarray,
            obs: np.ndarray, who: np.ndarray, sensing_m: float, counts: Agreement) -> None:
    """Add the agents at ``rows`` of the snapshot ``ids`` (lanes, observations, neighbours) to ``counts``."""
    vehicle = api.vehicle
    for i in rows:
        v = ids[i]
        found: dict[int, tuple[str, float] | None] = {}
        leader, follower = vehicle.getLeader(v, sensing_m + 10.0), vehicle.getFollower(v, 3 * sensing_m)
        found[1] = (leader[0], leader[1] + vehicle.getMinGap(v)) if leader and leader[0] else None
        found[4] = (follower[0], follower[1] + vehicle.getMinGap(follower[0])) if follower and follower[0] else None
        for slot, mode in ((0, 2), (2, 3), (3, 0), (5, 1)):  # getNeighbors: bit 1 = right, bit 2 = leaders
            near = vehicle.getNeighbors(v, mode)
            j, dist = min(near, key=lambda n: n[1]) if near else ("", 0.0)
            found[slot] = (j, dist + vehicle.getMinGap(v if slot < 3 else j)) if j else None
        ego_lane = graph.lane_ids[lanes[i]]
        all_agree = same_look = clamped = True
        for slot in range(6):
            side = (graph.left, None, graph.right)[slot % 3]
            if side is not None and side[lanes[i]] < 0:  # a wall: SUMO has no lane there either
                kind = "agree" if found[slot] is None else "unexplained"
            else:
                hit = found[slot]
                sumo = None if hit is None or hit[1] > sensing_m else (
                    hit[0], vehicle.getLaneID(hit[0]), hit[1], vehicle.getLanePosition(hit[0]))
                j = int(who[i, slot])
                ours = None if j < 0 else (ids[j], graph.lane_ids[lanes[j]], float(obs[i, I_DP][slot]))
                same = (ours is None and sumo is None) or (
                    ours is not None and sumo is not None and ours[0] == sumo[0] and abs(ours[2] - sumo[2]) <= 0.1)
                kind = "agree" if same else category(slot, ego_lane, ours, sumo, minor)
                if kind == OVERLAP and not (ours is not None and sumo is not None and ours[0] == sumo[0]
                                            and ours[2] == 0.0):
                    clamped = False
            if kind == "agree":
                counts.slot_agree[slot] += 1
            else:
                all_agree = False
                same_look &= kind in LOOK_RANGE
                clamped &= kind in LOOK_RANGE or kind == OVERLAP
                counts.categories[f"{SLOTS[slot]}: {kind}"] += 1
        counts.agent_steps += 1
        counts.agent_steps_agree += all_agree
        counts.agent_steps_same_look += same_look
        counts.agent_steps_clamped += same_look or clamped


def measure(config: EnvConfig, steps: int, seed: int,
            act: Callable[[np.ndarray, np.random.Generator], np.ndarray]) -> Agreement:
    """Every observation the driving agents get in ``steps`` steps (and at the reset), held against SUMO's."""
    core = NetworkTraffic(config)
    rng = np.random.default_rng(seed)
    counts = Agreement()
    net = Path(config.scenario) / "roundabout.net.xml"
    minor = minor_lanes(net)
    observe = core._observe

    def observe_and_compare() -> bool:
        changed = observe()
        driving = core.alive & core.on_road
        rows = [core._index[a] for a, d in zip(core.agent_ids, driving.tolist(), strict=True)
                if d and a in core._index]
        compare(core.sim.api, core.graph, minor, core._vehicle_ids, rows, core._lane_all, core._obs_phys_all,
                core._neighbours_all, core.sensing_range_m, counts)
        return changed

    core._observe = observe_and_compare  # type: ignore[method-assign]
    try:
        core.reset(seed, config.character_space.sample(rng, config.n_agents), np.full(config.n_agents, 3.5))
        x = core.policy_inputs(core.observations()[1])
        for _ in range(steps):
            if not core.alive.any():
                break
            x = core.next_inputs(core.step(np.asarray(act(x, rng), dtype=np.float64)))
        return counts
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
            c = measure(config, args.steps, args.seed, act)
        except ValueError as exc:
            parser.error(str(exc))
    n = max(c.agent_steps, 1)
    print(f"{c.agent_steps:,} agent-steps ({args.driver}, seed {args.seed}): all six slots agree on "
          f"{100 * c.agent_steps_agree / n:.2f} %; where both look the same distance on "
          f"{100 * c.agent_steps_same_look / n:.2f} %, and reading SUMO's gaps < 0 (an overlapping car) as 0 on "
          f"{100 * c.agent_steps_clamped / n:.2f} %")
    print("per slot: " + ", ".join(f"{s} {100 * a / n:.2f} %" for s, a in zip(SLOTS, c.slot_agree.tolist(),
                                                                              strict=True)))
    total = 6 * n
    for kind, k in c.categories.most_common():
        print(f"  {kind}: {k} slots ({100 * k / total:.3f} % of slots, {100 * k / n:.3f} % of agent-steps)")


if __name__ == "__main__":
    main()
