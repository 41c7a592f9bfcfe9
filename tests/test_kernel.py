"""The compiled step kernels against the numpy reference (observation, action, safety, reward): on random
rings, and inside RingTraffic.step on real SUMO traffic."""

from __future__ import annotations

import numpy as np
import pytest

from character_rl.env import kernel
from character_rl.env.action import acceleration_from_proto, post_process
from character_rl.env.config import EnvConfig
from character_rl.env.core import BACKSTOP_TOLERANCE_MPS2, RingTraffic
from character_rl.env.layout import I_K, I_V
from character_rl.env.merges import resolve_merges
from character_rl.env.observation import ring_neighbours, ring_observations, scale_observation
from character_rl.env.reward import RewardConfig, reward_terms
from character_rl.env.safety import SafetyConfig, apply_safety
from character_rl.scenario.population import BackgroundGroup

V_MAX, DT, TOLERANCE = EnvConfig().v_max_mps, EnvConfig().step_length_s, BACKSTOP_TOLERANCE_MPS2
SAFETY = {"on": SafetyConfig(), "off": SafetyConfig(enabled=False),
          "tight": SafetyConfig(reaction_time_s=0.5, min_gap_m=1.0, lead_gap_min_m=4.0, lane_change_headway_s=2.0)}


def _random_ring(rng: np.random.Generator, n: int, ring_m: float, n_lanes: int) -> tuple[np.ndarray, ...]:
    """(position m, lane, speed m/s, length m) of n vehicles, with ties: cars alongside, exact multiples of L."""
    position = rng.uniform(-0.5 * ring_m, 1.5 * ring_m, n)
    position[rng.random(n) < 0.15] = ring_m * rng.integers(-1, 3)
    alongside = rng.random(n) < 0.2
    position[alongside] = position[0]
    speed = np.where(rng.random(n) < 0.2, 0.0, rng.uniform(0.0, V_MAX, n))
    return position, rng.integers(0, n_lanes, n), speed, rng.choice([4.5, 5.0, 7.5], n)


def _ring_case(seed: int) -> tuple[tuple[np.ndarray, ...], float, int, float]:
    rng = np.random.default_rng(seed)
    n_lanes = int(rng.integers(1, 5))
    ring_m = float(rng.uniform(40.0, 400.0))
    sensing_m = float(rng.choice([ring_m, rng.uniform(5.0, ring_m)]))
    return _random_ring(rng, int(rng.integers(1, 30)), ring_m, n_lanes), ring_m, n_lanes, sensing_m


def _constants(safety: SafetyConfig, n_lanes: int, sensing_m: float, reward: RewardConfig | None = None
               ) -> np.ndarray:
    return kernel.pack_constants(reward or RewardConfig(), safety, dt_s=DT, v_max_mps=V_MAX, lane_change_W=1,
                                 n_lanes=n_lanes, sensing_range_m=sensing_m, backstop_tolerance_mps2=TOLERANCE)


@pytest.mark.parametrize("seed", range(60))
def test_ring_observations_equal_the_reference_bit_for_bit(seed: int) -> None:
    ring, ring_m, n_lanes, sensing_m = _ring_case(seed)
    expected, who = ring_neighbours(*ring, ring_m, n_lanes, sensing_m)
    got, got_who = kernel.ring_observations(*ring, ring_m, n_lanes, sensing_m)
    assert np.array_equal(got, expected)
    assert np.array_equal(got_who, who)


def test_ring_observations_of_an_empty_road_have_no_rows() -> None:
    empty = np.zeros(0)
    obs, who = kernel.ring_observations(empty, np.zeros(0, dtype=np.int64), empty, empty, 100.0, 2, 50.0)
    assert obs.shape == (0, 14) and who.shape == (0, 6)


