"""Step time of the batched core's SB3 VecEnv with and without `--ttc-penalty`, alternating, side by side.

    python tools/bench/ttc_penalty.py --envs 256 --steps 40 --rounds 2

The penalty keeps every simulation frame of a step and computes the score's box TTC on them
(drive.rewards.step_time_to_collision_s); this measures what that adds to a PPO rollout step. Prints one line per
round and setting.
"""

from __future__ import annotations  # noqa: I001

import argparse
import time

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np

from drive.envs import ScenarioConfig, make_sb3_vec_env
from drive.rewards import reward_vec_env


def step_ms(scenario: ScenarioConfig, envs: int, steps: int, ttc_penalty: float) -> float:
    """Milliseconds per step of `envs` envs taking random meta-actions, highway-env's reward, penalty 50."""
    venv = reward_vec_env(make_sb3_vec_env(scenario, envs), scenario, "highway", 50.0, ttc_penalty)
    venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.integers(0, 5, envs))
    return (time.perf_counter() - start) / steps * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="highway-fast")
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    scenario = ScenarioConfig(name=args.scenario, sim="batch")
    for round_number in range(args.rounds):
        for penalty in (0.0, 1.0):
            ms = step_ms(scenario, args.envs, args.steps, penalty)
            print(
                f"round {round_number + 1}, ttc penalty {penalty:g}: {ms:.1f} ms a step of {args.envs} envs"
            )


if __name__ == "__main__":
    main()
