"""Wall time of the character estimator at the paper's size: 21 vehicles x 3000 samples.

Data: one real rollout of ``--steps`` steps (default 3000) with the given policy (default: the shipped one)
in the env it was trained in; the first ``--vehicles`` vehicles of the episode
(learning agents first, then SUMO background vehicles: the estimator treats both alike) are the targets.
SUMO is closed before any timing.

Two timed runs on ``--threads`` torch threads (default: torch's, one per core; the estimate's large matrix
products use them all):

* paper budget: lr 1e-3, 200 Adam iterations, 1 random start (no grid scan), with ``lr_final`` so small
  that no row stops early, so exactly 200 steps are timed. Goal < 5 s.
* the default ``EstimatorConfig`` (restarts, adaptive step sizes, early stop). Goal < 30 s.

Each prints the wall time, the Adam steps of the longest best restart, the cost per (restart x vehicle x
sample) and step (exact for the fixed 200 steps; an upper bound for the default, whose loop may run a few
steps past its best restarts), the accuracy against the agents' true characters, and whether its goal is met.

Run: .venv/bin/python benchmarks/inference.py [--policy P] [--steps 3000] [--vehicles 21] [--threads N]
"""

from __future__ import annotations

import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from character_rl.cli import Parser, count_arg
from character_rl.inference.estimator import EstimatorConfig, estimate_characters
from character_rl.inference.export import accuracy_percent
from character_rl.inference.samples import TargetSamples, samples_from_trajectories
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import load_policy, policy_env_config
from character_rl.trajectories.rollout import RolloutSpec, record_rollouts

PAPER_BUDGET = EstimatorConfig(lr=1e-3, iterations=200, restarts=1, lr_final=1e-12, start_grid=0)
GOAL_SIZE = (21, 3000)  # (vehicles, samples per vehicle) the goals are set for: the paper's size
GOALS_S = {
    "paper budget (200 it x 1 restart)": (PAPER_BUDGET, 5.0),
    "default EstimatorConfig": (EstimatorConfig(), 30.0),
}


def rollout_targets(policy: Policy, steps: int, vehicles: int) -> TargetSamples:
    """Samples of the first ``vehicles`` vehicles (agents first) of one rollout of ``steps`` steps."""
    env = policy_env_config(policy, steps=steps)
    background = sum(group.count for group in env.background)
    if env.n_agents + background < vehicles:
        env = replace(env, n_agents=vehicles - background)
    df, meta = record_rollouts(policy, env, RolloutSpec(episodes=1, steps=steps), progress=False)
    ids = list(pd.unique(df.sort_values("is_agent", ascending=False, kind="stable")["vehicle_id"]))[:vehicles]
    return samples_from_trajectories(df, meta, replace(EstimatorConfig(), window=steps), vehicle_ids=ids)


def time_estimate(policy: Policy, target: TargetSamples, config: EstimatorConfig) -> dict[str, float]:
    """Wall time (s), Adam steps, cost per row-sample-step (us) and accuracy (%, agents) of one estimate."""
    started = time.perf_counter()
    with warnings.catch_warnings():  # flat-curvature notices: irrelevant to the timing
        warnings.simplefilter("ignore", UserWarning)
        result = estimate_characters(policy.actor, policy.character_space, target.samples, config, progress=False)
    seconds = time.perf_counter() - started
    steps = int(result.iterations.max())
    rows = config.restarts * target.samples.mask.numel()
    return {"seconds": seconds, "steps": steps, "us_per_row_step": 1e6 * seconds / max(steps, 1) / rows,
            "accuracy_pct": accuracy_percent(result.c_hat, target.truth, policy.character_space)}


def main() -> None:
    parser = Parser(prog="inference.py", description=__doc__.splitlines()[0])
    parser.add_argument("--policy", type=Path, default=None, help="policy file (default: the shipped policy)")
    parser.add_argument("--steps", type=count_arg, default=GOAL_SIZE[1],
                        help=f"rollout steps = samples per vehicle (default {GOAL_SIZE[1]})")
    parser.add_argument("--vehicles", type=count_arg, default=GOAL_SIZE[0],
                        help=f"target vehicles (default {GOAL_SIZE[0]})")
    parser.add_argument("--threads", type=count_arg, default=torch.get_num_threads(),
                        help="torch threads while estimating (default: one per core)")
    args = parser.parse_args()
    try:
        policy = load_policy(args.policy)
    except (ValueError, OSError) as exc:
        parser.error(str(exc))
    target = rollout_targets(policy, args.steps, args.vehicles)
    torch.set_num_threads(args.threads)
    n = target.samples.n_samples.numpy()
    at_goal_size = (target.samples.n_vehicles, int(n.min())) == GOAL_SIZE
    print(f"{target.samples.n_vehicles} vehicles x {int(np.median(n))} samples (min {n.min()}), "
          f"{args.threads} torch thread(s)")
    for name, (config, goal_s) in GOALS_S.items():
        r = time_estimate(policy, target, config)
        verdict = ("met" if r["seconds"] < goal_s else "NOT met") if at_goal_size else (
            f"not judged (the goal is for {GOAL_SIZE[0]} x {GOAL_SIZE[1]})")
        print(f"{name:<36} {r['seconds']:7.1f} s  {r['steps']:4d} steps  {r['us_per_row_step']:.2f} us/row-step  "
              f"accuracy {r['accuracy_pct']:.1f} %  goal < {goal_s:.0f} s: {verdict}")


if __name__ == "__main__":
    main()
