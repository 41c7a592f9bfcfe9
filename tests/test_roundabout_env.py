"""The roundabout world on real SUMO: the typed scenario, trips that end at their exits, respawns, the peer suites.

The scenario is ``character-rl scenario roundabout --lanes 2 --arms 4 --demand 300``; the runs are short (a few
hundred steps) and use a 50 m sensing range, which keeps the lane-graph search cheap.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

from character_rl.env import EnvConfig, RoundaboutEnv, RoundaboutParallelEnv
from character_rl.env.network import NetworkTraffic, make_traffic
from character_rl.rl.collect import EpisodeRunner
from character_rl.scenario import load
from character_rl.scenario.roundabout import MAX_LAPS, RoundaboutScenario, RoundaboutSpec, build_roundabout

RANGE_M = 50.0


@pytest.fixture(scope="module")
def rb(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_roundabout(RoundaboutSpec(lanes=2, arms=4, demand_vph=300.0), tmp_path_factory.mktemp("rb") / "rb")


def _config(rb: Path, **fields: object) -> EnvConfig:
    return EnvConfig(scenario=str(rb), sensing_range_m=RANGE_M, **fields)  # type: ignore[arg-type]


def test_the_typed_scenario_has_arms_routes_and_one_clear_error_per_bad_input(rb: Path) -> None:
    scenario = load(rb)
    assert isinstance(scenario, RoundaboutScenario) and scenario.n_lanes == 2 and len(scenario.arms) == 4
    assert scenario.route(0, 2) == ("in0", "c0", "c1", "out2")
    assert scenario.route(1, 1) == ("in1", "c1", "c2", "c3", "c0", "out1")  # the same arm: one full circle
    assert len(scenario.route(0, 2, laps=1)) == 4 + 4
    scenario.check(_config(rb, n_agents=12))
    with pytest.raises(ValueError, match=r"^n_agents: .* hold at most 48 learning agents"):
        scenario.check(_config(rb, n_agents=60))
    with pytest.raises(ValueError, match=rf"^laps: must be an integer in 0..{MAX_LAPS}"):
        scenario.check(_config(rb, laps=MAX_LAPS + 1))
    with pytest.raises(ValueError, match=r"^laps: must be an integer >= 0"):
        _config(rb, laps=-1)
    with pytest.raises(ValueError, match=r"^v_max_mps: must be the speed limit"):
        scenario.check(_config(rb, v_max_mps=12.0))
    with pytest.raises(ValueError, match=r"^n_agents: "):
        make_traffic(_config(rb, n_agents=60))


def test_trips_end_at_their_exits_and_the_agents_start_new_ones(rb: Path) -> None:
    """Agents asking for full throttle (the safety layer and SUMO's yielding decide the rest) finish trips; a
    trip's end is no crash, the car leaves on its exit arm and the agent is back on the road a few steps later.
    Their random lane requests meet every lane rule, and every refusal earns r_fail."""
    config = _config(rb, n_agents=6)
    core = make_traffic(config)
    assert isinstance(core, NetworkTraffic)
    rng = np.random.default_rng(0)
    try:
        core.reset(0, config.character_space.sample(rng, 6), np.full(6, 3.5))
        x = core.policy_inputs(core.observations()[1])
        ends, off_road_steps, rules, reasons = 0, 0, set(), set()
        for _ in range(700):
            exits = {a: core.world.arms[int(e)].exit for a, e in zip(core.agent_ids, core._exit, strict=True)}
            driving = core.agent_ids_driving()
            assert len(x) == len(driving)
            proto = np.column_stack([np.ones(len(x)), rng.uniform(-1, 1, len(x))])
            r = core.step(proto)
            assert r.world is not None and not r.crashed.any()
            for i in np.flatnonzero(r.world["trip_ended"]):
                lane = core.graph.lane_ids[core._lane_all[core._index[driving[i]]]]
                assert lane.rsplit("_", 1)[0] == exits[driving[i]]  # on its own exit arm
                ends += 1
            refused = (r.lane_requested != 0) & r.lane_refused
            assert (r.terms[refused, 3] == config.reward.r_fail).all() and (r.terms[~refused, 3] == 0).all()
            rules |= set(r.world["refused_by"][refused].tolist())
            reasons |= set(r.world["limited_by"].tolist())
            x = core.next_inputs(r)
            off_road_steps += int((~core.on_road).sum())
        assert ends >= 6 and core.trips_ended == ends and core.trips_started == 6 + ends - int((~core.on_road).sum())
        assert off_road_steps <= 5 * ends  # back on the road within a few steps of each trip's end
        assert core.alive.all()
        assert rules == {1, 2, 3, 4}  # safety, no_lane, junction, route
        assert reasons & {1, 2}  # SUMO braked for the junction: its right of way or the turn's speed limit
    finally:
        core.close()


def test_the_collector_stores_a_trips_end_as_no_crash(rb: Path) -> None:
    runner = EpisodeRunner(_config(rb, n_agents=4, episode_steps=400), seed=0)
    try:
        full_throttle = lambda x: np.column_stack([np.ones(len(x)), np.zeros(len(x))])  # noqa: E731
        t = runner.run(full_throttle, 400)
        assert isinstance(runner.core, NetworkTraffic) and runner.core.trips_ended >= 1
        assert len(t) >= 4 * 400 - 20 and not t.terminated.any()
    finally:
        runner.close()


@pytest.mark.filterwarnings("ignore:reset options")
def test_pettingzoo_parallel_api_suite_passes_on_the_roundabout(rb: Path) -> None:
    env = RoundaboutParallelEnv(_config(rb, n_agents=4, episode_steps=300))
    try:
        parallel_api_test(env, num_cycles=300)
        _, infos = env.reset(seed=1)
        _, _, _, _, infos = env.step({a: np.array([1.0, 1.0]) for a in env.agents})
        info = infos["agent_0"]
        assert {"trip", "lane_refused_by", "lane_change_by_sumo", "accel_limited_by", "accel_realised"} <= set(info)
        assert info["lane_refused_by"] in (None, "safety", "no_lane", "junction", "route")
    finally:
        env.close()


def test_pettingzoo_seed_suite_passes_on_the_roundabout(rb: Path) -> None:
    parallel_seed_test(lambda: RoundaboutParallelEnv(_config(rb, n_agents=3, episode_steps=100, backend="traci")),
                       num_cycles=100)


def test_gymnasium_env_checker_passes_on_the_roundabout(rb: Path) -> None:
    env = RoundaboutEnv(_config(rb, n_agents=1, episode_steps=100))
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_a_step_after_which_the_road_is_empty_ends_every_agent(tmp_path: Path) -> None:
    """No flows and both agents gone from SUMO in one step: the step reports them crashed (taken off the road)
    instead of failing on the empty snapshot."""
    empty = build_roundabout(RoundaboutSpec(lanes=2, arms=4, demand_vph=0.0), tmp_path / "empty")
    core = make_traffic(_config(empty, n_agents=2))
    try:
        core.reset(0, np.ones((2, 3)), np.full(2, 3.5))
        sumo_step = core.sim.step

        def step_without_them() -> list[str]:  # both leave the road within SUMO's step
            for vid in core.agent_ids:
                core.sim.remove_vehicle(vid)
            return sumo_step()

        core.sim.step = step_without_them  # type: ignore[method-assign]
        result = core.step(np.zeros((2, 2)))
        assert result.crashed.all() and not core.alive.any()
    finally:
        core.close()
