"""`KinematicsView`: an observation expert (rule, pursuit) driving a scenario whose observation is images.

The expert decides from the kinematics observation, so on an image scenario the view computes that
observation from the simulator at every decision, alongside the image the learner records. It READS
SIMULATOR STATE: the learner sees only the image stack, the expert the vehicles' states behind it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from drive.envs import ScenarioConfig


class KinematicsView:
    """Feeds `expert` the kinematics observation of `env`'s ego, whatever `env` itself observes."""

    def __init__(self, expert: Any, env: gym.Env, scenario: ScenarioConfig) -> None:
        from highway_env.envs.common.observation import KinematicObservation

        from drive.sim import FastKinematicObservation

        config = scenario.with_kinematics().to_highway_config()["observation"]
        config.pop("type")
        self.expert = expert
        self._batch_kinematics = getattr(
            env.unwrapped, "kinematics", None
        )  # the batched core computes it itself
        if self._batch_kinematics is not None:
            ranges = config["features_range"]
            self._rows = int(config["vehicles_count"])
            self._ranges = np.array([ranges[f] for f in ("x", "y", "vx", "vy")], dtype=float)
            return
        observation_class = FastKinematicObservation if scenario.sim == "fast" else KinematicObservation
        self.observation = observation_class(env.unwrapped, **config)

    def kinematics(self) -> np.ndarray:
        if self._batch_kinematics is not None:
            return self._batch_kinematics(self._rows, self._ranges)
        return self.observation.observe()

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ):
        """SB3's PolicyPredictor interface; `observation` (the image) is not what the expert reads."""
        return self.expert.predict(self.kinematics(), state, episode_start, deterministic)
