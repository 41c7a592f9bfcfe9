"""Multi-character TD3 (SPEC §7, appendix C.1, Algorithm 1): one actor and one twin critic for every character.

The reward is rebuilt from the stored terms, R = c . (R1, R2, R3) + r_fail, with c read from the policy input.
Beside the paper's plain form: character relabelling (``relabel_fraction``), the decomposed critic
(``decomposed_critic``: Psi(x, a) in R^4, Q = c . Psi[:3] + Psi[3]) and a pre-activation penalty in the actor
loss. TD3 as in Fujimoto et al. (2018). The update runs the hand-written passes of
:mod:`character_rl.rl.networks` on reused buffers; :mod:`character_rl.rl.td3_reference` states the same
algorithm with autograd, and the tests hold the two equal.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from character_rl.config import from_dict
from character_rl.env.layout import ACTION_DIM, N_REWARD_TERMS, OBS_DIM, POLICY_INPUT_DIM, CharacterSpace
from character_rl.rl.networks import (
    Actor,
    StackedMLP,
    Trace,
    TracedPass,
    TwinCritic,
    check_hidden,
    select_members,
)
from character_rl.rl.replay import Batch

_CHARACTER_SLICE = slice(OBS_DIM, OBS_DIM + 3)  # columns of the scaled character c in the policy input
_ACTION_LOW = torch.full((1, ACTION_DIM), -1.0)  # per-dimension proto-action bounds (acceleration, lane)
_ACTION_HIGH = torch.full((1, ACTION_DIM), 1.0)


def _require(ok: bool, name: str, allowed: str, value: object) -> None:
    if not ok:
        raise ValueError(f"{name}: expected {allowed}, got {value!r}")


@dataclass(frozen=True)
class TD3Config:
    """TD3 hyperparameters; defaults are the paper's (appendix C.1). Proto-actions are in [-1, 1]."""

    gamma: float = 0.99  # discount factor
    tau: float = 1e-3  # soft update rate of the target networks
    policy_delay: int = 2  # critic updates per actor (and target) update
    target_noise: float = 0.2  # std of the target policy smoothing noise
    target_noise_clip: float = 0.5  # that noise is clipped to +-this
    batch_size: int = 128  # transitions per gradient update
    actor_lr: float = 5e-4
    critic_lr: float = 5e-4
    hidden: tuple[int, ...] = (64, 64)  # hidden layer widths of actor and critics (ReLU)
    sigma_acceleration: float = 0.1  # exploration noise std on the acceleration proto-action (sigma1)
    sigma_lane: float = 0.6  # exploration noise std on the lane proto-action (sigma2)
    relabel_fraction: float = 0.0  # share of each batch given fresh characters c' (drawn like C.sample)
    decomposed_critic: bool = False  # critic predicts one value per reward term
    actor_preactivation_penalty: float = 0.0  # weight of mean(pre-tanh actor output^2) in the actor loss

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(self.hidden))
        _require(0.0 <= self.gamma < 1.0, "gamma", "a number in [0, 1)", self.gamma)
        _require(0.0 < self.tau <= 1.0, "tau", "a number in (0, 1]", self.tau)
        for name in ("policy_delay", "batch_size"):
            value = getattr(self, name)
            _require(isinstance(value, int) and value >= 1, name, "an integer >= 1", value)
        for name in ("target_noise", "target_noise_clip", "sigma_acceleration", "sigma_lane"):
            _require(getattr(self, name) >= 0.0, name, "a number >= 0", getattr(self, name))
        for name in ("actor_lr", "critic_lr"):
            _require(getattr(self, name) > 0.0, name, "a number > 0", getattr(self, name))
        object.__setattr__(self, "hidden", check_hidden(self.hidden))
        _require(0.0 <= self.relabel_fraction <= 1.0, "relabel_fraction", "a number in [0, 1]", self.relabel_fraction)
        _require(isinstance(self.decomposed_critic, bool), "decomposed_critic", "true or false", self.decomposed_critic)
        penalty = self.actor_preactivation_penalty
        _require(penalty >= 0.0, "actor_preactivation_penalty", "a number >= 0", penalty)


