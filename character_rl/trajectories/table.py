"""Recorded episodes -> the trajectory table of :mod:`character_rl.trajectories.schema`.

Observation noise (``noise_std``, on the scaled observations) models an imperfect observer: it perturbs
the 13 continuous observation values the estimator sees (``s_*`` and, consistently, ``o_*``; the lane index is
observed exactly). The observed actions come from the vehicles' true motion (speed difference / dt, lane
difference): the noise stands for errors in what the observer knows of the surroundings, as in the paper's
Table 1, not for a noisy accelerometer. Who the neighbours are (``nb_*``, when the recording knows) and which
what the world's rules did (``lane_closed_*``, ``accel_held``, ``lane_by_world``) are observed exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict

import numpy as np
import pandas as pd

from character_rl.env.config import EnvConfig
from character_rl.env.layout import OBS_INDEX, OBS_NAMES
from character_rl.env.observation import scale_observation, unscale_observation
from character_rl.trajectories.drive import Recording
from character_rl.trajectories.schema import LANE_CLOSED_COLUMNS, NEIGHBOUR_COLUMNS, WALL_COLUMNS, TrajectoryMeta


def trajectory_meta(env: EnvConfig, sensing_range_m: float, n_lanes: int, scenario: str) -> TrajectoryMeta:
    """The file-level facts of trajectories recorded in ``env``."""
    return TrajectoryMeta(
        dt_s=env.step_length_s, v_max_mps=env.v_max_mps, sensing_range_m=sensing_range_m, n_lanes=n_lanes,
        a_min_mps2=env.reward.a_min_mps2, a_max_mps2=env.reward.a_max_mps2, character_space=env.character_space,
        safety=asdict(env.safety) if env.safety.enabled else None, source="rollout", scenario=scenario,
    )


def recording_frame(rec: Recording, episode: int, meta: TrajectoryMeta, noise_std: float = 0.0,
                    rng: np.random.Generator | None = None) -> pd.DataFrame:
    """One episode as trajectory rows: every vehicle at every step t that it is still present at t + 1; with
    ``noise_std`` > 0, ``rng`` draws the observation noise."""
    v_now, v_next = rec.obs_phys[:-1, :, OBS_INDEX["v"]], rec.obs_phys[1:, :, OBS_INDEX["v"]]
    present = np.isfinite(v_now) & np.isfinite(v_next)
    if rec.trip is not None:
        present &= rec.trip[:-1] == rec.trip[1:]  # no row from one trip's last step to the next trip's first
    t_idx, v_idx = np.nonzero(present)
    phys = rec.obs_phys[t_idx, v_idx]
    k = phys[:, OBS_INDEX["k"]].copy()
    accel = (v_next[t_idx, v_idx] - v_now[t_idx, v_idx]) / rec.dt_s
    if rec.lane_change is not None:
        lane_change = rec.lane_change[t_idx, v_idx]
    else:
        lane_change = np.rint(rec.obs_phys[t_idx + 1, v_idx, OBS_INDEX["k"]] - k).astype(np.int64)
    scaled = scale_observation(phys, meta.v_max_mps, meta.sensing_range_m, meta.n_lanes).astype(np.float64)
    if noise_std > 0:
        if rng is None:
            raise ValueError("rng: observation noise needs a random generator")
        k_scaled = scaled[:, OBS_INDEX["k"]].copy()
        scaled = np.clip(scaled + rng.normal(0.0, noise_std, size=scaled.shape), -1.0, 1.0)
        scaled[:, OBS_INDEX["k"]] = k_scaled  # the lane index is observed exactly
        phys = unscale_observation(scaled, meta.v_max_mps, meta.sensing_range_m, meta.n_lanes)
        phys[:, OBS_INDEX["k"]] = k
    proto = rec.proto[t_idx, v_idx]
    frame = pd.DataFrame({
        "episode": episode, "step": t_idx, "time_s": t_idx * rec.dt_s,
        "vehicle_id": np.asarray(rec.vehicle_ids, dtype=object)[v_idx], "is_agent": rec.is_agent[v_idx],
        **{f"o_{n}": phys[:, i] for i, n in enumerate(OBS_NAMES)},
        **{f"s_{n}": scaled[:, i] for i, n in enumerate(OBS_NAMES)},
        "accel_observed_mps2": accel, "lane_change_observed": lane_change,
        "accel_proto_commanded": proto[:, 0], "lane_proto_commanded": proto[:, 1],
        "v_target_mps": rec.v_target_mps[v_idx],
        "c1": rec.characters[v_idx, 0], "c2": rec.characters[v_idx, 1], "c3": rec.characters[v_idx, 2],
    })
    if rec.neighbours is not None:
        names = np.asarray([*rec.vehicle_ids, ""], dtype=object)  # row -1: nobody
        who = rec.neighbours[t_idx, v_idx]
        for slot, column in enumerate(NEIGHBOUR_COLUMNS):
            frame[column] = names[who[:, slot]]
    _add_world_columns(frame, rec, t_idx, v_idx)
    return frame


def _add_world_columns(frame: pd.DataFrame, rec: Recording, t_idx: np.ndarray, v_idx: np.ndarray) -> None:
    """The schema's optional world columns (``WORLD_COLUMNS``) of the rows (t_idx, v_idx), where ``rec`` has them."""
    if rec.trip is not None:
        frame["trip"] = rec.trip[t_idx, v_idx]
    if rec.lane_code is not None and rec.lane_ids is not None and rec.lane_position_m is not None:
        frame["lane_id"] = np.asarray(rec.lane_ids, dtype=object)[rec.lane_code[t_idx, v_idx]]
        frame["lane_position_m"] = rec.lane_position_m[t_idx, v_idx]
    for name, columns in (("lane_closed", LANE_CLOSED_COLUMNS), ("walls", WALL_COLUMNS)):
        values = getattr(rec, name)
        if values is not None:
            for side, column in enumerate(columns):
                frame[column] = values[t_idx, v_idx, side]
    for name in ("accel_held", "lane_by_world"):
        values = getattr(rec, name)
        if values is not None:
            frame[name] = values[t_idx, v_idx]


def recordings_frame(recs: Sequence[Recording], meta: TrajectoryMeta, noise_std: float = 0.0,
                     seed: int = 0) -> pd.DataFrame:
    """Several episodes as one trajectory table (episode = position in ``recs``)."""
    rng = np.random.default_rng(seed)
    return pd.concat([recording_frame(r, e, meta, noise_std, rng) for e, r in enumerate(recs)], ignore_index=True)
