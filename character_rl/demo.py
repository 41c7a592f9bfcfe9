"""`make demo`: the whole pipeline on the shipped defaults, in a few minutes on 2 cores.

Build (or reuse) the default scenario, drive 21 learning agents with random characters using the shipped
policy (beside the policy's SUMO background traffic), infer every agent's character from its observed
trajectory with the states pooled over the scene first (as ``character-rl infer`` does by default), write
``characters.csv`` and print true against estimated for every agent.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

from character_rl.atomic import write_csv
from character_rl.inference.estimator import EstimatorConfig
from character_rl.inference.infer import infer_characters
from character_rl.inference.smoothing import SmootherConfig, smooth_trajectories
from character_rl.paths import output_folder
from character_rl.rl.policy_env import load_policy, policy_env_config
from character_rl.scenario import default_scenario
from character_rl.scenario import load as load_scenario
from character_rl.trajectories.rollout import PAPER_AGENTS, RolloutSpec, record_rollouts
from character_rl.trajectories.schema import write_trajectories


def run_demo(out: Path, scenario: Path | None = None, seed: int = 0, steps: int = 3000) -> Path:
    """Run the pipeline; return the path of the characters CSV."""
    start = time.perf_counter()
    if steps < (need := EstimatorConfig().min_samples):
        raise ValueError(f"steps: the demo infers characters from every agent's samples (one per step) and needs at "
                         f"least {need} steps, got {steps}")
    scenario = scenario or default_scenario()
    policy = load_policy(None)
    env = policy_env_config(policy, scenario=scenario, n_agents=PAPER_AGENTS, steps=steps)
    load_scenario(env.scenario).check(env, "--scenario")  # the policy's traffic and the agents fit, before any output
    out = output_folder(out)  # a file in the way or a read-only folder fails now, not after the drive
    print(f"1/3 driving {PAPER_AGENTS} agents with random characters (+{sum(g.count for g in env.background)} SUMO "
          f"vehicles) on {scenario.name} for {steps} steps with the shipped policy")
    df, meta = record_rollouts(policy, env, RolloutSpec(steps=steps, seed=seed))
    write_trajectories(df, meta, out / "trajectories.parquet")
    print(f"2/3 inferring the {PAPER_AGENTS} agents' characters from their {int(df['is_agent'].sum()):,} observed "
          f"samples, the states pooled over the scene ({len(df):,} samples of all vehicles) first")
    table = infer_characters(policy, df, meta, EstimatorConfig(), agents_only=True,
                             smoother=functools.partial(smooth_trajectories, config=SmootherConfig()))
    path = write_csv(table, out / "characters.csv")
    print(f"3/3 wrote {path} and {out / 'trajectories.parquet'} in {time.perf_counter() - start:.0f} s")
    return path
