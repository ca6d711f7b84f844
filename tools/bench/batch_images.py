"""How close the batched core's image frames are to highway-env's: per-pixel agreement over many frames.

    python tools/bench/batch_images.py --frames 1000

Episodes of the image scenario (the rule expert for meta-actions, pursuit for continuous control, seeds
from 0) run on the exact core and on the batched core side by side; the newest frame of each step's
stack is compared pixel by pixel until `--frames` frames are compared. Appends to docs/RESULTS.md
(--no-write to print).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import drive  # noqa: E402, F401, I001  (before numpy and torch: it pins their CPU paths)
import numpy as np  # noqa: E402
from results_file import append, heading  # noqa: E402

from drive.envs import ScenarioConfig, make_env, register_envs  # noqa: E402
from drive.experts import make_expert  # noqa: E402


def agreement(action: str, frames: int) -> tuple[int, int, float, int]:
    """(frames compared, identical frames, fraction of equal pixels, episodes)."""
    scenario = ScenarioConfig(observation="image", action=action)
    driver = "rule" if action == "discrete" else "pursuit"
    compared = identical = episodes = 0
    equal_pixels = total_pixels = 0
    seed = 0
    while compared < frames:
        envs = [make_env(scenario), make_env(scenario.replace(sim="batch"))]
        observations = [env.reset(seed=seed)[0] for env in envs]
        experts = [make_expert(driver, scenario, env, rng=np.random.default_rng(seed)) for env in envs]
        done = False
        while not done and compared < frames:
            a, b = observations[0][-1], observations[1][-1]
            compared += 1
            identical += bool(np.array_equal(a, b))
            equal_pixels += int((a == b).sum())
            total_pixels += a.size
            actions = [
                expert.predict(obs, deterministic=True)[0] for expert, obs in zip(experts, observations)
            ]
            steps = [env.step(act) for env, act in zip(envs, actions, strict=True)]
            observations = [step[0] for step in steps]
            done = steps[0][2] or steps[0][3]
        episodes += 1
        seed += 1
    return compared, identical, equal_pixels / total_pixels, episodes


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    register_envs()
    lines = [
        heading("Batched core's image frames against highway-env's"),
        "",
        f"`python tools/bench/batch_images.py --frames {args.frames}`",
        "",
        "| actions | frames | identical frames | equal pixels | episodes |",
        "|---|---|---|---|---|",
    ]
    for action in ("discrete", "continuous"):
        compared, identical, equal, episodes = agreement(action, args.frames)
        lines.append(f"| {action} | {compared} | {identical} | {equal:.6%} | {episodes} |")
    print("\n".join(lines))
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
