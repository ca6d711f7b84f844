"""Rule variants on validation seeds: collisions, speed, speed set-point requests and lane changes.

    python tools/rule_variants.py --first 600 --episodes 600 --variant '{}' \
        --variant '{"speed_up_headway_s": 0.8}'

Each variant is a JSON object of `RuleConfig` fields that replace those of the rule `drive` builds for the
scenario (`drive.experts.expert_config`). Seeds come from the validation range (8,000,000 + first on), never from the held-out one,
so that tuning leaves the benchmarks' seeds alone.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, fields, replace

import numpy as np

from drive.envs import ScenarioConfig
from drive.experts import expert_config
from drive.experts.rule import FASTER, SLOWER, RuleConfig, RuleExpert
from drive.rollout import run_episodes
from drive.seeding import scenario_seeds


@dataclass(frozen=True)
class RuleVariant:
    """Picklable episode source: the rule with some thresholds replaced."""

    overrides: tuple[tuple[str, float], ...]

    def build(self, scenario: ScenarioConfig, env, seed: int):
        config = replace(expert_config("rule", scenario), **dict(self.overrides))
        return RuleExpert(scenario.effective_lanes_count, scenario.target_speeds, config)


def measure(scenario: ScenarioConfig, overrides: dict, first: int, n_episodes: int, n_workers: int) -> dict:
    episodes = list(
        run_episodes(
            scenario,
            RuleVariant(tuple(sorted(overrides.items()))),
            scenario_seeds("validation", first, n_episodes),
            n_workers=n_workers,
            record_frames=False,
        )
    )
    decisions = sum(len(e) for e in episodes)
    minutes = decisions * scenario.policy_dt_s / 60
    km = sum(float(e.ego["x_m"][-1] - e.ego["x_m"][0]) for e in episodes) / 1000
    return {
        "collisions": sum(e.crashed for e in episodes),
        "mean_speed_mps": float(np.mean(np.concatenate([e.ego["speed_mps"] for e in episodes]))),
        # FASTER or SLOWER requests, whether or not the set-point could move.
        "speed_requests_per_min": sum(int(np.isin(e.actions, [FASTER, SLOWER]).sum()) for e in episodes)
        / minutes,
        "lane_changes_per_km": sum(int((np.diff(e.ego["lane"]) != 0).sum()) for e in episodes) / km,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scenario", default="highway-fast")
    parser.add_argument("--first", type=int, default=0, help="offset into the validation seeds")
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument(
        "--target-speeds", help="speed set-points in m/s, e.g. 10,15,20,25,30 (default: highway-env's)"
    )
    parser.add_argument("--variant", action="append", required=True, help="JSON object of RuleConfig fields")
    args = parser.parse_args()
    try:
        speeds = tuple(float(v) for v in args.target_speeds.split(",")) if args.target_speeds else None
    except ValueError:
        parser.error(
            f"--target-speeds {args.target_speeds!r}: give m/s values separated by commas, e.g. 10,15,20,25,30"
        )
    try:
        scenario = ScenarioConfig(name=args.scenario, target_speeds_mps=speeds)
    except ValueError as error:
        parser.error(str(error))
    known = {f.name for f in fields(RuleConfig)}
    for text in args.variant:
        try:
            overrides = json.loads(text)
        except json.JSONDecodeError as error:
            parser.error(
                f"--variant {text!r} is not JSON ({error}): pass an object such as '{{\"brake_ttc_s\": 4.5}}'"
            )
        if not isinstance(overrides, dict) or set(overrides) - known:
            parser.error(
                f"--variant {text!r}: use an object of RuleConfig fields ({', '.join(sorted(known))})"
            )
    print("| variant | collisions | mean speed m/s | FASTER/SLOWER per min | lane changes per km | seconds |")
    print("|---|---|---|---|---|---|")
    for text in args.variant:
        start = time.perf_counter()
        m = measure(scenario, json.loads(text), args.first, args.episodes, args.workers)
        print(
            f"| {text} | {m['collisions']}/{args.episodes} | {m['mean_speed_mps']:.2f} | "
            f"{m['speed_requests_per_min']:.1f} | {m['lane_changes_per_km']:.2f} | {time.perf_counter() - start:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
