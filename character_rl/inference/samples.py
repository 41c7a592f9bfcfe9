"""From a trajectory table to the estimator's per-vehicle samples (SPEC §8, Algorithm 2's input).

:func:`samples_from_trajectories` chooses an episode and its target vehicles' last ``window`` rows, and builds
the :class:`~character_rl.inference.likelihood.InferenceSamples` the estimator optimises over: the scaled
observations and observed actions, and the observer model's bounds on the executed acceleration and the lane
changes' feasibility (the safety layer applied to the observed states), with the smoothed states' errors where
the table carries them; for a policy with route inputs also those (:mod:`~character_rl.inference.routes`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch

from character_rl.env.action import proto_from_acceleration
from character_rl.env.layout import I_DP, I_DV, I_V, LEADER_LEFT, LEADER_RIGHT, LEADER_SAME, OBS_DIM, OBS_NAMES
from character_rl.env.safety import acceleration_cap, lane_change_feasible
from character_rl.inference.estimator import PAPER_WINDOW, EstimatorConfig
from character_rl.inference.likelihood import InferenceSamples
from character_rl.inference.routes import ROUTE_INPUT_COLUMNS, with_route_inputs
from character_rl.trajectories.schema import (
    CHARACTER_COLUMNS,
    LANE_CLOSED_COLUMNS,
    OBS_PHYS_COLUMNS,
    OBS_SCALED_COLUMNS,
    SEGMENT_COLUMNS,
    SPEED_STD_COLUMN,
    STATE_STD_COLUMNS,
    TrajectoryMeta,
)

Smoother = Callable[[pd.DataFrame, TrajectoryMeta], pd.DataFrame]
"""Hook for noisy observations (SPEC §8, errors in variables): a function returning the trajectory table
with its ``o_*`` and ``s_*`` columns replaced by smoothed estimates, and optionally their std in
``STATE_STD_COLUMNS`` and ``SPEED_STD_COLUMN`` with the segments in ``SEGMENT_COLUMNS``
(:func:`character_rl.inference.smoothing.smooth_trajectories` is one)."""


_SHORT_NAMED = 3  # the shortest vehicles a too-short-for-the-window error names


@dataclass(frozen=True)
class TargetSamples:
    """The samples of the target vehicles of one episode, in ``vehicle_ids`` order; ``truth`` [V, 3] (NaN
    where unknown). Left out: ``too_short``, with fewer than ``min_samples`` samples, and ``no_route``, for a
    route-input policy the vehicles none of whose paths is seen to its exit (their route inputs are unknown)."""

    episode: int
    vehicle_ids: list[str]
    samples: InferenceSamples
    truth: np.ndarray
    too_short: dict[str, int] = field(default_factory=dict)  # left out: vehicle id -> its samples
    no_route: list[str] = field(default_factory=list)  # left out: vehicle ids


def _choose_episode(df: pd.DataFrame, episode: int | None) -> int:
    episodes = sorted(int(e) for e in pd.unique(df["episode"]))
    if episode is None:
        if len(episodes) != 1:
            raise ValueError(f"episode: the table holds episodes {episodes}; choose one")
        return episodes[0]
    if episode not in episodes:
        raise ValueError(f"episode: {episode} is not in the table; it holds {episodes}")
    return episode


def policy_rows(rows: pd.DataFrame) -> pd.DataFrame:
    """The rows of a trajectory table that the estimator takes: all but the steps where SUMO chose the agent's lane
    for its route (``lane_by_world``), which say nothing of the policy's lane choice."""
    if "lane_by_world" in rows.columns:
        return rows[~rows["lane_by_world"].to_numpy(dtype=bool)]
    return rows


def _choose_rows(
    rows: pd.DataFrame, vehicle_ids: Sequence[str] | None, config: EstimatorConfig
) -> tuple[list[str], pd.DataFrame, dict[str, int]]:
    """The last ``window`` rows of each target vehicle (sorted by step), with the target order, and the vehicles
    left out. A vehicle with fewer rows than an explicit ``window`` is an error naming the shortest, and so is
    one with fewer than ``min_samples`` among ``vehicle_ids`` given; of every vehicle (``vehicle_ids`` None)
    those are left out (a roundabout's flows pass in seconds), unless that leaves none."""
    present = [str(v) for v in pd.unique(rows["vehicle_id"])]
    ids = present if vehicle_ids is None else [str(v) for v in vehicle_ids]
    if not ids:
        raise ValueError("vehicle_ids: no target vehicles in the episode (an agents-only estimate of an episode "
                         "without learning agents?)")
    if unknown := sorted(set(ids) - set(present)):
        raise ValueError(f"vehicle_ids: {unknown} not in the episode")
    rows = policy_rows(rows[rows["vehicle_id"].isin(ids)].sort_values(["vehicle_id", "step"]))
    counts = rows.groupby("vehicle_id").size().reindex(sorted(set(ids)), fill_value=0)  # none left: 0
    counts = counts.sort_values(kind="stable")  # shortest first, ties by id
    if config.window is not None and (short := counts[counts < config.window]).size > 0:
        raise ValueError(
            f"trajectory shorter than the window: estimator.window (--window) = {config.window} samples per "
            f"vehicle, but {short.size} of {counts.size} target vehicle(s) have fewer ({_shortest(short)}); give "
            f"--window {int(short.min())} or less, or leave it out (each vehicle then uses up to {PAPER_WINDOW} "
            "of its samples)"
        )
    short = counts[counts < config.min_samples]
    if vehicle_ids is None and 0 < short.size < counts.size:
        keep = [v for v in ids if v not in short.index]
        rows = rows[rows["vehicle_id"].isin(keep)]
        left_out = {str(v): int(n) for v, n in short.items()}
        return keep, rows.groupby("vehicle_id", sort=False).tail(config.samples_per_vehicle), left_out
    if short.size > 0:
        raise ValueError(
            f"trajectory too short: {short.size} vehicle(s) have fewer than estimator.min_samples = "
            f"{config.min_samples} samples ({_shortest(short)}); record longer trajectories"
        )
    return ids, rows.groupby("vehicle_id", sort=False).tail(config.samples_per_vehicle), {}


