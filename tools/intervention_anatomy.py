"""What the safety driver of METRICS.md's autonomy intervenes for, policy by policy (counting mode).

Every counted intervention by kind; each imminent collision (box TTC under 1 s) by its cause, read at the frame
that triggered it from the neighbour with the least box TTC: the ego changing lanes towards a car a lane
further than its target lane, the ego changing lanes with a car elsewhere, a neighbour changing lanes towards
the ego, or closing in on a car in the ego's own lane.

    python tools/intervention_anatomy.py --policy rule --policy rule-far-lane --target-speeds 10,15,20,25,30 \\
        --policy-frequency 5 --sim batch --episodes 1000

Seeds are drive eval's held-out ones (9,000,000 + --first-seed on), so the counts match its reports.
"""

from __future__ import annotations  # noqa: I001

import argparse
import collections

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np

from drive.envs import LANE_WIDTH_M, ScenarioConfig
from drive.evaluate import scenario_for
from drive.metrics import MetricsConfig, autonomy_triggers, count_interventions, time_to_collision
from drive.policies import PolicyError, PolicySource, policy_settings
from drive.rollout import run_episodes
from drive.seeding import scenario_seeds

CAUSES = ("ego lane change, car a lane further", "ego lane change, other", "cut-in", "own lane", "other")


def imminent_cause(frames: dict[str, np.ndarray], i: int, metrics: MetricsConfig) -> str:
    """Why frame `i`'s box TTC is under the threshold: see the module docstring."""
    frame = {name: values[i : i + 1] for name, values in frames.items()}
    ttc = [
        time_to_collision(
            {name: (v[:, [k]] if name.startswith("nb_") else v) for name, v in frame.items()}, metrics
        )[0]
        for k in range(frames["nb_x_m"].shape[1])
    ]
    k = int(np.argmin(ttc))
    lateral = abs(float(frames["nb_y_m"][i, k] - frames["y_m"][i]))
    if frames["changing_lane"][i]:
        return CAUSES[0] if lateral > 1.5 * LANE_WIDTH_M else CAUSES[1]
    if abs(float(frames["nb_heading_rad"][i, k])) > 0.02:
        return CAUSES[2]
    return CAUSES[3] if lateral < LANE_WIDTH_M / 2 else CAUSES[4]


def anatomy(scenario: ScenarioConfig, spec: str, seeds: list[int], workers: int) -> collections.Counter:
    metrics, counts = MetricsConfig(), collections.Counter()
    for episode in run_episodes(scenario_for(scenario, spec), PolicySource(spec), seeds, n_workers=workers):
        frames, t = episode.frames, episode.frames["t_s"]
        triggers = autonomy_triggers(frames, episode.frame_dt_s, metrics)
        for when, kind in count_interventions(triggers, metrics.intervention_s):
            counts[kind] += 1
            if kind == "imminent_collision":
                counts[imminent_cause(frames, int(np.searchsorted(t, when)), metrics)] += 1
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", required=True, help="an expert name or LABEL=PATH")
    parser.add_argument("--scenario", default="highway-fast")
    parser.add_argument(
        "--target-speeds", help="speed set-points in m/s, e.g. 10,15,20,25,30 (default: the policies')"
    )
    parser.add_argument("--policy-frequency", type=int, help="decisions per second (default: the policies')")
    parser.add_argument("--observation", default="kinematics", choices=("kinematics", "image"))
    parser.add_argument("--sim", default="auto", choices=("auto", "batch", "fast", "stock"))
    parser.add_argument("--first-seed", type=int, default=0, help="offset into drive eval's held-out seeds")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    try:
        # Settings left unset are the policies' own (on images, the first image policy's camera), as in drive eval.
        settings = policy_settings(args.policy, args.observation)
        if args.target_speeds:
            settings["target_speeds_mps"] = tuple(float(v) for v in args.target_speeds.split(","))
        if args.policy_frequency:
            settings["policy_frequency_hz"] = args.policy_frequency
        scenario = ScenarioConfig(name=args.scenario, observation=args.observation, sim=args.sim, **settings)
        seeds = scenario_seeds("eval", args.first_seed, args.episodes)
        for spec in args.policy:
            PolicySource(spec).validate(scenario_for(scenario, spec))
    except (ValueError, PolicyError) as error:
        parser.error(str(error))
    kinds = ("imminent_collision", "erratic_lateral", "stall", "lane_keeping", "road_departure", "collision")
    print(f"| policy | interventions | {' | '.join(kinds)} | imminent: {' / '.join(CAUSES)} |")
    print(f"|---|---|{'---|' * len(kinds)}---|")
    for spec in args.policy:
        counts = anatomy(scenario, spec, seeds, args.workers)
        label = PolicySource(spec).label
        total = sum(counts[k] for k in kinds)
        causes = " / ".join(str(counts[c]) for c in CAUSES)
        print(f"| {label} | {total} | {' | '.join(str(counts[k]) for k in kinds)} | {causes} |", flush=True)


if __name__ == "__main__":
    main()
