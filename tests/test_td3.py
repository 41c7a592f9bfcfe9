"""Multi-character TD3: the hand-written update against an autograd reference, target networks, delayed
actor updates, rewards from terms, relabelling, the decomposed critic, exact resume."""

from __future__ import annotations

import copy
import io

import numpy as np
import pytest
import torch
from torch import nn

from character_rl.config import load_config
from character_rl.env.layout import CharacterSpace
from character_rl.rl.collect import Exploration, collection_actions
from character_rl.rl.networks import Actor, StackedMLP, TwinCritic
from character_rl.rl.replay import Batch, ReplayBuffer
from character_rl.rl.td3 import TD3, TD3Config
from character_rl.rl.td3_reference import ReferenceTD3
from character_rl.rl.train import TrainConfig
from tests.helpers import ROOT, flat, load_script

SPACE = CharacterSpace()
TINY = {"hidden": (8, 8), "batch_size": 32}


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny networks run fastest on one thread (several threads only contend on a shared machine)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def random_batch(n: int, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.rand(n, 18, generator=g) * 2 - 1,
        action=torch.rand(n, 2, generator=g) * 2 - 1,
        reward_terms=torch.randn(n, 4, generator=g),
        next_obs=torch.rand(n, 18, generator=g) * 2 - 1,
        terminated=(torch.rand(n, 1, generator=g) < 0.2).float(),
    )


def filled_buffer(rows: int = 500, seed: int = 0) -> ReplayBuffer:
    """``rows`` random transitions: the learner benchmark's own buffer."""
    return load_script(ROOT / "benchmarks" / "train_step.py").filled_buffer(rows, seed)


def all_weights(td3: TD3) -> list[torch.Tensor]:
    return [flat(m) for m in (td3.actor, td3.critic, td3.actor_target, td3.critic_target)]


# ----- networks ----------------------------------------------------------------------------------------


def test_stacked_mlp_equals_a_stack_of_linear_layers() -> None:
    mlp = StackedMLP(2, (5, 7, 3))
    x = torch.randn(4, 5)
    for member in range(2):
        w1, w2 = (layer[member] for layer in mlp.layers(mlp.flat.detach()))
        first, second = nn.Linear(5, 7), nn.Linear(7, 3)
        for linear, w in ((first, w1), (second, w2)):
            linear.bias.data, linear.weight.data = w[:, 0].clone(), w[:, 1:].clone()
        torch.testing.assert_close(mlp(x)[member], second(torch.relu(first(x))))


def test_actor_and_twin_critic_shapes() -> None:
    x, a = torch.randn(6, 18), torch.randn(6, 2)
    assert Actor()(x).shape == (6, 2)
    assert Actor()(x * 100).abs().max() <= 1.0
    assert TwinCritic()(x, a).shape == (2, 6, 1)
    assert TwinCritic(output_dim=4)(x, a).shape == (2, 6, 4)


# ----- the hand-written update against autograd ---------------------------------------------------------


@pytest.mark.parametrize(
    "options",
    [{}, {"decomposed_critic": True, "actor_preactivation_penalty": 0.1}, {"actor_preactivation_penalty": 0.5},
     {"target_noise": 0.5, "target_noise_clip": 0.2}, {"target_noise": 0.3, "decomposed_critic": True},
     {"relabel_fraction": 0.5, "target_noise": 0.2}, {"relabel_fraction": 0.7, "decomposed_critic": True}],
    ids=["plain", "decomposed+penalty", "penalty", "target-smoothing", "target-smoothing+decomposed",
         "relabelled+smoothing", "relabelled+decomposed"],
)
def test_update_equals_the_autograd_reference(options: dict) -> None:
    config = TD3Config(**{"hidden": (16, 16), "target_noise": 0.0, "tau": 0.05, **options})
    td3 = TD3(config, CharacterSpace(low=(0.5, 0.0, 0.0), high=(1.5, 1.0, 2.0)), seed=1)
    reference = ReferenceTD3.from_learner(td3)
    start = all_weights(td3)
    for step in range(5):
        batch = random_batch(64, seed=step)
        td3.update(batch)
        reference.update(batch)
    ours = all_weights(td3)
    theirs = [flat(m) for m in (reference.actor, reference.critic, reference.actor_target, reference.critic_target)]
    for s, a, b in zip(start, ours, theirs, strict=True):
        assert not torch.equal(s, a)
        torch.testing.assert_close(a - s, b - s, rtol=1e-4, atol=1e-7)


