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

import numpy as np
import torch

from character_rl.env.layout import OBS_DIM, CharacterSpace
from character_rl.inference.estimator import (
    EstimatorConfig,
    TargetSamples,
    estimate_characters,
    samples_from_trajectories,
    state_error_groups,
)
from character_rl.inference.export import accuracy_percent
from character_rl.inference.likelihood import negative_log_likelihood, unscale_character
from character_rl.inference.schema import read_trajectories
from character_rl.inference.smoothing import SmootherConfig, smooth_trajectories
from character_rl.pipeline import load_policy
from character_rl.rl.policy import Policy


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("trajectories", help="a trajectory file recorded with smoothing-ready noise (Parquet/CSV)")
    parser.add_argument("--policy", default=None, help="the policy that drove them (default: the shipped policy)")
    parser.add_argument("--steps", type=int, default=300, help="Adam steps of the joint MAP (default 300)")
    parser.add_argument("--c-lr", type=float, default=3e-3, help="learning rate of scaled c (default 3e-3)")
    parser.add_argument("--offset-lr", type=float, default=0.05,
                        help="learning rate of the offsets; 0 = the control run, c alone (default 0.05)")
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)  # flat-curvature notices
    policy = load_policy(args.policy)
    space: CharacterSpace = policy.character_space
    df, meta = read_trajectories(args.trajectories)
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
