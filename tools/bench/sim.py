"""The exact fast core against stock highway-env: identical episodes, and the speed ratio per scenario.

    python tools/bench/sim.py --exact-episodes 200 --speed-episodes 6

Exactness: `--exact-episodes` highway-fast episodes driven by the rule expert on both cores, compared
step by step (observation bytes, rewards, flags, info, every vehicle's state). Speed: for each scenario,
stock and fast episodes of the same seeds alternate in one process (the rule expert, then random
meta-actions), so the ratio fast/stock is measured side by side. The clock runs inside `reset` and
`step` only, the simulator's time and not the driver's, and it is this process's CPU time: on a shared
machine, wall time also counts the moments other processes held the core. Appends to docs/RESULTS.md (--no-write to print).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))

import drive  # noqa: E402, F401, I001  (before numpy and torch: it pins their CPU paths)
import numpy as np  # noqa: E402
from results_file import append, heading  # noqa: E402
from test_sim import _episode  # noqa: E402  (the tests' own step-by-step record)

from drive.envs import SCENARIOS, ScenarioConfig, make_env  # noqa: E402
from drive.experts import make_expert  # noqa: E402


def _timed_episode(scenario: ScenarioConfig, seed: int, driver: str) -> tuple[float, int]:
    """Seconds spent in the env's reset and step over one episode, and the number of steps."""
    env = make_env(scenario)
    rng = np.random.default_rng(seed)
    start = time.process_time()
    obs, _ = env.reset(seed=seed)
    seconds = time.process_time() - start
    expert = make_expert(driver, scenario, env, rng=rng) if driver != "random" else None
    steps, done = 0, False
    while not done:
        action = (
            expert.predict(obs, deterministic=True)[0] if expert else int(rng.integers(env.action_space.n))
        )
        start = time.process_time()
        obs, _, terminated, truncated, _ = env.step(action)
        seconds += time.process_time() - start
        steps, done = steps + 1, terminated or truncated
    env.close()
    return seconds, steps


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--exact-episodes", type=int, default=200)
    parser.add_argument("--speed-episodes", type=int, default=6)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    lines = [
        heading("Fast simulation core"),
        "",
        f"`python tools/bench/sim.py --exact-episodes {args.exact_episodes} --speed-episodes {args.speed_episodes}` "
        f"(drive {drive.__version__}, highway-env 1.12)",
        "",
        "| scenario | episodes | stock steps per CPU s | fast steps per CPU s | fast/stock |",
        "|---|---|---|---|---|",
    ]
    for name in SCENARIOS:
        seconds, steps = {"stock": 0.0, "fast": 0.0}, {"stock": 0, "fast": 0}
        for seed in range(args.speed_episodes):
            driver = "random" if seed % 2 else "rule"
            for sim in ("stock", "fast"):
                episode_seconds, episode_steps = _timed_episode(
                    ScenarioConfig(name=name, sim=sim), 9_000_000 + seed, driver
                )
                seconds[sim] += episode_seconds
                steps[sim] += episode_steps
        rates = {sim: steps[sim] / seconds[sim] for sim in seconds}
        lines.append(
            f"| {name} | {args.speed_episodes} | {rates['stock']:.1f} | {rates['fast']:.1f} | "
            f"{rates['fast'] / rates['stock']:.2f}x |"
        )
        print(lines[-1], flush=True)
    differing = 0
    for seed in range(args.exact_episodes):
        scenario = ScenarioConfig(name="highway-fast")
        if _episode(scenario.replace(sim="stock"), 9_000_000 + seed, "rule") != _episode(
            scenario.replace(sim="fast"), 9_000_000 + seed, "rule"
        ):
            differing += 1
    lines += [
        "",
        f"Exactness: {args.exact_episodes - differing} of {args.exact_episodes} highway-fast rule episodes "
        "identical step by step on both cores (targets: 7x on highway, 4x on highway-fast, 10x aimed at).",
    ]
    print(lines[-1], flush=True)
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