def test_a_new_reference_starts_where_a_new_learner_does() -> None:
    config = TD3Config(**TINY)
    reference, td3 = ReferenceTD3.new(config, SPACE, seed=4), TD3(config, SPACE, seed=4)
    assert torch.equal(flat(reference.actor), flat(td3.actor)) and torch.equal(flat(reference.critic), flat(td3.critic))


def test_repeated_updates_lower_the_critic_loss_on_a_fixed_batch() -> None:
    td3 = TD3(TD3Config(**TINY, critic_lr=3e-3), SPACE, seed=0)
    batch = random_batch(32)
    losses = [td3.update(batch)["critic_loss"] for _ in range(300)]
    assert np.mean(losses[-20:]) < 0.5 * np.mean(losses[:5])


# ----- targets, delay, metrics --------------------------------------------------------------------------


def test_each_soft_update_moves_the_targets_by_tau_toward_the_online_networks() -> None:
    tau = 0.1
    td3 = TD3(TD3Config(**TINY, tau=tau, policy_delay=1), SPACE, seed=0)
    td3.update(random_batch(32))  # targets now differ from the online networks
    old_targets = [flat(td3.actor_target), flat(td3.critic_target)]
    td3.update(random_batch(32, seed=1))
    pairs = ((td3.actor, td3.actor_target), (td3.critic, td3.critic_target))
    for old, (online, new) in zip(old_targets, pairs, strict=True):
        torch.testing.assert_close(flat(new), old + tau * (flat(online) - old), rtol=1e-6, atol=1e-8)


def test_the_actor_and_targets_update_only_every_policy_delay_steps() -> None:
    td3 = TD3(TD3Config(**TINY, policy_delay=3), SPACE, seed=0)
    for step in range(1, 7):
        delayed = (td3.actor, td3.actor_target, td3.critic_target)
        before = [flat(m) for m in delayed]
        metrics = td3.update(random_batch(32, seed=step))
        moved = [not torch.equal(b, flat(m)) for b, m in zip(before, delayed, strict=True)]
        assert moved == [step % 3 == 0] * 3
        assert ("actor_loss" in metrics) == (step % 3 == 0)
        assert set(metrics) >= {"critic_loss", "q_mean"}
    assert td3.n_updates == 6


# ----- rewards, relabelling, decomposed critic ----------------------------------------------------------


def test_rewards_are_the_character_weighted_terms_hand_computed() -> None:
    td3 = TD3(TD3Config(**TINY), CharacterSpace(low=(0.5, 0.0, 0.0), high=(1.5, 1.0, 2.0)), seed=0)
    batch = random_batch(2)
    obs = batch.obs.clone()
    obs[:, 14:17] = torch.tensor([[1.0, -1.0, 0.0], [0.0, 0.0, 0.0]])  # c = (1.5, 0, 1) and (1, 0.5, 1)
    terms = torch.tensor([[1.0, -2.0, 0.5, -0.1], [1.0, -2.0, 0.5, -0.1]])
    r = td3.rewards(Batch(obs, batch.action, terms, batch.next_obs, batch.terminated))
    # 1.5 * 1 + 0 * -2 + 1 * 0.5 - 0.1 = 1.9;  1 * 1 + 0.5 * -2 + 1 * 0.5 - 0.1 = 0.4
    torch.testing.assert_close(r, torch.tensor([[1.9], [0.4]]))


def test_relabelling_gives_a_fraction_new_characters_and_recomputes_their_rewards() -> None:
    td3 = TD3(TD3Config(**TINY, relabel_fraction=0.25), SPACE, seed=0)
    batch = random_batch(8)
    original = copy.deepcopy(batch)
    relabelled = td3.relabel(batch)
    for tensor in ("obs", "next_obs"):  # the caller's batch is untouched
        assert torch.equal(getattr(batch, tensor), getattr(original, tensor))
    changed = (relabelled.obs != batch.obs).any(dim=1)
    assert changed.tolist() == [True, True] + [False] * 6  # round(0.25 * 8) = 2 rows
    assert torch.equal(relabelled.obs[:, :14], batch.obs[:, :14])
    assert torch.equal(relabelled.obs[:, 17], batch.obs[:, 17])
    assert torch.equal(relabelled.next_obs[:2, 14:17], relabelled.obs[:2, 14:17])
    assert torch.equal(relabelled.next_obs[2:], batch.next_obs[2:])
    assert relabelled.obs[:, 14:17].abs().max() <= 1.0
    c_new = torch.as_tensor(SPACE.unscale(relabelled.obs[:2, 14:17].numpy()), dtype=torch.float32)
    expected = (c_new * batch.reward_terms[:2, :3]).sum(1) + batch.reward_terms[:2, 3]
    torch.testing.assert_close(td3.rewards(relabelled)[:2, 0], expected)
    torch.testing.assert_close(td3.rewards(relabelled)[2:], td3.rewards(batch)[2:])


