"""How much of the score's TTC a per-decision reward can see: episodes whose frames fail the score's TTC term,
and how many of them a check at each decision finds.

    python tools/ttc_coverage.py --policy dagger=policies/highway-fast-dagger --episodes 300

The score fails an episode's TTC term when the box TTC (drive.metrics.time_to_collision) of any simulation
frame is below 0.95 s. A reward computed per decision reads only the observation after each decision: the
score reward's TTC term takes the leader's TTC in the lanes the ego spans (drive.rewards.time_to_leader_s); the
same box TTC can be computed from that observation too. `--ttc-penalty` reads every frame instead. Episodes come
from validation seeds (`--first-seed` is an offset into them), never held-out ones.
"""

from __future__ import annotations  # noqa: I001

import argparse

import drive  # noqa: F401  (before numpy and torch: it pins their CPU paths)
import numpy as np

from drive.envs import KINEMATICS_FEATURES, KINEMATICS_RANGES, ScenarioConfig
from drive.experts.scene import Scene
from drive.metrics import MetricsConfig, time_to_collision
from drive.policies import PolicySource
from drive.rewards import time_to_leader_s
from drive.rollout import run_episodes
from drive.seeding import scenario_seeds
from drive.sim.batch import dynamics

COLUMN = {name: i for i, name in enumerate(KINEMATICS_FEATURES)}


def _decoded(values: np.ndarray, feature: str) -> np.ndarray:
    low, high = KINEMATICS_RANGES[feature]
    return low + (values + 1.0) * 0.5 * (high - low)


def observed_frame(observation: np.ndarray) -> dict[str, np.ndarray]:
    """A kinematics observation as one recorded frame (ego at x = 0), for `time_to_collision`."""
    obs = np.asarray(observation, dtype=np.float64)
    ego, others = obs[0], obs[1:][obs[1:, COLUMN["presence"]] > 0.5]
    y = _decoded(ego[COLUMN["y"]], "y")
    vx, vy = _decoded(ego[COLUMN["vx"]], "vx"), _decoded(ego[COLUMN["vy"]], "vy")
    nb_vx, nb_vy = vx + _decoded(others[:, COLUMN["vx"]], "vx"), vy + _decoded(others[:, COLUMN["vy"]], "vy")
    size = np.full((1, len(others)), 1.0)
    return {
        "x_m": np.zeros(1),
        "y_m": np.array([y]),
        "heading_rad": np.array([np.arctan2(ego[COLUMN["sin_h"]], ego[COLUMN["cos_h"]])]),
        "speed_mps": np.array([np.hypot(vx, vy)]),
        "length_m": np.array([dynamics.LENGTH]),
        "width_m": np.array([dynamics.WIDTH]),
        "nb_x_m": _decoded(others[:, COLUMN["x"]], "x")[None],
        "nb_y_m": (y + _decoded(others[:, COLUMN["y"]], "y"))[None],
        "nb_heading_rad": np.arctan2(others[:, COLUMN["sin_h"]], others[:, COLUMN["cos_h"]])[None],
        "nb_speed_mps": np.hypot(nb_vx, nb_vy)[None],
        "nb_length_m": dynamics.LENGTH * size,
        "nb_width_m": dynamics.WIDTH * size,
    }


def coverage(scenario: ScenarioConfig, policy: str, seeds: list[int], workers: int) -> dict[str, int]:
    """Episodes, those failing the score's TTC, and those a per-decision check flags (each check, and with a
    failing frame too)."""
    config, lanes = MetricsConfig(), scenario.effective_lanes_count
    counts = dict.fromkeys(
        ("episodes", "frames fail", "leader", "leader and frames", "box", "box and frames"), 0
    )
    for episode in run_episodes(scenario, PolicySource(policy), seeds, n_workers=workers):
        after = episode.observations[1:]  # what each decision but the last led to
        frames_fail = bool(time_to_collision(episode.frames, config).min() < config.ttc_pass_s)
        leader = any(
            time_to_leader_s(Scene.from_observation(o, lanes), lanes) < config.ttc_pass_s for o in after
        )
        box = any(time_to_collision(observed_frame(o), config)[0] < config.ttc_pass_s for o in after)
        counts["episodes"] += 1
        counts["frames fail"] += frames_fail
        counts["leader"] += leader
        counts["leader and frames"] += leader and frames_fail
        counts["box"] += box
        counts["box and frames"] += box and frames_fail
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", action="append", required=True, help="an expert name or LABEL=PATH")
    parser.add_argument("--scenario", default="highway-fast")
    parser.add_argument("--first-seed", type=int, default=3000, help="offset into the validation seeds")
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    scenario = ScenarioConfig(name=args.scenario)
    seeds = scenario_seeds("validation", args.first_seed, args.episodes)
    for policy in args.policy:
        c = coverage(scenario, policy, seeds, args.workers)
        print(
            f"{policy}: {c['frames fail']} of {c['episodes']} episodes fail the score's TTC in some frame; "
            f"the leader's TTC after a decision flags {c['leader']} ({c['leader and frames']} of them), "
            f"the box TTC after a decision {c['box']} ({c['box and frames']} of them)"
        )


if __name__ == "__main__":
    main()
