"""The environments on real SUMO: peer API suites, the safety layer, bad input, a real RL client."""

from __future__ import annotations

import importlib.util
import json
import pickle
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

import character_rl  # noqa: F401  (registers character_rl/Roundabout-v0)
from character_rl.env import EnvConfig, RoundaboutEnv, RoundaboutParallelEnv
from character_rl.env.core import RingTraffic
from character_rl.env.layout import OBS_NAMES
from character_rl.env.parallel_env import step_info, step_infos
from character_rl.env.safety import SafetyConfig, lane_change_feasible
from character_rl.env.step_result import StepResult
from character_rl.scenario.population import BackgroundGroup
from character_rl.sim.vtype import VehicleType


@pytest.mark.filterwarnings("ignore:reset options")
def test_pettingzoo_parallel_api_suite_passes() -> None:
    env = RoundaboutParallelEnv(episode_steps=200)
    try:
        parallel_api_test(env, num_cycles=300)
    finally:
        env.close()


def test_pettingzoo_seed_suite_passes() -> None:
    # Two envs live at once: libsumo allows one simulation per process, so these use TraCI.
    parallel_seed_test(lambda: RoundaboutParallelEnv(episode_steps=100, backend="traci"), num_cycles=150)


def test_gymnasium_env_checker_passes() -> None:
    env = RoundaboutEnv(episode_steps=100)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_gymnasium_make_finds_the_registered_env_and_it_truncates_at_episode_steps() -> None:
    """The registered id builds the env with its kwargs: 7 steps, truncated on the 7th, none after."""
    env = gymnasium.make("character_rl/Roundabout-v0", episode_steps=7)
    try:
        obs, _ = env.reset(seed=0)
        assert obs.shape == (18,)
        ends = []
        for _ in range(7):
            obs, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
            ends.append((terminated, truncated))
        assert obs.shape == (18,)
        assert ends == [(False, False)] * 6 + [(False, True)]
        with pytest.raises(RuntimeError, match="after the episode ended"):
            env.step(np.zeros(2, dtype=np.float32))
    finally:
        env.close()


def test_info_carries_physical_observation_and_interventions() -> None:
    env = RoundaboutParallelEnv(episode_steps=5)
    try:
        obs, infos = env.reset(seed=1, options={"characters": {"agent_3": [0.5, 1.0, 1.5]},
                                                "target_velocity": {"agent_3": 4.0}})
        assert np.allclose(obs["agent_3"][14:17], [-0.5, 0.0, 0.5])
        assert obs["agent_3"][17] == pytest.approx(0.4)
        actions = {a: np.zeros(2, dtype=np.float32) for a in env.agents}
        _, rewards, _, _, infos = env.step(actions)
        info = infos["agent_3"]
        assert set(info["obs_physical"]) == set(OBS_NAMES)
        assert set(info["reward_terms"]) == {"R1", "R2", "R3", "r_fail"}
        assert set(info["lane_change"]) == {"requested", "executed", "refused"}
        assert "accel_realised" in info and "safety_interventions" in info
        terms = info["reward_terms"]
        expected = 0.5 * terms["R1"] + terms["R2"] + 1.5 * terms["R3"] + terms["r_fail"]
        assert rewards["agent_3"] == pytest.approx(expected)
    finally:
        env.close()


def _random_drive(config: EnvConfig, steps: int, seed: int = 0) -> dict[str, float]:
    core = RingTraffic(config)
    rng = np.random.default_rng(seed)
    try:
        core.reset(seed, config.character_space.sample(rng, config.n_agents), np.full(config.n_agents, 3.5))
        totals = {"agent_steps": 0, "crashed": 0, "refused": 0, "refused_with_r_fail": 0, "close": 0,
                  "backstop_accel": 0, "approved": 0, "overridden": 0}
        for _ in range(steps):
            n = int(core.alive.sum())
            if n == 0:
                break
            r = core.step(rng.uniform(-1, 1, size=(n, 2)))
            totals["agent_steps"] += n
            totals["crashed"] += int(r.crashed.sum())
            asked_refused = r.lane_refused & (r.lane_requested != 0)
            totals["refused"] += int(asked_refused.sum())
            totals["refused_with_r_fail"] += int(np.sum(asked_refused & (r.terms[:, 3] == config.reward.r_fail)))
            totals["close"] += int(np.sum(np.abs(r.accel_realised - r.accel_applied) <= 0.05))
            totals["backstop_accel"] += int(r.backstop_accel.sum())
            totals["approved"] += int(np.sum((r.lane_requested != 0) & ~r.lane_refused))
            totals["overridden"] += int(r.backstop_lane.sum())
        return totals
    finally:
        core.close()


