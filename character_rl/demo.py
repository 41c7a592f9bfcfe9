"""`make demo`: the whole pipeline on the shipped defaults, in a few minutes on 2 cores.

Build (or reuse) the default scenario, drive learning agents with random characters using the world's shipped
policy (21 beside the policy's SUMO background traffic on the ring, the policy's own count among the SUMO flows on
the roundabout), infer every agent's character from its observed trajectory with the states pooled over the scene
first (as ``character-rl infer`` does by default), write ``characters.csv`` and print true against estimated for
every agent. On the roundabout it also draws the drive (``roundabout.gif``, vehicles coloured by their estimates).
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
from character_rl.scenario import kind_of, resolve
from character_rl.scenario import load as load_scenario
from character_rl.trajectories.rollout import PAPER_AGENTS, RolloutSpec, record_rollouts
from character_rl.trajectories.schema import write_trajectories

RENDER_STEPS = 600  # of the drive the roundabout demo draws (60 s)


def run_demo(out: Path, scenario: Path | str | None = None, seed: int = 0, steps: int = 3000) -> Path:
    """Run the pipeline on ``scenario`` (a folder, or the shipped "ring" (None) or "roundabout"); return the path
    of the characters CSV."""
    start = time.perf_counter()
    if steps < (need := EstimatorConfig().min_samples):
        raise ValueError(f"steps: the demo infers characters from every agent's samples (one per step) and needs at "
                         f"least {need} steps, got {steps}")
    folder = resolve(scenario)
    world = kind_of(folder)
    policy = load_policy(None, folder)
    env = policy_env_config(policy, scenario=folder, n_agents=PAPER_AGENTS if world == "ring" else None, steps=steps)
    load_scenario(env.scenario).check(env, "--scenario")  # the policy's traffic and the agents fit, before any output
    out = output_folder(out)  # a file in the way or a read-only folder fails now, not after the drive
    parts = 4 if world == "roundabout" else 3
    traffic = (f"+{sum(g.count for g in env.background)} SUMO vehicles" if world == "ring"
               else "among the scenario's SUMO flows")
    print(f"1/{parts} driving {env.n_agents} agents with random characters ({traffic}) on {folder.name} for {steps} "
          f"steps with the shipped {world} policy")
    df, meta = record_rollouts(policy, env, RolloutSpec(steps=steps, seed=seed))
    trajectories = write_trajectories(df, meta, out / "trajectories.parquet")
    print(f"2/{parts} inferring the {env.n_agents} agents' characters from their {int(df['is_agent'].sum()):,} "
          f"observed samples, the states pooled over the scene ({len(df):,} samples of all vehicles) first")
    table = infer_characters(policy, df, meta, EstimatorConfig(), agents_only=True,
                             smoother=functools.partial(smooth_trajectories, config=SmootherConfig()))
    path = write_csv(table, out / "characters.csv")
    print(f"3/{parts} wrote {path} and {trajectories}")
    if world == "roundabout":
        from character_rl.analysis.render import RenderConfig, run_render

        gif = run_render(RenderConfig(trajectories=trajectories, out=out / "roundabout.gif", characters=path,
                                      steps=min(RENDER_STEPS, steps)), progress=False)
        print(f"4/{parts} drew the first {min(RENDER_STEPS, steps) // 10} s, the vehicles coloured by their "
              f"estimated characters: {gif}")
    print(f"done in {time.perf_counter() - start:.0f} s")
    return path
