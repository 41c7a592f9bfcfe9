"""Episodic future thinking (character_rl/eft, docs/eft.md): D against hand-computed values and SUMO, the modes'
predictions, online inference on a recorded window, the protocol's files and its resumption."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import torch

from character_rl.eft import protocol as protocol_module
from character_rl.eft.agent import EftDriver, drive_episode
from character_rl.eft.config import EftConfig
from character_rl.eft.foresight import Ring, RingState, actions_of, foresee, kinematic_step, predicted_actions
from character_rl.eft.online import OnlineInference, WorldRules
from character_rl.eft.protocol import FILES, PROGRESS_LOG, ProtocolConfig, draw, group_sizes, run_protocol
from character_rl.eft.report import mean_interval, t_quantile
from character_rl.env import kernel
from character_rl.env.core import RingTraffic
from character_rl.env.layout import I_DP, I_DV, I_K, I_V, OBS_INDEX, CharacterSpace, policy_input
from character_rl.env.network import make_traffic
from character_rl.env.reward import RewardConfig
from character_rl.env.safety import SafetyConfig
from character_rl.inference.estimator import EstimatorConfig
from character_rl.rl.networks import Actor
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import policy_env_config
from tests.helpers import META, ROOT, load_script

RING = Ring(length_m=300.0, n_lanes=3, sensing_range_m=300.0, v_max_mps=10.0, dt_s=0.1, a_min_mps2=-1.0,
            a_max_mps2=1.0)
SPACE = CharacterSpace()


@pytest.fixture(scope="module")
def policy() -> Policy:
    return Policy.default()


@pytest.fixture(scope="module")
def core(policy: Policy) -> Iterator[RingTraffic]:
    """21 learning agents alone on the shipped ring (the protocol's world), one SUMO for the module."""
    env = replace(policy_env_config(policy, n_agents=21), background=())
    traffic = make_traffic(env)
    yield traffic
    traffic.close()


def _characters(seed: int, n: int = 21) -> np.ndarray:
    return SPACE.sample(np.random.default_rng(seed), n)


# ---- D and the prediction, by hand --------------------------------------------------------------------------
def test_kinematic_model_moves_with_the_new_speed_wraps_and_clips() -> None:
    state = RingState(np.array([299.8, 10.0, 50.0]), np.array([2, 0, 1]), np.array([2.0, 9.95, 0.05]),
                      np.full(3, 5.0))
    nxt = kinematic_step(state, np.array([1.0, 1.0, -1.0]), np.array([1, -1, 1]), RING)
    np.testing.assert_allclose(nxt.speed_mps, [2.1, 10.0, 0.0])  # v + a dt, clipped to [0, v_max]
    np.testing.assert_allclose(nxt.position_m, [0.01, 11.0, 50.0], atol=1e-12)  # x + v' dt, wrapped at 300 m
    assert nxt.lane.tolist() == [2, 0, 2]  # lane + a^d, clipped to the road


def _fixed_actor(x: np.ndarray) -> np.ndarray:
    """Accelerate fully above 3.5 m/s, else keep the speed; change left from lane 0, else keep the lane."""
    fast = x[:, OBS_INDEX["v"]] > 0.35
    outer = x[:, OBS_INDEX["k"]] < -0.5
    return np.stack([np.where(fast, 1.0, 0.0), np.where(outer, 1.0, 0.0)], axis=1)


def test_foresight_predicts_the_ego_observation_by_hand() -> None:
    # the ego (row 0, lane 1, 2 m/s), a leader 20 m ahead at 4 m/s, a car in lane 0 10 m behind at 3 m/s
    state = RingState(np.array([100.0, 120.0, 90.0]), np.array([1, 1, 0]), np.array([2.0, 4.0, 3.0]),
                      np.full(3, 5.0))
    obs = RING.observe(state)
    assumed = np.ones((1, 3, 3))
    one = foresee(state, obs, np.array([0]), assumed, np.full(3, 3.5), _fixed_actor, RING, SPACE, horizon=1)
    o = one.observation[0]
    # ego null: 100.2; leader a = +1: v 4.1, x 120.41; the third changes into lane 1 at 3 m/s: x 90.3
    assert o[I_V] == pytest.approx(2.0) and o[I_K] == 1
    assert o[I_DP.start + 1] == pytest.approx(120.41 - 100.2 - 5.0)  # same-lane leader gap
    assert o[I_DV.start + 1] == pytest.approx(4.1 - 2.0)
    assert o[I_DP.start + 4] == pytest.approx(100.2 - 90.3 - 5.0)  # same-lane follower gap, the newcomer
    assert o[I_DV.start + 4] == pytest.approx(1.0)
    assert np.isnan(one.proto[0, 0]).all()  # the ego takes the null action
    np.testing.assert_allclose(one.proto[0, 1:], [[1.0, 0.0], [0.0, 1.0]])
    two = foresee(state, obs, np.array([0]), assumed, np.full(3, 3.5), _fixed_actor, RING, SPACE, horizon=2)
    o = two.observation[0]  # the leader accelerates again (4.2 m/s, 120.83 m); the newcomer keeps lane 1 now
    assert o[I_DP.start + 1] == pytest.approx(120.83 - 100.4 - 5.0)
    assert o[I_DP.start + 4] == pytest.approx(100.4 - 90.6 - 5.0)
    with pytest.raises(ValueError, match=r"horizon: must be an integer >= 1"):
        foresee(state, obs, np.array([0]), assumed, np.full(3, 3.5), _fixed_actor, RING, SPACE, horizon=0)
    # through the safety layer the newcomer's change is refused: 5 m behind the ego, short of 2.5 m + the
    # Krauss secure gap 1 s x 3 m/s + (3^2 - 2^2) / (2 x 4.5) m; it stays the ego's right follower
    safe = replace(RING, safety=kernel.pack_constants(RewardConfig(), SafetyConfig(), dt_s=0.1, v_max_mps=10.0,
                                                      lane_change_W=1, n_lanes=3, sensing_range_m=300.0,
                                                      backstop_tolerance_mps2=0.05))
    o = foresee(state, obs, np.array([0]), assumed, np.full(3, 3.5), _fixed_actor, safe, SPACE).observation[0]
    assert o[I_DP.start + 5] == pytest.approx(100.2 - 90.3 - 5.0)  # right-lane follower
    assert o[I_DP.start + 4] == pytest.approx(300.0 - (120.41 - 100.2) - 5.0)  # the leader, round the ring


def test_a_vehicle_without_a_character_keeps_its_speed_and_lane() -> None:
    state = RingState(np.array([100.0, 120.0]), np.array([1, 1]), np.array([2.0, 4.0]), np.full(2, 5.0))
    unknown = np.full((1, 2, 3), np.nan)
    fs = foresee(state, RING.observe(state), np.array([0]), unknown, np.full(2, 3.5), _fixed_actor, RING, SPACE)
    assert np.isnan(fs.proto).all()
    assert fs.observation[0, I_DP.start + 1] == pytest.approx(120.4 - 100.2 - 5.0)


# ---- against SUMO -------------------------------------------------------------------------------------------
def test_d_is_sumos_next_state(policy: Policy) -> None:
    """Constant speed, no lane change: D's state is SUMO's next one, and so are the rebuilt observations; with
    the accelerations SUMO realised, too (it moves with the new speed: x' = x + v' dt)."""
    env = replace(policy_env_config(policy, n_agents=21), background=(), initial_speed_mps=3.0, backend="traci")
    traffic = make_traffic(env)  # beside the module's libsumo one
    try:
        driver = EftDriver(traffic, policy, ["none"] * 21)
        driver.reset(7, _characters(7), np.full(21, 3.5))
        for proto in (np.zeros((21, 2)), np.tile([0.6, 0.0], (21, 1))):
            ids, _, now = driver.state()
            result = traffic.step(proto)
            if not proto.any():
                assert (result.accel_applied == 0.0).sum() >= 18  # constant speed, but where the safety layer brakes
            accel = _by_vehicle(traffic, result.accel_realised, len(ids))
            predicted = kinematic_step(now, accel, np.zeros(len(ids), np.int64), driver.ring)
            _, obs_next, after = driver.state()
            np.testing.assert_allclose(predicted.speed_mps, after.speed_mps, atol=1e-9)
            np.testing.assert_allclose(predicted.position_m, after.position_m, atol=1e-6)
            assert (predicted.lane == after.lane).all()
            np.testing.assert_allclose(driver.ring.observe(predicted), obs_next, atol=1e-6)
    finally:
        traffic.close()


def _by_vehicle(core: RingTraffic, per_agent: np.ndarray, n: int) -> np.ndarray:
    """Agent values [n_agents] in the rows of the vehicle snapshot [n] (0 for SUMO's cars)."""
    out = np.zeros(n)
    out[core.agent_rows()] = per_agent
    return out


def test_oracle_predicts_the_neighbours_own_actor_outputs(core: RingTraffic, policy: Policy) -> None:
    driver = EftDriver(core, policy, ["oracle"] * 21)
    x = driver.reset(3, _characters(3), np.full(21, 3.5))
    for _ in range(30):
        x = core.next_inputs(driver.step(driver.act(x)))
    driver.act(x)
    assert driver.last is not None
    own = policy.act(x)  # every agent's actor output on its own observation, its own character
    rows = core.agent_rows()
    for e in range(21):
        others = np.arange(21) != e
        np.testing.assert_allclose(driver.last.proto[e, rows[others]], own[others], rtol=0, atol=1e-6)
        assert np.isnan(driver.last.proto[e, rows[e]]).all()


def test_fce_assumes_the_ego_character_for_everyone_and_modes_mix(core: RingTraffic, policy: Policy) -> None:
    modes = ["fce"] * 5 + ["oracle"] * 5 + ["none"] * 11
    driver = EftDriver(core, policy, modes)
    chars = _characters(4)
    x = driver.reset(4, chars, np.full(21, 3.5))
    proto = driver.act(x)
    assert driver.last is not None and driver.last.proto.shape[0] == 10  # the ten thinking agents' worlds
    np.testing.assert_allclose(proto[10:], policy.act(x)[10:], rtol=0, atol=1e-6)  # mode none: the plain policy
    ids, obs, _ = driver.state()
    rows = core.agent_rows()
    for e in range(5):
        as_ego = policy_input(driver.ring.scale(obs), chars[e], np.full(len(ids), 3.5), 10.0, SPACE)
        expected = policy.act(as_ego)
        others = np.setdiff1d(np.arange(len(ids)), rows[e])
        np.testing.assert_allclose(driver.last.proto[e, others], expected[others], rtol=0, atol=1e-6)
    truth = np.array([driver.truth[v] for v in ids])
    oracle = predicted_actions(obs, truth[None], np.full(len(ids), 3.5), policy.act, driver.ring, SPACE)[0]
    np.testing.assert_allclose(driver.last.proto[5, rows[:5]], oracle[rows[:5]], rtol=0, atol=1e-6)


def test_inferred_mode_estimates_the_seen_vehicles_online(core: RingTraffic, policy: Policy) -> None:
    config = EftConfig(window=60, every=60, warm_iterations=3,
                       estimator=EstimatorConfig(restarts=1, start_grid=2, iterations=30))
    driver = EftDriver(core, policy, ["inferred"] * 2 + ["none"] * 19, config)
    episode = drive_episode(driver, 5, _characters(5), np.full(21, 3.5), 120)
    online = driver.online
    assert online is not None and episode.steps == 120
    assert online.estimates and set(online.estimates) <= set(driver.truth)
    assert set(online.estimated_at.values()) == {120}  # cold at 60, warm-started at 120
    assert SPACE.contains(np.array(list(online.estimates.values()))).all()
    assert np.isfinite(episode.inferred_mae)


# ---- online inference on a recorded window ------------------------------------------------------------------
def _sensitive_policy(seed: int = 1) -> Policy:
    """A random [32, 32] actor whose first layer amplifies the observation (x 8) and c (x 4), as
    tests/test_estimator.py's random actor does (scaled gaps vary little over a 300 m range)."""
    actor = Actor((32, 32), generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        first = actor.mlp.layers(actor.mlp.flat.data)[0]
        first[:, :, 1:15] *= 8.0
        first[:, :, 15:18] *= 4.0
    return Policy(actor, SPACE, {"test": True})


def _record_window(online: OnlineInference, policy: Policy, truth: np.ndarray, steps: int, seed: int) -> list[float]:
    """Drive nine cars on the ring for ``steps`` with D and the actor at their true characters, the observer
    recording; neighbour slots are drawn afresh every step (as tests/test_estimator.py's observations: a window
    that identifies c), every 40th step nobody is seen and the speeds are drawn anew (no pair spans the jump).
    Returns the largest error of the estimates after each update."""
    n, rng = len(truth), np.random.default_rng(seed)
    state = RingState(np.linspace(0.0, 300.0, n, endpoint=False), np.arange(n) % 3, rng.uniform(1.0, 6.0, n),
                      np.full(n, 5.0))
    ids, errors = [f"car{i}" for i in range(n)], []
    for t in range(steps):
        obs = RING.observe(state)
        road = obs[:, I_DP] > 0  # a missing lane's slots stay walls (gap 0)
        obs[:, I_DP] = np.where(road, np.where(rng.random((n, 6)) < 0.2, 300.0, rng.uniform(0.0, 25.0, (n, 6))), 0.0)
        obs[:, I_DV] = np.where(road, rng.uniform(-2.0, 2.0, (n, 6)), 0.0)
        if t % 40 == 39:
            online.record([], obs[:0])
            state = RingState(state.position_m, state.lane, rng.uniform(0.5, 9.5, n), state.length_m)
            continue
        online.record(ids, obs)
        if online.due:
            online.update()
            errors.append(float(np.abs(online.characters(ids) - truth).max()))
        proto = predicted_actions(obs, truth[None], np.full(n, 3.5), policy.act, RING, SPACE)[0]
        state = kinematic_step(state, *actions_of(proto, RING), RING)
    return errors


def test_inferred_characters_converge_to_the_truth_on_a_recorded_window() -> None:
    """Noise-free (no safety layer, as META records): every estimate within 0.1 of the truth (tests/
    test_estimator.py's tolerance, 5 % of C's width), the first one cold, the later ones warm-started; and a
    warm start from estimates 0.3 off comes back within it."""
    policy = _sensitive_policy()
    truth = np.array([[0.3, 1.6, 0.8], [1.5, 0.4, 1.2], [1.0, 1.0, 0.2], [1.8, 1.7, 1.5], [0.5, 0.6, 1.9],
                      [1.2, 0.2, 0.6], [0.2, 1.2, 1.4], [1.6, 1.4, 0.3], [0.8, 0.5, 1.0]])
    ids = [f"car{i}" for i in range(len(truth))]
    online = OnlineInference(policy, META, EftConfig(window=300, every=100, warm_iterations=40))
    online.reset(ids, truth, np.full(len(ids), 3.5), 3.5)
    online.see(ids)
    errors = _record_window(online, policy, truth, 310, seed=2)
    assert len(errors) == 3 and max(errors) < 0.1, errors
    online.estimates = {v: np.clip(c + 0.3 * np.sign(1.0 - c), 0.0, 2.0) for v, c in online.estimates.items()}
    assert online.update() == ids
    assert np.abs(online.characters(ids) - truth).max() < 0.1


def test_the_observer_follows_vehicles_that_come_and_go() -> None:
    """Lane changes as the world reads them between two lanes (not the lane index's difference), SUMO's holds and
    route lane changes as the world's rules say, a SUMO car dropped when it leaves (its column taken by the next
    newcomer, with nothing of it left), an agent kept between its trips, no pair across them."""
    def between(before: str, after: str) -> int:  # the edge "x" continues lane 1 of "e" as its lane 0
        return 0 if after.startswith("x") else int(after[-1]) - int(before[-1])

    online = OnlineInference(_sensitive_policy(), META, EftConfig(window=50), lane_change_between=between)
    online.reset(["a"], np.array([[0.5, 1.0, 1.5]]), np.array([3.0]), 3.5)
    obs = np.zeros((2, 14))
    obs[:, I_V], obs[:, I_K] = 2.0, 1.0
    moved = obs.copy()
    moved[:, I_K] = 0.0
    online.record(["a", "f1"], obs, ["e_1", "e_1"], np.array([1, 0]))
    online.record(["a", "f1"], moved, ["x_0", "e_0"], np.array([1, 0]),
                  WorldRules(["a"], np.array([[True, False]]), np.array([True]), np.array([False])))
    online.record(["a"], moved[:1], ["x_0"], np.array([1]))  # f1 has left: dropped
    assert online.tracked == ["a"]
    online.record(["f2"], obs[:1], ["e_1"], np.array([0]))  # a's trip has ended, f2 takes f1's column
    assert online.tracked == ["a", "f2"]
    online.record(["a", "f2"], obs, ["e_1", "e_1"], np.array([2, 0]))  # a's next trip, straight away
    online.record(["a", "f2"], obs, ["e_1", "e_1"], np.array([2, 0]),
                  WorldRules(["a"], np.zeros((1, 2), bool), np.array([False]), np.array([True])))
    frame = online.frame().set_index(["vehicle_id", "step"])
    assert sorted(frame.index) == [("a", 0), ("a", 1), ("a", 4), ("f2", 3), ("f2", 4)]  # none from trip 1 to 2
    assert frame.loc[("a", 0), "lane_change_observed"] == 0  # "e_1" -> "x_0": along the road, no change
    assert frame.loc[("a", 0), "accel_held"] and frame.loc[("a", 0), "lane_closed_right"]
    assert frame.loc[("a", 4), "lane_by_world"] and not frame.loc[("f2", 4), "lane_by_world"]
    assert np.isnan(frame.loc[("f2", 3), "c1"]) and frame.loc[("f2", 3), "v_target_mps"] == 3.5
    assert frame.loc[("a", 4), "c3"] == 1.5 and frame.loc[("a", 4), "v_target_mps"] == 3.0
    with pytest.raises(ValueError, match=r"^lanes: "):
        online.record(["a"], obs[:1])


# ---- the protocol -------------------------------------------------------------------------------------------
def test_groups_are_as_equal_as_the_count_allows_and_draws_are_paired() -> None:
    assert group_sizes(21, 4).tolist() == [6, 5, 5, 5] and group_sizes(21, 1).tolist() == [21]
    config = ProtocolConfig()
    chars, seed = draw(config, SPACE, 4, 2)
    assert len(np.unique(chars, axis=0)) == 4 and (chars[:6] == chars[0]).all()
    again, same_seed = draw(config, SPACE, 4, 2)
    assert (again == chars).all() and same_seed == seed
    assert not (draw(config, SPACE, 4, 3)[0] == chars).all()
    with pytest.raises(ValueError, match=r"eft.groups: distinct integers in 1..21"):
        ProtocolConfig(groups=(0, 2))
    with pytest.raises(ValueError, match=r"eft.modes: each must be one of none, oracle, inferred, fce; got 'eft'"):
        ProtocolConfig(modes=("none", "eft"))
    with pytest.raises(ValueError, match=r"eft.window: must be an integer in \[50, 3000\]"):
        EftConfig(window=10)


def test_student_t_interval() -> None:
    assert t_quantile(0.975, 9) == pytest.approx(2.2622, abs=1e-4)
    assert t_quantile(0.975, 1) == pytest.approx(12.7062, abs=1e-3)
    mean, low, high = mean_interval(np.array([1.0, 2.0, 3.0]))
    assert mean == 2.0 and high - mean == pytest.approx(4.3027 / np.sqrt(3), abs=1e-3) and low < mean


def test_the_protocol_writes_its_files_and_resumes_after_an_interrupt(
        policy: Policy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    config = ProtocolConfig(groups=(1, 2), runs=2, modes=("none", "oracle", "fce"), steps=100)
    env = replace(policy_env_config(policy), backend="traci")  # the module's engine holds libsumo
    straight = run_protocol(policy, env, config, tmp_path / "straight", progress=False)
    assert {p.name for p in straight.files.values()} == set(FILES.values()) and all(
        p.is_file() for p in straight.files.values())
    assert len(straight.runs) == 12 and (straight.runs["steps"] == 100).all()
    n1 = straight.runs[straight.runs["groups"] == 1].pivot(index="run", columns="mode", values="reward_per_agent")
    np.testing.assert_array_equal(n1["fce"], n1["oracle"])  # one group: everyone is like me, truly
    assert "| 1 |" in straight.text and "2899" in straight.text and "Paired difference" in straight.text
    calls = {"n": 0}
    real = protocol_module.drive_episode

    def interrupted(*args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(protocol_module, "drive_episode", interrupted)
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        run_protocol(policy, env, config, out, progress=False)
    assert len((out / PROGRESS_LOG).read_text().splitlines()) == 1 + 3  # fingerprint + three episodes
    calls["n"] = 10  # no more interrupts
    resumed = run_protocol(policy, env, config, out, progress=False)
    assert calls["n"] == 10 + 9 and not (out / PROGRESS_LOG).exists()
    columns = [c for c in straight.runs.columns if c != "wall_s"]
    pd.testing.assert_frame_equal(resumed.runs[columns], straight.runs[columns])


def test_the_benchmark_judges_the_protocol_and_refuses_bad_input(monkeypatch: pytest.MonkeyPatch,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    bench = load_script(ROOT / "benchmarks" / "eft_step.py")
    assert bench.protocol_seconds({"none": 1.0})["none"] == pytest.approx(50 * 3000 * 1e-3)
    assert bench.verdict({"none": 600.0, "inferred": 3000.0}, 2000.0)[-1].endswith(": met")
    # 9000 s: 1800 s too many; the 3000 s of estimates must fit into 1200 s
    assert bench.verdict({"none": 1000.0, "inferred": 8000.0}, 3000.0)[-1].endswith("must shrink 2.5x (window x "
                                                                                   "warm_iterations / every, or the "
                                                                                   "cold budget)")
    assert "NOT judged" in bench.verdict({"none": 1.0}, None)[-1]
    for argv, message in ((["--steps", "5000"], "--steps: must be in [1, 3000], got 5000"),
                          (["--horizons", "2"], "--horizons: must include 1 (the protocol's horizon), got [2]")):
        monkeypatch.setattr("sys.argv", ["eft_step.py", *argv])
        with pytest.raises(SystemExit) as exit_:
            bench.main()
        assert exit_.value.code == 2 and capsys.readouterr().err == f"error: {message} (see eft_step.py --help)\n"