def test_relabelled_characters_cover_the_character_space() -> None:
    td3 = TD3(TD3Config(**TINY, relabel_fraction=1.0), SPACE, seed=0)
    c = SPACE.unscale(td3.relabel(random_batch(4000)).obs[:, 14:17].numpy())
    assert SPACE.contains(c).all()
    np.testing.assert_allclose(c.mean(axis=0), [1.0, 1.0, 1.0], atol=0.05)


def test_characters_are_drawn_uniformly_in_c() -> None:
    rng_a, rng_b = np.random.default_rng(5), np.random.default_rng(5)
    np.testing.assert_array_equal(CharacterSpace().sample(rng_a, 7), rng_b.uniform(0.0, 2.0, size=(7, 3)))


def test_decomposed_critic_q_is_character_weighted_psi_plus_psi_fail() -> None:
    td3 = TD3(TD3Config(**TINY, decomposed_critic=True), SPACE, seed=0)
    batch = random_batch(16)
    psi = td3.critic(batch.obs, batch.action).detach()  # [2, B, 4]
    c = torch.as_tensor(SPACE.unscale(batch.obs[:, 14:17].numpy()), dtype=torch.float32)
    expected = (psi[..., :3] * c).sum(-1, keepdim=True) + psi[..., 3:]
    torch.testing.assert_close(td3.q_values(batch.obs, batch.action), expected)


# ----- acting -------------------------------------------------------------------------------------------


def test_exploration_noise_is_per_dimension_and_clipped_to_the_bounds() -> None:
    td3 = TD3(TD3Config(**TINY), SPACE, seed=0)
    x = np.random.default_rng(0).uniform(-1, 1, (200, 18)).astype(np.float32)
    with torch.no_grad():
        greedy = td3.actor(torch.from_numpy(x)).numpy()
    noisy = collection_actions(td3.actor, x, Exploration(0.0, 5.0), np.random.default_rng(1), random_actions=False)
    assert noisy.shape == (200, 2)
    np.testing.assert_allclose(noisy[:, 0], greedy[:, 0])  # sigma_acceleration = 0
    assert np.abs(noisy[:, 1]).max() <= 1.0 and (np.abs(noisy[:, 1]) == 1.0).mean() > 0.5
    warm_up = collection_actions(td3.actor, x, Exploration(0.0, 5.0), np.random.default_rng(1), random_actions=True)
    assert np.abs(warm_up).max() <= 1.0 and abs(warm_up.mean()) < 0.1 and warm_up.std() > 0.5  # uniform in [-1, 1]


# ----- determinism and checkpoints ----------------------------------------------------------------------


def test_same_seed_gives_bit_identical_learners() -> None:
    config = TD3Config(**TINY, relabel_fraction=0.5)
    runs = []
    for _ in range(2):
        td3, buffer = TD3(config, SPACE, seed=4), filled_buffer(seed=4)
        for _ in range(10):
            td3.update(buffer.sample(32))
        runs.append(all_weights(td3))
    assert all(torch.equal(a, b) for a, b in zip(*runs, strict=True))


@pytest.mark.parametrize("options", [{}, {"relabel_fraction": 0.5, "decomposed_critic": True}])
def test_state_dict_round_trip_resumes_bit_identically(options: dict) -> None:
    config = TD3Config(**TINY, **options)
    straight, buffer = TD3(config, SPACE, seed=2), filled_buffer()
    for _ in range(6):
        straight.update(buffer.sample(32))

    first, buffer = TD3(config, SPACE, seed=2), filled_buffer()
    for _ in range(3):
        first.update(buffer.sample(32))
    learner_file, buffer_file = io.BytesIO(), io.BytesIO()
    torch.save(first.state_dict(), learner_file)
    np.savez(buffer_file, **buffer.state_dict())
    for f in (learner_file, buffer_file):
        f.seek(0)
    resumed, buffer = TD3(config, SPACE, seed=123), ReplayBuffer(500, seed=0)
    resumed.load_state_dict(torch.load(learner_file, weights_only=True))
    buffer.load_state_dict(dict(np.load(buffer_file)))
    for _ in range(3):
        resumed.update(buffer.sample(32))

    assert all(torch.equal(a, b) for a, b in zip(all_weights(straight), all_weights(resumed), strict=True))
    x = torch.zeros(4, 18)
    torch.testing.assert_close(straight.actor(x), resumed.actor(x), rtol=0, atol=0)


