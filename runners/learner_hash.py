"""A fingerprint of the learner: SHA-256 of every tensor of a TD3 after 300 updates on a fixed random buffer.

Refactors of the learner must leave it unchanged, bit for bit, at one torch and one CPU capability; run it before
and after and compare (the plain learner, and the quick preset's options).

Run: .venv/bin/python runners/learner_hash.py [--updates 300]
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from character_rl.cli import Parser, count_arg
from character_rl.config import load_config
from character_rl.env.layout import ACTION_DIM, N_REWARD_TERMS, POLICY_INPUT_DIM, CharacterSpace
from character_rl.rl.replay import ReplayBuffer
from character_rl.rl.td3 import TD3, TD3Config
from character_rl.rl.train import TrainConfig


def fingerprint(config: TD3Config, n_updates: int, seed: int = 0) -> str:
    """The hex digest of the learner's state after ``n_updates`` updates (batches drawn from a seeded buffer)."""
    rng = np.random.default_rng(seed)
    rows = 20_000
    buffer = ReplayBuffer(rows, seed=seed)
    buffer.add_batch(rng.uniform(-1, 1, (rows, POLICY_INPUT_DIM)), rng.uniform(-1, 1, (rows, ACTION_DIM)),
                     rng.normal(size=(rows, N_REWARD_TERMS)), rng.uniform(-1, 1, (rows, POLICY_INPUT_DIM)),
                     rng.random(rows) < 0.01)
    learner = TD3(config, CharacterSpace(), seed=seed)
    for _ in range(n_updates):
        learner.update(buffer.sample(config.batch_size))
    digest = hashlib.sha256()
    for net in (learner.actor, learner.actor_target, learner.critic, learner.critic_target):
        for name, tensor in sorted(net.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()


def main(argv: Sequence[str] | None = None) -> None:
    """Print both fingerprints; bad input is one line ``error: ...`` and exit code 2."""
    parser = Parser(prog=Path(__file__).name, description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=count_arg, default=300, help="gradient updates (default 300)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for name, config in (("plain", TD3Config()), ("quick", load_config(TrainConfig, preset="quick").td3)):
        print(f"{name}: {fingerprint(config, args.updates)}")


if __name__ == "__main__":
    main()
