"""The replay buffer: ring-buffer wrap-around, uniform seeded sampling of filled rows, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from character_rl.rl.replay import ReplayBuffer, row_width


def transitions(ids: np.ndarray) -> tuple[np.ndarray, ...]:
    """Transitions whose every field encodes its id (obs[:, 0] = id, next_obs[:, 0] = id + 0.5, ...)."""
    n = len(ids)
    obs = np.zeros((n, 18))
    obs[:, 0] = ids
    next_obs = np.zeros((n, 18))
    next_obs[:, 0] = ids + 0.5
    action = np.stack([ids, -ids], axis=1)
    terms = np.stack([ids, 2 * ids, 3 * ids, -ids], axis=1)
    terminated = ids % 2 == 1
    return obs, action, terms, next_obs, terminated


def stored_ids(buffer: ReplayBuffer) -> list[float]:
    return buffer.state_dict()["rows"][:, 0].tolist()


def test_add_batch_wraps_around_and_overwrites_the_oldest_rows() -> None:
    buffer = ReplayBuffer(5)
    buffer.add_batch(*transitions(np.arange(1.0, 4.0)))  # ids 1, 2, 3 in rows 0..2
    buffer.add_batch(*transitions(np.arange(4.0, 8.0)))  # ids 4..7: rows 3, 4, then 0, 1
    assert len(buffer) == 5
    assert stored_ids(buffer) == [6.0, 7.0, 3.0, 4.0, 5.0]
    buffer.add_batch(*transitions(np.array([8.0])))  # next oldest is id 3, in row 2
    assert stored_ids(buffer) == [6.0, 7.0, 8.0, 4.0, 5.0]


def test_add_batch_of_more_than_capacity_keeps_the_newest_in_ring_order() -> None:
    buffer = ReplayBuffer(3)
    buffer.add_batch(*transitions(np.array([1.0])))
    buffer.add_batch(*transitions(np.arange(2.0, 9.0)))  # 7 rows into 3: ids 6, 7, 8 survive
    assert len(buffer) == 3
    assert sorted(stored_ids(buffer)) == [6.0, 7.0, 8.0]
    buffer.add_batch(*transitions(np.array([9.0])))  # must overwrite the oldest survivor, id 6
    assert sorted(stored_ids(buffer)) == [7.0, 8.0, 9.0]


def test_sample_draws_uniformly_from_filled_rows_only() -> None:
    buffer = ReplayBuffer(1000, seed=3)
    buffer.add_batch(*transitions(np.arange(1.0, 11.0)))  # 10 of 1000 rows filled
    ids = buffer.sample(5000).obs[:, 0].numpy()
    assert set(ids.tolist()) == set(range(1, 11))
    counts = np.bincount(ids.astype(int))[1:]
    assert counts.min() > 400 and counts.max() < 600  # 500 expected each


def test_batch_fields_keep_each_transition_together() -> None:
    buffer = ReplayBuffer(10)
    buffer.add_batch(*transitions(np.arange(1.0, 6.0)))
    batch = buffer.sample(64)
    ids = batch.obs[:, 0]
    assert batch.obs.shape == (64, 18) and batch.next_obs.shape == (64, 18)
    assert batch.action.shape == (64, 2) and batch.reward_terms.shape == (64, 4) and batch.terminated.shape == (64, 1)
    assert batch.obs.dtype == torch.float32
    torch.testing.assert_close(batch.next_obs[:, 0], ids + 0.5)
    torch.testing.assert_close(batch.action, torch.stack([ids, -ids], dim=1))
    torch.testing.assert_close(batch.reward_terms, torch.stack([ids, 2 * ids, 3 * ids, -ids], dim=1))
    torch.testing.assert_close(batch.terminated[:, 0], (ids % 2 == 1).float())


def test_sampling_is_reproducible_from_the_seed() -> None:
    a, b = ReplayBuffer(100, seed=7), ReplayBuffer(100, seed=7)
    for buffer in (a, b):
        buffer.add_batch(*transitions(np.arange(50.0)))
    assert torch.equal(a.sample(32).obs, b.sample(32).obs)


def test_state_dict_round_trip_through_npz_resumes_sampling(tmp_path) -> None:
    buffer = ReplayBuffer(8, seed=1)
    buffer.add_batch(*transitions(np.arange(1.0, 12.0)))  # wrapped
    buffer.sample(4)
    np.savez(tmp_path / "buffer.npz", **buffer.state_dict())
    restored = ReplayBuffer(8, seed=99)
    with np.load(tmp_path / "buffer.npz") as data:
        restored.load_state_dict(dict(data))
    assert len(restored) == len(buffer)
    assert torch.equal(restored.sample(16).obs, buffer.sample(16).obs)
    restored.add_batch(*transitions(np.array([12.0])))
    buffer.add_batch(*transitions(np.array([12.0])))
    assert stored_ids(restored) == stored_ids(buffer)


def test_load_state_dict_rejects_another_capacity() -> None:
    state = ReplayBuffer(8).state_dict()
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(9).load_state_dict(state)


def test_memory_bytes_of_the_paper_preset() -> None:
    assert row_width() == 18 + 2 + 4 + 18 + 1
    assert ReplayBuffer.memory_bytes(4_000_000) == 4_000_000 * 43 * 4  # 688 MB
    assert ReplayBuffer.memory_bytes(10, input_dim=20) == 10 * (20 + 2 + 4 + 20 + 1) * 4


def test_a_buffer_of_route_input_transitions_gives_back_what_it_stored() -> None:
    rng = np.random.default_rng(0)
    obs, next_obs = rng.uniform(-1, 1, (5, 20)), rng.uniform(-1, 1, (5, 20))
    action, terms = rng.uniform(-1, 1, (5, 2)), rng.normal(size=(5, 4))
    buffer = ReplayBuffer(5, input_dim=20)
    buffer.add_batch(obs, action, terms, next_obs, np.zeros(5))
    batch = buffer.sample(64)
    rows = {tuple(np.round(r, 5)) for r in obs.astype(np.float32)}
    assert batch.obs.shape == (64, 20) and batch.next_obs.shape == (64, 20) and batch.action.shape == (64, 2)
    assert {tuple(np.round(r, 5)) for r in batch.obs.numpy()} <= rows
    with pytest.raises(ValueError, match=r"obs: expected shape \[n, 20\]"):
        buffer.add_batch(obs[:, :18], action, terms, next_obs, np.zeros(5))


@pytest.mark.parametrize(
    ("field", "index", "bad"),
    [("obs", 0, np.zeros((3, 17))), ("action", 1, np.zeros((3, 3))), ("terminated", 4, np.zeros((2,)))],
)
def test_add_batch_names_the_badly_shaped_field(field: str, index: int, bad: np.ndarray) -> None:
    fields = list(transitions(np.arange(3.0)))
    fields[index] = bad
    with pytest.raises(ValueError, match=field):
        ReplayBuffer(10).add_batch(*fields)


def test_sample_from_an_empty_buffer_raises() -> None:
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(10).sample(4)


def test_capacity_must_be_a_positive_integer() -> None:
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0)
