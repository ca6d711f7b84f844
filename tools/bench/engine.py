"""The rollout engine: episodes per second with 1 and 2 workers, and a worker's memory over many episodes.

    python tools/bench/engine.py --episodes 40 --repeats 2 --memory-episodes 1000

Throughput: 1-worker and 2-worker batches of the same seeds alternate `--repeats` times in one run, so
machine noise hits both alike; the ratio is what counts. Memory: one process runs `--memory-episodes`
episodes (10 s each, with frame recording, as `drive eval` does) and reads its resident set size
(VmRSS) every 100 episodes. Appends a dated section to docs/RESULTS.md (--no-write to only print).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from results_file import append, heading

import drive
from drive.envs import ScenarioConfig
from drive.rollout import ExpertSource, run_episodes
from drive.seeding import scenario_seeds


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def throughput(n_episodes: int, repeats: int) -> dict[int, float]:
    scenario = ScenarioConfig(name="highway-fast")
    seeds = scenario_seeds("eval", 0, n_episodes)
    seconds = {1: 0.0, 2: 0.0}
    for _ in range(repeats):
        for workers in (1, 2):
            start = time.perf_counter()
            for _ in run_episodes(scenario, ExpertSource("rule"), seeds, n_workers=workers):
                pass
            seconds[workers] += time.perf_counter() - start
    return {w: repeats * n_episodes / s for w, s in seconds.items()}


def memory(n_episodes: int) -> list[tuple[int, float]]:
    scenario = ScenarioConfig(name="highway-fast", duration_s=10)
    samples = [(0, _rss_mib())]
    for i, _ in enumerate(
        run_episodes(scenario, ExpertSource("rule"), scenario_seeds("eval", 0, n_episodes)), 1
    ):
        if i % 100 == 0:
            samples.append((i, _rss_mib()))
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--memory-episodes", type=int, default=1000)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    lines = [
        heading("Rollout engine"),
        "",
        f"`python tools/bench/engine.py --episodes {args.episodes} --repeats {args.repeats} "
        f"--memory-episodes {args.memory_episodes}` (drive {drive.__version__}, rule expert, highway-fast)",
        "",
    ]
    rates = throughput(args.episodes, args.repeats)
    lines.append(
        f"- 1 worker {rates[1]:.2f} episodes/s, 2 workers {rates[2]:.2f} episodes/s: "
        f"{rates[2] / rates[1]:.2f}x (aim >= 1.8x)"
    )
    print(lines[-1], flush=True)
    samples = memory(args.memory_episodes)
    lines.append(
        "- resident memory of one worker (MiB) after N episodes: "
        + ", ".join(f"{n}: {rss:.0f}" for n, rss in samples)
        + f"; growth from episode 100 to {samples[-1][0]}: {samples[-1][1] - samples[1][1]:+.0f} MiB"
    )
    print(lines[-1], flush=True)
    if not args.no_write:
        append(lines)


if __name__ == "__main__":
    main()
