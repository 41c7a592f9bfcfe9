"""Collisions and SUMO's backstop with random agents: the safety layer with and without SUMO's own checks.

Every agent plays uniformly random proto-actions on the shipped ring (21 agents, no background traffic) for
``--steps`` steps per seed, in each of the settings below; per setting the script prints the agents' collisions,
the agent-steps on which SUMO changed the applied acceleration (its safe-speed backstop, ``backstop_accel``) and
the lane changes the safety layer approved that SUMO did not execute (``backstop_lane``), with their shares.

- ``layer+sumo``: the safety layer and SUMO's checks (speed mode 25, lane-change mode 512), the env's default;
- ``layer``: the safety layer alone, SUMO's checks off (speed mode 0, lane-change mode 0: ``sumo_checks=False``);
- ``none``: neither.

Run: .venv/bin/python runners/safety_counts.py [--seeds 3] [--steps 3000] [--settings layer+sumo layer none]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from character_rl.cli import Parser, count_arg
from character_rl.env.config import EnvConfig
from character_rl.env.core import RingTraffic
from character_rl.env.safety import SafetyConfig

SETTINGS = {
    "layer+sumo": EnvConfig(),
    "layer": EnvConfig(sumo_checks=False),
    "none": EnvConfig(safety=SafetyConfig(enabled=False)),
}


@dataclass
class Counts:
    """What random agents met in some episodes (sums over agent-steps)."""

    agent_steps: int = 0
    crashed: int = 0
    backstop_accel: int = 0  # SUMO changed the applied acceleration (by more than the env's tolerance)
    lane_approved: int = 0  # lane changes asked for and approved by the safety layer
    lane_overridden: int = 0  # of those, the ones SUMO did not execute

    def add(self, other: Counts) -> None:
        for name in vars(self):
            setattr(self, name, getattr(self, name) + getattr(other, name))

    @property
    def override_rate(self) -> float:
        return self.lane_overridden / max(self.lane_approved, 1)

    @property
    def backstop_accel_rate(self) -> float:
        return self.backstop_accel / max(self.agent_steps, 1)


def random_drive(config: EnvConfig, steps: int, seed: int = 0) -> Counts:
    """``steps`` steps of uniformly random proto-actions for every agent of ``config`` (seed: SUMO's, the
    placement's, the characters' and the actions')."""
    core = RingTraffic(config)
    rng = np.random.default_rng(seed)
    counts = Counts()
    try:
        core.reset(seed, config.character_space.sample(rng, config.n_agents), np.full(config.n_agents, 3.5))
        for _ in range(steps):
            n = int(core.alive.sum())
            if n == 0:
                break
            r = core.step(rng.uniform(-1, 1, size=(n, 2)))
            approved = (r.lane_requested != 0) & ~r.lane_refused & ~r.crashed
            counts.add(Counts(n, int(r.crashed.sum()), int(r.backstop_accel.sum()), int(approved.sum()),
                              int(r.backstop_lane.sum())))
        return counts
    finally:
        core.close()


def main(argv: Sequence[str] | None = None) -> None:
    """Print the counts per setting; bad input is one line ``error: ...`` and exit code 2."""
    parser = Parser(prog=Path(__file__).name, description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=count_arg, default=3, help="seeds 0..N-1 (default 3)")
    parser.add_argument("--steps", type=count_arg, default=3000, help="env steps per seed (default 3000)")
    parser.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS))
    args = parser.parse_args(argv)
    for name in args.settings:
        total = Counts()
        for seed in range(args.seeds):
            counts = random_drive(SETTINGS[name], args.steps, seed)
            print(f"{name} seed {seed}: {counts}", flush=True)
            total.add(counts)
        print(f"{name}: {total.crashed} collisions in {total.agent_steps:,} agent-steps; SUMO's backstop changed "
              f"the acceleration on {total.backstop_accel} ({100 * total.backstop_accel_rate:.3f} %) and did not "
              f"execute {total.lane_overridden} of {total.lane_approved:,} approved lane changes "
              f"({100 * total.override_rate:.2f} %)", flush=True)


if __name__ == "__main__":
    main()
