"""`planner`: privileged look-ahead over meta-actions, the strongest (and slowest) teacher.

It READS SIMULATOR STATE: for each meta-action it copies the simulator, applies the action, lets the
`rule` driver continue for a short horizon, and picks the action with the best discounted return (a
crash is heavily penalised). Other vehicles are deterministic given the state, so the look-ahead is exact.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from drive.experts.rule import BRISK_BELOW_MPS, RuleExpert

_ACTION_ORDER = (1, 3, 2, 0, 4)  # IDLE, FASTER, RIGHT, LEFT, SLOWER: ties go to the calmer action


@dataclass(frozen=True)
class PlannerConfig:
    horizon_steps: int = 6
    """Policy steps simulated after the candidate action (rule driver in control)."""
    discount: float = 0.9
    """Discount per policy step."""
    crash_penalty: float = 10.0
    """Return charged for a crash inside the horizon."""

    @classmethod
    def for_set_points(cls, target_speeds_mps: np.ndarray) -> PlannerConfig:
        """A 10-step horizon when the slowest set-point is 20 m/s or more. The ego cannot then slow behind a
        car slower than the floor, so it has to see a dead end (that car ahead, the next lane taken) while
        it can still brake and let the next lane clear; 6 steps saw it too late."""
        floored = float(np.min(target_speeds_mps)) >= BRISK_BELOW_MPS
        return cls(horizon_steps=10) if floored else cls()


class PlannerExpert:
    """Look-ahead planner on a copy of `env`'s simulator; see the module docstring."""

    def __init__(self, env: gym.Env, rule: RuleExpert, config: PlannerConfig | None = None):
        self.env = env
        self.rule = rule
        self.config = config or PlannerConfig.for_set_points(rule.target_speeds_mps)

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

    def _distinct_actions(self) -> list[int]:
        """Meta-actions that change something: no lane change off the road, no set-point beyond the ends
        (highway-env turns those into IDLE, so simulating them again would only repeat IDLE)."""
        sim: Any = self.env.unwrapped
        vehicle = sim.vehicle
        lanes = len(sim.road.network.all_side_lanes(vehicle.lane_index))
        lane, top = vehicle.target_lane_index[2], len(vehicle.target_speeds) - 1
        # MDPVehicle.act: FASTER/SLOWER move one set-point from the current speed's, clipped to the ends.
        current = vehicle.speed_to_index(vehicle.speed)
        useless = {
            0: lane == 0,
            2: lane == lanes - 1,
            3: min(current + 1, top) == vehicle.speed_index,
            4: max(current - 1, 0) == vehicle.speed_index,
        }
        return [a for a in _ACTION_ORDER if not useless.get(a, False)]

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's PolicyPredictor interface; plans from the simulator state, not from `observation`."""
        candidates = self._distinct_actions()
        values = {a: self._rollout_value(a) for a in candidates}
        best = max(candidates, key=lambda a: (values[a], -_ACTION_ORDER.index(a)))
        return np.int64(best), state
