"""Reference policies for reports and sanity checks: `idle` (never acts) and `random` (uniform actions)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class IdlePolicy:
    """Keeps lane and speed: the IDLE meta-action, or zero acceleration and steering."""

    def __init__(self, action_space: gym.Space):
        self.action_space = action_space

    def _one(self) -> np.ndarray | np.int64:
        if isinstance(self.action_space, gym.spaces.Discrete):
            return np.int64(1)  # DiscreteMetaAction's IDLE
        return np.zeros(self.action_space.shape, dtype=np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's PolicyPredictor interface, for one (unbatched) observation."""
        return self._one(), state


class RandomPolicy:
    """Uniformly random actions from its own seeded generator."""

    def __init__(self, action_space: gym.Space, *, rng: np.random.Generator):
        self.action_space = action_space
        self.rng = rng

    def _one(self):
        if isinstance(self.action_space, gym.spaces.Discrete):
            return np.int64(self.rng.integers(self.action_space.n))
        low, high = self.action_space.low, self.action_space.high
        return self.rng.uniform(low, high).astype(np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        """SB3's PolicyPredictor interface, for one (unbatched) observation."""
        return self._one(), state
