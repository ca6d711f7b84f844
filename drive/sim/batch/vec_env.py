"""The batched core behind SB3's `VecEnv` interface, so `PPO("MlpPolicy", venv)` trains on it directly.

SB3's conventions: an env whose episode ends is reset in the same step; the last observation of the
ended episode is `infos[i]["terminal_observation"]` and `infos[i]["TimeLimit.truncated"]` says it was
cut by the time limit. `seed(s)` seeds env i with s + i at the next `reset()`, as DummyVecEnv does.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from drive.sim.batch.core import BatchCore


class BatchVecEnv(VecEnv):
    def __init__(self, core: BatchCore, observation_space: gym.Space, action_space: gym.Space):
        self.core = core
        self.render_mode = None
        super().__init__(core.num_envs, observation_space, action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        observations = self.core.reset(seeds=list(self._seeds))
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        assert self._actions is not None, "step_async comes first"
        result = self.core.step(self._actions)
        self._actions = None
        done = result.terminated | result.truncated
        infos: list[dict[str, Any]] = []
        for e in range(self.num_envs):
            info = self.core.ego_info(e, None, result.reward_terms[e])
            if done[e]:
                info["terminal_observation"] = result.observations[e].copy()
                info["TimeLimit.truncated"] = bool(result.truncated[e] and not result.terminated[e])
            infos.append(info)
        observations = result.observations
        if done.any():
            observations = np.where(
                done.reshape(-1, *[1] * (observations.ndim - 1)), self.core.reset(done), observations
            )
        return observations, result.rewards.astype(np.float32), done, infos

    def close(self) -> None:
        pass

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name == "render_mode":
            return [None for _ in self._indices(indices)]
        raise AttributeError(f"the batched core's envs have no attribute {attr_name!r}")

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"the batched core's envs have no settable attribute {attr_name!r}")

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **kwargs: Any
    ) -> list[Any]:
        raise AttributeError(f"the batched core's envs have no method {method_name!r}")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]
