"""The ``rollout`` job: drive episodes with a policy and record them as a trajectory table. The agents' characters
come from a file (:data:`CHARACTER_FILE_COLUMNS`) or are drawn from C per episode; the episodes are driven without
noise, which is added when they become the table (:mod:`~character_rl.trajectories.table`)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from character_rl.env.config import EnvConfig
from character_rl.env.network import make_traffic
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import policy_env_config
from character_rl.scenario import load as load_scenario
from character_rl.trajectories.drive import Recording, drive
from character_rl.trajectories.schema import (
    TrajectoryMeta,
    check_output_path,
    check_target_velocities,
    numeric_column,
    write_trajectories,
)
from character_rl.trajectories.table import recordings_frame, trajectory_meta

CHARACTER_FILE_COLUMNS = ("vehicle_id", "c1", "c2", "c3", "v_target")
PAPER_AGENTS = 21  # the paper's |E| = 21, as learning agents beside the policy's SUMO cars (rollout, demo default)


def read_characters_file(path: str | Path, env: EnvConfig) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(vehicle ids, characters [n, 3], target velocities [n]) from a CSV with `vehicle_id, c1, c2, c3, v_target`."""
    try:
        df = pd.read_csv(path, dtype={"vehicle_id": str})
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise ValueError(f"characters: cannot read {path} ({exc})") from exc
    missing = [c for c in CHARACTER_FILE_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"characters: {path} lacks column(s) {missing}; needs {list(CHARACTER_FILE_COLUMNS)}")
    ids = df["vehicle_id"].fillna("").str.strip()
    if df.empty:
        raise ValueError(f"characters: {path} has no rows; it needs one row per learning agent")
    if (ids == "").any():
        raise ValueError(f"characters: {path} row {int(np.argmax(ids == '')) + 2} has no vehicle_id")
    if ids.duplicated().any():
        raise ValueError(f"characters: vehicle_id {ids[ids.duplicated()].iloc[0]!r} appears more than once in {path}; "
                         "each learning agent needs one row")
    columns = list(CHARACTER_FILE_COLUMNS)
    if (short := df[columns].isna().any(axis=1)).any():
        row = int(np.argmax(short))
        raise ValueError(f"characters: {path} row {row + 2} (vehicle {ids.iloc[row]!r}) has no value for "
                         f"{[c for c in columns if pd.isna(df[c].iloc[row])]}; every row needs {columns}")
    if clash := [v for v in ids if v.startswith("bg_")]:
        raise ValueError(f"characters: vehicle_id {clash[0]!r}: names starting with 'bg_' are the SUMO background "
                         "vehicles'")
    for column in ("c1", "c2", "c3", "v_target"):
        df[column] = numeric_column(df[column], f"characters: column {column!r} of {path}")
    df["vehicle_id"] = ids
    chars = df[["c1", "c2", "c3"]].to_numpy(dtype=np.float64)
    v = df["v_target"].to_numpy(dtype=np.float64)
    space = env.character_space
    if (bad := ~(np.isfinite(chars).all(axis=1) & space.contains(chars))).any():
        raise ValueError(f"characters: c1..c3 must lie in {space.describe()}; vehicle "
                         f"{ids.iloc[int(np.argmax(bad))]!r} has {chars[bad][0].tolist()}")
    check_target_velocities(v, env.v_max_mps, "characters", ids.tolist())
    return df["vehicle_id"].tolist(), chars, v


@dataclass(frozen=True)
class RolloutSpec:
    """What to record: episodes x steps, characters (file or random), observation noise, seed."""

    episodes: int = 1
    steps: int = 3000
    characters_file: str | None = None
    noise_std: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes: must be >= 1, got {self.episodes}")
        if self.steps < 2:
            raise ValueError(f"steps: must be >= 2 (steps of 0.1 s per episode), got {self.steps}")
        if not 0 <= self.noise_std <= 1:
            raise ValueError(f"noise: must be in [0, 1] (scaled observation units), got {self.noise_std}")


def record_recordings(policy: Policy, env: EnvConfig, spec: RolloutSpec,
                      progress: bool = True) -> tuple[list[Recording], TrajectoryMeta]:
    """Drive ``spec.episodes`` noise-free episodes with the policy; characters from the file or drawn per episode."""
    names = None
    if spec.characters_file:
        names, chars_fixed, v_fixed = read_characters_file(spec.characters_file, env)
        env = replace(env, n_agents=len(names))
    load_scenario(env.scenario).check(env, "--scenario")
    core = make_traffic(env)
    recs: list[Recording] = []
    bar = tqdm(total=spec.episodes * spec.steps, desc="rollout", unit="step", disable=not progress)
    try:
        for e in range(spec.episodes):
            bar.set_postfix(episode=f"{e + 1}/{spec.episodes}", refresh=False)
            rng = np.random.default_rng([spec.seed, e])
            if names is None:
                chars = env.character_space.sample(rng, env.n_agents)
                v_target = np.full(env.n_agents, env.v_target_mps)
            else:
                chars, v_target = chars_fixed, v_fixed
            rec = drive(env, policy.act, chars, v_target, int(rng.integers(2**31 - 1)), spec.steps, core=core,
                        on_step=bar.update)
            bar.update((e + 1) * spec.steps - bar.n)  # an episode every agent left early still counts whole
            if names is not None:
                rename = dict(zip(core.agent_ids, names, strict=True))
                rec.vehicle_ids = [rename.get(v, v) for v in rec.vehicle_ids]
            recs.append(rec)
        meta = trajectory_meta(env, core.sensing_range_m, core.n_lanes, str(core.scenario.path))
    finally:
        bar.close()
        core.close()
    return recs, meta


def record_rollouts(policy: Policy, env: EnvConfig, spec: RolloutSpec,
                    progress: bool = True) -> tuple[pd.DataFrame, TrajectoryMeta]:
    """The trajectory table (with ``spec.noise_std`` on the observations) of :func:`record_recordings`."""
    recs, meta = record_recordings(policy, env, spec, progress)
    return recordings_frame(recs, meta, spec.noise_std, spec.seed), meta


def rollout_to_file(policy: Policy, env: EnvConfig, spec: RolloutSpec, out: str | Path,
                    progress: bool = True) -> Path:
    """Record and write trajectories (Parquet or CSV by suffix), atomically."""
    check_output_path(out)
    df, meta = record_rollouts(policy, env, spec, progress)
    return write_trajectories(df, meta, out)


def run_rollout(policy: Policy, spec: RolloutSpec, out: str | Path, scenario: str | Path | None = None,
                agents: int | None = None, progress: bool = True) -> Path:
    """The ``rollout`` job: drive ``spec`` with ``policy`` in its env (on ``scenario``, None: the policy's) with
    ``agents`` learning agents (None: :data:`PAPER_AGENTS`; a characters file sets them itself) and write the
    trajectories to ``out`` (Parquet or CSV by suffix)."""
    if spec.characters_file is not None and agents is not None:
        raise ValueError("--agents: a characters file sets the learning agents (one per row); give one or the other")
    env = policy_env_config(policy, scenario=scenario, n_agents=PAPER_AGENTS if agents is None else agents,
                            steps=spec.steps)
    return rollout_to_file(policy, env, spec, out, progress)