class FlatAdam:
    """Adam (Kingma & Ba 2015, PyTorch's defaults) on one flat parameter tensor, in five in-place ops.

    Written out rather than ``torch.optim.Adam``: with one tensor per network the optimiser's per-step
    Python bookkeeping costs several times the arithmetic.
    """

    def __init__(
        self, param: torch.Tensor, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8
    ) -> None:
        self.param, self.lr, self.betas, self.eps = param, lr, betas, eps
        self.exp_avg = torch.zeros_like(param)
        self.exp_avg_sq = torch.zeros_like(param)
        self.steps = 0

    def step(self, grad: torch.Tensor) -> None:
        """One update of ``param`` along ``grad`` (same shape; overwritten as scratch)."""
        beta1, beta2 = self.betas
        self.steps += 1
        self.exp_avg.lerp_(grad, 1.0 - beta1)
        self.exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1.0 - beta2)
        # param -= lr / bc1 * m / (sqrt(v / bc2) + eps), with the bias corrections bc folded into scalars.
        bc2_sqrt = math.sqrt(1.0 - beta2**self.steps)
        denom = torch.sqrt(self.exp_avg_sq, out=grad).add_(self.eps * bc2_sqrt)  # grad is spent: reuse it
        self.param.addcdiv_(self.exp_avg, denom, value=-self.lr * bc2_sqrt / (1.0 - beta1**self.steps))

    def state_dict(self) -> dict[str, object]:
        return {"exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq, "steps": self.steps}

    def load_state_dict(self, state: dict[str, object]) -> None:
        self.exp_avg.copy_(state["exp_avg"])  # type: ignore[arg-type]
        self.exp_avg_sq.copy_(state["exp_avg_sq"])  # type: ignore[arg-type]
        self.steps = int(state["steps"])  # type: ignore[call-overload]


class _Learned:
    """One network being learned: online and target copies, Adam, gradient buffer, cached layer views."""

    def __init__(self, online: StackedMLP, target: StackedMLP, lr: float) -> None:
        # Views stay valid: Adam steps, soft updates and load_state_dict all write in place.
        flat, target_flat = online.flat.detach(), target.flat.detach()
        self.optimizer = FlatAdam(flat, lr)
        self.grad = torch.zeros_like(flat)
        self.layers = online.layers(flat)
        self.target_layers = target.layers(target_flat)
        self.grad_layers = online.layers(self.grad)
        self._flat, self._target_flat = flat, target_flat

    def step(self) -> None:
        """Adam step on the gradient the traced backward wrote into ``self.grad``."""
        self.optimizer.step(self.grad)

    def soft_update(self, tau: float) -> None:
        """target <- target + tau * (online - target)."""
        self._target_flat.lerp_(self._flat, tau)


class _Passes:
    """The traced passes of one batch size, sharing buffers wherever they do not overlap in time.

    All passes read one input matrix [B, 21]: column 0 ones, then the policy input x (18 columns, the
    actor's whole input; 20 with route inputs), then the proto-action a (2 columns, the critics' last inputs).
    """

    def __init__(self, actor: _Learned, critic: _Learned, batch: int, input_dim: int) -> None:
        critic_trace = Trace(critic.layers, batch)
        x = critic_trace.x
        self.policy_input, self.action = x[:, 1 : 1 + input_dim], x[:, 1 + input_dim :]
        actor_trace = Trace(actor.layers, batch, x[:, : 1 + input_dim], critic_trace.scratch)
        self.actor_target = TracedPass(actor.target_layers, actor_trace)  # on x'
        self.critic_target = TracedPass(critic.target_layers, critic_trace)  # on (x', a')
        self.critic = TracedPass(critic.layers, critic_trace)  # on (x, a)
        self.actor = TracedPass(actor.layers, actor_trace)  # on x
        members = slice(0, 1)  # critic 1 on (x, pi(x))
        self.critic1 = TracedPass(select_members(critic.layers, members), critic_trace.select(members))


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed))


