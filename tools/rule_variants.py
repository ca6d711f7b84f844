"""Rule variants on validation seeds: collisions, speed, speed set-point requests, lane changes and autonomy.

    python tools/rule_variants.py --first 600 --episodes 600 --variant '{}' \
        --variant '{"speed_up_headway_s": 0.8}' --variant '{"lane_choice.far_lane_behind_m": 5}'

Each variant is a JSON object of `RuleConfig` fields (`lane_choice.FIELD` for those of its lane choice) that
replace those of the rule `drive` builds for the scenario (`drive.experts.expert_config`). Autonomy is
METRICS.md's, in counting mode, as `drive eval` reports it. Seeds come from the validation range (8,000,000 + first on), never from the held-out one,
so that tuning leaves the benchmarks' seeds alone.
"""

from __future__ import annotations  # noqa: I001

import argparse
import json
import time
from dataclasses import dataclass, fields, replace

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np

from drive.envs import ScenarioConfig
from drive.experts import expert_config
from drive.experts.lane_choice import LaneChoiceConfig
from drive.experts.rule import FASTER, SLOWER, RuleConfig, RuleExpert
from drive.metrics import MetricsConfig, autonomy_triggers, count_interventions
from drive.rollout import run_episodes
from drive.seeding import scenario_seeds


@dataclass(frozen=True)
class RuleVariant:
    """Picklable episode source: the rule with some thresholds replaced."""

    overrides: tuple[tuple[str, float], ...]

    def build(self, scenario: ScenarioConfig, env, seed: int):
        config = expert_config("rule", scenario)
        overrides = dict(self.overrides)
        lane_choice = {k.split(".", 1)[1]: v for k, v in overrides.items() if k.startswith("lane_choice.")}
        top = {k: v for k, v in overrides.items() if not k.startswith("lane_choice.")}
        config = replace(config, lane_choice=replace(config.lane_choice, **lane_choice), **top)
        return RuleExpert(
            scenario.effective_lanes_count, scenario.target_speeds, config, scenario.policy_dt_s
        )


def measure(scenario: ScenarioConfig, overrides: dict, first: int, n_episodes: int, n_workers: int) -> dict:
    episodes = list(
        run_episodes(
            scenario,
            RuleVariant(tuple(sorted(overrides.items()))),
            scenario_seeds("validation", first, n_episodes),
            n_workers=n_workers,
        )
    )
    metrics = MetricsConfig()
    elapsed_s = sum(len(e.frames["t_s"]) * e.frame_dt_s for e in episodes)  # as drive.metrics counts it
    interventions = sum(
        len(count_interventions(autonomy_triggers(e.frames, e.frame_dt_s, metrics), metrics.intervention_s))
        for e in episodes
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
        "interventions": interventions,
        "autonomy_pct": 100.0 * (1.0 - interventions * metrics.intervention_s / elapsed_s),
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
    parser.add_argument("--policy-frequency", type=int, help="decisions per second (default: the scenario's)")
    parser.add_argument("--density", type=float, help="traffic density (default: the scenario's)")
    parser.add_argument(
        "--variant",
        action="append",
        required=True,
        help="JSON object of RuleConfig fields, lane_choice.FIELD for the lane choice's",
    )
    args = parser.parse_args()
    try:
        speeds = tuple(float(v) for v in args.target_speeds.split(",")) if args.target_speeds else None
    except ValueError:
        parser.error(
            f"--target-speeds {args.target_speeds!r}: give m/s values separated by commas, e.g. 10,15,20,25,30"
        )
    try:
        scenario = ScenarioConfig(
            name=args.scenario,
            target_speeds_mps=speeds,
            policy_frequency_hz=args.policy_frequency,
            vehicles_density=args.density,
        )
    except ValueError as error:
        parser.error(str(error))
    known = {f.name for f in fields(RuleConfig)} | {f"lane_choice.{f.name}" for f in fields(LaneChoiceConfig)}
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
    print(
        "| variant | collisions | mean speed m/s | FASTER/SLOWER per min | lane changes per km | interventions "
        "| autonomy | seconds |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for text in args.variant:
        start = time.perf_counter()
        m = measure(scenario, json.loads(text), args.first, args.episodes, args.workers)
        print(
            f"| {text} | {m['collisions']}/{args.episodes} | {m['mean_speed_mps']:.2f} | "
            f"{m['speed_requests_per_min']:.1f} | {m['lane_changes_per_km']:.2f} | {m['interventions']} | "
            f"{m['autonomy_pct']:.2f}% | {time.perf_counter() - start:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
