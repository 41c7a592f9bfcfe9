"""Route inputs (env/route.py): the distances along a route on hand arithmetic from the net file, the scaling on
hand values, and on a live roundabout run the env's route inputs (SUMO's routes) equal to those read from the path
each car was seen to drive; on the ring both are +1; sensor noise leaves them exact."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import sumolib

from character_rl.env import EnvConfig, RoundaboutParallelEnv
from character_rl.env.route import RouteMeter, path_route_inputs, scale_route_inputs
from character_rl.scenario import load
from character_rl.scenario.roundabout import RoundaboutScenario


@pytest.fixture(scope="module")
def scenario(roundabout: Path) -> RoundaboutScenario:
    loaded = load(str(roundabout))
    assert isinstance(loaded, RoundaboutScenario)
    return loaded


def test_the_distance_to_the_exit_adds_the_edges_and_the_junction_lanes_of_the_net_file(
        scenario: RoundaboutScenario) -> None:
    net = sumolib.net.readNet(str(scenario.net), withInternal=True)
    route = scenario.route(0, 2)  # in at arm 0, out at arm 2
    meter = RouteMeter(scenario.graph)
    from_end, from_start = meter.to_exit(scenario.graph.edges(list(route)))
    expected, total = [], 0.0
    for a, b in zip(route[-2::-1], route[:0:-1], strict=True):  # from the last junction back to the first edge
        via = min(sum(net.getLane(lane).getLength() for lane in _internal_chain(net, c))
                  for c in net.getEdge(a).getOutgoing()[net.getEdge(b)])
        total += via
        expected.append((total, total + net.getEdge(a).getLength()))
        total += net.getEdge(a).getLength()
    expected.reverse()
    np.testing.assert_allclose(from_end[:-1], [e for e, _ in expected], atol=1e-6)
    np.testing.assert_allclose(from_start[:-1], [s for _, s in expected], atol=1e-6)
    assert from_end[-1] == -np.inf and from_start[-1] == 0.0


def _internal_chain(net: sumolib.net.Net, connection: sumolib.net.connection.Connection) -> list[str]:
    """The internal lanes a connection drives through (its via lane and those after it)."""
    chain, lane = [], connection.getViaLaneID()
    while lane:
        chain.append(lane)
        outgoing = net.getLane(lane).getOutgoing()
        lane = outgoing[0].getViaLaneID() if outgoing and outgoing[0].getViaLaneID() else ""
        if not lane and outgoing and outgoing[0].getToLane().getEdge().getFunction() == "internal":
            lane = outgoing[0].getToLane().getID()
    return chain


def test_route_inputs_are_scaled_like_the_gaps_and_the_lane_flag_is_plus_or_minus_one() -> None:
    out = scale_route_inputs(np.array([0.0, 50.0, 100.0, 250.0]), np.array([True, False, True, False]), 100.0)
    np.testing.assert_allclose(out, [[-1.0, 1.0], [0.0, -1.0], [1.0, 1.0], [1.0, -1.0]])


def _drive(config: EnvConfig, steps: int, seed: int = 0) -> tuple[RoundaboutParallelEnv, list[dict]]:
    """Drive agents at random (accelerating on average) and keep every step's observations and lanes."""
    env = RoundaboutParallelEnv(config=config)
    obs, _ = env.reset(seed=seed)
    rng, seen = np.random.default_rng(seed), []
    for _ in range(steps):
        core = env.core
        seen.append({a: (o, int(core._lane_all[core._index[a]]), float(core._pos_all[core._index[a]]),
                         int(core.agent_trips()[int(a.split("_")[1])]))
                     for a, o in obs.items() if a in core._index})
        actions = {a: np.array([rng.uniform(0.0, 1.0), rng.uniform(-1.0, 1.0)], dtype=np.float32) for a in env.agents}
        obs, *_ = env.step(actions)
    return env, seen


def test_the_envs_route_inputs_equal_those_read_from_the_path_each_car_drove(roundabout: Path) -> None:
    config = EnvConfig(scenario=str(roundabout), n_agents=6, background=(), route_inputs=True, sensing_range_m=80.0)
    env, seen = _drive(config, 1500)
    try:
        assert env.observation_space("agent_0").shape == (20,)
        trips: dict[tuple[str, int], list[tuple[np.ndarray, int, float]]] = {}
        for step in seen:
            for agent, (o, lane, position, trip) in step.items():
                trips.setdefault((agent, trip), []).append((o, lane, position))
        complete = [key for key in trips if (key[0], key[1] + 1) in trips]  # seen to its end: a later trip began
        assert len(complete) >= 6
        rows = 0
        for key in complete:
            # the step that ends a trip draws the next one: its final observation is listed under the next trip
            steps = trips[key][1:] if key[1] > 1 else trips[key]
            observed = np.array([o[18:20] for o, _, _ in steps])
            lanes, positions = np.array([s[1] for s in steps]), np.array([s[2] for s in steps])
            expected = path_route_inputs(env.core.meter, lanes, positions, 80.0)
            np.testing.assert_allclose(observed, expected, atol=1e-6)
            rows += len(steps)
            assert observed[0, 0] > observed[-1, 0] == -1.0  # nearer the exit at the end, and on it
        assert rows > 3000
    finally:
        env.close()


def test_on_the_ring_both_route_inputs_are_plus_one_and_an_env_without_them_has_18() -> None:
    env = RoundaboutParallelEnv(config=EnvConfig(n_agents=4, episode_steps=20, route_inputs=True))
    try:
        obs, _ = env.reset(seed=1)
        obs, *_ = env.step({a: np.zeros(2, dtype=np.float32) for a in env.agents})
        assert all(o.shape == (20,) and (o[18:20] == 1.0).all() for o in obs.values())
    finally:
        env.close()
    plain = RoundaboutParallelEnv(config=EnvConfig(n_agents=4, episode_steps=20))
    try:
        assert plain.observation_space("agent_0").shape == (18,)
    finally:
        plain.close()


def test_sensor_noise_leaves_the_route_inputs_exact(roundabout: Path) -> None:
    base = EnvConfig(scenario=str(roundabout), n_agents=4, background=(), route_inputs=True)
    env, clean = _drive(base, 60)
    env.close()  # so that the next env has this process's libsumo (the recording reads the engine's state)
    env, noisy = _drive(EnvConfig(**{**base.__dict__, "observation_noise_std": 0.1}), 60)
    env.close()
    assert len(clean) == len(noisy)
    for a, b in zip(clean, noisy, strict=True):
        assert a.keys() == b.keys()
        for agent in a:
            assert (a[agent][0][18:20] == b[agent][0][18:20]).all()
            assert not np.array_equal(a[agent][0][:13], b[agent][0][:13])