def test_safety_layer_on_random_agents_never_crash_and_sumo_rarely_intervenes() -> None:
    t = _random_drive(EnvConfig(), steps=3000)
    assert t["agent_steps"] == 21 * 3000
    assert t["crashed"] == 0
    assert t["refused"] > 0 and t["refused_with_r_fail"] == t["refused"]
    # SUMO's backstop with both on (runners/safety_counts.py, 3 seeds x 3000 steps: 35 of 189,000 agent-steps):
    # it changed the applied acceleration on 10 of these 63,000 agent-steps; the bound is 0.05 %
    assert t["close"] == t["agent_steps"] - t["backstop_accel"]
    assert t["backstop_accel"] / t["agent_steps"] <= 0.0005
    # and did not execute 28 of the 11,031 lane changes the layer approved (0.25 %; before the merge rule 450 of
    # 14,941, 3.0 %, most of them a second agent changing into the same lane); the bound is SPEC §6's 0.5 %
    assert t["approved"] > 10_000 and t["overridden"] / t["approved"] < 0.005


def test_safety_layer_off_collisions_happen_and_end_those_agents() -> None:
    t = _random_drive(EnvConfig(safety=SafetyConfig(enabled=False)), steps=1500)
    assert t["crashed"] > 0


def _collisions_without_sumos_checks(layer: bool, steps: int) -> int:
    """Collisions of 21 random agents (seed 0, every agent may ask for a lane change every step) with SUMO's own
    checks off (speed mode 0, lane-change mode 0): what stops them is the safety layer alone."""
    core = RingTraffic(EnvConfig(safety=SafetyConfig(enabled=layer), sumo_checks=False))
    rng = np.random.default_rng(0)
    collisions = 0
    try:
        core.reset(0, core.config.character_space.sample(rng, 21), np.full(21, 3.5))
        vehicle = core.sim.api.vehicle  # type: ignore[union-attr]
        assert (vehicle.getSpeedMode("agent_0"), vehicle.getLaneChangeMode("agent_0")) == (0, 0)
        for _ in range(steps):
            n = int(core.alive.sum())
            if n == 0:
                break
            r = core.step(rng.uniform(-1, 1, size=(n, 2)))
            assert not r.backstop_accel.any() and not r.backstop_lane.any()  # nothing of SUMO's acts on the agents
            collisions += int(r.crashed.sum())
        return collisions
    finally:
        core.close()


def test_the_safety_layer_alone_keeps_random_agents_apart() -> None:
    """The layer apart from SUMO: with SUMO's checks off, 21 random agents do not collide in 3000 steps with the
    layer; without it they collide within 300. Two agents changing into one lane in the same step are what the
    merge rule is for (env/merges.py): without it, seed 0 had 9 such collisions in 1500 steps."""
    assert _collisions_without_sumos_checks(True, 3000) == 0
    assert _collisions_without_sumos_checks(False, 300) > 0


def test_an_approved_change_the_merge_rule_refuses_earns_r_fail_and_keeps_the_lane() -> None:
    """Random agents: the changes the merge rule refuses are reported as refused, earn r_fail, keep the lane,
    and merge_blocked reports each of them on its side."""
    config = EnvConfig()
    core = RingTraffic(config)
    rng = np.random.default_rng(1)
    seen = 0
    try:
        core.reset(1, config.character_space.sample(rng, config.n_agents), np.full(config.n_agents, 3.5))
        for _ in range(400):
            obs = core.observations()[0]
            r = core.step(rng.uniform(-1, 1, size=(int(core.alive.sum()), 2)))
            side = (r.lane_requested > 0).astype(int)
            by_merge = r.merge_blocked[np.arange(len(side)), side] & (r.lane_requested != 0)
            feasible = lane_change_feasible(obs, r.lane_requested, core.n_lanes, config.safety,
                                            sensing_range_m=core.sensing_range_m)
            merged_out = by_merge & feasible  # approved on the agent's own observation, refused by the rule
            seen += int(merged_out.sum())
            assert r.lane_refused[by_merge].all() and (r.lane_executed[by_merge] == 0).all()
            assert (r.terms[by_merge, 3] == config.reward.r_fail).all()
    finally:
        core.close()
    assert seen > 10


