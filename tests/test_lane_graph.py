"""The lane graph and the neighbour search on it: hand-computed cases, the ring's numbers, SUMO's own queries.

The live comparison drives a 2-lane, 4-arm roundabout with SUMO flows and holds every vehicle-step's six
neighbours against ``vehicle.getLeader`` / ``getFollower`` / ``getNeighbors`` (their gaps plus the minGap SUMO
leaves out). Where the two differ for a reason of definition, the case is classified (see ``_explained``).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from character_rl.env.config import EnvConfig
from character_rl.env.layout import I_DP, I_DV
from character_rl.env.neighbours import lane_graph_neighbours, lane_graph_observations
from character_rl.env.observation import ring_observations
from character_rl.scenario.files import read_scenario
from character_rl.scenario.lane_graph import LaneGraph, read_lane_graph
from character_rl.scenario.ring import RingGeometry
from character_rl.scenario.roundabout import RoundaboutSpec, build_roundabout
from character_rl.sim.binaries import run_netconvert, sumo_binary
from tests.helpers import ROOT, load_script

R = 50.0  # sensing range of the hand cases and the roundabout comparison, m
NODES = """<nodes>
    <node id="a" x="0" y="0"/> <node id="b" x="100" y="0"/> <node id="c" x="200" y="0"/>
    <node id="d" x="200" y="100"/>
</nodes>
"""
EDGES = """<edges>
    <edge id="ab" from="a" to="b" numLanes="2" speed="10"/>
    <edge id="bc" from="b" to="c" numLanes="2" speed="10"/>
    <edge id="bd" from="b" to="d" numLanes="1" speed="10"/>
