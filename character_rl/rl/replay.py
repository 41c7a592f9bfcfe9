"""The replay buffer of multi-character TD3: transitions with their reward *terms* (SPEC §7).

Every row holds one agent's transition ``(x, a, (R1, R2, R3, r_fail), x', terminated)`` with x the 18-number
policy input (its character c scaled to [-1, 1] at columns 14:17, v*/v_max at 17; 20 numbers with route inputs,
those two last). The terms are stored instead of the weighted reward so that the learner can recompute
R = c . (R1, R2, R3) + r_fail for any c (character relabelling). Rows live in one preallocated float32 table, so a
batch is a single gather.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from character_rl.env.layout import ACTION_DIM, N_REWARD_TERMS, POLICY_INPUT_DIM


def row_width(input_dim: int = POLICY_INPUT_DIM) -> int:
    """float32 numbers per stored transition: 43, or 47 with route inputs (x and x' of ``input_dim`` each)."""
    return 2 * input_dim + ACTION_DIM + N_REWARD_TERMS + 1




@dataclass(frozen=True)
class Batch:
    """A batch of transitions as float32 tensors (may be strided views of one table)."""

    obs: torch.Tensor  # [B, 18] policy input x
    action: torch.Tensor  # [B, 2] proto-action taken (with exploration noise)
    reward_terms: torch.Tensor  # [B, 4] (R1, R2, R3, r_fail)
    next_obs: torch.Tensor  # [B, 18] policy input x'
    terminated: torch.Tensor  # [B, 1] 1.0 where the episode terminated (a crash; not the time limit)

    def __len__(self) -> int:
        return self.obs.shape[0]


def _rows(value: np.ndarray, name: str, width: int, n: int | None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float32)
    if width == 1 and arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[1] != width or (n is not None and arr.shape[0] != n):
        rows = "n" if n is None else str(n)
        raise ValueError(f"{name}: expected shape [{rows}, {width}], got {tuple(np.shape(value))}")
    return arr


class ReplayBuffer:
    """A ring buffer of ``capacity`` transitions, sampled uniformly with its own seeded generator."""

    def __init__(self, capacity: int, seed: int = 0, input_dim: int = POLICY_INPUT_DIM) -> None:
        if int(capacity) != capacity or capacity < 1:
            raise ValueError(f"capacity: expected an integer >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self.input_dim = input_dim  # numbers in a policy input x (18, or 20 with route inputs)
        d = input_dim
        self._obs, self._action = slice(0, d), slice(d, d + ACTION_DIM)
        self._terms = slice(d + ACTION_DIM, d + ACTION_DIM + N_REWARD_TERMS)
        self._next_obs = slice(self._terms.stop, self._terms.stop + d)
        self._terminated = slice(self._next_obs.stop, self._next_obs.stop + 1)
        self._table = torch.empty(self.capacity, row_width(d))
        self._position = 0  # next row to write
        self._size = 0
        self._generator = torch.Generator().manual_seed(seed)

    @staticmethod
    def memory_bytes(capacity: int, input_dim: int = POLICY_INPUT_DIM) -> int:
        """Bytes the table of a buffer of ``capacity`` transitions takes (172 per transition; 188 with route
        inputs)."""
        return int(capacity) * row_width(input_dim) * 4

    def __len__(self) -> int:
        return self._size

    def add_batch(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward_terms: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Store n transitions at once: obs [n, 18], action [n, 2], reward_terms [n, 4], next_obs [n, 18],
        terminated [n] or [n, 1] (bool or 0/1). Once full, the oldest rows are overwritten."""
        obs = _rows(obs, "obs", self.input_dim, None)
        n = obs.shape[0]
        pieces = (
            obs,
            _rows(action, "action", ACTION_DIM, n),
            _rows(reward_terms, "reward_terms", N_REWARD_TERMS, n),
            _rows(next_obs, "next_obs", self.input_dim, n),
            _rows(terminated, "terminated", 1, n),
        )
        rows = np.concatenate(pieces, axis=1)[-self.capacity :]  # of more than capacity, the newest survive
        index = (self._position + n - rows.shape[0] + np.arange(rows.shape[0])) % self.capacity
        self._table[torch.from_numpy(index)] = torch.from_numpy(rows)
        self._position = int((self._position + n) % self.capacity)
        self._size = min(self._size + n, self.capacity)

    def sample(self, batch_size: int) -> Batch:
        """``batch_size`` transitions drawn uniformly (with replacement) from the filled rows."""
        if self._size == 0:
            raise ValueError("sample: the replay buffer is empty; add transitions first")
        index = torch.randint(self._size, (batch_size,), generator=self._generator)
        rows = self._table.index_select(0, index)
        return Batch(rows[:, self._obs], rows[:, self._action], rows[:, self._terms], rows[:, self._next_obs],
                     rows[:, self._terminated])

    @staticmethod
    def check_capacity(state: dict[str, np.ndarray], capacity: int, field: str = "capacity") -> None:
        """One ValueError naming ``field`` when a buffer of ``capacity`` cannot take the saved ``state`` (a
        :meth:`state_dict`): the capacities must match. Static, so that a resume checks before allocating."""
        if (saved := int(state["capacity"])) != capacity:
            raise ValueError(f"{field}: the checkpoint's buffer has capacity {saved:,}; resume with that value, got "
                             f"{capacity:,}")

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything needed to resume, as numpy arrays (a training checkpoint keeps it with ``torch.save``).
        ``rows`` is a view of the buffer's own table, not a copy: save it before the next :meth:`add_batch`."""
        return {
            "rows": self._table[: self._size].numpy(),
            "position": np.int64(self._position),
            "capacity": np.int64(self.capacity),
            "generator_state": self._generator.get_state().numpy(),
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Restore what :meth:`state_dict` returned (the capacity must match)."""
        self.check_capacity(state, self.capacity)
        rows = np.asarray(state["rows"], dtype=np.float32)
        width = self._table.shape[1]
        if rows.ndim != 2 or rows.shape[1] != width or rows.shape[0] > self.capacity:
            raise ValueError(f"rows: expected shape [<= {self.capacity}, {width}], got {rows.shape}")
        self._table[: rows.shape[0]] = torch.from_numpy(rows)
        self._size = rows.shape[0]
        self._position = int(state["position"])
        self._generator.set_state(torch.from_numpy(np.array(state["generator_state"], dtype=np.uint8)))
