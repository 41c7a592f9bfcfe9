"""The state smoother for noisy trajectories: own speed, the Kalman/RTS math, segments, walls, a noisy ring."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from character_rl.env.layout import I_DP, I_DV, I_K, I_V, OBS_DIM, OBS_NAMES, CharacterSpace
from character_rl.env.observation import scale_observation
from character_rl.inference.estimator import EstimatorConfig, _curvatures
from character_rl.inference.samples import samples_from_trajectories
from character_rl.inference.smoothing import (
    SmootherConfig,
    _backward,
    _forward,
    _gains,
    _likeliest,
    _Model,
    _noise_variance,
    smooth_trajectories,
)
from character_rl.rl.networks import Actor
from character_rl.trajectories.schema import OBS_PHYS_COLUMNS, OBS_SCALED_COLUMNS, STATE_STD_COLUMNS
from character_rl.trajectories.table import recordings_frame
from tests.helpers import DT, META, PER_VEHICLE, RING_M, meta_with, ring_recording

ONE_LANE = meta_with(n_lanes=1)
SLOT_MODEL = _Model(np.array([[1.0, DT, DT * DT], [0.0, 1.0, DT], [0.0, 0.0, 1.0]]), np.array([0.0, 0.0, 1.0]),
                    np.array([1.0]))
CONTINUOUS = [n for n in OBS_NAMES if n != "k"]


def single_lane_table(v_obs: np.ndarray, accel: np.ndarray, gap_m: float = RING_M) -> pd.DataFrame:
    """One vehicle alone on a one-lane road: observed speeds, accelerations; no neighbour in range."""
    obs = np.zeros((len(v_obs), OBS_DIM))
    obs[:, I_V] = v_obs
    obs[:, I_DP.start + 1] = obs[:, I_DP.start + 4] = gap_m  # same-lane leader and follower at the range
    df = pd.DataFrame({f"o_{n}": obs[:, i] for i, n in enumerate(OBS_NAMES)})
    df[list(OBS_SCALED_COLUMNS)] = scale_observation(obs, 10.0, RING_M, 1)
    return df.assign(episode=0, step=np.arange(len(v_obs)), vehicle_id="car", accel_observed_mps2=accel)


def test_own_speed_is_the_integrated_acceleration_plus_the_mean_residual() -> None:
    v_true = np.array([1.0, 1.1, 1.3, 1.3])  # accelerations 1, 2, 0 m/s^2 over dt = 0.1 s
    noise = np.array([0.2, 0.0, 0.1, -0.1])  # mean 0.05
    out = smooth_trajectories(single_lane_table(v_true + noise, np.array([1.0, 2.0, 0.0, 0.0])), ONE_LANE)
    np.testing.assert_allclose(out["o_v"], v_true + 0.05, atol=1e-12)
    np.testing.assert_allclose(out["s_v"], (v_true + 0.05) / 10.0, atol=1e-7)


def test_own_speed_offset_keeps_every_speed_non_negative() -> None:
    v_true = np.array([0.0, 0.1, 0.2, 0.3])  # starting at rest, 1 m/s^2
    noise = np.array([-0.2, 0.0, -0.1, 0.1])  # mean -0.05 would put the first speed below 0
    out = smooth_trajectories(single_lane_table(v_true + noise, np.ones(4)), ONE_LANE)
    np.testing.assert_allclose(out["o_v"], v_true, atol=1e-12)


def test_walls_and_empty_lanes_are_exact_and_other_columns_untouched() -> None:
    rng = np.random.default_rng(0)
    table = single_lane_table(np.full(50, 3.0), np.zeros(50))
    noisy = table.copy()
    dv, dp = [f"o_{n}" for n in CONTINUOUS if n.startswith("dv")], [f"o_{n}" for n in CONTINUOUS if n.startswith("dp")]
    noisy[dv] += rng.normal(0.0, 0.5, (50, 6))  # the recorder's noise: std 0.05 scaled, clipped at the range
    noisy[dp] = np.minimum(RING_M, noisy[dp] + rng.normal(0.0, 15.0, (50, 6)))
    noisy.index = noisy.index[::-1]  # any index survives
    out = smooth_trajectories(noisy, ONE_LANE)
    assert (out.index == noisy.index).all()
    for side in ("lL", "lR", "fL", "fR"):  # a one-lane road: walls on both sides
        assert (out[f"o_dp_{side}"] == 0.0).all() and (out[f"o_dv_{side}"] == 0.0).all()
    assert (out[["o_dp_lS", "o_dp_fS"]] == RING_M).all().all()  # nobody in range: the range, dv 0
    assert (out[["o_dv_lS", "o_dv_fS"]] == 0.0).all().all()
    assert (out[list(STATE_STD_COLUMNS)] == 0.0).all().all()  # known exactly: no uncertainty
    pd.testing.assert_series_equal(out["accel_observed_mps2"], noisy["accel_observed_mps2"])
    pd.testing.assert_series_equal(out["o_k"], noisy["o_k"])


def test_kalman_rts_smoother_equals_the_batch_least_squares_estimate() -> None:
    """Without jumps the RTS pass is the posterior: its mean minimises the observation residuals weighted by
    1/r, the jerks w_t by 1/q and the initial acceleration by 1/prior over (x_0, w_0..w_{T-2}), and its
    variances are those of that least-squares estimate."""
    rng = np.random.default_rng(1)
    steps, q, r = 6, np.array([0.3]), np.array([4.0, 0.25])
    y = rng.normal(size=(steps, 1, 2)) * np.sqrt(r)
    b = rng.normal(size=(steps, 1, 3)) * 0.1
    b[0] = 0.0
    start = np.zeros((steps, 1), dtype=bool)
    start[0] = True
    gains = _gains((SLOT_MODEL,), q, r, steps, rtol=0.0)
    run = _forward(SLOT_MODEL, gains, np.zeros(1, dtype=np.intp), y, b, start, jump_d2=np.inf)
    smoothed, variances = (a[:, 0] for a in _backward(gains, np.zeros(1, dtype=np.intp), run))

    f, load = SLOT_MODEL.transition, SLOT_MODEL.loading
    n_free = 3 + steps - 1
    design, offset = [np.eye(3, n_free)], [np.zeros(3)]  # x_t = design_t @ z + offset_t, z = (x_0, w)
    for t in range(1, steps):
        step_in = np.zeros((3, n_free))
        step_in[:, 3 + t - 1] = load
        design.append(f @ design[-1] + step_in)
        offset.append(f @ offset[-1] + b[t, 0])
    rows = [np.diag(1 / np.sqrt(r)) @ d[:2] for d in design]
    target = [np.diag(1 / np.sqrt(r)) @ (y[t, 0] - offset[t][:2]) for t in range(steps)]
    prior = np.zeros((1, n_free))
    prior[0, 2] = 1.0 / np.sqrt(SLOT_MODEL.prior[0])
    jerk = np.hstack([np.zeros((steps - 1, 3)), np.eye(steps - 1) / np.sqrt(q[0])])
    system = np.vstack([*rows, prior, jerk])
    z = np.linalg.lstsq(system, np.concatenate([*target, [0.0], np.zeros(steps - 1)]), rcond=None)[0]
    np.testing.assert_allclose(smoothed, np.array([d @ z + o for d, o in zip(design, offset, strict=True)]),
                               atol=1e-9)
    covariance = np.linalg.inv(system.T @ system)
    np.testing.assert_allclose(variances, np.array([np.diag(d[:2] @ covariance @ d[:2].T) for d in design]),
                               rtol=1e-9)


def test_each_series_gets_its_own_likeliest_jerk() -> None:
    """A neighbour at constant speed and one whose acceleration wanders, side by side: the first series
    picks the smallest candidate jerk std, the second a larger one."""
    rng = np.random.default_rng(3)
    steps, r = 600, np.array([1.0, 0.01])
    alpha = np.stack([np.zeros(steps), np.cumsum(rng.normal(0.0, 0.3, steps))], axis=1)  # m/s^2
    rate = np.cumsum(alpha * DT, axis=0)
    gap = 30.0 + np.cumsum(rate * DT, axis=0)
    y = np.stack([gap, rate], axis=-1) + rng.normal(size=(steps, 2, 2)) * np.sqrt(r)
    start = np.zeros((steps, 2), dtype=bool)
    start[0] = True
    q = np.array([1e-4, 1e-2, 0.3]) ** 2
    gains = _gains((SLOT_MODEL,) * len(q), q, r, steps)
    choice = _likeliest(SLOT_MODEL, gains, y, np.zeros((steps, 2, 3)), start, jump_d2=25.0)
    assert choice.tolist() == [0, 2]


def test_own_speed_std_is_the_offsets_noise_std_over_the_root_of_the_samples() -> None:
    rng = np.random.default_rng(3)
    v_true = np.full(400, 5.0)
    out = smooth_trajectories(single_lane_table(v_true + rng.normal(0.0, 0.2, 400), np.zeros(400)), ONE_LANE)
    assert (out["sd_v"] == out["sd_v"].iloc[0]).all()  # one offset, one std, for the whole series
    assert 0.7 * 0.2 / 20.0 < out["sd_v"].iloc[0] < 1.3 * 0.2 / 20.0
    assert abs(out["o_v"].iloc[0] - 5.0) < 3.0 * out["sd_v"].iloc[0]


def test_a_jump_of_the_gap_starts_a_new_segment() -> None:
    """A leader 20 m ahead is replaced by one 60 m ahead (same speed): neither side is smeared."""
    gap = np.where(np.arange(200) < 100, 20.0, 60.0)
    out = smooth_trajectories(_slot_table(gap, np.random.default_rng(2)), META)
    assert np.abs(out["o_dp_lS"] - gap).max() < 1.5
    assert np.abs(out["o_dp_lS"] - gap).mean() < 0.5
    segment = out["seg_lS"].to_numpy()  # numbered from 0, one more from the jump on
    assert segment[0] == 0 and (np.diff(segment) >= 0).all() and segment[-1] >= 1
    assert (segment[110:] == segment[-1]).all() and (segment[:90] < segment[-1]).all()
    exact = _slot_table(gap, np.random.default_rng(2), noise=0.0)  # noise-free: the jump stays where it is
    out = smooth_trajectories(exact, META)
    np.testing.assert_allclose(out[list(OBS_PHYS_COLUMNS)], exact[list(OBS_PHYS_COLUMNS)], atol=1e-6)


def _slot_table(leader_gap_m: np.ndarray, rng: np.random.Generator, noise: float = 1.0) -> pd.DataFrame:
    """A vehicle in the middle lane at a steady 5 m/s, its same-lane leader ``leader_gap_m`` [T] ahead, the
    other neighbours 150 m away, all at its speed; gaps observed with noise std 2 m, dv with 0.05 m/s
    (times ``noise``)."""
    steps = len(leader_gap_m)
    obs = np.zeros((steps, OBS_DIM))
    obs[:, I_V] = 5.0
    obs[:, I_DP] = 150.0 + noise * rng.normal(0.0, 2.0, (steps, 6))
    obs[:, I_DP.start + 1] += leader_gap_m - 150.0
    obs[:, I_DV] = noise * rng.normal(0.0, 0.05, (steps, 6))
    obs[:, I_K] = 1
    df = pd.DataFrame({f"o_{n}": obs[:, i] for i, n in enumerate(OBS_NAMES)})
    df[list(OBS_SCALED_COLUMNS)] = scale_observation(obs, 10.0, RING_M, 3)
    return df.assign(episode=0, step=np.arange(steps), vehicle_id="car", accel_observed_mps2=0.0)


def test_noise_variance_comes_from_second_differences_inside_segments() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(2000)[:, None] * DT
    smooth = 3.0 * np.sin(0.05 * t) + np.where(t > 100, 40.0, 0.0)  # slow drift and one jump
    start = np.zeros((2000, 1), dtype=bool)
    start[0] = True
    estimate = _noise_variance(smooth + rng.normal(0.0, 0.5, (2000, 1)), start, 0.0)
    assert np.sqrt(estimate) == pytest.approx(0.5, rel=0.05)
    assert _noise_variance(np.zeros((2, 1)), start[:2], 1e-6) == 1e-6  # too short: the floor


def _rms(a: pd.DataFrame, b: pd.DataFrame, names: list[str]) -> float:
    return float(np.sqrt(np.mean((a[names].to_numpy() - b[names].to_numpy()) ** 2)))


def test_smoothing_a_noise_free_ring_changes_nothing_that_matters() -> None:
    clean = recordings_frame([ring_recording()], META)
    # Within 2 mm and 2 mm/s: the noise floor is 0.3 mm of gap; measured 1.2 mm at most (0.7 mm with the
    # online jump test at 3.5 std instead of 5).
    out = smooth_trajectories(clean, META, PER_VEHICLE)
    np.testing.assert_allclose(out[list(OBS_PHYS_COLUMNS)], clean[list(OBS_PHYS_COLUMNS)], atol=2e-3)


def test_smoothing_a_noisy_ring_recovers_the_states() -> None:
    recording = ring_recording()
    clean = recordings_frame([recording], META)
    noisy = recordings_frame([recording], META, noise_std=0.05, seed=4)
    out = smooth_trajectories(noisy, META, PER_VEHICLE)
    speed, dv, dp = ["s_v"], [f"s_{n}" for n in CONTINUOUS if n.startswith("dv")], [f"s_{n}" for n in CONTINUOUS
                                                                                     if n.startswith("dp")]
    for names, gain in ((speed, 10.0), (dv, 2.0), (dp, 3.0)):
        assert _rms(out, clean, names) < _rms(noisy, clean, names) / gain, names
    given = smooth_trajectories(noisy, META, SmootherConfig(noise_std=0.05, scene=False))
    assert _rms(given, clean, dp) < _rms(noisy, clean, dp) / 3.0
    # The std columns: below the noise (0.05 x 300 m, 0.05 x 10 m/s) and calibrated where a neighbour is
    # (measured: 96 % of the gap errors and 97 % of the relative-speed errors within 2 std, 64 / 73 % within 1).
    for kind, noise in (("dp", 15.0), ("dv", 0.5)):
        names = [n for n in CONTINUOUS if n.startswith(kind)]
        std = out[[f"sd_{n}" for n in names]].to_numpy()
        err = np.abs(out[[f"o_{n}" for n in names]].to_numpy() - clean[[f"o_{n}" for n in names]].to_numpy())
        known = std > 0
        assert known.mean() > 0.3 and (std < noise).all()
        assert (err[known] < 2.0 * std[known]).mean() > 0.85, kind


def test_the_smoother_fits_the_estimators_hook() -> None:
    noisy = recordings_frame([ring_recording(steps=120)], META, noise_std=0.05, seed=5)
    target = samples_from_trajectories(noisy, META, smoother=smooth_trajectories, vehicle_ids=["car0"])
    assert target.samples.obs_scaled.shape == (1, 120, OBS_DIM)
    expected = smooth_trajectories(noisy, META).query("vehicle_id == 'car0'").sort_values("step")
    np.testing.assert_allclose(target.samples.obs_scaled[0].numpy(), expected[list(OBS_SCALED_COLUMNS)], atol=1e-6)


@pytest.mark.parametrize(
    ("changes", "message"),
    [({"jerk_grid_mps2": ()}, "jerk_grid_mps2"), ({"jump_sigma": 0.0}, "jump_sigma"),
     ({"jump_window": 0}, "jump_window"), ({"jump_rounds": 1.5}, "jump_rounds"), ({"noise_std": -0.1}, "noise_std"),
     ({"empty_share": 0.0}, "empty_share"), ({"scene": "yes"}, "scene")],
)
def test_bad_config_names_the_field(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=f"smoother.{message}"):
        SmootherConfig(**changes)  # type: ignore[arg-type]


def test_missing_or_non_finite_columns_are_rejected() -> None:
    table = single_lane_table(np.ones(5), np.zeros(5))
    with pytest.raises(ValueError, match="accel_observed_mps2"):
        smooth_trajectories(table.drop(columns="accel_observed_mps2"), ONE_LANE)
    table.loc[2, "o_v"] = np.nan
    with pytest.raises(ValueError, match="finite"):
        smooth_trajectories(table, ONE_LANE)


class _AutogradActor(nn.Module):
    """The same network, not an :class:`Actor`: the estimator takes its autograd path."""

    def __init__(self, actor: Actor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.actor(x)


def test_smoothed_states_give_the_standard_errors_a_state_term_by_hand_and_by_autograd() -> None:
    noisy = recordings_frame([ring_recording(steps=150)], META, noise_std=0.05, seed=6)
    target = samples_from_trajectories(noisy, META, smoother=smooth_trajectories)
    std = target.samples.obs_std
    assert std is not None and (std[..., I_V] > 0).all() and (std[..., I_DP] > 0).any()
    assert (std[..., I_K] == 0).all() and (target.samples.obs_segment[..., I_V] == 0).all()
    actor = Actor((16, 16), generator=torch.Generator().manual_seed(3)).requires_grad_(False)
    c_hat = np.tile([1.0, 0.5, 1.5], (target.samples.n_vehicles, 1))
    space = CharacterSpace()
    hessian, state = _curvatures(actor, c_hat, target.samples, space, EstimatorConfig())
    hessian_ag, state_ag = _curvatures(_AutogradActor(actor), c_hat, target.samples, space, EstimatorConfig())
    np.testing.assert_allclose(hessian, hessian_ag, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(state, state_ag, rtol=1e-5, atol=1e-12)
    assert np.abs(state).max() > 1e-6  # not negligible (7e-6 with the scene's stds, over 1e-5 with one vehicle's)
    exact = samples_from_trajectories(recordings_frame([ring_recording(steps=150)], META), META)
    assert exact.samples.obs_std is None
    assert _curvatures(actor, c_hat, exact.samples, space, EstimatorConfig())[1] is None