class TD3:
    """The multi-character TD3 learner: ``actor`` (collection plays it with :func:`~character_rl.rl.collect.explore`'s
    noise), ``update`` for one gradient update."""

    def __init__(self, config: TD3Config, character_space: CharacterSpace, seed: int = 0,
                 input_dim: int = POLICY_INPUT_DIM) -> None:
        """``input_dim``: the numbers in a policy input, 18, or 20 with route inputs
        (``EnvConfig.policy_input_dim``)."""
        self.config = config
        self.character_space = character_space
        # Three states, so that a seed gives the networks and updates it always gave; the third is unused.
        init_seed, update_seed, _ = np.random.SeedSequence(seed).generate_state(3)
        init = _generator(init_seed)
        n_outputs = N_REWARD_TERMS if config.decomposed_critic else 1
        self.actor = Actor(config.hidden, init, input_dim)
        self.critic = TwinCritic(config.hidden, n_outputs, init, input_dim)
        self._action_columns = slice(input_dim, input_dim + ACTION_DIM)  # of the critic's input [x, a]
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self._actor = _Learned(self.actor.mlp, self.actor_target.mlp, config.actor_lr)
        self._critic = _Learned(self.critic.mlp, self.critic_target.mlp, config.critic_lr)
        self._update_generator = _generator(update_seed)
        low, high = character_space.low_array[None], character_space.high_array[None]
        self._c_mid = torch.tensor((low + high) / 2, dtype=torch.float32)  # [1, 3]
        self._c_half = torch.tensor((high - low) / 2, dtype=torch.float32)
        fixed = list(character_space.fixed_components)  # held at `others` on an axis: relabelling keeps them there
        held = character_space.scale(np.full(3, character_space.others))[fixed]
        self._c_fixed = fixed, torch.tensor(held, dtype=torch.float32)
        self._passes: dict[int, _Passes] = {}
        self.n_updates = 0

    # ----- rewards and characters ---------------------------------------------------------------------
    def term_weights(self, obs: torch.Tensor) -> torch.Tensor:
        """Weights (c1, c2, c3, 1) of the reward terms, [B, 4], with c unscaled from ``obs[:, 14:17]``."""
        weights = torch.ones(obs.shape[0], N_REWARD_TERMS)
        torch.addcmul(self._c_mid, obs[:, _CHARACTER_SLICE], self._c_half, out=weights[:, :3])
        return weights

    def rewards(self, batch: Batch, weights: torch.Tensor | None = None) -> torch.Tensor:
        """R = c . (R1, R2, R3) + r_fail of every transition, [B, 1] (``weights``: its :meth:`term_weights`)."""
        return _weighted_sum(batch.reward_terms, self.term_weights(batch.obs) if weights is None else weights)

    def relabel(self, batch: Batch) -> Batch:
        """A copy of ``batch`` whose first round(relabel_fraction * B) rows have fresh characters c'.

        c' is drawn like :meth:`CharacterSpace.sample` draws (uniform in C is uniform in [-1, 1] after
        scaling; on an axis the other two weights stay at 0) and replaces the scaled character in both x and x';
        the reward follows, since it is always recomputed from the terms. Rows are in random order already.
        """
        n = round(self.config.relabel_fraction * len(batch))
        if n == 0:
            return batch
        c_scaled = torch.rand(n, 3, generator=self._update_generator).mul_(2.0).sub_(1.0)
        fixed, value = self._c_fixed
        if fixed:
            c_scaled[:, fixed] = value
        obs, next_obs = batch.obs.clone(), batch.next_obs.clone()
        obs[:n, _CHARACTER_SLICE] = c_scaled
        next_obs[:n, _CHARACTER_SLICE] = c_scaled
        return dataclasses.replace(batch, obs=obs, next_obs=next_obs)

    @torch.no_grad()
    def q_values(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Both critics' Q(x, a), [2, B, 1] (for the decomposed critic, c . Psi[:3] + Psi[3]): for looking at
        a learner; the update computes the same on its traced passes."""
        out = self.critic(obs, action)
        if self.config.decomposed_critic:
            return _weighted_sum(out, self.term_weights(obs))
        return out

    # ----- learning ---------------------------------------------------------------------------------------
    @torch.no_grad()
    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient update of the critics (and, every ``policy_delay`` calls, of the actor and targets).

        Returns ``critic_loss`` (one number: the sum over both critics of the mean squared TD error, the mean
        taken over the batch and, for the decomposed critic, its four terms), ``q_mean`` (mean Q of both critics
        on the batch) and, when the actor was updated, ``actor_loss`` (-mean Q1(x, pi(x)) plus the pre-activation
        penalty).
        """
        batch = self.relabel(batch)
        passes = self._passes_for(len(batch))
        weights = self.term_weights(batch.obs)
        y = self._td_target(batch, weights, passes)
        metrics = self._update_critic(batch, y, weights, passes)
        self.n_updates += 1
        if self.n_updates % self.config.policy_delay == 0:
            metrics["actor_loss"] = self._update_actor(weights, passes)
            self._actor.soft_update(self.config.tau)
            self._critic.soft_update(self.config.tau)
        return metrics

    def _passes_for(self, batch_size: int) -> _Passes:
        if batch_size not in self._passes:
            self._passes[batch_size] = _Passes(self._actor, self._critic, batch_size, self.actor.input_dim)
        return self._passes[batch_size]

    def _td_target(self, batch: Batch, weights: torch.Tensor, passes: _Passes) -> torch.Tensor:
        """y = r + gamma (1 - terminated) min_i Q_target_i(x', a'), a' = pi_target(x') + clipped noise, [B, 1]; for
        the decomposed critic, y = (R1, R2, R3, r_fail) + gamma (1 - terminated) Psi_target_j(x', a') [B, 4], where j is
        the twin with the smaller c . Psi_target (it supplies the whole vector)."""
        cfg = self.config
        noise = torch.randn(len(batch), ACTION_DIM, generator=self._update_generator)
        noise.mul_(cfg.target_noise).clamp_(-cfg.target_noise_clip, cfg.target_noise_clip)
        passes.policy_input.copy_(batch.next_obs)
        pre = passes.actor_target.forward()[0]
        torch.clamp(torch.tanh(pre).add_(noise), _ACTION_LOW, _ACTION_HIGH, out=passes.action)
        q_next = passes.critic_target.forward()
        discount = (1.0 - batch.terminated).mul_(cfg.gamma)
        terms = batch.reward_terms
        if cfg.decomposed_critic:
            # The twin with the smaller Q = c . Psi supplies the whole vector Psi of the target.
            q_sum = _weighted_sum(q_next, weights)
            smaller = torch.where(q_sum[0] <= q_sum[1], q_next[0], q_next[1])
            return torch.addcmul(terms, discount, smaller)
        return torch.addcmul(self.rewards(batch, weights), discount, q_next.amin(0))

    def _update_critic(self, batch: Batch, y: torch.Tensor, weights: torch.Tensor, passes: _Passes) -> dict[str, float]:
        """Step both critics along the gradient of their summed mean squared TD errors against ``y``."""
        passes.policy_input.copy_(batch.obs)
        passes.action.copy_(batch.action)
        q = passes.critic.forward()
        q_mean = float((_weighted_sum(q, weights) if self.config.decomposed_critic else q).mean())
        error = (q - y).view(-1)
        per_critic = error.numel() // q.shape[0]
        loss = float(error.dot(error)) / per_critic
        passes.critic.backward(error.mul_(2.0 / per_critic).view(q.shape), self._critic.grad_layers)
        self._critic.step()
        return {"critic_loss": loss, "q_mean": q_mean}

    def _update_actor(self, weights: torch.Tensor, passes: _Passes) -> float:
        """Step the actor along grad of -mean Q1(x, pi(x)) (+ penalty * mean pre^2); returns that loss.

        Runs on the policy input the critic update left in the passes' input matrix.
        """
        n = weights.shape[0]
        pre = passes.actor.forward()[0]
        # tanh into a contiguous tensor, then one copy: written straight into the strided action columns it
        # takes far longer (the same values either way).
        action = passes.action.copy_(torch.tanh(pre))
        q1 = passes.critic1.forward()
        if self.config.decomposed_critic:
            q1_value, grad_q1 = _weighted_sum(q1, weights), weights.mul(-1.0 / n).unsqueeze(0)
        else:
            q1_value, grad_q1 = q1, torch.full_like(q1, -1.0 / n)
        grad_action = passes.critic1.backward(grad_q1, input_columns=self._action_columns)[0]  # type: ignore[index]
        loss = -float(q1_value.mean())
        grad_pre = grad_action.mul_(1.0 - action.square())
        penalty = self.config.actor_preactivation_penalty
        if penalty > 0.0:
            # d/dpre of penalty * mean over the B x 2 entries of pre^2 (pre is [B, 2], one column per output)
            grad_pre.add_(pre, alpha=penalty / n)
            loss += penalty * float(pre.square().mean())
        passes.actor.backward(grad_pre.unsqueeze(0), self._actor.grad_layers)
        self._actor.step()
        return loss

    # ----- checkpoints --------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, object]:
        """Networks, targets, optimisers, generator states and update counter (``torch.save``-able;
        tensors share memory with the learner, so save before the next update)."""
        return {
            "config": dataclasses.asdict(self.config),
            "character_space": character_space_state(self.character_space),
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self._actor.optimizer.state_dict(),
            "critic_optimizer": self._critic.optimizer.state_dict(),
            "update_generator": self._update_generator.get_state(),
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Resume exactly from :meth:`state_dict` of a learner with the same config and character space."""
        check_same_config(state, self.config)
        saved_space, space = state["character_space"], character_space_state(self.character_space)
        if saved_space != space:
            raise ValueError(f"character_space: the checkpoint has {saved_space}, this learner {space}")
        for name in ("actor", "actor_target", "critic", "critic_target"):
            getattr(self, name).load_state_dict(state[name])
        self._actor.optimizer.load_state_dict(state["actor_optimizer"])  # type: ignore[arg-type]
        self._critic.optimizer.load_state_dict(state["critic_optimizer"])  # type: ignore[arg-type]
        self._update_generator.set_state(state["update_generator"])  # type: ignore[arg-type]
        self.n_updates = int(state["n_updates"])  # type: ignore[call-overload]


def check_same_config(state: dict[str, object], config: TD3Config) -> None:
    """One ValueError naming every ``td3.*`` option in which ``config`` differs from the checkpoint's learner
    ``state`` (a :meth:`TD3.state_dict`), with both values: a learner resumes only with its own options."""
    saved = from_dict(TD3Config, state["config"], "checkpoint td3")  # type: ignore[arg-type]
    changed = [f"td3.{f.name} (checkpoint {getattr(saved, f.name)!r}, now {getattr(config, f.name)!r})"
               for f in dataclasses.fields(TD3Config) if getattr(saved, f.name) != getattr(config, f.name)]
    if changed:
        raise ValueError(f"{', '.join(changed)}: a run resumes only with the learner options it was trained with; "
                         "use the checkpoint's values")


def character_space_state(space: CharacterSpace) -> dict[str, Any]:
    """The bounds of C as plain data, ``{"low": [...], "high": [...]}``, with ``"axis"`` and ``"others"`` when it
    has an axis (for checkpoints and policy files)."""
    state: dict[str, Any] = {"low": [float(v) for v in space.low], "high": [float(v) for v in space.high]}
    if space.axis is not None:
        state |= {"axis": space.axis, "others": float(space.others)}
    return state


def character_space_from_state(state: dict[str, Any]) -> CharacterSpace:
    """Inverse of :func:`character_space_state`."""
    return CharacterSpace(low=tuple(state["low"]), high=tuple(state["high"]), axis=state.get("axis"),
                          others=state.get("others", 0.0))


def _weighted_sum(values: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """sum_k values[..., k] * weights[:, k]: [..., B, 4] x [B, 4] -> [..., B, 1]."""
    return (values * weights).sum(-1, keepdim=True)
