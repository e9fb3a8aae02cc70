"""A fixed-capacity FIFO replay buffer in numpy, sampled with its own `numpy.random.Generator`.

Besides the SAC batch keys it keeps `timeouts` (truncation flags), so that its contents in insertion
order form valid episodes and can be exported as the medium-replay dataset.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


class ReplayBuffer:
    """Circular transition storage.

    obs_dim, act_dim: dimensions; capacity: the most transitions kept (oldest dropped first);
    seed: seeds the sampling generator.
    """

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, seed: int = 0) -> None:
        if capacity <= 0:
            raise ValueError(f"capacity must be > 0, got {capacity}")
        self.obs_dim, self.act_dim, self.capacity = int(obs_dim), int(act_dim), int(capacity)
        self.observations = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, act_dim), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.next_observations = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.terminals = np.zeros(capacity, dtype=np.float32)
        self.timeouts = np.zeros(capacity, dtype=np.float32)
        self.rng = np.random.Generator(np.random.PCG64(seed))
        self._next = 0  # slot of the next write
        self._size = 0
        self.total_added = 0

    def __len__(self) -> int:
        return self._size

    def add(
        self,
        observation: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_observation: np.ndarray,
        terminal: bool,
        timeout: bool = False,
    ) -> None:
        """Store one transition."""
        i = self._next
        self.observations[i] = observation
        self.actions[i] = action
        self.rewards[i] = reward
        self.next_observations[i] = next_observation
        self.terminals[i] = float(terminal)
        self.timeouts[i] = float(timeout)
        self._advance(1)

    def add_batch(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminals: np.ndarray,
        timeouts: np.ndarray | None = None,
    ) -> None:
        """Store N transitions (arrays with leading dimension N), e.g. model rollouts."""
        obs = np.asarray(observations, dtype=np.float32)
        n = obs.shape[0] if obs.ndim == 2 else -1
        arrays = {
            "observations": (obs, (n, self.obs_dim)),
            "actions": (np.asarray(actions, dtype=np.float32), (n, self.act_dim)),
            "rewards": (np.asarray(rewards, dtype=np.float32), (n,)),
            "next_observations": (np.asarray(next_observations, dtype=np.float32), (n, self.obs_dim)),
            "terminals": (np.asarray(terminals, dtype=np.float32), (n,)),
            "timeouts": (
                np.zeros(max(n, 0), np.float32) if timeouts is None else np.asarray(timeouts, dtype=np.float32),
                (n,),
            ),
        }
        for name, (arr, shape) in arrays.items():
            if arr.shape != shape:
                raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
        if n == 0:
            return
        if n > self.capacity:  # only the newest `capacity` rows survive anyway
            arrays = {k: (a[-self.capacity :], s) for k, (a, s) in arrays.items()}
            n = self.capacity
        idx = (self._next + np.arange(n)) % self.capacity
        for name, (arr, _) in arrays.items():
            getattr(self, name)[idx] = arr
        self._advance(n)

    def _advance(self, n: int) -> None:
        self._next = (self._next + n) % self.capacity
        self._size = min(self._size + n, self.capacity)
        self.total_added += n

    def sample(self, batch_size: int, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
        """A uniformly sampled batch (with replacement) as float32 tensors (SAC batch keys)."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty ReplayBuffer")
        idx = self.rng.integers(0, self._size, size=batch_size)
        return {
            key: torch.as_tensor(getattr(self, key)[idx], device=device)
            for key in ("observations", "actions", "rewards", "next_observations", "terminals")
        }

    def ordered_arrays(self) -> dict[str, np.ndarray]:
        """Copies of the stored transitions, oldest first (the insertion order)."""
        if self._size < self.capacity:
            order = np.arange(self._size)
        else:
            order = (self._next + np.arange(self.capacity)) % self.capacity
        return {key: getattr(self, key)[order].copy() for key in _KEYS}

    def state_dict(self) -> dict[str, Any]:
        """Contents (only the filled rows), positions and the sampling RNG state."""
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "capacity": self.capacity,
            "next": self._next,
            "size": self._size,
            "total_added": self.total_added,
            "rng": self.rng.bit_generator.state,
            **{key: getattr(self, key)[: self._size].copy() for key in _KEYS},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a `state_dict()` of a buffer with the same dimensions.

        The capacity may differ only if the saved buffer never overwrote a transition (its slots are
        then in insertion order), e.g. a resumed run whose capacity grew with its step budget.
        """
        for key in ("obs_dim", "act_dim"):
            if int(state[key]) != getattr(self, key):
                raise ValueError(f"buffer state {key}={state[key]} does not match this buffer's {getattr(self, key)}")
        size, saved_capacity = int(state["size"]), int(state["capacity"])
        never_wrapped = int(state["total_added"]) == size
        if saved_capacity != self.capacity and (not never_wrapped or size > self.capacity):
            raise ValueError(
                f"buffer state (capacity {saved_capacity}, {size} stored) "
                f"cannot be loaded into capacity {self.capacity}"
            )
        for key in _KEYS:
            getattr(self, key)[:size] = state[key]
        self._size, self.total_added = size, int(state["total_added"])
        self._next = int(state["next"]) if saved_capacity == self.capacity else size % self.capacity
        self.rng.bit_generator.state = state["rng"]