</edges>
"""


@pytest.fixture(scope="module")
def fork(tmp_path_factory: pytest.TempPathFactory) -> LaneGraph:
    """A fork without internal lanes: ab (2 lanes) splits into bc (2 lanes) and bd (1 lane)."""
    folder = tmp_path_factory.mktemp("fork")
    (folder / "f.nod.xml").write_text(NODES)
    (folder / "f.edg.xml").write_text(EDGES)
    run_netconvert(["--node-files", "f.nod.xml", "--edge-files", "f.edg.xml", "--no-internal-links", "true",
                    "--no-turnarounds", "true", "--output-file", "f.net.xml"], folder)
    return read_lane_graph(folder / "f.net.xml")


@pytest.fixture(scope="module")
def roundabout(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_roundabout(RoundaboutSpec(lanes=2, arms=4, demand_vph=450.0, seed=3),
                            tmp_path_factory.mktemp("rb") / "rb")


def test_the_lane_graph_links_lanes_side_by_side_and_through_junctions(fork: LaneGraph, roundabout: Path) -> None:
    ab0, ab1, bc0, bd0 = fork.lanes(["ab_0", "ab_1", "bc_0", "bd_0"])
    assert (fork.left[ab0], fork.right[ab0], fork.left[ab1], fork.right[ab1]) == (ab1, -1, -1, ab0)
    assert bc0 in fork.successors(ab0) and ab0 in fork.predecessors(bc0)
    assert fork.left[bd0] == fork.right[bd0] == -1
    graph = read_lane_graph(roundabout / "roundabout.net.xml")
    c0 = graph.lane("c0_0")
    assert {graph.lane_ids[s] for s in graph.successors(c0)} == {":r1_1_0", ":r1_2_0"}
    assert [graph.lane_ids[s] for s in graph.successors(graph.lane(":r1_1_0"))] == ["out1_0"]
    assert graph.internal[graph.lane(":r1_2_1")] and not graph.internal[c0]
    assert graph.lane_ids[graph.left[c0]] == "c0_1" and graph.right[c0] == -1
    # the yielding links' internal lanes: the entries' (and nothing on a net without internal lanes)
    yielding = {graph.lane_ids[i] for i in np.flatnonzero(graph.yields)}
    net = roundabout / "roundabout.net.xml"
    assert yielding and yielding == {lane for lane in _minor_lanes(net) if lane.startswith(":")}
    assert not fork.yields.any()


def test_bad_nets_raise_one_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="file not found"):
        read_lane_graph(tmp_path / "missing.net.xml")
    (tmp_path / "x.net.xml").write_text("<routes/>")
    with pytest.raises(ValueError, match="not a SUMO network"):
        read_lane_graph(tmp_path / "x.net.xml")
    (tmp_path / "y.net.xml").write_text("not xml")
    with pytest.raises(ValueError, match="not a SUMO network"):
        read_lane_graph(tmp_path / "y.net.xml")


def test_hand_computed_gaps_walls_and_open_road(fork: LaneGraph) -> None:
    ab0, bc0 = fork.lanes(["ab_0", "bc_0"])
    end = fork.length_m[ab0]
    lane = np.array([ab0, ab0, bc0])
    pos = np.array([10.0, end - 10.0, 20.0])
    speed = np.array([5.0, 6.0, 8.0])
    obs, who = lane_graph_neighbours(fork, lane, pos, speed, np.full(3, 5.0), R)
    # car 1 follows car 0 by (end - 20) - 5 (beyond range: open road); car 2 leads car 1 by 10 + 20 - 5 = 25 m.
    assert obs[1, I_DP][1] == pytest.approx(25.0) and who[1, 1] == 2 and obs[1, I_DV][1] == pytest.approx(2.0)
    assert obs[2, I_DP][4] == pytest.approx(25.0) and who[2, 4] == 1 and obs[2, I_DV][4] == pytest.approx(-2.0)
    assert end - 25.0 > R and who[0, 1] == -1 and obs[0, I_DP][1] == R and obs[0, I_DV][1] == 0.0
    # the right of lane 0 is a wall; its left lane exists and is empty: open road
    assert obs[0, I_DP][2] == 0.0 and obs[0, I_DP][5] == 0.0 and obs[0, I_DP][0] == R and who[0, 0] == -1
    assert obs[0, 13] == 0


def test_the_route_picks_the_branch_ahead(fork: LaneGraph) -> None:
    ab1, bc1, bd0 = fork.lanes(["ab_1", "bc_1", "bd_0"])
    assert set(fork.successors(ab1)) == {bc1, bd0}  # netconvert forks the left lane
    end = fork.length_m[ab1]
    lane, pos = np.array([ab1, bc1, bd0]), np.array([end - 5.0, 20.0, 10.0])
    args = (fork, lane, pos, np.zeros(3), np.full(3, 5.0), R)
    assert lane_graph_neighbours(*args)[1][0, 1] == 2  # every branch: the nearest, on bd (5 + 10 - 5 = 10 m)
    to_bc = np.full((3, 1), -1)
    to_bc[0, 0] = fork.edge("bc")
    obs, who = lane_graph_neighbours(*args, route=to_bc)
    assert who[0, 1] == 1 and obs[0, I_DP][1] == pytest.approx(20.0)
    # left of the left lane: a wall; car 0 follows the bc car 20 m back, and the bd car 10 m back whatever its
    # route (SUMO's getFollower looks back over every branch, whatever the follower's route)
    assert obs[0, I_DP][0] == 0.0 and who[0, 0] == -1 and who[1, 4] == 0 and obs[1, I_DP][4] == pytest.approx(20.0)
    assert who[2, 4] == 0 and obs[2, I_DP][4] == pytest.approx(10.0) and lane_graph_neighbours(*args)[1][2, 4] == 0
    # a car just turned onto bd whose rear is still on ab_1 leads car 0 on its way to bc (by its rear, as in SUMO)
    pos = np.array([end - 5.0, 20.0, 2.0])
    obs, who = lane_graph_neighbours(fork, lane, pos, np.zeros(3), np.full(3, 5.0), R, route=to_bc)
    assert who[0, 1] == 2 and obs[0, I_DP][1] == pytest.approx(5.0 + 2.0 - 5.0)


def test_the_ring_gives_todays_numbers_on_sumo_states(default_scenario: Path) -> None:
    import libsumo

    files = read_scenario(default_scenario)["files"]
    net = default_scenario / files["net"]
    graph, geometry = read_lane_graph(net), RingGeometry.from_net(net)
    routes = f"{default_scenario / files['routes']},{default_scenario / files['vehicles']}"
    libsumo.start([sumo_binary("sumo"), "-n", str(net), "-r", routes, "--step-length", "0.1", "--no-step-log",
                   "--no-warnings", "--seed", "0"])
    try:
        compared = 0
        for step in range(300):
            libsumo.simulationStep()
            ids = libsumo.vehicle.getIDList()
            if step % 10 or not ids:
                continue
            lane_id = [libsumo.vehicle.getLaneID(v) for v in ids]
            pos = np.array([libsumo.vehicle.getLanePosition(v) for v in ids])
            speed = np.array([libsumo.vehicle.getSpeed(v) for v in ids])
            length = np.array([libsumo.vehicle.getLength(v) for v in ids])
            lanes = graph.lanes(lane_id)
            for sensing in (geometry.length_m, 40.0):
                ours = lane_graph_observations(graph, lanes, pos, speed, length, sensing)
                edge = [graph.edge_ids[e] for e in graph.lane_edge[lanes]]
                ring = ring_observations(geometry.ring_position(edge, pos), graph.lane_index[lanes], speed, length,
                                         geometry.length_m, geometry.n_lanes, sensing)
                np.testing.assert_allclose(ours, ring, rtol=0.0, atol=1e-9)
                compared += len(ids)
        assert compared > 500
    finally:
        libsumo.close()


def _minor_lanes(net: Path) -> set[str]:
    """The roundabout's entry lanes, as the agreement runner finds them (one definition for both)."""
    return set(load_script(ROOT / "runners" / "neighbour_agreement.py").minor_lanes(net))