def _floor_it_or_brake(agents: list[str]) -> dict[str, np.ndarray]:
    """Full throttle for the even-numbered agents, full braking for the odd ones; no lane changes."""
    return {a: np.array([1.0 if int(a.rsplit("_", 1)[1]) % 2 == 0 else -1.0, 0.0]) for a in agents}


def test_safety_layer_off_a_crashed_agent_terminates_with_the_crash_penalty_and_leaves_the_env() -> None:
    """With no safety layer, accelerating agents rear-end braking ones (seed 0: within ~3 s of sim)."""
    env = RoundaboutParallelEnv(EnvConfig(safety=SafetyConfig(enabled=False)), episode_steps=300)
    try:
        # c = 0: an agent's reward is the last term alone, r_fail * failed + crash_penalty * crashed
        env.reset(seed=0, options={"characters": dict.fromkeys(env.possible_agents, (0.0, 0.0, 0.0))})
        crashed: list[str] = []
        for _ in range(300):
            before = list(env.agents)
            _, rewards, terminations, truncations, infos = env.step(_floor_it_or_brake(before))
            crashed = [a for a in before if terminations[a]]
            if crashed:
                break
        assert crashed, "no collision in 300 steps (30 s) with the safety layer off"
        survivors = [a for a in before if a not in crashed]
        for a in crashed:
            assert infos[a]["crashed"] and not truncations[a]
            # the crash penalty: RewardConfig.crash_penalty = -10 (SPEC §5), no lane change asked for
            assert infos[a]["reward_terms"]["r_fail"] == -10.0
            assert rewards[a] == -10.0
        assert all(rewards[a] == 0.0 and not terminations[a] for a in survivors)
        assert env.agents == survivors and len(survivors) == 21 - len(crashed)
        assert not set(crashed) & set(env.core.sim.api.vehicle.getIDList())  # type: ignore[union-attr]
        with pytest.raises(ValueError, match="unknown or finished agent"):
            env.step({**_floor_it_or_brake(survivors), crashed[0]: np.zeros(2)})
        obs, rewards, terminations, truncations, _ = env.step(_floor_it_or_brake(survivors))
        assert list(obs) == list(rewards) == list(terminations) == list(truncations) == survivors
        assert not set(crashed) & set(env.agents)
    finally:
        env.close()


def test_bad_actions_and_options_give_clear_errors() -> None:
    env = RoundaboutParallelEnv(episode_steps=5)
    try:
        env.reset(seed=0)
        good = {a: np.zeros(2) for a in env.agents}
        with pytest.raises(ValueError, match="expected shape"):
            env.step({**good, "agent_0": np.zeros(3)})
        with pytest.raises(ValueError, match="NaN or inf"):
            env.step({**good, "agent_0": np.array([np.nan, 0.0])})
        with pytest.raises(ValueError, match="NaN or inf"):
            env.step({**good, "agent_0": np.array([np.inf, 0.0])})
        with pytest.raises(ValueError, match="unknown or finished agent"):
            env.step({**good, "agent_99": np.zeros(2)})
        with pytest.raises(ValueError, match="outside C"):
            env.reset(seed=0, options={"characters": {"agent_0": [3.0, 0.0, 0.0]}})
        with pytest.raises(ValueError, match="unknown agent id"):
            env.reset(seed=0, options={"characters": {"car_7": [1.0, 1.0, 1.0]}})
        env.reset(seed=0)
        with pytest.warns(UserWarning, match="clipped"):
            _, _, _, _, infos = env.step({**good, "agent_0": np.array([2.0, 0.0])})
        assert "clipped" in infos["agent_0"]["warning"]
    finally:
        env.close()


