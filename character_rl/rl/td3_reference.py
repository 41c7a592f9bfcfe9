"""Multi-character TD3 written the textbook way: autograd and ``torch.optim.Adam`` on the learner's networks.

The readable statement of what :class:`~character_rl.rl.td3.TD3` computes with its hand-written passes: the tests
hold the fast learner equal to it update by update (same networks and random stream,
:meth:`ReferenceTD3.from_learner`), and ``benchmarks/train_step.py`` times it as the yardstick of the learner's
speed. One update: relabel part of the batch with characters uniform in C; fit both critics to the clipped
double-Q target with target policy smoothing; every ``policy_delay`` updates, step the actor along Q1 and move
both targets by tau. The update in formulas: ``docs/math.md``.
"""

from __future__ import annotations

import copy

import torch

from character_rl.env.layout import ACTION_DIM, OBS_DIM, CharacterSpace
from character_rl.rl.networks import Actor, TwinCritic
from character_rl.rl.replay import Batch
from character_rl.rl.td3 import TD3, TD3Config

_C = slice(OBS_DIM, OBS_DIM + 3)  # the scaled character's columns of the policy input


class ReferenceTD3:
    """Autograd TD3 on its own copies of an actor and a twin critic; ``generator`` draws relabels and noise."""

    def __init__(self, config: TD3Config, space: CharacterSpace, actor: Actor, critic: TwinCritic,
                 generator: torch.Generator) -> None:
        self.config, self.generator = config, generator
        self.actor, self.critic = actor, critic
        self.actor_target = copy.deepcopy(actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(critic).requires_grad_(False)
        self.actor_optimizer = torch.optim.Adam(actor.parameters(), lr=config.actor_lr)
        self.critic_optimizer = torch.optim.Adam(critic.parameters(), lr=config.critic_lr)
        self.c_low = torch.tensor(space.low, dtype=torch.float32)
        self.c_high = torch.tensor(space.high, dtype=torch.float32)
        self.n_updates = 0

    @classmethod
    def from_learner(cls, td3: TD3) -> ReferenceTD3:
        """A reference at ``td3``'s state: copies of its networks (targets included) and of its random stream."""
        generator = torch.Generator()
        generator.set_state(td3._update_generator.get_state())
        reference = cls(td3.config, td3.character_space, copy.deepcopy(td3.actor), copy.deepcopy(td3.critic),
                        generator)
        reference.actor_target.load_state_dict(td3.actor_target.state_dict())
        reference.critic_target.load_state_dict(td3.critic_target.state_dict())
        reference.n_updates = td3.n_updates
        return reference

    @classmethod
    def new(cls, config: TD3Config, space: CharacterSpace, seed: int = 0) -> ReferenceTD3:
        """A fresh reference, initialised as a ``TD3(config, space, seed)`` is."""
        return cls.from_learner(TD3(config, space, seed))

    def weights(self, obs: torch.Tensor) -> torch.Tensor:
        """(c1, c2, c3, 1) per row, [B, 4]: the character read from x, unscaled from [-1, 1] to C."""
        c = self.c_low + (obs[:, _C] + 1.0) / 2.0 * (self.c_high - self.c_low)
        return torch.cat([c, torch.ones(len(obs), 1)], dim=1)

    def q(self, critic_out: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """Q from a critic's output, [..., B, 1]."""
        if self.config.decomposed_critic:
            return (critic_out * weights).sum(-1, keepdim=True)
        return critic_out

    def relabel(self, b: Batch) -> Batch:
        n = round(self.config.relabel_fraction * len(b))
        if n == 0:
            return b
        c_new = torch.rand(n, 3, generator=self.generator) * 2.0 - 1.0
        obs, next_obs = b.obs.clone(), b.next_obs.clone()
        obs[:n, _C], next_obs[:n, _C] = c_new, c_new
        return Batch(obs, b.action, b.reward_terms, next_obs, b.terminated)

    def update(self, b: Batch) -> None:
        cfg = self.config
        b = self.relabel(b)
        w = self.weights(b.obs)
        with torch.no_grad():
            noise = torch.randn(len(b), ACTION_DIM, generator=self.generator) * cfg.target_noise
            a_next = (self.actor_target(b.next_obs) + noise.clamp(-cfg.target_noise_clip, cfg.target_noise_clip))
            out_next = self.critic_target(b.next_obs, a_next.clamp(-1.0, 1.0))  # [2, B, outputs]
            q_next = self.q(out_next, w)
            smaller = torch.where(q_next[0] <= q_next[1], out_next[0], out_next[1])
            r = b.reward_terms if cfg.decomposed_critic else (b.reward_terms * w).sum(1, keepdim=True)
            y = r + cfg.gamma * (1.0 - b.terminated) * smaller
        critic_loss = ((self.critic(b.obs, b.action) - y) ** 2).mean(dim=(1, 2)).sum()
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        self.critic_optimizer.step()
        self.n_updates += 1
        if self.n_updates % cfg.policy_delay:
            return
        pre = self.actor.preactivation(b.obs)
        q1 = self.q(self.critic(b.obs, torch.tanh(pre)), w)[0]
        actor_loss = -q1.mean() + cfg.actor_preactivation_penalty * (pre**2).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        with torch.no_grad():
            for online, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
                for p, p_target in zip(online.parameters(), target.parameters(), strict=True):
                    p_target.lerp_(p, cfg.tau)
