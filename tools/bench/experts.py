"""Expert quality benchmark: collision rate (95% Wilson interval), speed, return, road departures and
decisions per second of each scripted expert on held-out evaluation seeds.

    python tools/bench/experts.py --experts rule pursuit vi idle --episodes-fast 500 --episodes-highway 100

Appends a dated section to docs/RESULTS.md (--no-write to only print).
"""

from __future__ import annotations  # noqa: I001

import argparse
import platform
import sys
import time

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np
from results_file import append, heading

from drive.envs import ScenarioConfig, make_env
from drive.rollout import ExpertSource, run_episode, run_episodes
from drive.seeding import scenario_seeds
from drive.stats import wilson_interval

SLOW_SPEEDS = (10.0, 15.0, 20.0, 25.0, 30.0)


class _TimedPolicy:
    """Wraps a predictor and adds up the wall time spent deciding."""

    def __init__(self, policy):
        self.policy, self.seconds, self.calls = policy, 0.0, 0

    def predict(self, *args, **kwargs):
        start = time.perf_counter()
        out = self.policy.predict(*args, **kwargs)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out


def expert_decisions_per_s(expert: str, scenario: ScenarioConfig, n_episodes: int = 5) -> float:
    """Decisions per second of the expert alone (simulation excluded), over a few in-process episodes."""
    env = make_env(scenario)
    seconds = calls = 0
    for seed in scenario_seeds("eval", 0, n_episodes):
        timed = _TimedPolicy(ExpertSource(expert).build(scenario, env, seed))
        run_episode(env, timed, seed)
        seconds, calls = seconds + timed.seconds, calls + timed.calls
    env.close()
    return calls / max(seconds, 1e-9)


def bench(expert: str, scenario: ScenarioConfig, n_episodes: int, n_workers: int) -> dict:
    seeds = scenario_seeds("eval", 0, n_episodes)
    start = time.perf_counter()
    episodes = list(run_episodes(scenario, ExpertSource(expert), seeds, n_workers=n_workers))
    wall = time.perf_counter() - start
    steps = sum(len(e) for e in episodes)
    crashes = sum(e.crashed for e in episodes)
    lo, hi = wilson_interval(crashes, len(episodes))
    return {
        "expert": expert,
        "scenario": scenario.name,
        "speeds": "10-30" if scenario.target_speeds_mps else "default",
        "episodes": len(episodes),
        "collisions": crashes,
        "rate": crashes / len(episodes),
        "ci": (lo, hi),
        "speed": float(np.mean(np.concatenate([e.ego["speed_mps"] for e in episodes]))),
        "return": float(np.mean([e.episode_return for e in episodes])),
        "offroad": int(sum((~e.ego["on_road"]).any() for e in episodes)),
        # steps per second of one process: decisions plus simulation, over the wall time of all workers
        "steps_per_s": steps / (wall * n_workers),
        "decisions_per_s": expert_decisions_per_s(expert, scenario),
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--experts", nargs="+", default=["rule", "pursuit", "vi", "idle"])
    parser.add_argument("--episodes-fast", type=int, default=500)
    parser.add_argument("--episodes-highway", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--no-slow-speeds", action="store_true", help="skip the 10-30 m/s target-speed variant"
    )
    parser.add_argument("--only-slow-speeds", action="store_true", help="run only the 10-30 m/s variant")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()

    rows = []
    for expert in args.experts:
        action = "continuous" if expert == "pursuit" else "discrete"
        for name, n in (("highway-fast", args.episodes_fast), ("highway", args.episodes_highway)):
            if n <= 0:
                continue
            variants = [ScenarioConfig(name=name, action=action)]
            if action == "discrete" and expert in ("rule", "planner") and not args.no_slow_speeds:
                variants.append(ScenarioConfig(name=name, target_speeds_mps=SLOW_SPEEDS))
            if args.only_slow_speeds:
                variants = variants[1:]
            for scenario in variants:
                row = bench(expert, scenario, n, args.workers)
                rows.append(row)
                print(_format(row), flush=True)

    header = (
        "| expert | scenario | target speeds | episodes | collisions | rate [95% CI] | mean speed m/s "
        "| return | left road | expert decisions/s | env steps/s |\n|---|---|---|---|---|---|---|---|---|---|---|"
    )
    table = "\n".join([header, *(_format(r) for r in rows)])
    if not args.no_write:
        command = "python tools/bench/experts.py " + " ".join(sys.argv[1:])
        append(
            [
                heading("Expert quality"),
                "",
                f"Command: `{command}`  ",
                f"{platform.machine()}, Python {platform.python_version()}; drive {drive.__version__}; "
                "held-out evaluation seeds from 9,000,000.",
                "",
                table,
            ]
        )
    print(table)
    return 0


def _format(r: dict) -> str:
    lo, hi = r["ci"]
    return (
        f"| {r['expert']} | {r['scenario']} | {r['speeds']} | {r['episodes']} | {r['collisions']} | "
        f"{100 * r['rate']:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] | {r['speed']:.2f} | {r['return']:.2f} | "
        f"{r['offroad']} | {r['decisions_per_s']:.0f} | {r['steps_per_s']:.1f} |"
    )


if __name__ == "__main__":
    raise SystemExit(main())
