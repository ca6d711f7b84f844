"""The batched core behind gymnasium's `VectorEnv` interface.

`BatchVectorEnv` is what `gym.make_vec("drive/highway-fast-v0", num_envs=N)` returns. Autoreset follows
gymnasium's default, `AutoresetMode.NEXT_STEP`: the step that ends an episode returns its last
observation, reward and terminated/truncated flag; the next `step` starts that env's new episode (its
action is ignored) and returns the first observation with reward 0 and both flags False. Seeds follow
gymnasium: `reset(seed=s)` seeds env i with s + i, `reset(seed=[...])` one seed per env, and later
episodes continue each env's generator, exactly as `env.reset()` with no seed does.

`infos` are gymnasium's vector dicts: per-env arrays with a boolean `_name` mask beside each, holding
highway-env's step info (speed, crashed, and the reward terms under "rewards").
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from drive.sim.batch.core import REWARD_TERMS, BatchCore


def seeds_for(seed: int | list[int | None] | None, num_envs: int) -> list[int | None]:
    """gymnasium's vector seeding: an int s seeds env i with s + i; a list gives one seed per env."""
    if seed is None:
        return [None] * num_envs
    if isinstance(seed, int | np.integer):
        return [int(seed) + i for i in range(num_envs)]
    seeds = list(seed)
    if len(seeds) != num_envs:
        raise ValueError(f"got {len(seeds)} seeds for {num_envs} envs: give one per env, or one int")
    return seeds


class BatchVectorEnv(gym.vector.VectorEnv):
    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        core: BatchCore,
        single_observation_space: gym.Space,
        single_action_space: gym.Space,
    ):
        self.core = core
        self.num_envs = core.num_envs
        self.single_observation_space = single_observation_space
        self.single_action_space = single_action_space
        self.observation_space = batch_space(single_observation_space, self.num_envs)
        self.action_space = batch_space(single_action_space, self.num_envs)
        self.render_mode = None
        self._ended = np.zeros(self.num_envs, dtype=bool)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if options:
            raise ValueError(f"the batched core takes no reset options (got {sorted(options)})")
        observations = self.core.reset(seeds=seeds_for(seed, self.num_envs))
        self._ended[:] = False
        return observations, {}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(actions)
        restarting = self._ended.copy()
        running = ~restarting
        if self.core.continuous:
            actions = np.where(restarting[:, None], 0.0, actions).astype(actions.dtype, copy=False)
        result = self.core.step(actions, running)
        observations = result.observations
        if restarting.any():
            observations = np.where(
                restarting.reshape(-1, *[1] * (observations.ndim - 1)),
                self.core.reset(restarting),
                observations,
            )
        rewards = np.where(running, result.rewards, 0.0)
        terminated, truncated = result.terminated & running, result.truncated & running
        self._ended = terminated | truncated
        infos = {
            "speed": self.core.speed[:, 0].copy(),
            "_speed": running.copy(),
            "crashed": self.core.crashed[:, 0].copy(),
            "_crashed": running.copy(),
            "rewards": {name: result.reward_terms[:, k].copy() for k, name in enumerate(REWARD_TERMS)},
            "_rewards": running.copy(),
        }
        return observations, rewards, terminated, truncated, infos
