"""`planner`: privileged look-ahead over meta-actions, the strongest (and slowest) teacher.

It READS SIMULATOR STATE: for each meta-action it copies the simulator, applies the action, lets the
`rule` driver continue for a short horizon, and picks the action with the best discounted return (a
crash is heavily penalised). Other vehicles are deterministic given the state, so the look-ahead is exact.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from drive.experts.rule import RuleExpert

_ACTION_ORDER = (1, 3, 2, 0, 4)  # IDLE, FASTER, RIGHT, LEFT, SLOWER: ties go to the calmer action


@dataclass(frozen=True)
class PlannerConfig:
    horizon_steps: int = 6
    """Policy steps simulated after the candidate action (rule driver in control)."""
    discount: float = 0.9
    """Discount per policy step."""
    crash_penalty: float = 10.0
    """Return charged for a crash inside the horizon."""


class PlannerExpert:
    """Look-ahead planner on a copy of `env`'s simulator; see the module docstring."""

    def __init__(self, env: gym.Env, rule: RuleExpert, config: PlannerConfig | None = None):
        self.env = env
        self.rule = rule
        self.config = config or PlannerConfig()

    def _rollout_value(self, action: int) -> float:
        cfg = self.config
        sim = copy.deepcopy(self.env.unwrapped)
        sim.render_mode = None
        value, weight, a = 0.0, 1.0, action
        for _ in range(cfg.horizon_steps + 1):
            obs, reward, terminated, truncated, info = sim.step(a)
            if info["crashed"]:
                return value - weight * cfg.crash_penalty
            value += weight * float(reward)
            if terminated or truncated:
                break
            weight *= cfg.discount
            a = self.rule.act(obs)
        return value

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's PolicyPredictor interface; plans from the simulator state, not from `observation`."""
        values = {a: self._rollout_value(a) for a in _ACTION_ORDER}
        best = max(_ACTION_ORDER, key=lambda a: (values[a], -_ACTION_ORDER.index(a)))
        return np.int64(best), state
