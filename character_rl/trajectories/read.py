"""Trajectories from a file of any kind the toolkit reads: its own tables (.parquet, .csv) or SUMO FCD output
(.xml, .xml.gz), checked against the policy that is to explain them."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from character_rl.env.config import EnvConfig
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import policy_env_config
from character_rl.scenario import kind_of
from character_rl.trajectories.fcd import read_fcd
from character_rl.trajectories.schema import SUFFIXES, TrajectoryMeta, check_step_length, read_trajectories


def world_of(path: str | Path, net: str | Path | None = None) -> str:
    """The world ("ring" or "roundabout") trajectories come from, without reading them: SUMO FCD output is the
    world of its ``net``'s scenario folder (a ring's net may stand alone); a table is a roundabout's when it has
    trips (the ``trip`` column). Names the shipped policy that explains them by default."""
    path = Path(path)
    if net is not None:
        folder = Path(net).parent
        return kind_of(folder) if (folder / "scenario.json").exists() else "ring"
    if not path.is_file() or path.suffix.lower() not in SUFFIXES:
        return "ring"  # read_any_trajectories names what is wrong with it
    if path.suffix.lower() == ".parquet":
        import pyarrow.parquet as pq

        columns = pq.read_schema(path).names
    else:
        columns = list(pd.read_csv(path, nrows=0).columns)
    return "roundabout" if "trip" in columns else "ring"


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
            raise ValueError("net: FCD input needs --net, the .net.xml of the run (a ring's, or a roundabout's in its "
                             "scenario folder)")
        env = EnvConfig() if policy is None else policy_env_config(policy)  # with the policy's C
        return read_fcd(path, net, env, v_target_mps=v_target_mps)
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