def test_human_render_without_display_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    env = RoundaboutParallelEnv(render_mode="human", episode_steps=5)
    with pytest.raises(RuntimeError, match="needs a display"):
        env.reset(seed=0)


def test_stable_baselines3_td3_trains_on_the_gymnasium_env() -> None:
    sb3 = pytest.importorskip("stable_baselines3")
    env = RoundaboutEnv(episode_steps=100)
    try:
        model = sb3.TD3("MlpPolicy", env, learning_starts=100, batch_size=64, seed=0,
                        policy_kwargs={"net_arch": [32, 32]}, verbose=0)
        model.learn(total_timesteps=300)
        assert model.num_timesteps == 300
        buffer = model.replay_buffer
        # three episodes of exactly T = 100 steps, each ended by the time limit (truncated), none terminated
        assert buffer.dones[:300].sum() == buffer.timeouts[:300].sum() == 3
        assert np.flatnonzero(buffer.timeouts[:300, 0]).tolist() == [99, 199, 299]
        assert np.ptp(buffer.rewards[:300]) > 0  # rewards that vary with the driving
        action, _ = model.predict(env.reset(seed=1)[0], deterministic=True)
        assert action.shape == (2,)
    finally:
        env.close()


def test_episodes_truncate_at_exactly_t_steps_and_the_gym_reward_is_the_characters() -> None:
    env = RoundaboutParallelEnv(episode_steps=5)
    try:
        env.reset(seed=0)
        for t in range(1, 6):
            actions = {a: np.zeros(2, dtype=np.float32) for a in env.agents}
            _, _, terminations, truncations, _ = env.step(actions)
            assert len(truncations) == 21 and all(truncations.values()) == (t == 5) and not any(terminations.values())
        assert env.agents == []
    finally:
        env.close()
    ego = RoundaboutEnv(episode_steps=5)
    try:
        _, info = ego.reset(seed=0, options={"character": [1.5, 0.5, 1.0]})
        assert info["character"] == [1.5, 0.5, 1.0]
        c = np.array([1.5, 0.5, 1.0])
        ends = []
        for _ in range(5):
            _, reward, terminated, truncated, info = ego.step(np.array([0.5, 0.9], dtype=np.float32))
            terms = info["reward_terms"]
            assert reward == pytest.approx(c @ [terms["R1"], terms["R2"], terms["R3"]] + terms["r_fail"])
            ends.append((terminated, truncated))
        assert ends == [(False, False)] * 4 + [(False, True)]
    finally:
        ego.close()


def _two_agent_result(clipped: bool = False) -> StepResult:
    """A hand-made step of two agents: agent row 0 asked left, was refused and capped; row 1 kept its lane."""
    accel_commanded, v_command, accel_applied = [0.5, -1.0], [3.0, 2.0], [0.25, -1.0]
    lane_requested, lane_change = [1, 0], [0, 0]
    accel_capped, lane_refused = [True, False], [True, False]
    obs_phys = np.arange(28.0).reshape(2, 14)
    terms, reward, accel_realised = [[1.0, -0.5, 0.0, -0.1], [0.5, 0.0, 0.0, 0.0]], [0.4, 0.5], [0.2, -1.0]
    crashed, backstop_accel, backstop_lane = [False, False], [False, False], [False, False]
    return StepResult(
        np.zeros((2, 18), dtype=np.float32), 0, int(clipped),
        np.array([accel_commanded, v_command, accel_applied]), np.array([lane_requested, lane_change, [-1, -1]]),
        np.array([accel_capped, lane_refused, [clipped, False]]),
        np.column_stack([obs_phys, terms, reward, accel_realised]), np.array([0, 0]),
        np.array([crashed, backstop_accel, backstop_lane]),
    )


