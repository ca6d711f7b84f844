"""Gradient-step time of drive's networks with 1 and 2 torch threads, measured side by side.

    python tools/bench/threads.py --steps 40

drive's networks are small (an ego-attention encoder and two 256-unit layers), so on a laptop CPU the
cost of a gradient step is mostly per-operation overhead, which more intra-op threads do not shrink and
thread hand-offs can grow. This times a BC/PPO policy step (batch 64 and 256) and a SAC update (batch 64)
with 1 and 2 threads, alternating in rounds, and appends a table to docs/RESULTS.md (--no-write to print).
"""

from __future__ import annotations  # noqa: I001

import argparse
import time

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np
import torch
from results_file import append, heading

from drive.envs import ScenarioConfig, make_env
from drive.policies import new_model


def _ppo_step(model, obs: torch.Tensor, actions: torch.Tensor) -> None:
    _, log_prob, entropy = model.policy.evaluate_actions(obs, actions)
    loss = -log_prob.mean() - 1e-3 * entropy.mean()
    model.policy.optimizer.zero_grad()
    loss.backward()
    model.policy.optimizer.step()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=40, help="gradient steps per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="alternations of 1 and 2 threads")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()

    discrete = ScenarioConfig(name="highway-fast")
    continuous = ScenarioConfig(name="highway-fast", action="continuous")
    ppo = new_model(discrete, "ppo", make_env(discrete), seed=0)
    sac = new_model(continuous, "sac", make_env(continuous), seed=0, learning_starts=0, buffer_size=2_000)
    sac.learn(300)  # fills the replay buffer with something to sample
    rng = np.random.default_rng(0)
    shape = ppo.observation_space.shape

    def ppo_case(batch: int):
        obs = torch.as_tensor(rng.uniform(-1, 1, size=(batch, *shape)), dtype=torch.float32)
        obs[..., 0] = 1.0
        actions = torch.as_tensor(rng.integers(ppo.action_space.n, size=batch))
        return lambda: _ppo_step(ppo, obs, actions)

    cases = {
        "BC / PPO policy, batch 64": ppo_case(64),
        "BC / PPO policy, batch 256": ppo_case(256),
        "SAC update (actor, 2 critics, targets), batch 64": lambda: sac.train(
            gradient_steps=1, batch_size=64
        ),
    }
    seconds = {(name, n): 0.0 for name in cases for n in (1, 2)}
    for _ in range(args.rounds):
        for name, step in cases.items():
            for n_threads in (1, 2):
                torch.set_num_threads(n_threads)
                step()  # warm-up outside the clock
                start = time.perf_counter()
                for _ in range(args.steps):
                    step()
                seconds[(name, n_threads)] += time.perf_counter() - start
    per_step = {key: value / (args.rounds * args.steps) * 1e3 for key, value in seconds.items()}
    lines = [
        heading("Torch threads for training"),
        "",
        f"`python tools/bench/threads.py --steps {args.steps} --rounds {args.rounds}` (drive {drive.__version__}, "
        f"torch {torch.__version__})",
        "",
        "| gradient step | 1 thread ms | 2 threads ms | 2 threads / 1 thread |",
        "|---|---|---|---|",
    ]
    for name in cases:
        one, two = per_step[(name, 1)], per_step[(name, 2)]
        lines.append(f"| {name} | {one:.1f} | {two:.1f} | {two / one:.2f}x |")
        print(lines[-1], flush=True)
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