@pytest.mark.parametrize("seed", range(20))
def test_lane_observations_place_vehicles_by_lane_code_as_ring_position_does(seed: int) -> None:
    (position, lane, speed, length), ring_m, n_lanes, sensing_m = _ring_case(seed)
    offsets = np.array([0.0, ring_m / 3, 2 * ring_m / 3])  # three edges, n_lanes lanes each, code 0 = no lane
    code_offset = np.concatenate([[np.nan], np.repeat(offsets, n_lanes)])
    code_lane = np.concatenate([[-1], np.tile(np.arange(n_lanes), 3)])
    p = np.mod(position, ring_m)
    edge = np.minimum(p // (ring_m / 3), 2).astype(np.int64)
    code, lane_pos = 1 + edge * n_lanes + lane, p - offsets[edge]
    got = kernel.lane_observations(code, lane_pos, speed, length, code_offset, code_lane, ring_m, n_lanes, sensing_m)
    expected = ring_neighbours(np.mod(offsets[edge] + lane_pos, ring_m), lane, speed, length, ring_m, n_lanes,
                               sensing_m)
    assert all(np.array_equal(a, b) for a, b in zip(got, expected, strict=True))


def _reference_command(obs: np.ndarray, proto: np.ndarray, safety: SafetyConfig, n_lanes: int, sensing_m: float,
                       merge: tuple[np.ndarray, np.ndarray, float] | None = None) -> tuple[np.ndarray, ...]:
    """What RingTraffic.step computed with the numpy functions before SUMO, in kernel.command's order; with
    ``merge`` (ring positions m, lengths m, ring length m) the merge rule too."""
    reward = RewardConfig()
    clipped = (np.abs(proto) > 1.0).any(axis=1)
    proto = np.clip(proto, -1.0, 1.0)
    accel = acceleration_from_proto(proto[:, 0], reward.a_min_mps2, reward.a_max_mps2)
    asked = post_process(proto[:, 1], 1)
    safe = apply_safety(obs, accel, asked, n_lanes, DT, safety, sensing_range_m=sensing_m)
    refused = safe.lane_refused
    if merge is not None:  # then the merge rule, and the safety layer again on the changes it refused
        position, length, period = merge
        target = np.where(safe.lane_change != 0, obs[:, I_K].astype(np.int64) + safe.lane_change, -1)
        late = resolve_merges(position, obs[:, I_V], length, target, safety, period)
        safe = apply_safety(obs, accel, np.where(late, 0, asked), n_lanes, DT, safety, sensing_range_m=sensing_m)
        refused = safe.lane_refused | late
    v_cmd = np.minimum(np.maximum(obs[:, I_V] + safe.accel_mps2 * DT, 0.0), V_MAX)
    return (accel, asked, safe.accel_capped, safe.lane_change, refused, clipped, v_cmd,
            (v_cmd - obs[:, I_V]) / DT)


def _command_fields(packed: tuple[np.ndarray, np.ndarray, np.ndarray, int, int],
                    obs: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """kernel.command's packed rows in _reference_command's order (no NaN or inf among the proto-actions);
    checks the counts and, given the observations, the target lanes."""
    (accel, v_cmd, applied), (asked, lane_change, target), (capped, refused, clipped), n_bad, n_clipped = packed
    assert n_bad == 0 and n_clipped == clipped.sum()
    if obs is not None:
        assert np.array_equal(target, np.where(lane_change != 0, obs[:, I_K].astype(np.int64) + lane_change, -1))
    return accel, asked, capped, lane_change, refused, clipped, v_cmd, applied


def _random_proto(rng: np.random.Generator, n: int) -> np.ndarray:
    """Proto-actions in [-1.3, 1.3]^2, some exactly on the lane bins' edges and on the bounds."""
    proto = rng.uniform(-1.3, 1.3, (n, 2))
    edges = rng.random((n, 2)) < 0.2
    proto[edges] = rng.choice([-1.0, -1 / 3, 1 / 3, 1.0, 0.0], int(edges.sum()))
    return proto


@pytest.mark.parametrize("safety", SAFETY.values(), ids=SAFETY.keys())
@pytest.mark.parametrize("seed", range(40))
def test_command_equals_the_reference_action_and_safety_layer(seed: int, safety: SafetyConfig) -> None:
    ring, ring_m, n_lanes, sensing_m = _ring_case(seed)
    rng = np.random.default_rng(1000 + seed)
    obs_all = ring_observations(*ring, ring_m, n_lanes, sensing_m)
    rows = rng.permutation(len(obs_all))[: rng.integers(1, len(obs_all) + 1)]
    proto = _random_proto(rng, len(rows))
    got = _command_fields(kernel.command(obs_all[rows], proto, _constants(safety, n_lanes, sensing_m)),
                          obs_all[rows])
    expected = _reference_command(obs_all[rows], proto, safety, n_lanes, sensing_m)
    for g, e in zip(got, expected, strict=True):
        assert g.dtype.kind == e.dtype.kind and np.array_equal(g, e)


@pytest.mark.parametrize("safety", SAFETY.values(), ids=SAFETY.keys())
def test_command_equals_the_reference_on_values_that_tie_at_the_thresholds(safety: SafetyConfig) -> None:
    # Observations on a 0.5 grid: gaps equal the secure gaps, the minimum gaps or the sensing range exactly.
    rng = np.random.default_rng(7)
    n, n_lanes, sensing_m = 4000, 3, 5.0
    obs = np.empty((n, 14))
    obs[:, I_V] = rng.integers(0, 11, n) * 0.5
    obs[:, 1:7] = rng.integers(-2, 3, (n, 6)) * 0.5
    obs[:, 7:13] = rng.integers(0, 11, (n, 6)) * 0.5  # up to the sensing range
    obs[:, I_K] = rng.integers(0, n_lanes, n)
    proto = _random_proto(rng, n)
    got = _command_fields(kernel.command(obs, proto, _constants(safety, n_lanes, sensing_m)), obs)
    expected = _reference_command(obs, proto, safety, n_lanes, sensing_m)
    for g, e in zip(got, expected, strict=True):
        assert np.array_equal(g, e)


def test_command_counts_proto_actions_with_nan_or_inf_and_zeroes_their_rows() -> None:
    ring, ring_m, n_lanes, sensing_m = _ring_case(3)
    obs = ring_observations(*ring, ring_m, n_lanes, sensing_m)[:4]
    proto = _random_proto(np.random.default_rng(0), 4)
    proto[1, 0], proto[3, 1] = np.nan, -np.inf
    constants = _constants(SafetyConfig(), n_lanes, sensing_m)
    real, lanes, flags, n_bad, n_clipped = kernel.command(obs, proto, constants)
    assert n_bad == 2 and n_clipped == flags[2].sum()
    assert (real[:, [1, 3]] == 0).all() and (lanes[:2, [1, 3]] == 0).all() and (lanes[2, [1, 3]] == -1).all()
    assert not flags[:, [1, 3]].any()
    fine = _command_fields(kernel.command(obs[[0, 2]], proto[[0, 2]], constants))
    for got, expected in zip(_command_fields((real, lanes, flags, 0, n_clipped)), fine, strict=True):
        assert np.array_equal(got[[0, 2]], expected)


def _reference_outcome(obs_all: np.ndarray, rows: np.ndarray, obs_now: np.ndarray, applied: np.ndarray,
                       lane_change: np.ndarray, refused: np.ndarray, collided: np.ndarray, characters: np.ndarray,
                       v_target: np.ndarray, n_lanes: int, sensing_m: float, reward: RewardConfig
                       ) -> tuple[np.ndarray, ...]:
    """What RingTraffic.step computed with the numpy functions after SUMO, in kernel.outcome's order."""
    present = rows >= 0
    obs = obs_now.copy()
    obs[present] = obs_all[rows[present]]
    crashed = collided | ~present
    accel_real = (obs[:, I_V] - obs_now[:, I_V]) / DT
    lane_exec = (obs[:, I_K] - obs_now[:, I_K]).astype(np.int64)
    backstop_accel = present & (np.abs(accel_real - applied) > TOLERANCE)
    backstop_lane = present & (lane_change != 0) & (lane_exec != lane_change)
    terms = reward_terms(obs, obs_now, lane_exec, refused, crashed, v_target, sensing_m, reward)
    total = np.einsum("ij,ij->i", characters, terms[:, :3]) + terms[:, 3]
    scaled = scale_observation(obs, V_MAX, sensing_m, n_lanes)
    return obs, scaled, terms, total, crashed, accel_real, lane_exec, backstop_accel, backstop_lane


def _outcome(*args: np.ndarray | float) -> tuple[np.ndarray, ...]:
    """kernel.outcome's packed arrays in _reference_outcome's order; the policy inputs' columns after the
    scaled observation are filled beforehand and must stay as they were."""
    n = len(args[1])  # rows
    inputs = np.full((n, 18), 7.0, dtype=np.float32)
    real, lane_exec, (crashed, backstop_accel, backstop_lane), n_crashed = kernel.outcome(*args, inputs)
    assert n_crashed == crashed.sum() and (inputs[:, 14:] == 7.0).all()
    scaled = inputs[:, :14]
    obs, terms = real[:, :14], real[:, 14:18]
    return obs, scaled, terms, real[:, 18], crashed, real[:, 19], lane_exec, backstop_accel, backstop_lane


@pytest.mark.parametrize("seed", range(60))
def test_outcome_equals_the_reference_rewards_and_scaled_observations(seed: int) -> None:
    (position, lane, speed, length), ring_m, n_lanes, sensing_m = _ring_case(seed)
    rng = np.random.default_rng(2000 + seed)
    reward = RewardConfig(s0_m=float(rng.uniform(0.0, 4.0)), r3_scale=float(rng.uniform(0.0, 200.0)),
                          a_min_mps2=-float(rng.uniform(0.5, 3.0)), a_max_mps2=float(rng.uniform(0.5, 3.0)))
    obs_before = ring_observations(position, lane, speed, length, ring_m, n_lanes, sensing_m)
    moved = np.clip(lane + rng.integers(-1, 2, len(lane)), 0, n_lanes - 1)
    obs_all = ring_observations(position + rng.uniform(0.0, 1.5, len(lane)), moved,
                                np.clip(speed + rng.uniform(-1.0, 1.0, len(lane)), 0.0, None), length,
                                ring_m, n_lanes, sensing_m)
    n = len(lane)
    rows = np.where(rng.random(n) < 0.1, -1, rng.permutation(n))  # some left the road
    args = (obs_all, rows, obs_before, rng.uniform(-2.0, 2.0, n), rng.integers(-1, 2, n), rng.random(n) < 0.3,
            rng.random(n) < 0.05, rng.uniform(0.0, 2.0, (n, 3)), rng.uniform(0.5, V_MAX, n))
    got = _outcome(*args, _constants(SafetyConfig(), n_lanes, sensing_m, reward))
    expected = _reference_outcome(*args, n_lanes, sensing_m, reward)
    names = ("obs_phys", "obs_scaled", "terms", "reward", "crashed", "accel_realised", "lane_executed",
             "backstop_accel", "backstop_lane")
    for name, g, e in zip(names, got, expected, strict=True):
        assert g.dtype == e.dtype and g.shape == e.shape, name
        if name == "reward":  # einsum may add the three products in another order
            np.testing.assert_allclose(g, e, rtol=0.0, atol=1e-12)
        else:
            assert np.array_equal(g, e), name


def _ring_positions(core: RingTraffic, ids: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Ring positions (m) and lengths (m) of the vehicles ``ids``, read from SUMO now."""
    state = core.sim.poll_vehicles()
    rows = [state.index[v] for v in ids]
    position = core.geometry.ring_position(state.edge, state.lane_position_m)[rows]
    return position, core.sim.vehicle_lengths(state.ids)[rows]


def _reference_step(core: RingTraffic, obs_now: np.ndarray, proto: np.ndarray, alive: np.ndarray,
                    before: tuple[np.ndarray, np.ndarray]) -> dict[str, np.ndarray]:
    """The StepResult fields of the step just made, recomputed with the numpy functions from SUMO's state
    (``before``: the agents' :func:`_ring_positions` before the step)."""
    config = core.config
    command = _reference_command(obs_now, proto, config.safety, core.n_lanes, core.sensing_range_m,
                                 (*before, core.geometry.length_m))
    state = core.sim.poll_vehicles()
    obs_all = ring_observations(core.geometry.ring_position(state.edge, state.lane_position_m), state.lane_index,
                                state.speed_mps, core.sim.vehicle_lengths(state.ids), core.geometry.length_m,
                                core.n_lanes, core.sensing_range_m)
    ids = [core.agent_ids[a] for a in alive]
    rows = np.array([state.index.get(a, -1) for a in ids])
    outcome = _reference_outcome(obs_all, rows, obs_now, command[7], command[3], command[4],
                                 np.isin(ids, core.sim.collisions), core.characters[alive], core.v_target[alive],
                                 core.n_lanes, core.sensing_range_m, config.reward)
    names = ("obs_phys", "obs_scaled", "terms", "reward", "crashed", "accel_realised", "lane_executed",
             "backstop_accel", "backstop_lane")
    expected = dict(zip(names, outcome, strict=True))
    expected.update(accel_commanded=command[0], lane_requested=command[1], accel_capped=command[2],
                    lane_refused=command[4], clipped=command[5], accel_applied=command[7], all_obs=obs_all)
    return expected


SUMO_CASES = {"safety on": EnvConfig(), "safety off": EnvConfig(safety=SafetyConfig(enabled=False)),
              "background": EnvConfig(n_agents=12, background=(BackgroundGroup(8),))}


@pytest.mark.parametrize("config", SUMO_CASES.values(), ids=SUMO_CASES.keys())
def test_ring_traffic_steps_equal_the_numpy_reference_on_sumo(config: EnvConfig) -> None:
    core = RingTraffic(config)
    rng = np.random.default_rng(5)
    crashed = 0
    try:
        core.reset(3, config.character_space.sample(rng, config.n_agents), rng.uniform(2.0, 6.0, config.n_agents))
        for _ in range(300):
            alive = np.flatnonzero(core.alive)
            obs_now, _ = core.observations()
            proto = _random_proto(rng, alive.size)
            before = _ring_positions(core, [core.agent_ids[a] for a in alive])
            result = core.step(proto)
            expected = _reference_step(core, obs_now, proto, alive, before)
            assert np.array_equal(core.all_vehicle_observations()[1], expected.pop("all_obs"))
            np.testing.assert_allclose(result.reward, expected.pop("reward"), rtol=0.0, atol=1e-12)
            for name, value in expected.items():
                got = getattr(result, name)
                assert got.dtype == value.dtype and np.array_equal(got, value), name
            crashed += int(result.crashed.sum())
    finally:
        core.close()
    assert (crashed > 0) == (not config.safety.enabled)  # the unsafe run covers agents leaving the road
