"""Experiment: the smoothed states' segment offsets as random effects, estimated jointly with c.

The standard estimate takes the smoother's states as exact; its errors at noise >= 0.05 come from the
smoother's error, which inside a segment is mostly one offset per observation value (``docs/results.md``).
Here every (vehicle, observation value, segment) gets an offset ``delta`` in units of the smoother's std with
a standard-normal prior; starting from the standard estimate, Adam minimises
``NLL(c; states + std * delta) + 0.5 * sum(delta^2)`` over c and the offsets together (MAP), by autograd
through the reference NLL (slow: ~1 min per 21 vehicles x 3000 samples x 300 steps on 2 threads). A control
run (``--offset-lr 0``) continues the optimisation of c alone, the same way. Prints each episode's accuracy of
the agents and the pooled one.

Run: .venv/bin/python runners/state_offsets.py TRAJECTORIES [--policy P] [--steps 300] [--offset-lr 0.05] [--c-lr 3e-3]
(trajectories from ``character-rl rollout --agents 12 --noise 0.05 ...``)
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from character_rl.cli import Parser, count_arg
from character_rl.env.layout import OBS_DIM, CharacterSpace
from character_rl.inference.estimator import EstimatorConfig, estimate_characters, state_error_groups
from character_rl.inference.export import accuracy_percent
from character_rl.inference.likelihood import negative_log_likelihood, unscale_character
from character_rl.inference.samples import TargetSamples, samples_from_trajectories
from character_rl.inference.smoothing import SmootherConfig, smooth_trajectories
from character_rl.rl.policy import Policy
from character_rl.rl.policy_env import load_policy
from character_rl.scenario.files import check_positive, check_range
from character_rl.trajectories.read import read_any_trajectories
from character_rl.trajectories.schema import CHARACTER_COLUMNS, SUFFIXES, TrajectoryMeta


def with_offsets(policy: Policy, target: TargetSamples, c_start: np.ndarray, steps: int, c_lr: float,
                 offset_lr: float, sigma: float) -> np.ndarray:
    """MAP characters [V, 3] with the state offsets as standard-normal random effects (module docstring),
    under the observer noise std ``sigma`` (scaled acceleration units)."""
    samples, space = target.samples, policy.character_space
    if samples.obs_std is None or samples.obs_segment is None:
        raise ValueError("trajectories: no smoother std columns; the offsets need smoothed states")
    v, n = samples.mask.shape
    key = state_error_groups(samples.obs_segment)
    delta = torch.zeros(v, int(key.max()) + 1, requires_grad=True)
    u = torch.tensor(space.scale(c_start), dtype=torch.float32).requires_grad_(True)
    optimiser = torch.optim.Adam([{"params": [u], "lr": c_lr}, {"params": [delta], "lr": offset_lr}])
    std = samples.obs_std.reshape(v, -1)
    for _ in range(steps):
        optimiser.zero_grad()
        shift = (std * torch.gather(delta, 1, key)).reshape(v, n, OBS_DIM)
        shifted = dataclasses.replace(samples, obs_scaled=(samples.obs_scaled + shift).clamp(-1.0, 1.0))
        c = unscale_character(u, space)
        loss = negative_log_likelihood(policy.actor, c, shifted, space, sigma).sum() + 0.5 * delta.pow(2).sum()
        loss.backward()
        optimiser.step()
        with torch.no_grad():
            u.clamp_(-1.0, 1.0)
    return unscale_character(u.detach(), space).numpy().astype(np.float64)


def main(argv: Sequence[str] | None = None) -> None:
    """Run the experiment; bad input is one line ``error: ...`` and exit code 2, before any work."""
    parser = Parser(prog=Path(__file__).name, description=__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("trajectories", help="a trajectory file recorded with smoothing-ready noise (Parquet/CSV)")
    parser.add_argument("--policy", default=None, help="the policy that drove them (default: the shipped policy)")
    parser.add_argument("--steps", type=count_arg, default=300, help="Adam steps of the joint MAP (default 300)")
    parser.add_argument("--c-lr", type=float, default=3e-3, help="learning rate of scaled c, > 0 (default 3e-3)")
    parser.add_argument("--offset-lr", type=float, default=0.05,
                        help="learning rate of the offsets, >= 0; 0 = the control run, c alone (default 0.05)")
    args = parser.parse_args(argv)
    try:
        policy, df, meta = checked_inputs(args)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # flat-curvature notices
            run(args, policy, df, meta)
    except (ValueError, OSError) as exc:
        parser.error(str(exc))


def checked_inputs(args: argparse.Namespace) -> tuple[Policy, pd.DataFrame, TrajectoryMeta]:
    """The options checked, the policy and the trajectories read (ValueError naming the bad one)."""
    check_positive("--c-lr", args.c_lr)
    check_range("--offset-lr", args.offset_lr, low=0.0)
    path = Path(args.trajectories)
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"trajectories: {path} must be a trajectory table ({', '.join(SUFFIXES)}), got suffix "
                         f"{path.suffix.lower() or 'none'!r}")
    policy = load_policy(args.policy)
    df, meta = read_any_trajectories(path, policy=policy)
    if not df[list(CHARACTER_COLUMNS)].notna().all(axis=1).any():
        raise ValueError(f"trajectories: {path} holds no vehicle of known character (c1, c2, c3) to measure the "
                         "accuracy on; record agents with character-rl rollout --agents 12 --noise 0.05 ...")
    return policy, df, meta


def run(args: argparse.Namespace, policy: Policy, df: pd.DataFrame, meta: TrajectoryMeta) -> None:
    """Estimate every episode both ways and print the accuracies (module docstring)."""
    space: CharacterSpace = policy.character_space
    pooled: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for episode in sorted(int(e) for e in df["episode"].unique()):
        # the per-vehicle smoother, whose segment offsets this models (the default pools the scene instead)
        target = samples_from_trajectories(df, meta, episode=episode, smoother=functools.partial(
            smooth_trajectories, config=SmootherConfig(scene=False)))
        agents = ~np.isnan(target.truth).any(axis=1)
        standard = estimate_characters(policy.actor, space, target.samples, EstimatorConfig(), progress=False).c_hat
        joint = with_offsets(policy, target, standard, args.steps, args.c_lr, args.offset_lr, EstimatorConfig().sigma)
        pooled.append((standard[agents], joint[agents], target.truth[agents]))
        print(f"episode {episode}: standard {accuracy_percent(standard[agents], target.truth[agents], space):.2f} %, "
              f"with offsets {accuracy_percent(joint[agents], target.truth[agents], space):.2f} %", flush=True)
    standard, joint, truth = (np.concatenate(parts) for parts in zip(*pooled, strict=True))
    print(f"all {len(truth)} agents: standard {accuracy_percent(standard, truth, space):.2f} %, "
          f"with offsets {accuracy_percent(joint, truth, space):.2f} %")


if __name__ == "__main__":
    main()