def test_load_state_dict_refuses_another_config() -> None:
    state = TD3(TD3Config(**TINY), SPACE).state_dict()
    with pytest.raises(ValueError, match="gamma"):
        TD3(TD3Config(**TINY, gamma=0.9), SPACE).load_state_dict(state)


@pytest.mark.parametrize(
    ("field", "value"),
    [("gamma", 1.0), ("tau", 0.0), ("policy_delay", 0), ("batch_size", 2.5), ("target_noise", -0.1),
     ("actor_lr", 0.0), ("hidden", ()), ("relabel_fraction", 1.5), ("sigma_lane", -1.0),
     ("actor_preactivation_penalty", -1.0)],
)  # fmt: skip
def test_config_errors_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        TD3Config(**{field: value})  # type: ignore[arg-type]


def test_config_defaults_are_the_papers() -> None:
    cfg = TD3Config()
    assert (cfg.gamma, cfg.tau, cfg.policy_delay, cfg.target_noise, cfg.batch_size) == (0.99, 1e-3, 2, 0.2, 128)
    assert (cfg.actor_lr, cfg.critic_lr, cfg.hidden, cfg.sigma_acceleration, cfg.sigma_lane) == (
        5e-4, 5e-4, (64, 64), 0.1, 0.6
    )  # fmt: skip


# ----- learning: a trivial task with a known optimum ---------------------------------------------------


def _bandit_terms(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """A one-step task whose best action depends on c: R1 = -(a0 - 0.5)^2, R2 = -(a0 + 0.5)^2, R3 = -(a1 - x0)^2,
    r_fail = 0. For c = (c1, c2, c3) the best a0 is 0.5 (c1 - c2) / (c1 + c2), the best a1 is x0."""
    return np.stack([-(a[:, 0] - 0.5) ** 2, -(a[:, 0] + 0.5) ** 2, -(a[:, 1] - x[:, 0]) ** 2, np.zeros(len(x))], 1)


def _bandit_regret(x: np.ndarray, a: np.ndarray) -> float:
    """Mean over the states ``x`` of R(best action) - R(a), R = c . (R1, R2, R3) (c unscaled from C = [0, 2]^3)."""
    c = x[:, 14:17].astype(np.float64) + 1.0
    best = np.stack([0.5 * (c[:, 0] - c[:, 1]) / np.maximum(c[:, 0] + c[:, 1], 1e-9), x[:, 0]], 1)

    def reward(action: np.ndarray) -> np.ndarray:
        return (_bandit_terms(x, action)[:, :3] * c).sum(1)

    return float(np.mean(reward(best) - reward(a)))


def learn_the_bandit(config: TD3Config, updates: int = 1500, seed: int = 0) -> float:
    """TD3 on the one-step task (every transition terminal, states uniform in [-1, 1]^18): 1000 uniformly random
    actions, then per update 4 transitions of the actor with its exploration noise; the regret of the deterministic
    actor on 4000 fresh states."""
    rng = np.random.default_rng(seed)
    td3 = TD3(config, SPACE, seed=seed)
    buffer = ReplayBuffer(1000 + 4 * updates, seed=seed)
    exploration = Exploration.of(config)

    def add(x: np.ndarray, a: np.ndarray) -> None:
        buffer.add_batch(x, a, _bandit_terms(x, a), x, np.ones(len(x)))

    add(rng.uniform(-1, 1, (1000, 18)).astype(np.float32), rng.uniform(-1, 1, (1000, 2)))
    for _ in range(updates):
        x = rng.uniform(-1, 1, (4, 18)).astype(np.float32)
        add(x, collection_actions(td3.actor, x, exploration, rng, random_actions=False))
        td3.update(buffer.sample(config.batch_size))
    test_states = np.random.default_rng(99).uniform(-1, 1, (4000, 18)).astype(np.float32)
    with torch.no_grad():
        return _bandit_regret(test_states, td3.actor(torch.from_numpy(test_states)).numpy())


@pytest.mark.parametrize("preset", ["plain", "quick"])
def test_td3_learns_a_character_dependent_one_step_task(preset: str) -> None:
    """The learner learns (as SB3's identity-env tests): 1500 updates take the regret from 1.42 (random actions) and
    0.41 (a = 0) to 0.022-0.025 (plain) and 0.0065-0.0069 (the quick preset's options), seeds 0-2. The best action
    depends on c: the same actor with the scaled c zeroed in its input has regret 0.093-0.113, so 0.05 needs c."""
    config = TD3Config() if preset == "plain" else load_config(TrainConfig, preset="quick").td3
    assert learn_the_bandit(config) <= 0.05