def _explained(slot: int, ego_lane: str, ours: tuple[str, str, float] | None,
               sumo: tuple[str, str, float, float] | None, minor: set[str]) -> str:
    """Why ours and SUMO's differ, where a definition explains it (else 'unexplained'); ``sumo``'s last
    number: how far its neighbour's front is into its lane (m)."""
    follower = slot >= 3
    if sumo is not None and sumo[2] < -0.1:
        return "overlap at a merge (SUMO's gap < 0)"
    if follower and ours is not None and ours[1] in minor and ego_lane not in minor:
        return "follower behind a yield link (SUMO skips it)"
    if slot % 3 != 1 and sumo is not None and sumo[1] == ego_lane:
        return "lane change this step (SUMO's side lane lists lag)"
    if sumo is not None and sumo[3] < 5.0:
        return "partial occupation (SUMO's neighbour's rear is still on the path)"
    if any(n is not None and n[1].startswith(":") for n in (ours, sumo)) or ego_lane.startswith(":"):
        return "junction: foe or partial occupation of internal lanes"
    if follower and sumo is None:
        return "beyond SUMO's follower look-back (upstream lanes' brake distance)"
    if slot != 1 and sumo is None:
        return "beyond getNeighbors' look-ahead"
    return "unexplained"


def test_the_roundabout_search_matches_sumo(roundabout: Path) -> None:
    import libsumo

    net = roundabout / "roundabout.net.xml"
    graph, minor = read_lane_graph(net), _minor_lanes(net)
    libsumo.start([sumo_binary("sumo"), "-n", str(net), "-r", str(roundabout / "roundabout.rou.xml"),
                   "--step-length", "0.1", "--no-step-log", "--no-warnings", "--seed", "3"])
    counts: Counter[str] = Counter()
    try:
        for _ in range(300):  # the arms fill
            libsumo.simulationStep()
        for _ in range(1200):
            libsumo.simulationStep()
            _compare_step(libsumo, graph, minor, counts)
    finally:
        libsumo.close()
    total = sum(counts.values())
    agree = counts["agree"]
    explained = sum(n for k, n in counts.items() if k not in ("agree", "unexplained"))
    print(f"\n{total} neighbour slots: {agree / total:.2%} agree, {counts['unexplained'] / total:.2%} unexplained;",
          dict(counts))
    assert total > 20000
    assert agree / total >= 0.95 and counts["unexplained"] / total <= 0.002 and agree + explained <= total


