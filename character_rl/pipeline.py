"""The user-facing jobs behind the CLI: record trajectories with a policy, infer characters, export them."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from character_rl.atomic import atomic_output
from character_rl.config import from_dict
from character_rl.env.core import EnvConfig, RingTraffic, read_ring_scenario
from character_rl.inference.estimator import (
    EstimatorConfig,
    Smoother,
    estimate_characters,
    samples_from_trajectories,
)
from character_rl.inference.export import characters_frame, frame_arrays, summary_table, truth_line
from character_rl.inference.fcd import check_speed_scale, read_fcd
from character_rl.inference.record import recordings_frame, trajectory_meta
from character_rl.inference.schema import (
    TrajectoryMeta,
    check_output_path,
    check_target_velocities,
    numeric_column,
    write_trajectories,
)
from character_rl.joblog import JobLog
from character_rl.paths import default_scenario
from character_rl.rl.policy import Policy
from character_rl.rl.rollout import Recording, drive
from character_rl.scenario.population import check_ring_capacity
from character_rl.scenario.ring import RingGeometry

CHARACTER_FILE_COLUMNS = ("vehicle_id", "c1", "c2", "c3", "v_target")
PAPER_AGENTS = 21  # the paper's |E| = 21, as learning agents beside the policy's SUMO cars (rollout, demo default)


def load_policy(path: str | Path | None) -> Policy:
    """The policy at ``path``, or the shipped default."""
    return Policy.default() if path is None else Policy.load(path)


def policy_env_config(policy: Policy, scenario: str | Path | None = None, n_agents: int | None = None,
                      steps: int | None = None) -> EnvConfig:
    """The env the policy was trained in (its traffic mix), optionally on another scenario or agent count.

    Training-only devices are switched off: sensor noise (the agents perceive the true states; add noise to
    recordings with ``--noise`` instead).
    Another ``scenario`` must fit the policy's traffic (:func:`check_scenario_fits`; the count of learning agents
    is checked where it is final, as a characters file may set it), checked here, before any work or output.
    """
    raw = policy.metadata.get("config", {}).get("env")
    env = from_dict(EnvConfig, raw, "policy.env") if raw else EnvConfig()
    changes: dict[str, object] = {"observation_noise_std": 0.0}
    if scenario is not None:
        changes["scenario"] = str(scenario)
    if n_agents is not None:
        changes["n_agents"] = n_agents
    if steps is not None:
        changes["episode_steps"] = steps
    env = replace(env, **changes)
    if scenario is not None:
        check_scenario_fits(env, agents=False)
    return env


def check_scenario_fits(env: EnvConfig, agents: bool = True) -> None:
    """``env`` (a policy's: its background traffic and speed scale) can drive its scenario folder (default: the
    shipped ring): every background lane is one of the ring's lanes, its speed limit is v_max (m/s) and, with
    ``agents``, all vehicles, the ``n_agents`` learning agents too, fit on it. Otherwise one ValueError naming
    ``--scenario`` and what would fit, raised before any work or output; the env itself (:class:`RingTraffic`)
    checks them only once driving starts."""
    scenario = Path(env.scenario) if env.scenario else default_scenario()
    files = read_ring_scenario(scenario)["files"]  # a folder the env cannot drive at all fails here
    geometry = RingGeometry.from_net(scenario / files["net"])
    n_lanes = geometry.n_lanes
    population = env.population()
    if (beyond := population.lane_beyond(n_lanes)) is not None:
        i, lane = beyond
        group = env.background[i]
        need = max(max(g.lanes or (0,)) for g in env.background) + 1
        raise ValueError(f"--scenario: {scenario} has {n_lanes} lane(s), 0..{n_lanes - 1}; the policy was "
                         f"trained with background traffic on lane {lane} (background[{i}].lanes = "
                         f"{list(group.lanes or ())}, {group.count} SUMO car(s), in its config.env): drive it on a "
                         f"ring with at least {need} lanes (character-rl scenario ring --lanes {need}), or use a "
                         "policy trained without background traffic there")
    check_speed_scale(geometry, f"--scenario: {scenario}", env)
    if not agents:
        return
    try:
        check_ring_capacity(population, geometry.length_m, n_lanes)
    except ValueError as exc:
        raise ValueError(f"--scenario: {scenario} cannot hold {env.n_agents} learning agent(s) beside the policy's "
                         f"{sum(g.count for g in env.background)} SUMO car(s) ({exc})") from None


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
        raise ValueError(f"characters: c1..c3 must lie in C = [{list(space.low)}, {list(space.high)}]; vehicle "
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
    check_scenario_fits(env)
    core = RingTraffic(env)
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
        meta = trajectory_meta(env, core.sensing_range_m, core.n_lanes, str(core.scenario))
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


def infer_characters(policy: Policy, df: pd.DataFrame, meta: TrajectoryMeta, config: EstimatorConfig,
                     agents_only: bool = False, progress: bool = True,
                     smoother: Smoother | None = None, log: JobLog | None = None) -> pd.DataFrame:
    """Every vehicle's estimated character, episode by episode (an `episode` column when there are several).
    With ``log``, the episodes finished before an interrupt are taken from it and each new one is added as it
    ends.

    Runs on torch's threads (one per core by default): the estimate's large matrix products use them all
    (21 vehicles x 3000 samples, 200 iterations: 3.7 s on 2 threads, 6.5 s on 1; ``benchmarks/inference.py``).
    """
    frames = []
    episodes = sorted(int(e) for e in pd.unique(df["episode"]))
    if not episodes:
        raise ValueError("trajectories: the table holds no rows")
    done = {} if log is None else log.done
    for i, episode in enumerate(episodes):
        label = f"episode {episode} ({i + 1} of {len(episodes)})" if len(episodes) > 1 else "the trajectories"
        if (key := JobLog.key(episode)) in done:
            frames.append(pd.DataFrame(done[key]["rows"]))
            continue
        rows = df[df["episode"] == episode]
        ids = list(pd.unique(rows.loc[rows["is_agent"], "vehicle_id"])) if agents_only else None
        if progress:
            print(f"{label}: {'smoothing the states, then ' if smoother else ''}estimating the characters")
        target = samples_from_trajectories(rows, meta, config, episode=episode, vehicle_ids=ids, smoother=smoother)
        result = estimate_characters(policy.actor, policy.character_space, target.samples, config, progress)
        truth = target.truth if np.isfinite(target.truth).any() else None
        frame = characters_frame(result, target.vehicle_ids, truth)
        if len(episodes) > 1:
            frame.insert(0, "episode", episode)
        frames.append(frame)
        done[key] = {"rows": frame.to_dict(orient="records")}
        if log is not None:
            log.add(key, done[key])
        if progress:
            print(summary_table(result, target.vehicle_ids, policy.character_space, truth, sigma=config.sigma))
    table = pd.concat(frames, ignore_index=True)
    if progress and len(episodes) > 1 and "true_c1" in table:
        c_hat, se, truth = (frame_arrays(table, kind) for kind in ("estimate", "se", "truth"))
        print(f"all {len(episodes)} episodes, {len(table)} vehicle(s): "
              f"{truth_line(c_hat, se, truth, policy.character_space)}")
    return table


def read_any_trajectories(path: str | Path, net: str | Path | None = None, v_target_mps: float | None = None,
                          policy: Policy | None = None) -> tuple[pd.DataFrame, TrajectoryMeta]:
    """A trajectory table from our own files (.parquet/.csv) or from SUMO FCD output (.xml, needs ``net``).

    FCD input is observed through the env ``policy`` was trained in (:func:`policy_env_config`, with the
    policy's character space; :class:`EnvConfig`'s defaults without a policy), every vehicle with v* =
    ``v_target_mps`` (default: that env's). ``net`` and ``v_target_mps`` are for FCD input only: a table
    carries its own, so giving them with one is an error.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"trajectories: file not found: {path}")
    if path.suffix.lower() == ".xml" or path.name.lower().endswith(".xml.gz"):
        if net is None:
            raise ValueError("net: FCD input needs --net, the ring's .net.xml")
        env = EnvConfig() if policy is None else replace(policy_env_config(policy),
                                                         character_space=policy.character_space)
        return read_fcd(path, net, env, v_target_mps=v_target_mps)
    from character_rl.inference.schema import SUFFIXES, check_step_length, read_trajectories

    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"trajectories: {path} must be a trajectory table ({', '.join(SUFFIXES)}) or SUMO FCD "
                         f"output (.xml, .xml.gz); got suffix {path.suffix.lower() or 'none'!r}")
    if given := [name for name, value in (("--net", net), ("--target-velocity", v_target_mps)) if value is not None]:
        raise ValueError(f"{'/'.join(given)}: only for SUMO FCD input (.xml, .xml.gz); {path} is a trajectory table, "
                         "which carries its own network facts and v_target_mps: leave them out")
    df, meta = read_trajectories(path)
    if policy is not None:
        env = policy_env_config(policy)
        check_step_length(meta.dt_s, env.step_length_s, f"trajectories: {path}",
                          f"record them with a step of {env.step_length_s:g} s")
        _check_scales(meta, env, path)
    return df, meta


def _check_scales(meta: TrajectoryMeta, env: EnvConfig, path: Path) -> None:
    """A table's speed scale (m/s), acceleration bounds (m/s^2) and, where the policy fixed one, sensing range (m)
    must be the policy's: they scale its inputs and its acceleration proto-action."""
    pairs = [("v_max_mps", meta.v_max_mps, env.v_max_mps), ("a_min_mps2", meta.a_min_mps2, env.reward.a_min_mps2),
             ("a_max_mps2", meta.a_max_mps2, env.reward.a_max_mps2)]
    if env.sensing_range_m is not None:
        pairs.append(("sensing_range_m", meta.sensing_range_m, env.sensing_range_m))
    if wrong := [f"meta.{name} = {table:g} (the policy's: {own:g})" for name, table, own in pairs
                 if abs(table - own) > 1e-9 * max(1.0, abs(own))]:
        raise ValueError(f"trajectories: {path} has {', '.join(wrong)}; the policy's inputs and actions are scaled "
                         "by these, so its recordings must share them: record with the env the policy was trained in")


def write_csv(df: pd.DataFrame, path: str | Path) -> Path:
    """Write a table to CSV atomically."""
    with atomic_output(path) as tmp:
        df.to_csv(tmp, index=False)
    return Path(path)
