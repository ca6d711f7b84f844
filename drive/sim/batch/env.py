"""One episode of the batched core as a gymnasium `Env`: what `make_env` returns for `--sim batch`.

It is a `BatchCore` of one env with highway-env's single-env conventions: `reset(seed=...)` as
`AbstractEnv.reset`, `step` returning highway-env's info, `config` the resolved highway-env config.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from drive.sim.batch.core import FEATURES, BatchCore


def spaces_of(config: dict[str, Any]) -> tuple[gym.Space, gym.Space]:
    """The observation and action spaces highway-env builds for `config` (kinematics, meta or continuous)."""
    rows = int(config["observation"]["vehicles_count"])
    observation = gym.spaces.Box(low=-np.inf, high=np.inf, shape=(rows, len(FEATURES)), dtype=np.float32)
    if config["action"]["type"] == "ContinuousAction":
        return observation, gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    return observation, gym.spaces.Discrete(5)


class BatchEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, name: str, config: dict[str, Any], default_target_speeds: np.ndarray):
        self.config = config
        self.core = BatchCore(name, config, 1, default_target_speeds)
        self.observation_space, self.action_space = spaces_of(config)
        self.render_mode = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if options:
            raise ValueError(f"the batched core takes no reset options (got {sorted(options)})")
        observation = self.core.reset(seeds=[seed])[0]
        return observation, self.core.ego_info(0, None, self.core.rewards()[1][0])

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        actions = np.asarray(action)[None] if self.core.continuous else np.array([int(action)])
        result = self.core.step(actions)
        info = self.core.ego_info(0, action, result.reward_terms[0])
        return (
            result.observations[0],
            float(result.rewards[0]),
            bool(result.terminated[0]),
            bool(result.truncated[0]),
            info,
        )
