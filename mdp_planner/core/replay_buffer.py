"""Experience replay for off-policy agents (TD3): a ring buffer of transitions.

Preallocated float32 numpy arrays with torch views on the same memory, so storing a step
is a row write and sampling a batch is one gather per field, with no conversion.
"""

from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    """Fixed-size ring buffer of transitions in preallocated float32 numpy arrays.

    The torch views share memory with the arrays, so a sampled batch is one gather per
    field and no conversion. ``terminated`` (not ``truncated``) is stored: a time-limit
    end still bootstraps from the next observation.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity = int(capacity)
        self.obs = np.zeros((self.capacity, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((self.capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((self.capacity, act_dim), dtype=np.float32)
        self.rewards = np.zeros((self.capacity, 1), dtype=np.float32)
        self.terminated = np.zeros((self.capacity, 1), dtype=np.float32)
        self._fields = (self.obs, self.actions, self.rewards, self.next_obs, self.terminated)
        self._tensors = tuple(torch.from_numpy(a) for a in self._fields)
        self.pos = 0
        self.size = 0

    def __len__(self):
        return self.size

    def add(self, obs, next_obs, action, reward: float, terminated: bool):
        """Store one transition, overwriting the oldest when full."""
        i = self.pos
        self.obs[i] = obs
        self.next_obs[i] = next_obs
        self.actions[i] = action
        self.rewards[i, 0] = reward
        self.terminated[i, 0] = terminated
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator):
        """``(obs, actions, rewards, next_obs, terminated)`` tensors of ``batch_size`` rows."""
        idx = torch.from_numpy(rng.integers(0, self.size, size=batch_size))
        return tuple(t.index_select(0, idx) for t in self._tensors)

    def state_dict(self) -> dict:
        """The stored transitions (only the filled rows) and the write position."""
        n = self.size
        return {'capacity': self.capacity, 'pos': self.pos, 'size': n,
                'fields': [torch.from_numpy(a[:n].copy()) for a in self._fields]}

    def load_state_dict(self, state: dict):
        """Restore from :meth:`state_dict` (the capacity must match)."""
        if int(state['capacity']) != self.capacity:
            raise ValueError(f"replay buffer capacity {state['capacity']} != {self.capacity}")
        n = int(state['size'])
        for a, t in zip(self._fields, state['fields']):
            a[:n] = t.numpy()
        self.pos, self.size = int(state['pos']), n