def _compare_step(api: object, graph: LaneGraph, minor: set[str], counts: Counter[str]) -> None:
    vehicle = api.vehicle  # type: ignore[attr-defined]
    ids = vehicle.getIDList()
    if not ids:
        return
    lane_id = [vehicle.getLaneID(v) for v in ids]
    lanes = graph.lanes(lane_id)
    pos = np.array([vehicle.getLanePosition(v) for v in ids])
    speed = np.array([vehicle.getSpeed(v) for v in ids])
    length = np.array([vehicle.getLength(v) for v in ids])
    min_gap = {v: vehicle.getMinGap(v) for v in ids}
    route = np.full((len(ids), 8), -1)
    for i, v in enumerate(ids):
        upcoming = vehicle.getRoute(v)[vehicle.getRouteIndex(v) + 1 :][:8]
        route[i, : len(upcoming)] = graph.edges(list(upcoming))
    obs, who = lane_graph_neighbours(graph, lanes, pos, speed, length, R, route)
    for i, v in enumerate(ids):
        found: dict[int, tuple[str, float] | None] = {}
        leader, follower = vehicle.getLeader(v, R + 10.0), vehicle.getFollower(v, 3 * R)
        found[1] = (leader[0], leader[1] + min_gap[v]) if leader and leader[0] else None
        found[4] = (follower[0], follower[1] + min_gap[follower[0]]) if follower and follower[0] else None
        # getNeighbors' mode: bit 1 = right (else left), bit 2 = leaders (else followers)
        for slot, mode in ((0, 2), (2, 3), (3, 0), (5, 1)):
            near = vehicle.getNeighbors(v, mode)
            j, dist = min(near, key=lambda n: n[1]) if near else ("", 0.0)
            found[slot] = (j, dist + (min_gap[v] if slot < 3 else min_gap[j])) if j else None
        for slot in range(6):
            side = (graph.left, None, graph.right)[slot % 3]
            if side is not None and side[lanes[i]] < 0:  # a wall: SUMO has no lane there either
                counts["agree" if found[slot] is None else "unexplained"] += 1
                continue
            sumo_hit = found[slot]
            sumo = None if sumo_hit is None or sumo_hit[1] > R else (
                sumo_hit[0], vehicle.getLaneID(sumo_hit[0]), sumo_hit[1], vehicle.getLanePosition(sumo_hit[0]))
            j = who[i, slot]
            ours = None if j < 0 else (ids[j], lane_id[j], float(obs[i, I_DP][slot]))
            same = (ours is None and sumo is None) or (
                ours is not None and sumo is not None and ours[0] == sumo[0] and abs(ours[2] - sumo[2]) <= 0.1)
            counts["agree" if same else _explained(slot, lane_id[i], ours, sumo, minor)] += 1


def test_the_agents_neighbours_equal_sumos_reference_on_a_live_roundabout(tmp_path: Path) -> None:
    """The acceptance run's setup (2-lane, 4-arm roundabout, 300 veh/h per arm, 12 agents, the env's sensing range),
    short: agents accelerating with random lane requests reach the ring and its junctions within a few hundred
    steps. Every agent-step is held against SUMO's reference of ``runners/neighbour_agreement.py`` (SUMO's
    queries, looked on beyond where they stop looking): at least 99 % agree in all six slots, and every slot that
    does not falls in a named category."""
    runner = load_script(ROOT / "runners" / "neighbour_agreement.py")
    scenario = build_roundabout(RoundaboutSpec(lanes=2, arms=4, demand_vph=300.0), tmp_path / "rb")

    def act(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.stack([np.ones(len(x)), rng.uniform(-1.0, 1.0, len(x))], axis=1)

    counts, *_ = runner.measure(EnvConfig(scenario=str(scenario), n_agents=12), 400, 0, act)
    assert counts.agent_steps > 4500
    assert counts.agent_steps_agree >= 0.99 * counts.agent_steps
    assert not [k for k in counts.categories if k.endswith("unexplained")], dict(counts.categories)
    # SUMO's own answers decide most agreeing agent-steps; the look beyond them the rest
    assert 0 < counts.agent_steps_beyond < 0.5 * counts.agent_steps_agree
