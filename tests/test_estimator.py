"""The batched character estimator: recovery of known characters, samples from a table, standard errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from character_rl.atomic import write_csv
from character_rl.env.action import acceleration_from_proto, post_process
from character_rl.env.layout import (
    I_DP,
    I_DV,
    I_K,
    I_V,
    OBS_DIM,
    OBS_NAMES,
    POLICY_INPUT_DIM,
    CharacterSpace,
    policy_input,
)
from character_rl.env.observation import scale_observation
from character_rl.env.safety import SafetyConfig, apply_safety
from character_rl.inference.estimator import (
    PAPER_WINDOW,
    PER_VEHICLE_CAP_MARGIN_STD,
    EstimateResult,
    EstimatorConfig,
    _objective,
    _starts,
    estimate_characters,
    standard_errors,
    state_error_covariance,
)
from character_rl.inference.export import (
    accuracy_percent,
    characters_frame,
    natural_order,
    summary_table,
    truth_line,
)
from character_rl.inference.likelihood import poor_fit_nll
from character_rl.inference.samples import samples_from_trajectories
from character_rl.trajectories.schema import STATE_STD_COLUMNS, TrajectoryMeta
from tests.helpers import DOCUMENTED_ESTIMATE_COLUMNS, DOCUMENTED_TRUTH_COLUMNS, meta_with

SPACE = CharacterSpace()
META = meta_with(safety={})  # the shared synthetic ring's facts, driven through the default safety layer


def random_actor(seed: int, hidden: int = 32, c_gain: float = 4.0, obs_gain: float = 8.0) -> nn.Module:
    """A seeded random actor 18 -> hidden -> 2 (tanh) whose observation and c inputs are amplified
    (the scaled observations vary little: gaps are divided by a 300 m range)."""
    torch.manual_seed(seed)
    actor = nn.Sequential(nn.Linear(POLICY_INPUT_DIM, hidden), nn.ReLU(), nn.Linear(hidden, 2), nn.Tanh())
    with torch.no_grad():
        actor[0].weight[:, :OBS_DIM] *= obs_gain
        actor[0].weight[:, OBS_DIM : OBS_DIM + 3] *= c_gain
    return actor


def random_observations(rng: np.random.Generator, n: int, meta: TrajectoryMeta) -> np.ndarray:
    """Physical observations [n, 14] with close leaders often enough that the safety cap binds."""
    obs = np.zeros((n, OBS_DIM))
    obs[:, I_V] = rng.uniform(0.0, 8.0, n)
    obs[:, I_DV] = rng.uniform(-2.0, 2.0, (n, 6))
    obs[:, I_DP] = np.where(rng.random((n, 6)) < 0.2, meta.sensing_range_m, rng.uniform(0.0, 25.0, (n, 6)))
    obs[:, I_K] = rng.integers(0, meta.n_lanes, n)
    for lane, blocks in ((0, (2, 5)), (meta.n_lanes - 1, (0, 3))):  # right / left blocks of a missing lane
        missing = obs[:, I_K] == lane
        for b in blocks:
            obs[missing, I_DV.start + b] = 0.0
            obs[missing, I_DP.start + b] = 0.0
    return obs


def synthetic_trajectories(
    actor: nn.Module, truth: np.ndarray, n_steps: int, seed: int, meta: TrajectoryMeta = META
) -> pd.DataFrame:
    """A trajectory table of len(truth) vehicles driven by ``actor`` with characters ``truth`` [V, 3]
    through the safety layer and the road (speed in [0, v_max]); iid observations, noise-free."""
    rng = np.random.default_rng(seed)
    frames = []
    for j, c in enumerate(truth):
        obs = random_observations(rng, n_steps, meta)
        scaled = scale_observation(obs, meta.v_max_mps, meta.sensing_range_m, meta.n_lanes)
        with torch.no_grad():
            proto = actor(torch.from_numpy(policy_input(scaled, c, 3.5, meta.v_max_mps, SPACE))).numpy()
        accel = acceleration_from_proto(proto[:, 0], meta.a_min_mps2, meta.a_max_mps2)
        safe = apply_safety(
            obs, accel, post_process(proto[:, 1]), meta.n_lanes, meta.dt_s, SafetyConfig(),
            sensing_range_m=meta.sensing_range_m,
        )  # fmt: skip
        v_next = np.clip(obs[:, I_V] + safe.accel_mps2 * meta.dt_s, 0.0, meta.v_max_mps)
        frame = pd.DataFrame({f"o_{name}": obs[:, i] for i, name in enumerate(OBS_NAMES)})
        frame[[f"s_{name}" for name in OBS_NAMES]] = scaled
        frame = frame.assign(
            episode=0, step=np.arange(n_steps), time_s=np.arange(n_steps) * meta.dt_s, vehicle_id=f"agent{j}",
            is_agent=True, accel_observed_mps2=(v_next - obs[:, I_V]) / meta.dt_s,
            lane_change_observed=safe.lane_change, accel_proto_commanded=proto[:, 0],
            lane_proto_commanded=proto[:, 1], v_target_mps=3.5, c1=c[0], c2=c[1], c3=c[2],
            capped=safe.accel_capped,
        )  # fmt: skip
        frames.append(frame)
    return pd.concat(frames, ignore_index=True)


def test_recovers_known_characters_from_short_synthetic_trajectories() -> None:
    """Noise-free: every component within 0.1 of the truth (5 % of the width of C) from 400 samples."""
    actor = random_actor(seed=1)
    truth = np.array([[0.3, 1.6, 0.8], [1.5, 0.4, 1.2], [1.0, 1.0, 0.2]])
    df = synthetic_trajectories(actor, truth, n_steps=400, seed=2)
    assert 0.15 < df["capped"].mean() < 0.6  # the cap matters in this setup
    target = samples_from_trajectories(df, META, EstimatorConfig())
    result = estimate_characters(actor, SPACE, target.samples, EstimatorConfig(), progress=False)
    np.testing.assert_allclose(target.truth, truth)
    np.testing.assert_array_less(np.abs(result.c_hat - truth), 0.1)
    assert result.converged.all()
    assert (result.n_samples == 400).all()


def test_window_keeps_the_last_samples_and_rejects_short_trajectories() -> None:
    actor = random_actor(seed=1)
    df = synthetic_trajectories(actor, np.array([[1.0, 1.0, 1.0]]), n_steps=120, seed=3)
    target = samples_from_trajectories(df, META, EstimatorConfig(window=100, min_samples=10))
    last = df[df["step"] >= 20]
    np.testing.assert_allclose(target.samples.obs_scaled[0, :, I_V].numpy(), last["s_v"].to_numpy(), rtol=1e-6)
    with pytest.raises(ValueError, match=r"^trajectory too short: 1 vehicle\(s\) .*min_samples = 200 samples "
                                         r"\(agent0: 120\)"):
        samples_from_trajectories(df, META, EstimatorConfig(min_samples=200))
    assert samples_from_trajectories(df, META).samples.n_samples.tolist() == [120]  # no window: all of it


def test_a_window_longer_than_a_trajectory_names_the_field_and_the_shortest_vehicles() -> None:
    actor = random_actor(seed=1)
    df = synthetic_trajectories(actor, np.tile([[1.0, 1.0, 1.0]], (5, 1)), n_steps=120, seed=3)
    df = df[~((df["vehicle_id"] == "agent3") & (df["step"] < 30))]  # 90 samples
    with pytest.raises(ValueError) as info:
        samples_from_trajectories(df, META, EstimatorConfig(window=3000))
    assert str(info.value) == (
        "trajectory shorter than the window: estimator.window (--window) = 3000 samples per vehicle, but 5 of 5 "
        "target vehicle(s) have fewer (agent3: 90, agent0: 120, agent1: 120 and 2 more); give --window 90 or less, "
        "or leave it out (each vehicle then uses up to 3000 of its samples)")
    with pytest.raises(ValueError, match=r"window \(--window\) = 100 .* 1 of 5 target vehicle\(s\) have fewer "
                                         r"\(agent3: 90\); give --window 90"):
        samples_from_trajectories(df, META, EstimatorConfig(window=100))
    assert samples_from_trajectories(df, META, EstimatorConfig(window=90)).samples.n_samples.tolist() == [90] * 5


def test_without_a_window_each_vehicle_gives_up_to_the_papers_3000_samples() -> None:
    actor = random_actor(seed=1)
    df = synthetic_trajectories(actor, np.array([[1.0, 1.0, 1.0]]), n_steps=PAPER_WINDOW + 50, seed=3)
    target = samples_from_trajectories(df, META)
    assert target.samples.n_samples.tolist() == [PAPER_WINDOW]
    np.testing.assert_allclose(target.samples.obs_scaled[0, :, I_V].numpy(), df["s_v"].to_numpy()[50:], rtol=1e-6)
    assert EstimatorConfig().samples_per_vehicle == 3000
    with pytest.raises(ValueError, match=r"estimator\.window must be an integer >= 1, got 0"):
        EstimatorConfig(window=0)


def test_padding_of_vehicles_with_fewer_samples() -> None:
    actor = random_actor(seed=1)
    df = synthetic_trajectories(actor, np.array([[1.0, 1.0, 1.0], [0.5, 0.5, 0.5]]), n_steps=60, seed=4)
    df = df[~((df["vehicle_id"] == "agent1") & (df["step"] < 20))]
    target = samples_from_trajectories(df, META, EstimatorConfig(min_samples=10))
    assert target.samples.n_samples.tolist() == [60, 40]
    assert not target.samples.mask[1, 40:].any()


def test_several_episodes_need_a_choice() -> None:
    actor = random_actor(seed=1)
    df = synthetic_trajectories(actor, np.array([[1.0, 1.0, 1.0]]), n_steps=60, seed=5)
    both = pd.concat([df, df.assign(episode=1)], ignore_index=True)
    with pytest.raises(ValueError, match=r"episodes \[0, 1\]; choose one"):
        samples_from_trajectories(both, META, EstimatorConfig(min_samples=10))
    assert samples_from_trajectories(both, META, EstimatorConfig(min_samples=10), episode=1).episode == 1
    with pytest.raises(ValueError, match="not in the episode"):
        samples_from_trajectories(df, META, EstimatorConfig(min_samples=10), vehicle_ids=["nobody"])


def test_standard_errors_invert_a_positive_definite_hessian() -> None:
    h = np.array([[[4.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.25]]])
    se, ok = standard_errors(h)
    np.testing.assert_allclose(se, [[0.5, 1.0, 2.0]])
    assert ok.all()


def test_standard_errors_add_the_states_error_through_the_inverse_curvature() -> None:
    h = np.diag([4.0, 1.0, 0.25])[None]
    state = np.diag([16.0, 0.0, 0.0])[None]  # var(c1) = 1/4 + (1/4) 16 (1/4) = 1.25
    se, ok = standard_errors(h, state)
    np.testing.assert_allclose(se, [[np.sqrt(1.25), 1.0, 2.0]])
    assert ok.all()


def test_state_error_covariance_shares_one_offset_per_segment_and_value() -> None:
    mixed = torch.zeros(1, 3, OBS_DIM, 3, dtype=torch.float64)
    mixed[0, :, 1, 0] = torch.tensor([1.0, 2.0, 3.0])  # value 1 moves the c1 gradient
    mixed[0, :, 2, 1] = torch.tensor([1.0, 1.0, 1.0])  # value 2 moves the c2 gradient
    std = torch.full((1, 3, OBS_DIM), 0.5)
    segment = torch.zeros(1, 3, OBS_DIM, dtype=torch.long)
    segment[0, 2, :] = 1  # the last sample starts a new segment
    cov = state_error_covariance(mixed, std, segment)[0]
    # value 1: (1 + 2) 0.5 = 1.5 and 3 x 0.5 = 1.5 -> 4.5; value 2: 2 x 0.5 = 1 and 0.5 -> 1.25
    np.testing.assert_allclose(cov, np.diag([4.5, 1.25, 0.0]))


def test_standard_errors_of_a_flat_direction_are_inf_only_where_it_reaches() -> None:
    flat_c3 = np.diag([4.0, 1.0, 0.0])[None]
    ridge_c1_c2 = np.array([[[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 4.0]]])  # flat along (1, -1, 0)
    nan = np.full((1, 3, 3), np.nan)
    se, ok = standard_errors(np.concatenate([flat_c3, ridge_c1_c2, nan]))
    np.testing.assert_allclose(se[0], [0.5, 1.0, np.inf])
    np.testing.assert_allclose(se[1], [np.inf, np.inf, 0.5])
    assert np.isnan(se[2]).all()
    assert not ok.any()


def test_estimator_leaves_the_actor_as_it_was_and_rejects_bad_config() -> None:
    actor = random_actor(seed=1)
    df = synthetic_trajectories(actor, np.array([[1.0, 1.0, 1.0]]), n_steps=60, seed=6)
    target = samples_from_trajectories(df, META, EstimatorConfig(min_samples=10))
    weights = [p.detach().clone() for p in actor.parameters()]
    for training in (True, False):
        actor.train(training)
        estimate_characters(actor, SPACE, target.samples, EstimatorConfig(iterations=3, restarts=2), progress=False)
        assert all(p.requires_grad for p in actor.parameters()) and actor.training is training
        assert all(torch.equal(p, w) for p, w in zip(actor.parameters(), weights, strict=True))
    with pytest.raises(ValueError, match=r"estimator\.restarts"):
        EstimatorConfig(restarts=0)
    with pytest.raises(ValueError, match=r"estimator\.lr"):
        EstimatorConfig(lr=-1.0)
    with pytest.raises(ValueError, match=r"estimator\.start_grid"):
        EstimatorConfig(start_grid=-1)
    with pytest.raises(ValueError, match=r"estimator\.start_grid must be an integer in \[0, 10\]"):
        EstimatorConfig(start_grid=50)  # 125,000 NLL evaluations before the first step
    with pytest.raises(ValueError, match=r"estimator\.cap_margin_std"):
        EstimatorConfig(cap_margin_std=-0.5)


def test_restarts_start_from_the_best_points_of_the_grid() -> None:
    actor = random_actor(seed=1)
    df = synthetic_trajectories(actor, np.array([[0.3, 1.6, 0.8], [1.5, 0.4, 1.2]]), n_steps=100, seed=3)
    config = EstimatorConfig(start_grid=3, restarts=2)
    samples = samples_from_trajectories(df, META, config).samples
    objective = _objective(actor, SPACE, samples, config)
    starts = _starts(objective, 2, config)
    centres = torch.tensor([-2 / 3, 0.0, 2 / 3])
    grid = torch.cartesian_prod(centres, centres, centres)  # the 27 cell centres of [-1, 1]^3
    nll, _ = objective(grid.unsqueeze(1).expand(-1, 2, -1).contiguous(), torch.ones(27, 2, dtype=torch.bool))
    for v in range(2):
        torch.testing.assert_close(starts[:, v], grid[nll[:, v].argsort()[:2]])
    random = _starts(objective, 2, EstimatorConfig(start_grid=0, restarts=2))
    assert not any(torch.isclose(random[0, 0], point).all() for point in grid)
    single = _starts(objective, 2, EstimatorConfig(start_grid=1, restarts=3))  # the centre, then random starts
    assert (single[0] == 0.0).all() and (single[1:] != 0.0).all() and (single.abs() <= 1.0).all()


def test_state_std_columns_make_the_cap_uncertain_below_its_estimate() -> None:
    actor = random_actor(seed=1)
    df = synthetic_trajectories(actor, np.array([[1.0, 1.0, 1.0]]), n_steps=200, seed=4)
    margin = EstimatorConfig(cap_margin_std=PER_VEHICLE_CAP_MARGIN_STD)
    exact = samples_from_trajectories(df, META, margin).samples
    assert torch.equal(exact.accel_upper_low, exact.accel_upper)
    zero = samples_from_trajectories(df.assign(**dict.fromkeys(STATE_STD_COLUMNS, 0.0)), META, margin).samples
    assert torch.equal(zero.accel_upper_low, zero.accel_upper)
    uncertain = samples_from_trajectories(df.assign(**dict.fromkeys(STATE_STD_COLUMNS, 0.5)), META, margin).samples
    capped = torch.isfinite(exact.accel_upper) & (exact.accel_upper < 1.0)
    assert capped.float().mean() > 0.1
    low, upper = uncertain.accel_upper_low[capped], exact.accel_upper[capped]
    assert (low < upper).float().mean() > 0.2  # a closer leader, a lower cap (the rest sit at the cap's floor)
    bad = df.assign(**dict.fromkeys(STATE_STD_COLUMNS, 0.5)).assign(sd_dp_lS=np.nan)
    with pytest.raises(ValueError, match="state std columns"):
        samples_from_trajectories(bad, META, margin)
    torch.testing.assert_close(uncertain.accel_upper, exact.accel_upper)
    # The default (margin 0, for exact and scene-pooled states) takes the cap as computed.
    off = samples_from_trajectories(df.assign(**dict.fromkeys(STATE_STD_COLUMNS, 0.5)), META).samples
    assert torch.equal(off.accel_upper_low, off.accel_upper)


def test_a_character_the_actor_ignores_gets_infinite_standard_error_and_a_warning() -> None:
    actor = random_actor(seed=1)
    with torch.no_grad():
        actor[0].weight[:, OBS_DIM + 2] = 0.0  # c3 has no effect at all
    df = synthetic_trajectories(actor, np.array([[1.0, 0.5, 1.0]]), n_steps=100, seed=7)
    target = samples_from_trajectories(df, META, EstimatorConfig(min_samples=10))
    with pytest.warns(UserWarning, match=r"standard errors \(the \*_se columns\) are inf or NaN"):
        result = estimate_characters(actor, SPACE, target.samples, EstimatorConfig(iterations=50), progress=False)
    assert np.isinf(result.se[0, 2]) and np.isfinite(result.se[0, :2]).all()
    assert not result.hessian_ok[0]


def hand_result() -> EstimateResult:
    return EstimateResult(
        c_hat=np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]]), se=np.array([[0.1, 0.1, 0.1], [0.3, 0.3, np.inf]]),
        nll_per_sample=np.array([0.5, 0.7]), n_samples=np.array([300, 200]), iterations=np.array([40, 60]),
        converged=np.array([True, False]), restarts=4, hessian_ok=np.array([True, False]),
    )  # fmt: skip


TRUTH = np.array([[1.2, 1.0, 1.0], [0.0, 0.0, 0.4]])


def test_characters_csv_has_exactly_the_documented_columns(tmp_path: Path) -> None:
    plain = pd.read_csv(write_csv(characters_frame(hand_result(), ["a", "b"]), tmp_path / "plain.csv"))
    assert tuple(plain.columns) == DOCUMENTED_ESTIMATE_COLUMNS
    with_truth = pd.read_csv(write_csv(characters_frame(hand_result(), ["a", "b"], TRUTH), tmp_path / "truth.csv"))
    assert tuple(with_truth.columns) == (*DOCUMENTED_ESTIMATE_COLUMNS, *DOCUMENTED_TRUTH_COLUMNS)
    np.testing.assert_allclose(with_truth[["abs_err_c1", "abs_err_c3"]], [[0.2, 0.0], [0.0, 0.4]])
    assert np.isinf(with_truth.loc[1, "c3_se"]) and with_truth["converged"].tolist() == [True, False]


def test_characters_frame_rejects_mismatched_ids() -> None:
    with pytest.raises(ValueError, match=r"vehicle_ids: need one id per estimate \(2\), got 1"):
        characters_frame(hand_result(), ["a"])


def test_vehicles_are_listed_in_reading_order_with_their_own_numbers() -> None:
    assert natural_order(["agent_10", "bg_1", "agent_2", "agent_1b", "agent_1"]).tolist() == [4, 3, 2, 0, 1]
    frame = characters_frame(hand_result(), ["agent_10", "agent_9"], TRUTH)
    assert frame["vehicle_id"].tolist() == ["agent_9", "agent_10"]
    assert frame["c1"].tolist() == [0.0, 1.0] and frame["true_c3"].tolist() == [0.4, 1.0]  # rows moved whole
    rows = summary_table(hand_result(), ["agent_10", "agent_9"], SPACE).splitlines()[1:3]
    assert rows[0].split()[0] == "agent_9" and rows[1].split()[0] == "agent_10"


def test_accuracy_is_one_minus_the_mean_error_over_the_width_of_c() -> None:
    # mean |err| / width = (0.2 + 0.4) / 6 / 2 = 0.05
    assert accuracy_percent(hand_result().c_hat, TRUTH, SPACE) == pytest.approx(95.0)
    text = summary_table(hand_result(), ["a", "b"], SPACE, truth=TRUTH)
    assert "accuracy 95.00 %" in text and "MAE c1 0.100  c2 0.000  c3 0.200" in text
    assert "1 with a singular curvature (se = inf" in text
    assert len(text.splitlines()) == 5
    assert summary_table(hand_result(), ["a", "b"], SPACE, truth=TRUTH, sigma=0.3) == text  # both fit


def test_coverage_counts_only_the_components_with_a_finite_standard_error() -> None:
    # errors 1 (se inf: a flat direction, no interval) and 0.1 (se 0.01: outside +-2 se)
    c_hat, truth = np.array([[1.0, 1.0, 1.0], [1.1, 1.0, 1.0]]), np.array([[0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    se = np.array([[np.inf, 0.1, 0.1], [0.01, 0.1, 0.1]])
    assert "truth within 2 se 80 % (of the finite se)" in truth_line(c_hat, se, truth, SPACE)  # 4 of 5
    assert "truth within 2 se - %" in truth_line(c_hat, np.full((2, 3), np.inf), truth, SPACE)


def test_the_summary_lists_all_21_vehicles_of_the_papers_scene() -> None:
    def result(n: int) -> EstimateResult:
        return dataclasses.replace(
            hand_result(), c_hat=np.ones((n, 3)), se=np.full((n, 3), 0.1), nll_per_sample=np.zeros(n),
            n_samples=np.full(n, 300), iterations=np.full(n, 40), converged=np.ones(n, dtype=bool),
            hessian_ok=np.ones(n, dtype=bool))

    ids = [f"agent_{j}" for j in range(22)]
    lines = summary_table(result(21), ids[:21], SPACE).splitlines()
    assert [line.split()[0] for line in lines[1:22]] == ids[:21] and "more vehicle" not in "\n".join(lines)
    assert "... 1 more vehicle(s)" in summary_table(result(22), ids, SPACE)


def test_the_summary_names_the_vehicles_the_policy_explains_at_no_character() -> None:
    # 0.5 ln(2 pi 0.09) + 2^2 / 2 = 0.5 (-0.57007) + 2 = 1.71497: a density sample missed by 2 sigma
    assert poor_fit_nll(0.3) == pytest.approx(1.71497, abs=1e-5)
    result = dataclasses.replace(hand_result(), nll_per_sample=np.array([0.5, 2.0]))
    text = summary_table(result, ["a", "b"], SPACE, sigma=0.3)
    assert "poor fit: 1 vehicle(s) (b) with NLL/sample > 1.71" in text
    assert "poor fit" not in summary_table(result, ["a", "b"], SPACE)  # no sigma, no verdict


def test_the_written_out_adam_steps_exactly_as_torch_adam() -> None:
    from character_rl.inference.estimator import _Adam

    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 5, 3, generator=g)
    mine, theirs = x.clone(), x.clone().requires_grad_(True)
    adam, reference = _Adam(mine, 0.05), torch.optim.Adam([theirs], lr=0.05)
    for _ in range(7):
        grad = torch.randn(2, 5, 3, generator=g)
        adam.step(mine, grad)
        theirs.grad = grad.clone()
        reference.step()
    torch.testing.assert_close(mine, theirs.detach(), rtol=0, atol=1e-7)


@pytest.mark.parametrize("field", ["lr", "sigma", "cap_margin_std"])
def test_infinite_estimator_settings_are_refused(field: str) -> None:
    with pytest.raises(ValueError, match=rf"estimator.{field} must be a finite number"):
        EstimatorConfig(**{field: float("inf")})