def test_step_infos_read_write_and_compare_as_the_plain_dicts() -> None:
    result = _two_agent_result()
    infos = step_infos(result, ["a", "b"])
    info = infos["a"]
    assert info == step_info(result, 0) and dict(infos["b"]) == step_info(result, 1)
    assert info["obs_physical"]["k"] == 13.0 and infos["b"]["obs_physical"]["v"] == 14.0
    assert info["lane_change"] == {"requested": 1, "executed": 0, "refused": True}
    assert info["safety_interventions"]["lane_refused"] and info["safety_interventions"]["accel_capped"]
    assert not infos["b"]["safety_interventions"]["lane_refused"]
    assert info["reward_terms"] == {"R1": 1.0, "R2": -0.5, "R3": 0.0, "r_fail": -0.1}
    assert "warning" not in info and len(info) == 8
    info["episode"] = {"r": 1.0}  # wrappers write into infos
    plain = pickle.loads(pickle.dumps(info))
    assert type(plain) is dict and plain["episode"] == {"r": 1.0} and plain == dict(info)
    assert json.loads(json.dumps(dict(info)))["accel_realised"] == 0.2


def test_step_infos_warn_and_mark_clipped_actions() -> None:
    with pytest.warns(UserWarning, match="clipped"):
        infos = step_infos(_two_agent_result(clipped=True), ["a", "b"])
    assert "clipped" in infos["a"]["warning"] and "warning" not in infos["b"]