def _shortest(counts: pd.Series) -> str:
    """``counts`` (samples per vehicle, ascending) as text: the first :data:`_SHORT_NAMED`, then how many more."""
    named = ", ".join(f"{vid}: {int(n)}" for vid, n in counts.iloc[:_SHORT_NAMED].items())
    return named + (f" and {counts.size - _SHORT_NAMED} more" if counts.size > _SHORT_NAMED else "")


def _observer_bounds(rows: pd.DataFrame, meta: TrajectoryMeta, config: EstimatorConfig) -> tuple[np.ndarray, ...]:
    """Scaled (upper, lowest plausible upper, lower) bounds of the executed acceleration [n] and lane
    feasibility (right, left) [n, 2].

    Upper: the safety cap given the executed lane change, and the speed limit; lower: the deceleration
    that stops the car within one step. The lowest plausible upper bound equals the upper one unless the
    rows carry the std of their states (``STATE_STD_COLUMNS``): then it is the upper bound with the
    leaders' gaps and relative speeds ``config.cap_margin_std`` std lower. The own speed (smoothed to a few
    mm/s) and the lane feasibility are taken as exact; a change a rule of the world closed
    (``LANE_CLOSED_COLUMNS``) is infeasible, and a step SUMO held (``accel_held``) is capped at the observed
    acceleration, so censored as a capped one is.
    """
    obs = rows[list(OBS_PHYS_COLUMNS)].to_numpy(dtype=np.float64)
    lane_change = rows["lane_change_observed"].to_numpy()
    safety = meta.safety_config()
    v = obs[:, I_V]

    def upper_bound(states: np.ndarray) -> np.ndarray:
        cap = acceleration_cap(states, meta.dt_s, safety, lane_change=lane_change,
                               sensing_range_m=meta.sensing_range_m)
        return proto_from_acceleration(np.minimum(cap, (meta.v_max_mps - v) / meta.dt_s), meta.a_min_mps2,
                                       meta.a_max_mps2)

    upper = upper_bound(obs)
    if "accel_held" in rows.columns:  # held by SUMO: the policy asked for at least what was realised
        observed = proto_from_acceleration(rows["accel_observed_mps2"].to_numpy(), meta.a_min_mps2, meta.a_max_mps2)
        upper = np.where(rows["accel_held"].to_numpy(dtype=bool), np.minimum(upper, observed), upper)
    upper_low = upper
    if set(STATE_STD_COLUMNS) <= set(rows.columns) and config.cap_margin_std > 0:
        std = rows[list(STATE_STD_COLUMNS)]
        if not (np.isfinite(std.to_numpy()) & (std.to_numpy() >= 0)).all():
            raise ValueError(f"trajectories: the state std columns {list(STATE_STD_COLUMNS)} must be finite and >= 0")
        low = obs.copy()
        for slot in (LEADER_LEFT, LEADER_SAME, LEADER_RIGHT):
            for i in (I_DP.start + slot, I_DV.start + slot):
                low[:, i] -= config.cap_margin_std * std[f"sd_{OBS_NAMES[i]}"].to_numpy()
        low[:, I_DP] = np.maximum(low[:, I_DP], 0.0)
        upper_low = np.minimum(upper_bound(low), upper)
    lower = proto_from_acceleration(-np.maximum(v, 0.0) / meta.dt_s, meta.a_min_mps2, meta.a_max_mps2)
    feasible = np.stack(
        [lane_change_feasible(obs, d, meta.n_lanes, safety, sensing_range_m=meta.sensing_range_m) for d in (-1, 1)],
        axis=1,
    )
    if set(LANE_CLOSED_COLUMNS) <= set(rows.columns):  # the world's lane rules, as the rollout recorded them
        feasible &= ~rows[list(LANE_CLOSED_COLUMNS)].to_numpy(dtype=bool)
    return upper, upper_low, lower, feasible


