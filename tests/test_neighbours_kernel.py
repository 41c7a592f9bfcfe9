"""The compiled lane-graph neighbour search against the numpy reference, value for value: random scenes on a real
roundabout (internal junction lanes, merges, yielding links), on the shipped ring (paths that come round to their
start lane) and on a fork without internal lanes, with and without routes; and inside NetworkTraffic on SUMO."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from character_rl.env import neighbours, neighbours_kernel, network
from character_rl.env.layout import I_DP
from character_rl.scenario import load
from character_rl.scenario.files import read_scenario
from character_rl.scenario.lane_graph import LaneGraph, read_lane_graph
from character_rl.scenario.roundabout import RoundaboutScenario, RoundaboutSpec, build_roundabout
from character_rl.sim.binaries import run_netconvert

Scene = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # lane, position (m), speed (m/s), length (m)


@pytest.fixture(scope="module")
def roundabout(tmp_path_factory: pytest.TempPathFactory) -> RoundaboutScenario:
    """``character-rl scenario roundabout --lanes 2 --arms 4 --demand 300``."""
    folder = build_roundabout(RoundaboutSpec(lanes=2, arms=4, demand_vph=300.0), tmp_path_factory.mktemp("rb") / "rb")
    scenario = load(folder)
    assert isinstance(scenario, RoundaboutScenario)
    return scenario


@pytest.fixture(scope="module")
def ring(default_scenario: Path) -> LaneGraph:
    return read_lane_graph(default_scenario / read_scenario(default_scenario)["files"]["net"])


@pytest.fixture(scope="module")
def fork(tmp_path_factory: pytest.TempPathFactory) -> LaneGraph:
    """ab (2 lanes) splits into bc (2 lanes) and bd (1 lane), no internal lanes."""
    folder = tmp_path_factory.mktemp("fork")
    (folder / "f.nod.xml").write_text('<nodes><node id="a" x="0" y="0"/><node id="b" x="100" y="0"/>'
                                      '<node id="c" x="200" y="0"/><node id="d" x="200" y="100"/></nodes>')
    (folder / "f.edg.xml").write_text('<edges><edge id="ab" from="a" to="b" numLanes="2" speed="10"/>'
                                      '<edge id="bc" from="b" to="c" numLanes="2" speed="10"/>'
                                      '<edge id="bd" from="b" to="d" numLanes="1" speed="10"/></edges>')
    run_netconvert(["--node-files", "f.nod.xml", "--edge-files", "f.edg.xml", "--no-internal-links", "true",
                    "--no-turnarounds", "true", "--output-file", "f.net.xml"], folder)
    return read_lane_graph(folder / "f.net.xml")


def _scene(graph: LaneGraph, rng: np.random.Generator, n: int) -> Scene:
    """n vehicles on a few lanes (most lanes empty), a third on junction lanes where there are any, with the
    ties the search must break as the reference: cars alongside, at the same spot, at a lane's start and end,
    and long cars whose rear reaches back over several lanes."""
    internal = np.flatnonzero(graph.internal)
    lanes = rng.choice(graph.n_lanes, size=min(graph.n_lanes, int(rng.integers(1, 9))), replace=False)
    lane = rng.choice(lanes, n)
    if internal.size:
        on_junction = rng.random(n) < 0.3
        lane[on_junction] = rng.choice(internal, int(on_junction.sum()))
    end = graph.length_m[lane]
    position = rng.uniform(0.0, 1.0, n) * end
    position = np.where(rng.random(n) < 0.1, 0.0, np.where(rng.random(n) < 0.1, end, position))
    same = rng.random(n) < 0.15
    position[same] = np.minimum(position[0], end[same])  # alongside car 0, or at its spot
    near_start = rng.random(n) < 0.2
    position[near_start] = rng.uniform(0.0, 3.0, int(near_start.sum()))
    speed = np.where(rng.random(n) < 0.2, 0.0, rng.uniform(0.0, 10.0, n))
    return lane, np.minimum(position, end), speed, rng.choice([4.5, 5.0, 7.5, 16.0], n, p=[0.3, 0.4, 0.2, 0.1])


def _hints(graph: LaneGraph, routes: list[np.ndarray], rng: np.random.Generator, n: int) -> np.ndarray | None:
    """None, or [n, H] next route edges: suffixes of real routes, random edges, -1 holes, H from 0 past K."""
    if rng.random() < 0.25:
        return None
    width = int(rng.choice([0, 1, 3, 12]))
    hint = np.full((n, width), -1, dtype=np.int64)
    for row in range(n):
        route = routes[int(rng.integers(len(routes)))]
        ahead = route[int(rng.integers(len(route))) + 1 :][:width]
        hint[row, : len(ahead)] = ahead
    noise = rng.random(hint.shape)
    hint[noise < 0.1] = -1
    hint[noise > 0.95] = rng.integers(0, len(graph.edge_ids), int((noise > 0.95).sum()))
    return hint


def _assert_same(graph: LaneGraph, scene: Scene, sensing_m: float, route: np.ndarray | None) -> tuple[np.ndarray, ...]:
    expected = neighbours.lane_graph_neighbours(graph, *scene, sensing_m, route)
    got = neighbours_kernel.lane_graph_neighbours(graph, *scene, sensing_m, route)
    assert got[0].dtype == expected[0].dtype and got[1].dtype == expected[1].dtype
    assert np.array_equal(got[0], expected[0]) and np.array_equal(got[1], expected[1])
    return expected


def _rb_routes(scenario: RoundaboutScenario) -> list[np.ndarray]:
    arms = len(scenario.arms)
    return [scenario.graph.edges(list(scenario.route(a, b, laps))) for a in range(arms) for b in range(arms)
            for laps in (0, 1)]


@pytest.mark.parametrize("seed", range(80))
def test_random_roundabout_scenes_equal_the_reference(roundabout: RoundaboutScenario, seed: int) -> None:
    graph, rng = roundabout.graph, np.random.default_rng(seed)
    n = int(rng.integers(1, 70))
    scene = _scene(graph, rng, n)
    sensing_m = float(rng.choice([roundabout.circumference_m, rng.uniform(1.0, 250.0), 0.5]))
    _assert_same(graph, scene, sensing_m, _hints(graph, _rb_routes(roundabout), rng, n))


@pytest.mark.parametrize("seed", range(20))
def test_random_scenes_on_the_ring_and_a_fork_equal_the_reference(ring: LaneGraph, fork: LaneGraph, seed: int) -> None:
    rng = np.random.default_rng(1000 + seed)
    for graph in (ring, fork):
        n = int(rng.integers(1, 40))
        scene = _scene(graph, rng, n)
        routes = [np.arange(len(graph.edge_ids))[::-1], np.arange(len(graph.edge_ids))]
        _assert_same(graph, scene, float(rng.uniform(5.0, 400.0)), _hints(graph, routes, rng, n))


def test_cars_at_one_spot_of_a_ring_lead_and_never_follow_each_other(ring: LaneGraph) -> None:
    """With the whole ring in range, the paths behind come round to the start lane: a car at the very spot of
    the ego (its lane or the side lane) is its leader at gap 0, and no follower a lap back."""
    circumference = float(ring.length_m[ring.lane_index == 0].sum())
    lane = ring.lane_ids.index(next(i for i in ring.lane_ids if i.endswith("_0")))
    for pair in ([lane, lane], [lane, int(ring.left[lane])]):
        scene = (np.array(pair), np.full(2, 10.0), np.array([3.0, 4.0]), np.full(2, 5.0))
        _, who = _assert_same(ring, scene, circumference, None)
        slot = 1 if pair[1] == lane else 0  # same lane, or the left
        assert who[0, slot] == 1 and who[0, 3 + slot] == -1


def test_gaps_at_the_sensing_range_and_the_reach_boundary(roundabout: RoundaboutScenario) -> None:
    """A gap exactly at the range is seen, one a hair beyond it is open road; ranges whose reach (range plus the
    longest car) falls on a multiple of 10 m."""
    graph, rng = roundabout.graph, np.random.default_rng(7)
    scene = _scene(graph, rng, 40)
    gaps = _assert_same(graph, scene, 150.0, None)[0][:, I_DP]
    gap = float(gaps[(gaps > 1.0) & (gaps < 150.0)][0])
    for sensing_m in (gap, np.nextafter(gap, 0.0), np.nextafter(gap, np.inf), 30.0 - scene[3].max(), 1e-9):
        _assert_same(graph, scene, float(sensing_m), None)
    seen = neighbours_kernel.lane_graph_neighbours(graph, *scene, gap)[1]
    beyond = neighbours_kernel.lane_graph_neighbours(graph, *scene, float(np.nextafter(gap, 0.0)))[1]
    assert (seen >= 0).sum() > (beyond >= 0).sum()


def test_empty_roads_lone_cars_and_unknown_routes(roundabout: RoundaboutScenario) -> None:
    graph = roundabout.graph
    empty = np.zeros(0)
    obs, who = neighbours_kernel.lane_graph_neighbours(graph, np.zeros(0, dtype=np.int64), empty, empty, empty, 50.0)
    assert obs.shape == (0, 14) and who.shape == (0, 6)
    for lane in range(graph.n_lanes):  # one car on each lane in turn: walls and open road only
        scene = (np.array([lane]), np.array([1.0]), np.array([3.0]), np.array([5.0]))
        obs, who = _assert_same(graph, scene, 50.0, np.full((1, 4), -1))
        assert (who == -1).all()
    rng = np.random.default_rng(3)
    scene = _scene(graph, rng, 30)
    unknown = _assert_same(graph, scene, 100.0, np.full((30, 12), -1))
    assert all(np.array_equal(a, b) for a, b in zip(unknown, _assert_same(graph, scene, 100.0, None), strict=True))


def test_bad_inputs_raise_the_references_errors(roundabout: RoundaboutScenario) -> None:
    graph, one = roundabout.graph, np.ones(1)
    cases: list[tuple[np.ndarray, np.ndarray, float, np.ndarray | None]] = [
        (np.array([graph.n_lanes]), one, 50.0, None), (np.array([0]), np.ones(2), 50.0, None),
        (np.array([0]), one, 0.0, None), (np.array([0]), one, float("inf"), None),
        (np.array([0]), one, 50.0, np.zeros((2, 3), dtype=np.int64)), (np.array([0]), one, 1e5, None)]
    for lane, position, sensing_m, route in cases:
        messages = []
        for search in (neighbours.lane_graph_neighbours, neighbours_kernel.lane_graph_neighbours):
            with pytest.raises(ValueError) as error:
                search(graph, lane, position, one, one, sensing_m, route)
            messages.append(str(error.value))
        assert messages[0] == messages[1]


def test_network_traffic_observes_with_the_kernel_as_the_reference_would(roundabout: RoundaboutScenario,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """Every search of a short roundabout episode (SUMO's states, the env's route hints) checked against numpy."""
    from character_rl.env import EnvConfig

    calls = [0]
    compiled: Callable[..., tuple[np.ndarray, np.ndarray]] = neighbours_kernel.lane_graph_neighbours

    def both(*args: Any) -> tuple[np.ndarray, np.ndarray]:
        got, expected = compiled(*args), neighbours.lane_graph_neighbours(*args)
        assert all(np.array_equal(a, b) for a, b in zip(got, expected, strict=True))
        calls[0] += 1
        return got

    monkeypatch.setattr(network.neighbours_kernel, "lane_graph_neighbours", both)
    config = EnvConfig(scenario=str(roundabout.path), n_agents=8)
    core = network.make_traffic(config)
    rng = np.random.default_rng(0)
    try:
        core.reset(0, config.character_space.sample(rng, 8), np.full(8, 5.0))
        for _ in range(300):
            n = len(core.agent_ids_driving())
            core.step(np.column_stack([rng.uniform(0.0, 1.0, n), rng.uniform(-1.0, 1.0, n)]))
    finally:
        core.close()
    assert calls[0] == 301
