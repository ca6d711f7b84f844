"""`vi`: value iteration on highway-env's finite time-to-collision MDP; privileged and fast.

It READS SIMULATOR STATE: at each decision `highway_env.envs.common.finite_mdp.finite_mdp` turns the
scene into a (speed, lane, time) grid MDP under a constant-speed prediction of the other vehicles;
Bellman optimality backups run until the largest value change falls below a tolerance, and the greedy
action of the current state is taken. highway-env builds the MDP into a `finite_mdp.mdp.DeterministicMDP`,
from the `finite-mdp` package that is not on PyPI; drive provides the small container it expects.
"""

from __future__ import annotations

import sys
import types
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np


class DeterministicMDP:
    """A finite MDP with deterministic transitions, as highway-env's `finite_mdp()` constructs it.

    Args:
        transition: (n_states, n_actions) int array, next state index.
        reward: (n_states, n_actions) float array.
        terminal: (n_states,) bool array.
        state: the current state index.
    """

    def __init__(self, transition: np.ndarray, reward: np.ndarray, terminal: np.ndarray, state: int = 0):
        self.transition = np.asarray(transition, dtype=np.int64)
        self.reward = np.asarray(reward, dtype=np.float64)
        self.terminal = np.asarray(terminal, dtype=bool)
        self.state = int(state)
        self.original_shape: tuple[int, ...] | None = None


def _install_finite_mdp_module() -> None:
    if "finite_mdp.mdp" in sys.modules:
        return
    package = types.ModuleType("finite_mdp")
    module = types.ModuleType("finite_mdp.mdp")
    module.DeterministicMDP = DeterministicMDP  # type: ignore[attr-defined]
    package.mdp = module  # type: ignore[attr-defined]
    sys.modules.setdefault("finite_mdp", package)
    sys.modules["finite_mdp.mdp"] = module


def value_iteration(
    mdp: DeterministicMDP, discount: float, tolerance: float, max_iterations: int = 1000
) -> np.ndarray:
    """Q-values (n_states, n_actions) by Bellman optimality backups until max |V' - V| < tolerance.

    A terminal state pays its reward once and ends: V(s) = max_a R(s, a) there.
    """
    value: np.ndarray = np.zeros(mdp.reward.shape[0])
    q = mdp.reward.copy()
    for _ in range(max_iterations):
        q = mdp.reward + discount * value[mdp.transition]
        new_value = np.where(mdp.terminal, mdp.reward.max(axis=1), q.max(axis=1))
        if np.max(np.abs(new_value - value)) < tolerance:
            value = new_value
            break
        value = new_value
    return q


@dataclass(frozen=True)
class ValueIterationConfig:
    discount: float = 0.9
    tolerance: float = 1e-4
    horizon_s: float = 10.0
    """Prediction horizon of the TTC grid."""


class ValueIterationExpert:
    """Greedy policy of the finite TTC MDP rebuilt at every decision; see the module docstring."""

    def __init__(self, env: gym.Env, config: ValueIterationConfig | None = None):
        _install_finite_mdp_module()
        self.env = env
        self.config = config or ValueIterationConfig()

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's PolicyPredictor interface; plans from the simulator state, not from `observation`."""
        from highway_env.envs.common.finite_mdp import finite_mdp

        sim: Any = self.env.unwrapped
        dt = 1.0 / sim.config["policy_frequency"]
        mdp = finite_mdp(sim, time_quantization=dt, horizon=self.config.horizon_s)
        q = value_iteration(mdp, self.config.discount, self.config.tolerance)
        return np.int64(int(np.argmax(q[mdp.state]))), state