def test_policy_inputs_of_the_agents_use_their_character_and_target_velocity() -> None:
    """Columns 14:17 are c scaled from C = [0, 2]^3 to [-1, 1], 17 is v* / 10 m/s; 0:14 follow SUMO's state."""
    core = RingTraffic(EnvConfig(n_agents=6))
    try:
        chars = np.array([[0.0, 0.5, 1.0], [1.0, 1.0, 1.0], [2.0, 1.5, 0.5],
                          [0.2, 1.8, 2.0], [0.0, 0.0, 0.0], [2.0, 2.0, 2.0]])
        v_target = np.array([3.0, 3.5, 4.0, 5.0, 2.0, 10.0])
        c_scaled = [[-1.0, -0.5, 0.0], [0.0, 0.0, 0.0], [1.0, 0.5, -0.5],  # 2 (c - 0) / (2 - 0) - 1 = c - 1
                    [-0.8, 0.8, 1.0], [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
        v_ratio = [0.3, 0.35, 0.4, 0.5, 0.2, 1.0]
        core.reset(0, chars, v_target)
        x = core.policy_inputs(core.observations()[1])
        np.testing.assert_allclose(x[:, 14:17], c_scaled, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(x[:, 17], v_ratio, rtol=1e-6)
        for _ in range(20):  # the step hands back the next inputs, with the same c and v*
            result = core.step(np.tile([1.0, 0.0], (6, 1)))
        np.testing.assert_allclose(result.inputs[:, 14:17], c_scaled, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(result.inputs[:, 17], v_ratio, rtol=1e-6)
        # the observation part, against SUMO's own view: speed, lane, and the same-lane leader's gap and speed
        vehicle = core.sim.api.vehicle  # type: ignore[union-attr]
        speed = np.array([vehicle.getSpeed(a) for a in core.agent_ids])
        lane = np.array([vehicle.getLaneIndex(a) for a in core.agent_ids])
        leaders = [vehicle.getLeader(a, core.sensing_range_m) for a in core.agent_ids]
        assert all(leader for leader, _ in leaders), leaders  # seed 0 puts no agent alone in its lane
        # getLeader's distance leaves out the ego's minGap (2.5 m, the safety layer's)
        gap = np.array([dist + 2.5 for _, dist in leaders])
        dv = np.array([vehicle.getSpeed(leader) for leader, _ in leaders]) - speed
        phys, scaled = core.observations()
        np.testing.assert_allclose(phys[:, [0, 2, 8, 13]], np.column_stack([speed, dv, gap, lane]), atol=1e-6)
        expected = np.column_stack([speed / 10.0, dv / 10.0, gap / core.sensing_range_m, lane - 1.0])
        np.testing.assert_allclose(scaled[:, [0, 2, 8, 13]], expected, atol=1e-6)
        np.testing.assert_allclose(result.inputs[:, [0, 2, 8, 13]], expected, atol=1e-6)
    finally:
        core.close()


def _drive(config: EnvConfig, steps: int) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """(policy inputs, true scaled observations, rewards) of ``steps`` steps of one lane change and then zeros."""
    core = RingTraffic(config)
    try:
        core.reset(3, np.full((4, 3), 1.0), np.full(4, 3.5))
        inputs, truth, rewards = [core.policy_inputs(core.observations()[1])], [core.observations()[1]], []
        for t in range(steps):
            r = core.step(np.tile([0.5, 0.8 if t == 0 else 0.0], (4, 1)))
            inputs.append(r.inputs.copy())
            truth.append(core.scale(r.obs_phys))
            rewards.append(r.reward.copy())
        return inputs, truth, rewards
    finally:
        core.close()


def test_sensor_noise_touches_the_agents_inputs_only() -> None:
    clean = _drive(EnvConfig(n_agents=4), 40)
    noisy = _drive(EnvConfig(n_agents=4, observation_noise_std=0.05), 40)
    again = _drive(EnvConfig(n_agents=4, observation_noise_std=0.05), 40)
    for a, b in zip(noisy[0], again[0], strict=True):  # the same seed, the same noise
        np.testing.assert_array_equal(a, b)
    for x, x_clean, truth in zip(noisy[0], clean[0], clean[1], strict=True):
        np.testing.assert_array_equal(x[:, 13], truth[:, 13])  # the lane index is exact
        np.testing.assert_array_equal(x[:, 14:], x_clean[:, 14:])  # c and v* are not observations
        assert np.all(np.abs(x[:, :14]) <= 1.0)
    error = np.concatenate([x[:, :13] - truth[:, :13] for x, truth in zip(noisy[0], clean[1], strict=True)])
    unclipped = np.abs(np.concatenate([t[:, :13] for t in clean[1]])) < 0.8
    assert abs(error[unclipped].std() - 0.05) < 0.005 and abs(error[unclipped].mean()) < 0.005
    for r, r_clean in zip(noisy[2], clean[2], strict=True):  # the actions act on the true states: same rewards
        np.testing.assert_array_equal(r, r_clean)
    with pytest.raises(ValueError, match="observation_noise_std"):
        EnvConfig(observation_noise_std=-0.1)


def test_benchmark_replay_drives_the_same_trajectories_as_the_env(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = importlib.util.spec_from_file_location("env_step", Path(__file__).parents[1] / "benchmarks" / "env_step.py")
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "env_step", bench)  # its dataclasses look their module up there
    spec.loader.exec_module(bench)
    env = RoundaboutParallelEnv()
    try:
        log = bench.CommandLog()
        _, logged_final = bench.run_env(env, 60, seed=0, log=log)
        _, env_final = bench.run_env(env, 60, seed=0)
        _, raw_final = bench.run_raw(env, log, read=False)
    finally:
        env.close()
    assert len(log.speeds) == 60 and any(movers for movers, _ in log.lane_changes)
    assert len(env_final[0]) == 21 and bench.same_states(env_final, raw_final)
    assert bench.same_states(env_final, logged_final)


def test_ring_traffic_on_libsumo_polls_the_states_a_subscription_would_give() -> None:
    core = RingTraffic(EnvConfig(n_agents=5, background=(BackgroundGroup(3),)))
    try:
        core.reset(0, np.ones((5, 3)), np.full(5, 3.5))
        assert len(core.sim.read_vehicles()) == 0  # nothing subscribed: SUMO builds no results each step
        for vid in core.sim.poll_vehicles().ids:
            core.sim.subscribe(vid)
        core.step(np.zeros((5, 2)))
        polled, subscribed = core.sim.poll_vehicles(), core.sim.read_vehicles()
    finally:
        core.close()
    assert polled.ids == subscribed.ids == sorted(polled.ids) and len(polled) == 8
    assert polled.edge == subscribed.edge
    for column in ("lane_position_m", "lane_index", "speed_mps"):
        got, expected = getattr(polled, column), getattr(subscribed, column)
        assert got.dtype == expected.dtype and np.array_equal(got, expected), column


def test_reset_names_characters_or_target_velocities_of_the_wrong_shape_or_sign() -> None:
    core = RingTraffic(EnvConfig(n_agents=3))
    try:
        with pytest.raises(ValueError, match=r"characters: expected shape \(3, 3\)"):
            core.reset(0, np.ones((2, 3)), np.full(3, 3.5))
        with pytest.raises(ValueError, match="v_target: expected 3 speeds > 0"):
            core.reset(0, np.ones((3, 3)), np.array([3.5, 0.0, 3.5]))
        with pytest.raises(ValueError, match="v_target: expected 3 speeds > 0"):
            core.reset(0, np.ones((3, 3)), np.full(4, 3.5))
    finally:
        core.close()


def test_config_errors_name_the_sensing_range_initial_speed_and_a_speed_scale_unlike_the_rings() -> None:
    for bad in (0.0, -5.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="sensing_range_m: must be a finite distance > 0 m"):
            EnvConfig(sensing_range_m=bad)
    with pytest.raises(ValueError, match=r"initial_speed_mps: must be in \[0, v_max_mps = 10.0\], got -3"):
        EnvConfig(initial_speed_mps=-3.0)
    with pytest.raises(ValueError, match=r"v_max_mps: must be the speed limit of the scenario .* \(10 m/s"):
        RingTraffic(EnvConfig(n_agents=3, v_max_mps=15.0))


def test_sumos_backstop_for_the_agents_follows_the_safety_layers_parameters() -> None:
    safety = SafetyConfig(min_gap_m=4.0, decel_mps2=3.0, emergency_decel_mps2=7.0, reaction_time_s=1.5)
    core = RingTraffic(EnvConfig(n_agents=3, safety=safety))
    try:
        core.reset(0, np.ones((3, 3)), np.full(3, 3.5))
        vtype = core.sim.api.vehicletype  # type: ignore[union-attr]
        assert (vtype.getMinGap("agent"), vtype.getDecel("agent"), vtype.getEmergencyDecel("agent"),
                vtype.getTau("agent"), vtype.getMaxSpeed("agent")) == (4.0, 3.0, 7.0, 1.5, 10.0)
    finally:
        core.close()


def test_a_wide_safety_min_gap_spaces_the_agents_so_sumo_inserts_every_one() -> None:
    """Placement spaces agents by the vType SUMO drives them with (its min gap is the safety layer's)."""
    core = RingTraffic(EnvConfig(safety=SafetyConfig(min_gap_m=8.0)))
    try:
        assert core.population.agent_vtype.min_gap_m == 8.0
        for seed in range(5):
            core.reset(seed, np.ones((21, 3)), np.full(21, 3.5))
            assert len(core.observations()[0]) == 21
    finally:
        core.close()


@pytest.mark.parametrize(("vtype", "changes", "needle"), [
    (VehicleType("x", car_follow_model="EIDM"), {}, r"background\[0\].vtype.car_follow_model: .* got 'EIDM'"),
    (VehicleType("x", lane_change_model="SL2015"), {}, r"background\[0\].vtype.lane_change_model: .* 'SL2015'"),
    (VehicleType("background", max_speed_mps=2.0), {}, r"background\[0\].vtype.id: 'background' is the scenario's"),
    (VehicleType("x", max_speed_mps=2.0), {"initial_speed_mps": 3.0},
     r"initial_speed_mps: must be at most every background car's max_speed_mps \(background\[0\].vtype: 2\), got 3"),
])
def test_a_background_vtype_the_env_cannot_drive_is_named(vtype: VehicleType, changes: dict[str, float],
                                                          needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        EnvConfig(background=(BackgroundGroup(2, vtype),), **changes)  # type: ignore[arg-type]


def test_vtype_speed_factors_and_ids_are_checked() -> None:
    with pytest.raises(ValueError, match=r"vtype x: speed_factor must be a finite number > 0, got -1"):
        VehicleType("x", speed_factor=-1.0)
    with pytest.raises(ValueError, match=r"vtype x: speed_dev must be a finite number >= 0, got nan"):
        VehicleType("x", speed_dev=float("nan"))
    with pytest.raises(ValueError, match=r"background\[1\].vtype.id: 'x' names another vType already"):
        EnvConfig(background=(BackgroundGroup(1, VehicleType("x")), BackgroundGroup(1, VehicleType("x", sigma=0.5))))