def _state_errors(rows: pd.DataFrame, meta: TrajectoryMeta,
                  pad: Callable[[np.ndarray, object], torch.Tensor]) -> dict[str, torch.Tensor]:
    """``obs_std`` and ``obs_segment`` of :class:`InferenceSamples` from the smoother's columns (scaled units;
    the own speed's error one offset per series, each slot's one per segment), or nothing where the rows
    lack them (exact states)."""
    needed = [*STATE_STD_COLUMNS, SPEED_STD_COLUMN, *SEGMENT_COLUMNS]
    if not set(needed) <= set(rows.columns):
        return {}
    values = rows[needed].to_numpy(dtype=np.float64)
    if not (np.isfinite(values) & (values >= 0)).all():
        raise ValueError(f"trajectories: the smoother's columns {needed} must be finite and >= 0")
    std = np.zeros((len(rows), OBS_DIM))
    segment = np.zeros((len(rows), OBS_DIM), dtype=np.int64)
    std[:, I_V] = rows[SPEED_STD_COLUMN].to_numpy() / meta.v_max_mps
    for slot, column in enumerate(SEGMENT_COLUMNS):
        for block, scale in ((I_DV, meta.v_max_mps), (I_DP, meta.sensing_range_m)):
            i = block.start + slot
            std[:, i] = rows[f"sd_{OBS_NAMES[i]}"].to_numpy() / scale
            segment[:, i] = rows[column].to_numpy()
    return {"obs_std": pad(std.astype(np.float32), 0.0), "obs_segment": pad(segment, 0)}


def _padder(vehicle: np.ndarray, position: np.ndarray, n_vehicles: int) -> Callable[[np.ndarray, object], torch.Tensor]:
    """A function scattering per-row values [n, ...] into a padded tensor [V, N_max, ...] (``fill`` elsewhere)."""
    shape = (n_vehicles, int(position.max()) + 1)

    def pad(values: np.ndarray, fill: object) -> torch.Tensor:
        out = np.full((*shape, *values.shape[1:]), fill, dtype=values.dtype)
        out[vehicle, position] = values
        return torch.from_numpy(out)

    return pad


def samples_from_trajectories(
    df: pd.DataFrame,
    meta: TrajectoryMeta,
    config: EstimatorConfig | None = None,
    *,
    episode: int | None = None,
    vehicle_ids: Sequence[str] | None = None,
    smoother: Smoother | None = None,
    route_inputs: bool = False,
) -> TargetSamples:
    """Per-vehicle samples of one episode's target vehicles (default: every vehicle in it), float32.

    ``episode`` is required when the table holds more than one. The observer model (cap, feasibility) is
    the safety layer of ``meta.safety`` applied to the physical observations. ``route_inputs``: for a policy
    that takes them (``Policy.route_inputs``), the samples carry them, and only the rows whose route inputs are
    known enter (:func:`~character_rl.inference.routes.with_route_inputs`).
    """
    config = config or EstimatorConfig()
    if smoother is not None:
        df = smoother(df, meta)
    chosen = _choose_episode(df, episode)
    rows = df[df["episode"] == chosen]
    no_route: list[str] = []
    if route_inputs:
        rows, vehicle_ids, no_route = with_route_inputs(rows, meta, vehicle_ids)
    ids, rows, too_short = _choose_rows(rows, vehicle_ids, config)
    vehicle = pd.Categorical(rows["vehicle_id"], categories=ids).codes
    pad = _padder(vehicle, rows.groupby("vehicle_id", sort=False).cumcount().to_numpy(), len(ids))
    upper, upper_low, lower, feasible = _observer_bounds(rows, meta, config)
    accel = proto_from_acceleration(rows["accel_observed_mps2"].to_numpy(), meta.a_min_mps2, meta.a_max_mps2)
    f32 = np.float32
    samples = InferenceSamples(
        obs_scaled=pad(rows[list(OBS_SCALED_COLUMNS)].to_numpy(dtype=f32), 0.0),
        v_target_scaled=pad((rows["v_target_mps"].to_numpy() / meta.v_max_mps).astype(f32), 0.0),
        accel_observed=pad(accel.astype(f32), 0.0),
        accel_upper=pad(upper.astype(f32), np.inf),
        accel_upper_low=pad(upper_low.astype(f32), np.inf),
        accel_lower=pad(lower.astype(f32), -np.inf),
        lane_observed=pad(rows["lane_change_observed"].to_numpy().astype(f32), 0.0),
        lane_feasible=pad(feasible, False),
        mask=pad(np.ones(len(rows), dtype=bool), False),
        **_state_errors(rows, meta, pad),
        route=pad(rows[list(ROUTE_INPUT_COLUMNS)].to_numpy(dtype=f32), 0.0) if route_inputs else None,
    )
    truth = rows.groupby("vehicle_id", sort=False)[list(CHARACTER_COLUMNS)].last().reindex(ids).to_numpy()
    return TargetSamples(episode=chosen, vehicle_ids=ids, samples=samples, truth=truth.astype(np.float64),
                         too_short=too_short, no_route=no_route)
